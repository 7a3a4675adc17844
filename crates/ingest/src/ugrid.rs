//! AFLR3 UGRID: reader for every binary variant (byte order, f32/f64 reals, i32/i64 integers,
//! C stream or Fortran unformatted records), a streaming writer, and per-type detection of the
//! pyramid and prism vertex conventions.
//!
//! Layout (the AFLR3 UGRID convention): 7 counts `nnodes ntri nquad ntet npyr nprism nhex`; `xyz`
//! interleaved; boundary triangles (×3) and quads (×4), 1-based; one surface id per boundary
//! face; tets (×4), pyramids (×5), prisms (×6), hexes (×8), 1-based; optional trailing data.
//!
//! ## Conventions
//! Tets and hexes are in VTK order in every tool. Pyramids and prisms are not:
//!
//! | convention | pyramid (VTK ← UGRID) | prism (VTK ← UGRID) |
//! |---|---|---|
//! | [`UgridConvention::Refine`] (NASA refine, AFLR3, meshio, Fun3D) | `[u1,u0,u3,u4,u2]` | `[u1,u0,u2,u4,u3,u5]` |
//! | [`UgridConvention::Umesh`] | `[u0,u1,u2,u3,u4]` | `[u3,u4,u5,u0,u1,u2]` |
//! | [`UgridConvention::Identity`] | `[u0,u1,u2,u3,u4]` | `[u0,u1,u2,u3,u4,u5]` |
//!
//! The reader detects the convention per type on each file. A signed volume cannot tell
//! pyramid maps apart (a wrong apex can keep the volume positive), so the test is the *corner
//! Jacobians*: an element counts as valid under a map when the scaled Jacobian (the triple
//! product of the three edges leaving a corner, divided by their lengths) is above
//! [`CORNER_JACOBIAN_MIN`] at every base corner of a pyramid (which also requires a planar-ish
//! base: with a wrong map one "base" corner lies in the plane of the true base and gives 0) and at
//! all six corners of a prism. The map under which most elements are valid wins (ties: the sum of
//! the per-element minimum scaled Jacobians, then refine). Refine's and umesh's prism maps give
//! the same prism (relabelled), so for prisms they always tie and refine is named; what can be
//! told apart, and matters, is refine/umesh versus the identity map, which inverts every prism.
//!
//! ## Modules
//! `variant` (variants and header counts), `convention` (convention detection), `read` (the
//! reader), `write` (the streaming writer).

mod convention;
mod read;
mod variant;
mod write;

pub use convention::{CandidateScore, ConventionCheck, UgridConvention, CORNER_JACOBIAN_MIN};
pub(crate) use read::{check_header, compact, parse, read_from};
pub use read::{read_ugrid, read_ugrid_with, UgridReadOptions, UgridReport};
pub use variant::{UgridCounts, UgridVariant};
pub use write::{write_ugrid, UgridWriteOptions, UgridWriteReport, UgridWriter};
