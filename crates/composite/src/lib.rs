//! # shellmarch-composite — deep compositing of per-pixel fragment lists across ranks
//!
//! Every rank renders its clusters into per-pixel lists of [`Fragment`]s (one per ray segment:
//! entry depth, premultiplied RGBA, cluster id). Because clusters are non-convex, a ray can leave
//! and re-enter a cluster, so the fragments of different ranks interleave along a ray and no
//! per-rank collapse followed by a rank-ordered blend (IceT) can be right. This crate implements
//! the paper's *deep compositor* (section III-D):
//!
//! 1. [`FragmentStore`] (or [`PixelLists::from_per_pixel`], or parallel rows through
//!    [`FragmentStore::par_rows_mut`]) collects fragments per pixel — unbounded
//!    ([`FragmentPolicy::All`]) or at most `max` with [`Overflow::Drop`] / [`Overflow::Merge`] —
//!    and [`FragmentStore::finish`] packs them, depth-sorted, into [`PixelLists`].
//! 2. [`composite`] splits the frame into `R` contiguous pixel ranges (direct send), agrees on the
//!    counter width (2, 4, 8 or 32 bits, [`counter_bits`]) from the longest list, exchanges
//!    packed counters and then fragments with all-to-all-v, merges each pixel's `R` sorted lists
//!    (scan of list heads or a binary heap, [`Merge`]), composites front to back with [`over`]
//!    and gathers the image on rank 0. [`Mode::Icet`] is the single-fragment baseline.
//! 3. [`Comm`] hides the transport: [`LocalComm`] for one process, `MpiComm` (feature `mpi`)
//!    for MPI. [`composite_virtual`] runs `R` virtual ranks in one process, bit for bit as
//!    [`composite`] over `R` real ranks.
//!
//! ## Determinism
//! The merge follows a total order: depth ([`f32::total_cmp`]), cluster id, source rank,
//! position in the source list (which keeps arrival order for equal depth and cluster). When
//! every cluster's fragments live on one rank, the composite is bitwise the same for 1 rank and
//! for `N` ranks, whatever the distribution. With [`Encoding::Compact8`] cluster ids are not sent,
//! so equal depths from different ranks are ordered by source rank (arrival order) instead.
//! `over` is computed with separate multiplies and adds, never fused.
//!
//! ## Host copies
//! The exchange goes through host memory. Full-precision fragments are sent straight from
//! [`PixelLists::frags`] and received straight into the merge buffer; counter packing, Compact8
//! encoding/decoding and unpacking the gathered frame are staging copies, counted in
//! [`CompositeStats::host_copies`] and [`CompositeStats::host_copy_bytes`].
//!
//! ## Errors
//! Input checks (frame size, list invariants, buffer limits) are agreed on by all ranks, so all
//! return the same [`CompositeError`]. A panic on one of several ranks calls [`Comm::abort`].
//!
//! ## Dump format (version 1)
//! [`save`] / [`save_with`] write one rank's lists; [`load`] / [`load_with_info`] read them back,
//! checking every header size against the file length before allocating. All integers and
//! floats are little-endian.
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 8 | magic `b"SMFRAGS\0"` |
//! | 8 | 4 | version, u32 = 1 |
//! | 12 | 4 | width, u32 |
//! | 16 | 4 | height, u32 |
//! | 20 | 4 | rank, u32 (< nranks) |
//! | 24 | 4 | nranks, u32 (≥ 1) |
//! | 28 | 4 | encoding, u32: 0 = Full, 1 = Compact8 |
//! | 32 | 8 | overflow events, u64 |
//! | 40 | 8 | fragment count `n`, u64 (≤ u32::MAX) |
//! | 48 | 4·(w·h+1) | offsets, u32: prefix sums of the list lengths, first 0, last `n` |
//! | … | 24·n or 8·n | fragments, pixel by pixel, each list depth-sorted |
//!
//! A Full fragment is f32 depth, f32 r, g, b, a (premultiplied), u32 cluster (24 bytes); a
//! Compact8 fragment is f32 depth then r, g, b, a as u8 (`round(clamp(c,0,1)·255)`, 8 bytes; it
//! loads with cluster 0). The file length must be exactly `48 + 4·(w·h+1) + n·size`.
//!
//! ## Example
//! Two clusters interleave along the ray: A.0 (rank 0), B.0 (rank 1), A.1 (rank 0), B.1 (rank 1),
//! as in the paper's Fig. 8. Deep compositing is the sorted composite; IceT is not.
//!
//! ```
//! use shellmarch_composite::*;
//! let red = |depth| Fragment::new(depth, [0.5, 0.0, 0.0, 0.5], 0); // cluster A
//! let green = |depth| Fragment::new(depth, [0.0, 0.5, 0.0, 0.5], 1); // cluster B
//! let mut rank0 = FragmentStore::new(1, 1, FragmentPolicy::All);
//! rank0.push(0, red(1.0)); // A.0
//! rank0.push(0, red(3.0)); // A.1
//! let mut rank1 = FragmentStore::new(1, 1, FragmentPolicy::All);
//! rank1.push(0, green(2.0)); // B.0
//! rank1.push(0, green(4.0)); // B.1
//! let ranks = [rank0.finish(), rank1.finish()];
//! let deep = composite_virtual(&ranks, Mode::Deep, &[]);
//! // A.0 + B.0/2 + A.1/4 + B.1/8 of each colour:
//! assert_eq!(deep.rgba[0], [0.5 + 0.125, 0.25 + 0.0625, 0.0, 0.9375]);
//! assert_eq!((deep.fragments[0], deep.depth[0]), (4, 1.0));
//! // IceT collapses each rank first (A = 0.75 red, B = 0.75 green), then blends A over B:
//! let icet = composite_virtual(&ranks, Mode::Icet, &[1.0, 2.0]);
//! assert_eq!(icet.rgba[0], [0.75, 0.1875, 0.0, 0.9375]);
//! ```
//!
//! ## Speed (measured on the project's 2-core machine, `cargo bench -p shellmarch-composite`)
//! Virtual ranks in one process (no network), 512² pixels, unique depths, best of 3, noisy
//! (other builds shared the cores). Deep, Full, scan merge, total / merge ms:
//! R = 2, F = 1: 14.9 / 6.2; R = 16, F = 4: 112 / 56; R = 64, F = 16 (3.9 M fragments):
//! 328 / 180. Scan beats the heap up to ~16 non-empty lists per pixel; at 256², R = 64,
//! F = 64 (~40 non-empty lists) the heap merges in 166 ms against 237 ms, hence
//! [`SCAN_MAX_LISTS`] = 16. Compact8 sends 2.4× fewer bytes (107 → 45 MB at R = 64, F = 16) but
//! in-process its encode/decode costs more than the memcpy it saves; its max abs error against
//! Full is 2.0e-3 (F = 1) to 8.9e-3 (F = 16).

mod comm;
mod composite;
mod counters;
mod dump;
mod fragment;
mod store;
pub mod synth;

#[cfg(feature = "mpi")]
pub use comm::MpiComm;
pub use comm::{Comm, LocalComm};
pub use composite::{
    composite, composite_virtual, composite_virtual_with, composite_with, pixel_range,
    CompositeError, CompositeParams, CompositeStats, Composited, Image, Merge, Mode,
    SCAN_MAX_LISTS,
};
pub use counters::{counter_bits, pack_counts, packed_len, unpack_counts};
pub use dump::{
    load, load_with_info, save, save_with, Dump, DumpError, DumpInfo, DUMP_HEADER_BYTES,
    DUMP_MAGIC, DUMP_VERSION,
};
pub use fragment::{over, Encoding, Fragment};
pub use store::{FragmentPolicy, FragmentStore, ListsError, Overflow, PixelLists, RowMut};
