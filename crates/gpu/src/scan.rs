//! Exclusive prefix sums on the GPU (`shaders/scan.wgsl`), recorded into a frame or submitted alone.

use shellmarch_vk::{
    spirv_words, Bind, Buffer, Context, Dispatch, Pipeline, Recording, Timing, VkError,
};

use crate::{shaders, ScanParams};

/// The block-sum buffers of a scan of up to `n` elements, made once and reused by
/// [`Scanner::record`].
pub struct ScanScratch {
    n: u64,
    counts: Vec<u64>,
    sums: Vec<Buffer>,
    dummy: Buffer,
}

impl ScanScratch {
    /// Scratch for scans of up to `n` elements.
    pub fn new(ctx: &Context, n: u64) -> Result<ScanScratch, VkError> {
        let mut counts = vec![n.max(1)];
        while *counts.last().unwrap() > SCAN_BLOCK {
            counts.push(counts.last().unwrap().div_ceil(SCAN_BLOCK));
        }
        let mut sums = Vec::new();
        for &c in &counts[1..] {
            sums.push(ctx.alloc_uninit(c * 4, "scan block sums")?);
        }
        Ok(ScanScratch {
            n,
            counts,
            sums,
            dummy: ctx.alloc_uninit(4, "scan top sum")?,
        })
    }

    /// The largest scan this scratch serves.
    pub fn capacity(&self) -> u64 {
        self.n
    }
}

/// Elements one `scan_blocks` workgroup scans (`SCAN_BLOCK` in `shaders/scan.wgsl`).
pub const SCAN_BLOCK: u64 = 1024;
const SCAN_THREADS: u32 = 256;

/// The two scan pipelines, made once and reused.
pub struct Scanner {
    scan_blocks: Pipeline,
    add_offsets: Pipeline,
}

impl Scanner {
    /// Builds the pipelines of `shaders/scan.wgsl`.
    pub fn new(ctx: &Context) -> Result<Scanner, VkError> {
        let words = spirv_words(shaders::SCAN);
        let push = size_of::<ScanParams>() as u32;
        Ok(Scanner {
            scan_blocks: ctx.compute_pipeline(&words, "scan_blocks", 2, push)?,
            add_offsets: ctx.compute_pipeline(&words, "add_block_offsets", 2, push)?,
        })
    }

    /// Records an exclusive scan of the first `scratch.capacity()` u32 of `data` into `rec`,
    /// with barriers between its levels and after it.
    pub fn record(
        &self,
        rec: &mut Recording,
        data: &Buffer,
        scratch: &ScanScratch,
    ) -> Result<(), VkError> {
        let counts = &scratch.counts;
        let level = |k: usize| if k == 0 { data } else { &scratch.sums[k - 1] };
        let sum_of = |k: usize| scratch.sums.get(k).unwrap_or(&scratch.dummy);
        let push = |c: u64| -> [u8; 16] {
            bytemuck::cast(ScanParams {
                count: c as u32,
                ..Default::default()
            })
        };
        let groups = |c: u64| {
            rec_groups(
                c.div_ceil(SCAN_BLOCK) * SCAN_THREADS as u64,
                SCAN_THREADS,
                data,
            )
        };
        for (k, &c) in counts.iter().enumerate() {
            rec.dispatch(
                &self.scan_blocks,
                &[Bind::from(level(k)), Bind::from(sum_of(k))],
                &push(c),
                groups(c),
                "scan.blocks",
            )?;
            rec.barrier();
        }
        for k in (0..counts.len() - 1).rev() {
            rec.dispatch(
                &self.add_offsets,
                &[Bind::from(level(k)), Bind::from(sum_of(k))],
                &push(counts[k]),
                groups(counts[k]),
                "scan.add_offsets",
            )?;
            rec.barrier();
        }
        Ok(())
    }

    /// Scans the first `n` u32 of `data` in place (exclusive, wrapping), in one submission:
    /// block scans down the levels of block sums, then offset additions back up.
    pub fn scan_in_place(
        &self,
        ctx: &Context,
        data: &Buffer,
        n: u64,
    ) -> Result<Vec<Timing>, VkError> {
        assert!(
            n * 4 <= data.len_bytes(),
            "scan of {n} u32 over a smaller buffer"
        );
        if n == 0 {
            return Ok(Vec::new());
        }
        // Level k has counts[k] elements in levels[k]; levels[k + 1] holds its block sums.
        let mut counts = vec![n];
        while *counts.last().unwrap() > SCAN_BLOCK {
            counts.push(counts.last().unwrap().div_ceil(SCAN_BLOCK));
        }
        let mut sums = Vec::new();
        for &c in &counts[1..] {
            sums.push(ctx.alloc(c * 4)?);
        }
        let dummy = ctx.alloc(4)?; // the top level's block total goes nowhere
        let level = |k: usize| if k == 0 { data } else { &sums[k - 1] };
        let sum_of = |k: usize| sums.get(k).unwrap_or(&dummy);
        let push: Vec<[u8; 16]> = counts
            .iter()
            .map(|&c| {
                bytemuck::cast(ScanParams {
                    count: c as u32,
                    ..Default::default()
                })
            })
            .collect();
        let bufs: Vec<[&Buffer; 2]> = (0..counts.len()).map(|k| [level(k), sum_of(k)]).collect();
        let groups: Vec<[u32; 3]> = counts
            .iter()
            .map(|&c| ctx.groups_for(c.div_ceil(SCAN_BLOCK) * SCAN_THREADS as u64, SCAN_THREADS))
            .collect();
        let mut ds = Vec::new();
        for k in 0..counts.len() {
            ds.push(Dispatch {
                pipeline: &self.scan_blocks,
                buffers: &bufs[k],
                push_constants: &push[k],
                groups: groups[k],
                label: "scan.blocks",
            });
        }
        for k in (0..counts.len() - 1).rev() {
            ds.push(Dispatch {
                pipeline: &self.add_offsets,
                buffers: &bufs[k],
                push_constants: &push[k],
                groups: groups[k],
                label: "scan.add_offsets",
            });
        }
        ctx.dispatch_many(&ds)
    }
}

/// Exclusive prefix sum of `data` on the GPU (u32, wrapping like `u32::wrapping_add`).
pub fn exclusive_scan(ctx: &Context, data: &[u32]) -> Result<Vec<u32>, VkError> {
    if data.is_empty() {
        return Ok(Vec::new());
    }
    let buf = ctx.upload(data)?;
    Scanner::new(ctx)?.scan_in_place(ctx, &buf, data.len() as u64)?;
    ctx.download(&buf)
}

/// Workgroups covering `items` invocations (two-dimensional past 65535 groups), as
/// [`Context::groups_for`] with the conservative limit every device meets.
fn rec_groups(items: u64, workgroup_size: u32, _any: &Buffer) -> [u32; 3] {
    let groups = items.div_ceil(workgroup_size as u64);
    let max_x = 65_535u64;
    if groups <= max_x {
        [groups as u32, 1, 1]
    } else {
        [max_x as u32, groups.div_ceil(max_x) as u32, 1]
    }
}
