//! The GPU stages' basic pieces on a device: the struct layouts the shaders see, the exclusive
//! scan, and gathers through a [`BigBuffer`]'s descriptor array. Without a Vulkan device each
//! test prints `SKIP <test>: ...` and passes, unless `SHELLMARCH_REQUIRE_GPU=1`.

use shellmarch_gpu::{exclusive_scan, shaders, BigParams, GpuFragment, ScanParams, Scanner};
use shellmarch_testkit::{assert_no_validation_errors, gpu, Feature};
use shellmarch_vk::{spirv_words, BigBuffer, Timings};

fn cpu_exclusive_scan(v: &[u32]) -> Vec<u32> {
    let mut acc = 0u32;
    v.iter()
        .map(|&x| {
            let r = acc;
            acc = acc.wrapping_add(x);
            r
        })
        .collect()
}

/// Small deterministic generator (xorshift), so tests need no dependency and repeat exactly.
struct Rng(u64);
impl Rng {
    fn next_u32(&mut self) -> u32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 32) as u32
    }
}

#[test]
fn struct_roundtrip() {
    let Some(ctx) = gpu("struct_roundtrip", &[]) else {
        return;
    };
    const WRITTEN: usize = 2; // one more element stays untouched as a canary
    let canary = 0xdead_beefu32;
    let fill = |bytes: usize| {
        ctx.upload(&vec![canary; (WRITTEN + 1) * bytes / 4])
            .unwrap()
    };
    let fr = fill(size_of::<GpuFragment>());
    let sp = fill(size_of::<ScanParams>());
    let bp = fill(size_of::<BigParams>());
    let pipe = ctx
        .compute_pipeline(&spirv_words(shaders::STRUCT_ROUNDTRIP), "main", 3, 16)
        .unwrap();
    let params = ScanParams {
        count: WRITTEN as u32,
        ..Default::default()
    };
    ctx.dispatch(
        &pipe,
        &[&fr, &sp, &bp],
        bytemuck::bytes_of(&params),
        [WRITTEN as u32, 1, 1],
        "struct_roundtrip",
    )
    .unwrap();
    let frags: Vec<GpuFragment> = ctx.download(&fr).unwrap();
    let scans: Vec<ScanParams> = ctx.download(&sp).unwrap();
    let bigs: Vec<BigParams> = ctx.download(&bp).unwrap();
    for i in 0..WRITTEN {
        let b = 1000 * (i as u32 + 1);
        let f = |k: u32| (b + k) as f32;
        assert_eq!(
            frags[i],
            GpuFragment {
                rgba: [f(1), f(2), f(3), f(4)],
                depth: f(5),
                cluster: b + 6,
                pad: [b + 7, b + 8],
            }
        );
        let s = ScanParams {
            count: b + 1,
            pixels: b + 2,
            pad: [b + 3, b + 4],
        };
        assert_eq!(scans[i], s);
        let g = BigParams {
            chunk_elems: b + 1,
            chunk_count: b + 2,
            count: b + 3,
            pad: b + 4,
        };
        assert_eq!(bigs[i], g);
    }
    // The canary element after the written ones is untouched: strides agree.
    assert!(bytemuck::cast_slice::<_, u32>(&frags[WRITTEN..])
        .iter()
        .all(|&w| w == canary));
    assert!(bytemuck::cast_slice::<_, u32>(&scans[WRITTEN..])
        .iter()
        .all(|&w| w == canary));
    assert!(bytemuck::cast_slice::<_, u32>(&bigs[WRITTEN..])
        .iter()
        .all(|&w| w == canary));
    assert_no_validation_errors();
}

#[test]
fn exclusive_scan_matches_cpu() {
    let Some(ctx) = gpu("exclusive_scan_matches_cpu", &[]) else {
        return;
    };
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    for n in [1usize, 255, 256, 257, 1023, 1024, 1025, 100_000, 1_000_003] {
        let v: Vec<u32> = (0..n).map(|_| rng.next_u32() % 1000).collect();
        assert_eq!(
            exclusive_scan(ctx, &v).unwrap(),
            cpu_exclusive_scan(&v),
            "n = {n}"
        );
    }
    // Wrapping: totals past u32::MAX wrap like u32::wrapping_add.
    let v = vec![u32::MAX / 3; 5000];
    assert_eq!(exclusive_scan(ctx, &v).unwrap(), cpu_exclusive_scan(&v));
    assert!(exclusive_scan(ctx, &[]).unwrap().is_empty());
    assert_no_validation_errors();
}

#[test]
fn big_buffer_gather_across_chunks() {
    let Some(ctx) = gpu(
        "big_buffer_gather_across_chunks",
        &[Feature::NonUniformIndexing],
    ) else {
        return;
    };
    // 1000 u32 under a 1000-byte "maxStorageBufferRange": 4 chunks of 250.
    let data: Vec<u32> = (0..1000u32).map(|i| i * 7 + 3).collect();
    let big = BigBuffer::upload_with_limit(ctx, &data, 1000).unwrap();
    assert_eq!(big.chunks().len(), 4);
    // Gather through the descriptor array on the GPU, chunk boundaries included.
    let mut rng = Rng(3);
    let mut idx: Vec<u32> = vec![0, 249, 250, 251, 499, 500, 749, 750, 999];
    idx.extend((0..500).map(|_| rng.next_u32() % 1000));
    let ib = ctx.upload(&idx).unwrap();
    let out = ctx.alloc(idx.len() as u64 * 4).unwrap();
    let pipe = ctx
        .compute_pipeline_with_arrays(&spirv_words(shaders::BIG_GATHER), "main", &[4, 1, 1], 16)
        .unwrap();
    let params = BigParams {
        count: idx.len() as u32,
        ..BigParams::of(&big)
    };
    let mut bufs = big.bindings(4);
    bufs.extend([&ib, &out]);
    ctx.dispatch(
        &pipe,
        &bufs,
        bytemuck::bytes_of(&params),
        ctx.groups_for(idx.len() as u64, 64),
        "big_gather",
    )
    .unwrap();
    let got: Vec<u32> = ctx.download(&out).unwrap();
    let want: Vec<u32> = idx.iter().map(|&i| data[i as usize]).collect();
    assert_eq!(got, want);

    assert_no_validation_errors();
}

#[test]
fn timings_are_reported() {
    let Some(ctx) = gpu("timings_are_reported", &[]) else {
        return;
    };
    let data: Vec<u32> = (0..200_000).collect();
    let buf = ctx.upload(&data).unwrap();
    let scanner = Scanner::new(ctx).unwrap();
    let t = scanner.scan_in_place(ctx, &buf, data.len() as u64).unwrap();
    // 200 000 > 1024^1: two levels down, one back up.
    let labels: Vec<&str> = t.iter().map(|t| t.label.as_str()).collect();
    assert_eq!(labels, ["scan.blocks", "scan.blocks", "scan.add_offsets"]);
    let all: Timings = t.iter().collect();
    eprintln!("scan of 200k on {}: {:?}", ctx.features().device_name, all);
    if ctx.features().timestamps {
        assert!(t.iter().all(|t| t.gpu_ms.is_some_and(|ms| ms >= 0.0)));
    }
    assert!(all.total_ms() > 0.0);
    assert_no_validation_errors();
}
