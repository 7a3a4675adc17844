//! # shellmarch-gpu — the pipeline's GPU stages on `shellmarch-vk`
//!
//! Safe code only: cluster data goes to the device through `shellmarch-vk` buffers, and the
//! WGSL shaders in `shaders/` do the work.
//! - [`traverse`]: shell traversal on the GPU (compute-shader BVH walk everywhere; a
//!   ray-tracing pipeline, [`traverse_rt`], or ray queries, [`traverse_rq`], where the device
//!   has them) producing
//!   [`shellmarch_vk::GpuSegment`]s.
//! - [`rays`]: the frame's rays, generated in the shaders from a pinhole rule; [`shell`]: what
//!   the traversals share (a cluster's shell on the device, push constants, errors);
//!   [`options`]: the traversal options, read from the environment by the CLI only.
//! - [`walk_emu`]: the compute walk emulated on the CPU in f32, for diagnosis.
//! - [`march`]: element marching of segments into fragments, the GPU twin of `shellmarch-march`.
//! - [`frame`]: the whole frame of one rank on the device (traversal, scan, march, deep
//!   compositing) in one submission.

pub mod frame;
pub mod march;
pub mod options;
pub mod rays;
pub mod shell;
pub mod traverse;
pub mod traverse_rq;
pub mod traverse_rt;
pub mod walk_emu;
