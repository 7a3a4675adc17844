//! # shellmarch-topology — element connectivity and the outward shell of a cluster
//!
//! The pre-process of paper §III-A 2)–3), run once per cluster: which element lies across every
//! element face ([`Connectivity`]), and the faces with nothing across them, turned outward and
//! triangulated ([`Shell`]), which the shell BVH is built over and every ray segment starts from.
//!
//! ## Records
//! Elements are named by a packed 32-bit record in the style of PBRT's BVH nodes
//! ([`pack`]/[`unpack`]): bits 0–1 hold the [`ElemType`] code (0 tet, 1 pyramid, 2 wedge,
//! 3 hex), bits 2–31 the element's index within its type. [`FACE_NONE`] (all ones) is "nothing
//! there"; it would decode as hex 2³⁰−1, which [`ElemType::MAX_PER_TYPE`] keeps out of range, so
//! [`build`] refuses clusters with more elements of one type ([`TopologyError::TooManyElements`]).
//!
//! ## Connectivity
//! One `u32` per element face, faces in VTK order ([`ElemType::faces`]):
//! `neighbors[base[t] + i·t.num_faces() + f]` is the record across face `f` of element `i` of
//! type `t`, or [`FACE_NONE`]. Triangles and quads are matched separately. The default
//! ([`FaceSort::Bucket`]) never materialises face keys for the whole cluster: a counting sort
//! buckets the faces' 4-byte slots by their smallest vertex id (two sweeps over the elements:
//! histogram per thread, then scatter), and each bucket — a vertex's few faces — has its faces'
//! sorted vertex ids read back from the elements, packed into the narrowest integer that holds
//! them and the face's rank in the bucket (`u64` for triangles of clusters below 2²¹ vertices
//! or so, else `u128`), sorted in cache and matched on the spot; every slot is written once, so
//! the table needs no initial fill. Keys are ordered "by vertex set, then by slot", so the
//! result is deterministic and equal to the packed-item sorts kept for comparison
//! ([`FaceSort::Radix`]: faces keyed by their sorted local ids in one `u128` with the slot, an
//! MSD counting pass on the top bits and tiny bucket sorts; [`FaceSort::RadixLsd`];
//! [`FaceSort::Comparison`], rayon's `par_sort_unstable`). Measured rates are in
//! `docs/performance.md`.
//!
//! Problems are **reported, not repaired** ([`TopologyReport`]); the faces involved keep
//! [`FACE_NONE`] and therefore also appear in the shell:
//! - a face shared by more than two elements (non-manifold),
//! - a quad face whose four vertices are covered by two unmatched triangle faces of other
//!   elements (non-conforming hex/wedge/pyramid against tets),
//! - a face with a repeated vertex (degenerate); it is never matched.
//!
//! ## Shell
//! Every face with [`FACE_NONE`] is emitted, turned outward by the element's **own** orientation:
//! the face-table order, reversed only if the element is inverted beyond round-off
//! ([`Cluster::element_is_inverted`]: signed volume below minus its round-off tolerance), so
//! grossly inverted elements still give an outward shell. A **flat** element (|volume| within
//! the tolerance, e.g. a boundary-layer sliver whose volume rounds to 0 or slightly below) keeps
//! its VTK winding: the sign of a round-off volume says nothing, and the file's winding agrees
//! with the neighbours' in a conforming mesh. Quads are split by [`split_quad`], whose
//! diagonal goes through the vertex with the smallest *global* id, so the two clusters on either
//! side of a seam triangulate every seam quad identically whatever their local numbering.
//!
//! Each shell triangle is a [`ShellTri`] — the paper's int4: three local vertex ids,
//! counter-clockwise seen from outside, plus the packed record of the element behind it — and a
//! fifth word kept beside it, [`Shell::face`]: which face (VTK order) of that element the
//! triangle lies on. That is how the marcher starting from a shell hit knows its entry face: the
//! record gives type and index, `face` gives the face, and [`ElemType::faces`] the face's vertex
//! slots. All triangles of quad faces come first, in pairs `(2k, 2k+1)` — the halves
//! `[a, b, c]` and `[a, c, d]` of quad `(a, b, c, d)` — so the quad's fourth vertex is in the
//! partner triangle `j ^ 1` ([`Shell::face_vertices`]); triangle faces follow. The XOR-compacted
//! elements of `shellmarch-compact` need the whole entry face, not one half of it.
//!
//! ## Modules
//! - `build`: [`build`], [`BuildParams`], [`FaceSort`], the state the matching paths share;
//! - `connectivity`: [`Connectivity`] and its slot arithmetic;
//! - `bucket`: matching by buckets (the default); `sorted` (with `radix`): matching by sorted
//!   packed items;
//! - `nonconforming`: quads covered by two triangles of other elements;
//! - `shell`: [`Shell`], [`ShellTri`] and their construction;
//! - `report`: [`TopologyReport`] and the faces it names; `error`: [`TopologyError`];
//! - `synth`: synthetic clusters for tests and benchmarks.
//!
//! ```
//! use shellmarch_mesh::{Cluster, ElemType, FACE_NONE};
//! use shellmarch_topology::{build, pack};
//! let mut c = Cluster::new(0);
//! c.positions = vec![[0., 0., 0.], [1., 0., 0.], [0., 1., 0.], [0., 0., 1.], [1., 1., 1.]];
//! c.elements.tets = vec![[0, 1, 2, 3], [1, 2, 3, 4]];
//! c.derive_global_ids_from_positions();
//! let topo = build(&c).unwrap();
//! // Face 1 of tet 0 is (1, 2, 3), shared with tet 1.
//! assert_eq!(topo.conn.neighbor(ElemType::Tet, 0, 1), pack(ElemType::Tet, 1));
//! assert_eq!(topo.conn.neighbor(ElemType::Tet, 0, 0), FACE_NONE);
//! assert_eq!(topo.report.interior_pairs, 1);
//! assert_eq!(topo.shell.tris.len(), 6);
//! ```

mod bucket;
mod build;
mod connectivity;
mod error;
mod nonconforming;
mod radix;
mod report;
mod shell;
mod sorted;
pub mod synth;

pub use build::{build, build_with, BuildParams, FaceSort, Topology};
pub use connectivity::Connectivity;
pub use error::TopologyError;
pub use report::{FaceRef, NonConformingFace, NonManifoldFace, PhaseSeconds, TopologyReport};
pub use shell::{Shell, ShellTri};
/// The packed element records and the quad diagonal rule shared by topology and marching
/// (defined in `shellmarch-mesh`, beside [`FACE_NONE`], since every crate uses them).
pub use shellmarch_mesh::{pack, split_quad, unpack, ElemType, FACE_NONE};
