//! Host twins of the structs in `shaders/shared.wgsl`, field for field, in the same order.
//!
//! Each is `#[repr(C)]` + [`bytemuck::Pod`] with explicit padding; the size and field-offset
//! asserts below fail the build if a field moves, `tests/layouts.rs` compares them with naga's
//! layout of the WGSL, and `tests/stages.rs::struct_roundtrip` checks on a device that the
//! shader sees the same layout. Change both files together.

use bytemuck::{Pod, Zeroable};
use core::mem::{offset_of, size_of};
use shellmarch_vk::BigBuffer;

/// One ray segment's integrated colour (WGSL `Fragment`, 32 bytes, 16-byte aligned there).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct GpuFragment {
    /// Premultiplied (associated) colour and opacity.
    pub rgba: [f32; 4],
    /// Entry distance along the ray; lists are sorted by it, nearest first.
    pub depth: f32,
    /// Cluster that produced the fragment.
    pub cluster: u32,
    /// Explicit padding to WGSL's 16-byte struct alignment.
    pub pad: [u32; 2],
}
const _: () = assert!(size_of::<GpuFragment>() == 32);
const _: () = assert!(offset_of!(GpuFragment, depth) == 16);
const _: () = assert!(offset_of!(GpuFragment, cluster) == 20);

/// Parameters of the scan and count dispatches (WGSL `ScanParams`, 16 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct ScanParams {
    /// Elements scanned, or fragments counted.
    pub count: u32,
    /// Pixels (count pass only).
    pub pixels: u32,
    /// Padding.
    pub pad: [u32; 2],
}
const _: () = assert!(size_of::<ScanParams>() == 16);

/// Parameters of a gather through a [`BigBuffer`] (WGSL `BigParams`, 16 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct BigParams {
    /// Elements per chunk (all chunks but the last are full).
    pub chunk_elems: u32,
    /// Number of chunks.
    pub chunk_count: u32,
    /// Number of gathers.
    pub count: u32,
    /// Padding.
    pub pad: u32,
}
const _: () = assert!(size_of::<BigParams>() == 16);

impl BigParams {
    /// The chunk geometry of `big` for a shader (`count` left for the caller).
    pub fn of(big: &BigBuffer) -> BigParams {
        BigParams {
            chunk_elems: u32::try_from(big.chunk_elems()).unwrap_or(u32::MAX),
            chunk_count: big.chunks().len() as u32,
            count: 0,
            pad: 0,
        }
    }
}

/// One ray segment through one cluster, from shell traversal to marching (WGSL `Segment`, 32 B).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct GpuSegment {
    /// Pixel index `y * width + x`.
    pub pixel: u32,
    /// Index of the cluster in the frame's cluster list (not its id).
    pub cluster: u32,
    /// Packed element record behind the entry face (low 2 bits type, high 30 bits index).
    pub rec: u32,
    /// Entry face of that element, VTK face order.
    pub face: u32,
    /// Ray parameter of the entry.
    pub t_in: f32,
    /// Ray parameter of the shell exit found by traversal.
    pub t_exit: f32,
    /// Padding.
    pub pad: [u32; 2],
}
const _: () = assert!(size_of::<GpuSegment>() == 32);
const _: () = assert!(offset_of!(GpuSegment, t_in) == 16);
