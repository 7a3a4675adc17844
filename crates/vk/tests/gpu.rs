//! GPU tests as data: each test states what it needs; without a Vulkan device (or the
//! feature) it prints `SKIP <test>: <reason> (adapter: ...)` to stderr and passes, unless
//! `SHELLMARCH_REQUIRE_GPU=1`, which turns every skip into a failure (set it on real GPUs).

use std::sync::OnceLock;

use shellmarch_vk::{
    exclusive_scan, fragment_offsets, resolve_fragments, resolve_fragments_with, shaders,
    spirv_words, BigBuffer, BigParams, Context, DeviceKind, DeviceRequest, Features, FrameParams,
    GpuFragment, ScanParams, VkError,
};

/// What a test needs from the device.
#[derive(Clone, Copy, Default)]
struct Needs {
    non_uniform_indexing: bool,
}

fn require_gpu() -> bool {
    std::env::var("SHELLMARCH_REQUIRE_GPU").is_ok_and(|v| v == "1")
}

fn skip(test: &str, reason: &str, adapter: &str) {
    let msg = format!("SKIP {test}: {reason} (adapter: {adapter})");
    if require_gpu() {
        panic!("{msg}, and SHELLMARCH_REQUIRE_GPU=1");
    }
    eprintln!("{msg}");
}

/// One context for the whole test binary (device creation costs; lavapipe has 2 cores here).
fn shared_context() -> &'static Result<Context, String> {
    static CTX: OnceLock<Result<Context, String>> = OnceLock::new();
    CTX.get_or_init(|| {
        let _ = tracing_subscriber::fmt()
            .with_env_filter("info")
            .with_test_writer()
            .try_init();
        Context::new(&DeviceRequest::ANY).map_err(|e| e.to_string())
    })
}

/// The shared context if it exists and has what `needs` asks for; else prints a skip.
fn gpu(test: &str, needs: Needs) -> Option<&'static Context> {
    match shared_context() {
        Err(e) => {
            skip(test, &format!("no Vulkan device: {e}"), "none");
            None
        }
        Ok(ctx) => {
            let f = ctx.features();
            if needs.non_uniform_indexing && !f.storage_buffer_array_non_uniform_indexing {
                skip(
                    test,
                    "needs non-uniform storage-buffer array indexing",
                    &f.device_name,
                );
                return None;
            }
            Some(ctx)
        }
    }
}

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
    fn unit(&mut self) -> f32 {
        (self.next_u32() >> 8) as f32 / (1u32 << 24) as f32
    }
}

#[test]
fn device_selection_logs_choice() {
    let Some(ctx) = gpu("device_selection_logs_choice", Needs::default()) else {
        return;
    };
    let sel = ctx.selection();
    let f: &Features = ctx.features();
    let chosen = &sel.adapters[sel.chosen];
    eprintln!("chose {} because {}", chosen.name, sel.reason);
    let json = serde_json::to_string(f).unwrap();
    assert!(json.contains("\"max_storage_buffer_range\""));
    if chosen.is_software {
        // Software only because nothing else exists (or it was asked for by name).
        let hw = sel.adapters.iter().any(|a| a.usable && !a.is_software);
        let named = std::env::var(shellmarch_vk::DEVICE_ENV).is_ok();
        assert!(
            !hw || named,
            "software device chosen over hardware: {sel:?}"
        );
        assert!(
            sel.reason.contains("no hardware GPU") || named,
            "{}",
            sel.reason
        );
        assert!(f.is_software);
    } else {
        assert_ne!(chosen.kind, DeviceKind::Cpu);
    }
    if f.driver_name.contains("llvmpipe") {
        // Measured lavapipe facts (TOOLCHAIN.md).
        assert_eq!(f.max_storage_buffer_range, 128 << 20);
        assert!(f.ray_query && f.int64 && f.atomic_int64);
    }
}

