//! # shellmarch-insitu — rendering inside a running solver
//!
//! A [`Session`] lives as long as the simulation. The solver hands over its mesh once
//! ([`Session::set_mesh`]: validation, connectivity, shells, compaction and shell BVH are built
//! once, and timed), then every N steps replaces the field ([`Session::set_field`]: only the
//! scalars are copied and uploaded, nothing is rebuilt — [`Session::counters`] shows it) and
//! renders any number of [`View`]s ([`Session::render`]). Rendering goes through the same
//! prepared scene and backends as `shellmarch render` (`shellmarch_render::backend`).
//!
//! Under MPI (feature `mpi`) a session works on a duplicate of the communicator it is given;
//! it never initialises, finalises or aborts MPI; every call that a rank could fail is agreed
//! across ranks, so an error is returned on every rank and the session stays usable. Its
//! threads are a rayon pool of [`Config::threads`].
//!
//! ```
//! use shellmarch_insitu::{Config, Connectivity, Part, Positions, Session, View, Association};
//! use shellmarch_insitu::LocalComm;
//!
//! // One hexahedron (VTK order) split into nothing: a unit cube with a field x + y + z.
//! let xyz: Vec<f64> = (0..8)
//!     .flat_map(|i| [(i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64])
//!     .collect();
//! let hex = [0u32, 1, 3, 2, 4, 5, 7, 6];
//! let part = Part::new(
//!     0,
//!     Positions::F64(&xyz),
//!     Connectivity::ByType { tets: &[], pyramids: &[], wedges: &[], hexes: &hex },
//! );
//! let cfg = Config { backend: shellmarch_insitu::Backend::Cpu, threads: Some(1), ..Config::default() };
//! let mut s = Session::new(&LocalComm, cfg).unwrap();
//! s.set_mesh(&[part]).unwrap();
//! let view = View::builder()
//!     .camera([3.0, -4.0, 2.5], [0.5, 0.5, 0.5])
//!     .size(32, 24)
//!     .preset("Cool to Warm")
//!     .range(0.0, 3.0)
//!     .build()
//!     .unwrap();
//! for step in 0..3 {
//!     let t: Vec<f64> = xyz.chunks(3).map(|p| p[0] + p[1] + p[2] + step as f64).collect();
//!     s.set_field("T", Association::Point, &[&t]).unwrap();
//!     let frame = s.render(&view).unwrap();
//!     let img = frame.image().expect("rank 0 has the image");
//!     assert!(img.rgba.iter().any(|p| p[3] > 0.0));
//! }
//! // Built once, whatever the number of steps.
//! assert_eq!(s.counters().topology_builds, 1);
//! assert_eq!(s.counters().scalar_updates, 3);
//! ```

pub mod capi;
mod mesh;
mod view;

pub use mesh::{Connectivity, Part, Positions};
pub use shellmarch_composite::{Image, LocalComm};
pub use shellmarch_mesh::Association;
pub use shellmarch_render::backend::Counters;
pub use view::{Backend, Config, Fragments, Mode, Traversal, View, ViewBuilder};

use shellmarch_composite::Comm;
use shellmarch_render::backend::{agree_with, PrepareSpec, PreparedScene};
use shellmarch_render::RenderError;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

