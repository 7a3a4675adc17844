//! shellmarch-vk: the unsafe Vulkan layer of shellmarch — the one crate with `ash` code.
//!
//! It loads Vulkan at run time, picks a device, and offers storage buffers, compute and
//! ray-tracing pipelines from SPIR-V, timed dispatches, command recording and acceleration
//! structures. It knows no shader and no domain type: the shaders, their host twins and the
//! stages built on them (scan, traversal, marching, the frame) are `shellmarch-gpu`'s. Crates
//! above it stay safe and see no ash types.
//!
//! ```no_run
//! use shellmarch_vk::{Context, DeviceRequest};
//! let ctx = Context::new(&DeviceRequest::ANY)?;
//! println!("{} ({})", ctx.features().device_name, ctx.selection().reason);
//! let buf = ctx.upload(&[3u32, 1, 4])?;
//! assert_eq!(ctx.download::<u32>(&buf)?, vec![3, 1, 4]);
//! # Ok::<(), shellmarch_vk::VkError>(())
//! ```
//!
//! # Design choices
//! - **Loaded, not linked**: `ash::Entry::load()` opens `libvulkan.so.1` at run time, so the
//!   binaries start (and report [`VkError::LoaderMissing`]) on machines without Vulkan.
//! - **Device choice is explicit and logged**: hardware before software, discrete >
//!   integrated > virtual, NVIDIA among equals, enumeration order last; an installed Mesa
//!   lavapipe never takes an NVIDIA GPU's place. `SHELLMARCH_DEVICE` (index or name substring)
//!   overrides. See [`select_device`].
//! - **Probe, don't assume**: [`Features`] records what the device has (ray queries exist on
//!   lavapipe, not on an H100) for the renderer to choose a traversal and to put in reports.
//! - **One compute queue, one fence per submission**: every call records a fresh command
//!   buffer, submits, and waits on a fence before returning, so no object can be freed while
//!   the GPU uses it, which is most of the safety contract. A [`Recording`] puts a whole
//!   frame (dispatches, indirect dispatches, fills, copies, timestamps) into one submission;
//!   [`Context::submissions`] counts them.
//! - **Memory through gpu-allocator**; buffers are storage buffers in device-local memory,
//!   moved through staging buffers. Arrays beyond `maxStorageBufferRange` are split with
//!   [`BigBuffer`] and bound as descriptor arrays.
//! - **Pipelines take SPIR-V words** ([`spirv_words`] turns embedded bytes into them); the
//!   WGSL shaders and their build live in `shellmarch-gpu`. Push constants carry per-dispatch
//!   parameters.
//!
//! # Safety contract
//! The public API is safe. Internally:
//! - Every [`Buffer`] and [`Pipeline`] holds an `Arc` of the device state, so the device,
//!   allocator and instance are destroyed after the last object made from them.
//! - Each submission waits for its fence before the call returns (on an error path it waits
//!   for the device to idle), so command buffers, descriptor pools, and the buffers a dispatch
//!   borrows are never destroyed while in use.
//! - Dispatches are checked on the host before submission: buffers and pipeline belong to this
//!   context, the buffer count and push-constant size match the pipeline, workgroup counts
//!   and binding sizes are within limits. Using a buffer of another context panics.
//! - Queue submission is serialised by a mutex; `Context` is `Send + Sync`.
//! - A lost device returns [`VkError::DeviceLost`] naming the last submitted dispatch(es).
//! - No wait is unbounded: a submission that runs past the context's GPU timeout
//!   (`SHELLMARCH_GPU_TIMEOUT_S`, default [`DEFAULT_GPU_TIMEOUT_S`]) returns
//!   [`VkError::Timeout`] naming it; the context is then marked hung, refuses later work, and
//!   leaks (rather than waits on) what the device may still use.
//! - [`Context::raw`] and [`Buffer::raw`] hand out ash handles and are `unsafe`; their docs
//!   state what the caller must uphold.

#![warn(missing_docs)]

mod big;
mod context;
mod error;
mod record;
mod rt;
mod select;

pub use big::BigBuffer;
pub use context::{
    validation_error_count, Buffer, Context, Dispatch, Features, Pipeline, RawHandles, Timing,
    Timings, DEFAULT_GPU_TIMEOUT_S,
};
pub use error::VkError;
pub use record::{Bind, Recording, RecordingTimes, MAX_MARKS};
pub use rt::{AccelerationStructure, RtPipeline, RtShaders, TlasInstance, Trace, IDENTITY_3X4};
pub use select::{
    select_device, AdapterInfo, DeviceKind, DeviceRequest, DeviceSelection, DEVICE_ENV,
    VENDOR_NVIDIA,
};

/// SPIR-V bytes (as embedded with `include_bytes!`) to words, whatever their alignment.
///
/// # Panics
/// If the bytes are not SPIR-V (length not a multiple of 4 or wrong magic number); the
/// embedded shaders are validated at build time.
pub fn spirv_words(bytes: &[u8]) -> Vec<u32> {
    ash::util::read_spv(&mut std::io::Cursor::new(bytes)).expect("embedded SPIR-V is valid")
}
