//! # shellmarch-gpu — the pipeline's GPU stages on `shellmarch-vk`
//!
//! Safe code only: cluster data goes to the device through `shellmarch-vk` buffers, and the
//! WGSL shaders in `shaders/` (compiled and validated by naga in this crate's `build.rs`, no
//! external compiler) do the work.
//! - [`consts`]: the constants shared with the shaders (written into their generated prelude).
//! - [`shaders`]: the SPIR-V of every shader; [`shared`]: the host twins of the structs in
//!   `shaders/shared.wgsl` ([`GpuSegment`], [`GpuFragment`], [`ScanParams`], [`BigParams`]).
//! - [`scan`]: the exclusive prefix sum ([`Scanner`], [`ScanScratch`], [`exclusive_scan`]).
//! - [`traverse`]: shell traversal on the GPU (compute-shader BVH walk everywhere; a
//!   ray-tracing pipeline, [`traverse_rt`], or ray queries, [`traverse_rq`], where the device
//!   has them) producing [`GpuSegment`]s.
//! - [`rays`]: the frame's rays, generated in the shaders from a pinhole rule; [`shell`]: what
//!   the traversals share (a cluster's shell on the device, push constants, errors);
//!   [`options`]: the traversal options, read from the environment by the CLI only.
//! - [`walk_emu`]: the compute walk emulated on the CPU in f32, for diagnosis.
//! - [`march`]: element marching of segments into fragments, the GPU twin of `shellmarch-march`.
//! - [`frame`]: the whole frame of one rank on the device (traversal, scan, march, deep
//!   compositing) in one submission.
//!
//! Every shader loop is bounded, and indices are clamped (naga `Restrict`), so an indexing bug
//! gives wrong numbers in a test instead of a lost device.

pub mod consts;
pub mod frame;
pub mod march;
pub mod options;
pub mod rays;
pub mod scan;
pub mod shared;
pub mod shell;
pub mod traverse;
pub mod traverse_rq;
pub mod traverse_rt;
pub mod walk_emu;

/// SPIR-V of the shaders in `shaders/`, compiled by `build.rs`.
pub mod shaders {
    include!(concat!(env!("OUT_DIR"), "/shaders.rs"));
}

pub use scan::{exclusive_scan, ScanScratch, Scanner, SCAN_BLOCK};
pub use shared::{BigParams, GpuFragment, GpuSegment, ScanParams};