/// Runs this test binary again with `SHELLMARCH_DEVICE` set, checking the override reaches
/// device selection (a child process, since setting env vars under parallel tests races).
#[test]
fn device_override_env() {
    let Some(ctx) = gpu("device_override_env", Needs::default()) else {
        return;
    };
    let name = ctx.features().device_name.clone();
    let needle: String = name.split_whitespace().next().unwrap().to_lowercase();
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "override_child",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(shellmarch_vk::DEVICE_ENV, &needle)
        .env("SHELLMARCH_OVERRIDE_CHILD", &name)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout) + String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{text}");
    assert!(text.contains("OVERRIDE_OK"), "{text}");

    let bad = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "override_child",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(shellmarch_vk::DEVICE_ENV, "no-such-device-anywhere")
        .env("SHELLMARCH_OVERRIDE_CHILD", "!")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&bad.stdout) + String::from_utf8_lossy(&bad.stderr);
    assert!(bad.status.success(), "{text}");
    assert!(text.contains("OVERRIDE_REJECTED"), "{text}");
}

/// Child half of `device_override_env`; does nothing in a normal run.
#[test]
fn override_child() {
    let Ok(expect) = std::env::var("SHELLMARCH_OVERRIDE_CHILD") else {
        return;
    };
    match Context::new(&DeviceRequest::HARDWARE_ONLY) {
        Ok(ctx) if expect != "!" => {
            assert_eq!(ctx.features().device_name, expect);
            assert!(ctx.selection().reason.contains(shellmarch_vk::DEVICE_ENV));
            eprintln!("OVERRIDE_OK {}", ctx.selection().reason);
        }
        Err(e @ VkError::NoMatchingDevice { .. }) if expect == "!" => {
            assert!(e.to_string().contains("no-such-device-anywhere"));
            eprintln!("OVERRIDE_REJECTED {e}");
        }
        other => panic!("unexpected: {other:?}"),
    }
}

#[test]
fn struct_roundtrip() {
    let Some(ctx) = gpu("struct_roundtrip", Needs::default()) else {
        return;
    };
    const WRITTEN: usize = 2; // one more element stays untouched as a canary
    let canary = 0xdead_beefu32;
    let fill = |bytes: usize| {
        ctx.upload(&vec![canary; (WRITTEN + 1) * bytes / 4])
            .unwrap()
    };
    let fr = fill(size_of::<GpuFragment>());
    let fp = fill(size_of::<FrameParams>());
    let sp = fill(size_of::<ScanParams>());
    let bp = fill(size_of::<BigParams>());
    let pipe = ctx
        .compute_pipeline(&spirv_words(shaders::STRUCT_ROUNDTRIP), "main", 4, 16)
        .unwrap();
    let params = ScanParams {
        count: WRITTEN as u32,
        ..Default::default()
    };
    ctx.dispatch(
        &pipe,
        &[&fr, &fp, &sp, &bp],
        bytemuck::bytes_of(&params),
        [WRITTEN as u32, 1, 1],
        "struct_roundtrip",
    )
    .unwrap();
    let frags: Vec<GpuFragment> = ctx.download(&fr).unwrap();
    let frames: Vec<FrameParams> = ctx.download(&fp).unwrap();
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
        assert_eq!(
            frames[i],
            FrameParams {
                width: b + 1,
                height: b + 2,
                pixel_count: b + 3,
                fragment_count: b + 4,
                max_steps: b + 5,
                opaque_alpha: f(6),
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
    assert!(bytemuck::cast_slice::<_, u32>(&frames[WRITTEN..])
        .iter()
        .all(|&w| w == canary));
    assert!(bytemuck::cast_slice::<_, u32>(&scans[WRITTEN..])
        .iter()
        .all(|&w| w == canary));
    assert!(bytemuck::cast_slice::<_, u32>(&bigs[WRITTEN..])
        .iter()
        .all(|&w| w == canary));
}

#[test]
fn exclusive_scan_matches_cpu() {
    let Some(ctx) = gpu("exclusive_scan_matches_cpu", Needs::default()) else {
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
}