/// What a session call can fail with. Bad solver input names the part, the array and the
/// entry; it is returned on every rank and leaves the session as it was.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    #[error("part {part}: array `{array}` has {got} entries, expected {want}")]
    Length {
        part: usize,
        array: &'static str,
        got: usize,
        want: usize,
    },
    #[error("part {part}: array `{array}`, element {index}: vertex index {value} is out of range 0..{limit}")]
    Index {
        part: usize,
        array: &'static str,
        index: usize,
        value: i64,
        limit: usize,
    },
    #[error("part {part}: array `{array}`, {what} {index}: not a finite number")]
    NotFinite {
        part: usize,
        array: &'static str,
        what: &'static str,
        index: usize,
    },
    #[error("part {part}: array `types`, cell {cell}: VTK cell type {vtk_type} is not a volume element (10 tet, 11 voxel, 12 hex, 13 wedge, 14 pyramid)")]
    CellType {
        part: usize,
        cell: usize,
        vtk_type: u8,
    },
    #[error("part {part}: array `offsets`, cell {cell}: {problem}")]
    Offsets {
        part: usize,
        cell: usize,
        problem: String,
    },
    #[error("{got} parts given, this rank's mesh has {want}")]
    PartCount { got: usize, want: usize },
    #[error("part {part}: the connectivity differs from set_mesh's (set_positions keeps the topology; call set_mesh for a new one)")]
    TopologyChanged { part: usize },
    #[error("field `{name}`: {problem}")]
    Field { name: String, problem: String },
    #[error("no mesh: call set_mesh first")]
    NoMesh,
    #[error("view key `{key}`: {problem}")]
    View { key: &'static str, problem: String },
    #[error("environment variable {variable}={value:?}: expected {expected}")]
    Env {
        variable: &'static str,
        value: String,
        expected: &'static str,
    },
    #[error("rank {rank} failed: {message}")]
    OtherRank { rank: usize, message: String },
    #[error("the session's thread pool")]
    ThreadPool(#[source] rayon::ThreadPoolBuildError),
    #[error(transparent)]
    Scene(#[from] shellmarch_render::scene::SceneError),
    #[error("rendering")]
    Render(#[from] RenderError),
    #[error(transparent)]
    Output(#[from] shellmarch_render::output::OutputError),
}

/// A communicator a session can work on: it duplicates it ([`LocalComm`] alone; with feature
/// `mpi`, any rsmpi `SimpleCommunicator`).
pub trait SessionComm {
    #[doc(hidden)]
    fn dup_for_session(&self) -> Box<dyn Comm>;
}

impl SessionComm for LocalComm {
    fn dup_for_session(&self) -> Box<dyn Comm> {
        Box::new(LocalComm)
    }
}

#[cfg(feature = "mpi")]
impl SessionComm for mpi::topology::SimpleCommunicator {
    fn dup_for_session(&self) -> Box<dyn Comm> {
        use mpi::topology::Communicator;
        Box::new(shellmarch_composite::MpiComm::from_world(
            Communicator::duplicate(self),
        ))
    }
}

/// What a part needs beyond its prepared cluster: where the solver's cells went, its cell and
/// connectivity facts for later checks.
struct PartInfo {
    cell_to_element: Option<Vec<u32>>,
    cells: usize,
    vertices: usize,
    connectivity_hash: u64,
}

/// A rendering session on one communicator (see the crate docs).
pub struct Session {
    comm: Box<dyn Comm>,
    pool: std::sync::Arc<rayon::ThreadPool>,
    cfg: Config,
    scene: Option<PreparedScene>,
    parts: Vec<PartInfo>,
    field: String,
    timings: BTreeMap<String, f64>,
}

/// One rendered frame: the image on rank 0, timings and counters on every rank.
pub struct Frame {
    image: Option<Image>,
    background: [f64; 4],
    /// Seconds by stage on this rank (`frame` for the whole call; `upload` when the frame
    /// uploaded the mesh to the device; the backend's stages).
    pub timings: BTreeMap<String, f64>,
    pub counters: Counters,
    /// The report of this rank, as `shellmarch render --report` writes it per rank.
    pub report: shellmarch_render::RankReport,
}

impl Frame {
    /// The image (premultiplied linear RGBA f32 and depth per pixel), on rank 0 only.
    pub fn image(&self) -> Option<&Image> {
        self.image.as_ref()
    }

    /// Writes the image as an 8-bit sRGB PNG over the view's background; on ranks other than
    /// 0 does nothing. Returns whether it wrote.
    pub fn write_png(&self, path: &Path) -> Result<bool, Error> {
        match &self.image {
            Some(img) => {
                shellmarch_render::output::write_png(path, img, self.background)?;
                Ok(true)
            }
            None => Ok(false),
        }
    }

    /// Writes the image as an EXR (R, G, B, A premultiplied, Z depth, fragments); on ranks
    /// other than 0 does nothing. Returns whether it wrote.
    pub fn write_exr(&self, path: &Path) -> Result<bool, Error> {
        match &self.image {
            Some(img) => {
                let d = shellmarch_render::output::Diagnostics { steps: None };
                shellmarch_render::output::write_exr(path, img, &d)?;
                Ok(true)
            }
            None => Ok(false),
        }
    }
}

impl Session {
    /// A session on a duplicate of `comm` (collective over it). MPI must be initialised by the
    /// solver and is left as it is; drop the session before finalising MPI.
    pub fn new(comm: &dyn SessionComm, cfg: Config) -> Result<Session, Error> {
        Self::with_comm(comm.dup_for_session(), cfg)
    }

    /// A session on a communicator this crate already wraps (used by the C ABI).
    #[doc(hidden)]
    pub fn with_comm(comm: Box<dyn Comm>, cfg: Config) -> Result<Session, Error> {
        let mut b = rayon::ThreadPoolBuilder::new().thread_name(|i| format!("shellmarch-{i}"));
        if let Some(n) = cfg.threads {
            b = b.num_threads(n);
        }
        let pool = agree(comm.as_ref(), b.build().map_err(Error::ThreadPool))?.into();
        Ok(Session {
            comm,
            pool,
            cfg,
            scene: None,
            parts: Vec::new(),
            field: "field".into(),
            timings: BTreeMap::new(),
        })
    }

    /// This rank and the number of ranks.
    pub fn rank(&self) -> (usize, usize) {
        (self.comm.rank(), self.comm.size())
    }

    /// Hands over this rank's parts (collective). Every array is checked (lengths, indices,
    /// finite coordinates, cell types), then validation, topology, compaction and the shell
    /// BVH are built, once; the device upload follows with the first frame. Replaces any
    /// earlier mesh. Until [`Session::set_field`] the field is 0 on every vertex.
    pub fn set_mesh(&mut self, parts: &[Part<'_>]) -> Result<(), Error> {
        let t0 = Instant::now();
        let comm = self.comm.as_ref();
        let converted: Result<Vec<_>, Error> = self.pool.install(|| {
            parts
                .iter()
                .enumerate()
                .map(|(k, p)| mesh::convert(k, p))
                .collect()
        });
        let converted = agree(comm, converted)?;
        let convert_s = t0.elapsed().as_secs_f64();
        let mut clusters = Vec::with_capacity(converted.len());
        let mut infos = Vec::with_capacity(converted.len());
        for mut c in converted {
            let nv = c.cluster.positions.len();
            c.cluster.fields = vec![shellmarch_mesh::Field::scalar(
                &self.field,
                Association::Point,
                vec![0.0; nv],
            )];
            infos.push(PartInfo {
                cell_to_element: c.cell_to_element,
                cells: c.cells,
                vertices: nv,
                connectivity_hash: c.connectivity_hash,
            });
            clusters.push(c.cluster);
        }
        let spec = PrepareSpec {
            path: self.cfg.name.clone().into(),
            field: self.field.clone(),
            reorder: Default::default(),
            repair: self.cfg.repair,
            validation: self.cfg.validation(),
            backend: self.cfg.backend_key(),
            traversal: self.cfg.traversal_key(),
            traversal_options: Default::default(),
            device_options: Default::default(),
            cpu_options: Default::default(),
            pool: Some(self.pool.clone()),
        };
        let t1 = Instant::now();
        let ps = PreparedScene::new(clusters, spec, comm)?;
        self.timings.clear();
        self.timings
            .insert("set_mesh".into(), t0.elapsed().as_secs_f64());
        self.timings.insert("set_mesh.check".into(), convert_s);
        self.timings
            .insert("set_mesh.prepare".into(), t1.elapsed().as_secs_f64());
        for (k, v) in &ps.report.stages_s {
            self.timings.insert(format!("set_mesh.{k}"), *v);
        }
        self.scene = Some(ps);
        self.parts = infos;
        Ok(())
    }

    /// Replaces the rendered field (collective): `values[k]` for part `k`, per vertex
    /// (`Point`) or per cell in the solver's cell order (`Cell`; ghosts' values are ignored).
    /// Copies the scalars and recomputes their ranges; nothing else is rebuilt, and on the
    /// device only the scalars are uploaded. Non-finite values are allowed (they are
    /// transparent). A wrong count is an error naming the field and part, on every rank.
    pub fn set_field(
        &mut self,
        name: &str,
        association: Association,
        values: &[&[f64]],
    ) -> Result<(), Error> {
        let comm = self.comm.as_ref();
        let check = || -> Result<(), Error> {
            if self.scene.is_none() {
                return Err(Error::NoMesh);
            }
            if values.len() != self.parts.len() {
                return Err(Error::PartCount {
                    got: values.len(),
                    want: self.parts.len(),
                });
            }
            for (k, (v, p)) in values.iter().zip(&self.parts).enumerate() {
                let (want, what) = match association {
                    Association::Point => (p.vertices, "vertices"),
                    Association::Cell => (p.cells, "cells"),
                };
                if v.len() != want {
                    return Err(Error::Field {
                        name: name.into(),
                        problem: format!(
                            "part {k}: {} values, the part has {want} {what}",
                            v.len()
                        ),
                    });
                }
            }
            Ok(())
        };
        agree(comm, check())?;
        let t0 = Instant::now();
        let ps = self.scene.as_mut().expect("checked");
        let result = (|| -> Result<(), Error> {
            // Cell values in element order, only while they are handed over (not kept).
            let mut scratch = Vec::new();
            for (k, v) in values.iter().enumerate() {
                let vals: &[f64] = match (association, &self.parts[k].cell_to_element) {
                    (Association::Cell, Some(map)) => {
                        let n = map.iter().filter(|&&m| m != u32::MAX).count();
                        scratch.clear();
                        scratch.resize(n, 0.0);
                        for (c, &m) in map.iter().enumerate() {
                            if m != u32::MAX {
                                scratch[m as usize] = v[c];
                            }
                        }
                        &scratch
                    }
                    _ => v,
                };
                ps.set_scalar(k, association, vals)?;
            }
            Ok(())
        })();
        agree(comm, result)?;
        self.field = name.into();
        self.timings
            .insert("set_field".into(), t0.elapsed().as_secs_f64());
        Ok(())
    }

    /// Moves the mesh's vertices (collective): the same parts as [`Session::set_mesh`] with
    /// new positions and the same connectivity (checked). Recomputes only what depends on
    /// positions: bounds, the default step's statistics, orientation checks, and refits
    /// the shell BVH (its tree kept, boxes recomputed bottom-up; `counters().bvh_refits`); the
    /// device copy is uploaded again before the next frame. Timed in
    /// [`Session::timings`] (`set_positions.*`, each stage summed over the parts).
    pub fn set_positions(&mut self, parts: &[Part<'_>]) -> Result<(), Error> {
        let t0 = Instant::now();
        let comm = self.comm.as_ref();
        let checked = self.pool.install(|| -> Result<Vec<_>, Error> {
            if self.scene.is_none() {
                return Err(Error::NoMesh);
            }
            if parts.len() != self.parts.len() {
                return Err(Error::PartCount {
                    got: parts.len(),
                    want: self.parts.len(),
                });
            }
            let mut out = Vec::with_capacity(parts.len());
            for (k, p) in parts.iter().enumerate() {
                let c = mesh::convert(k, p)?;
                if c.connectivity_hash != self.parts[k].connectivity_hash
                    || c.cluster.positions.len() != self.parts[k].vertices
                {
                    return Err(Error::TopologyChanged { part: k });
                }
                let v = c.cluster.validate();
                if self.cfg.strict && v.inverted_total() + v.mirrored_total() > 0 {
                    return Err(Error::Render(RenderError::Inverted {
                        path: self.cfg.name.clone().into(),
                        count: v.inverted_total() + v.mirrored_total(),
                        examples: format!("part {k}"),
                    }));
                }
                out.push(c.cluster.positions);
            }
            Ok(out)
        });
        let positions = agree(comm, checked)?;
        let check_s = t0.elapsed().as_secs_f64();
        let ps = self.scene.as_mut().expect("checked");
        // The scene times each part's update by stage; the session reports their sums.
        let mut stage_s = BTreeMap::<String, f64>::new();
        let r = (|| -> Result<(), Error> {
            for (k, p) in positions.iter().enumerate() {
                ps.set_positions(k, p)?;
                for (name, v) in &ps.positions_s {
                    *stage_s.entry(name.clone()).or_default() += v;
                }
            }
            Ok(())
        })();
        agree(comm, r)?;
        self.timings.insert("set_positions.check".into(), check_s);
        for (k, v) in stage_s {
            self.timings.insert(format!("set_positions.{k}"), v);
        }
        self.timings
            .insert("set_positions".into(), t0.elapsed().as_secs_f64());
        Ok(())
    }

    /// Renders `view` (collective): the image on rank 0. Views may differ from frame to frame
    /// (cameras, transfer functions): all reuse the prepared state.
    pub fn render(&mut self, view: &View) -> Result<Frame, Error> {
        let t0 = Instant::now();
        let comm = self.comm.as_ref();
        let ps = agree(comm, self.scene.as_mut().ok_or(Error::NoMesh))?;
        let scene = view.scene(&self.field, &self.cfg);
        let uploads = ps.counters.device_uploads;
        let out = (|| -> Result<_, RenderError> {
            let spec = ps.frame_spec(&scene, view.size, comm)?;
            let out = ps.render(&spec, comm)?;
            Ok((spec, out))
        })();
        let (spec, out) = out?;
        let mut image = out.image.map(|(img, _)| img);
        if let Some(img) = &mut image {
            if matches!(
                spec.params.mode,
                shellmarch_march::Mode::PathLength | shellmarch_march::Mode::ElementCount
            ) {
                for (p, &n) in img.rgba.iter_mut().zip(&img.fragments) {
                    p[3] = if n > 0 { 1.0 } else { 0.0 };
                }
            }
        }
        let mut timings = ps.report.stages_s.clone();
        if ps.counters.device_uploads == uploads {
            timings.remove("upload");
        }
        timings.insert("frame".into(), t0.elapsed().as_secs_f64());
        if let Some(u) = timings.get("upload") {
            self.timings.insert("first_upload".into(), *u);
        }
        Ok(Frame {
            image,
            background: scene.render.background,
            timings,
            counters: ps.counters,
            report: ps.report.clone(),
        })
    }

    /// Values per part a field of `association` needs (vertices or the solver's cells).
    pub fn part_sizes(&self, association: Association) -> Vec<usize> {
        self.parts
            .iter()
            .map(|p| match association {
                Association::Point => p.vertices,
                Association::Cell => p.cells,
            })
            .collect()
    }

    /// How often each structure was built or replaced.
    pub fn counters(&self) -> Counters {
        self.scene
            .as_ref()
            .map_or_else(Counters::default, |s| s.counters)
    }

    /// Seconds of the last `set_mesh` (`set_mesh`, `set_mesh.topology`, `set_mesh.bvh_build`,
    /// ...), of the first device upload (`first_upload`, apart from `set_mesh`), the last
    /// `set_field` and `set_positions`.
    pub fn timings(&self) -> &BTreeMap<String, f64> {
        &self.timings
    }

    /// Host bytes the session holds beyond the solver's arrays, by structure (this rank).
    pub fn bytes(&self) -> BTreeMap<String, u64> {
        let mut b = self.scene.as_ref().map(|s| s.bytes()).unwrap_or_default();
        let maps: u64 = self
            .parts
            .iter()
            .map(|p| p.cell_to_element.as_ref().map_or(0, |m| m.len() as u64 * 4))
            .sum();
        b.insert("cell_map".into(), maps);
        // Allocated beyond the lengths counted above, where the vectors are reachable.
        let unused: u64 = self
            .scene
            .iter()
            .flat_map(|s| s.clusters())
            .map(|p| {
                let (c, t, k) = (&p.cluster, &p.topo, &p.compact);
                slack(&c.positions)
                    + slack(&c.global_ids)
                    + slack(&t.conn.neighbors)
                    + slack(&t.shell.tris)
                    + slack(&t.shell.face)
                    + slack(&p.scalar)
                    + slack(&k.tets)
                    + slack(&k.pyramids)
                    + slack(&k.wedges)
                    + slack(&k.hexes)
                    + k.order.iter().map(slack).sum::<u64>()
            })
            .sum();
        b.insert("unused_capacity".into(), unused);
        b
    }

    /// The backend that renders (`"cpu"` or `"vulkan"`), once a mesh is set.
    pub fn backend(&self) -> Option<&'static str> {
        self.scene.as_ref().map(|s| s.backend().name())
    }
}

/// Bytes a vector has allocated beyond its length.
fn slack<T>(v: &Vec<T>) -> u64 {
    ((v.capacity() - v.len()) * std::mem::size_of::<T>()) as u64
}

fn agree<T>(comm: &dyn Comm, r: Result<T, Error>) -> Result<T, Error> {
    agree_with(comm, r, |rank, message| Error::OtherRank { rank, message })
}
