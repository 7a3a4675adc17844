//! # shellmarch-ingest — mesh files in, shellmarch clusters out (and back)
//!
//! Reads the unstructured-grid formats simulation codes and ParaView write into the
//! [`shellmarch_mesh::Mesh`] data model, and writes clusters back as VTU/PVTU:
//!
//! - **`.vtu`** in every encoding: `ascii`, inline `binary` (base64; `UInt32` or `UInt64`
//!   headers; header and data as one base64 stream or as two), `appended` raw or base64, each
//!   optionally zlib-compressed (`vtkZLibDataCompressor` blocks), either byte order.
//! - **`.pvtu`**: every `<Piece Source=...>` becomes one cluster (id = piece index).
//! - **`.vtk`** legacy `UNSTRUCTURED_GRID`, versions 2.0–4.2 and 5.1, ASCII and BINARY.
//! - **`.pvd`**: a collection of the above; one time step is chosen by [`TimeStep`].
//!
//! What the readers do beyond decoding, following the counting rules of the reference data:
//! lower-dimensional cells are skipped and counted; quadratic/higher-order cells and polyhedra
//! are an error (or a counted skip with [`ReadOptions::skip_unsupported`]); ghost cells
//! (`vtkGhostType & 1`) are dropped; each cluster keeps only the vertices its cells use; global
//! vertex ids come from `vtkOriginalPointIds` / `GlobalNodeId` when present and otherwise from
//! the positions ([`shellmarch_mesh::Cluster::derive_global_ids_from_positions`]); cell fields are
//! permuted into element order (tets, pyramids, wedges, hexes). A file can be split into
//! clusters by a cell array ([`ReadOptions::clusters_by`]).
//!
//! Untrusted input: every size read from a file is checked against the bytes present before
//! anything is allocated, indices and offsets are range-checked, and errors name the file and
//! the byte offset or cell. No input makes the readers panic.
//!
//! ```no_run
//! use shellmarch_ingest::{read, ReadOptions};
//! let r = read("mesh.pvtu".as_ref(), &ReadOptions::default())?;
//! println!("{} clusters, {} points ({})", r.mesh.clusters.len(), r.mesh.points(), r.format);
//! # Ok::<(), shellmarch_ingest::IngestError>(())
//! ```

mod assemble;
mod binary;
pub mod convert;
mod counts;
mod error;
pub mod fun3d;
mod progress;
mod select;
pub mod ugrid;
mod vtk;
mod vtu;
mod vtu_piece;
mod write;
mod xmltree;

pub use convert::{convert, merge_clusters, ConvertOptions, ConvertReport, OutputFormat};
pub use counts::{piece_counts, PieceCounts};
pub use error::IngestError;
pub use fun3d::{
    read_fun3d, read_fun3d_with, write_fun3d_dump, Fun3dReadOptions, Fun3dReport, Fun3dStep,
    Fun3dWriteOptions,
};
pub use ugrid::{
    read_ugrid, read_ugrid_with, write_ugrid, UgridConvention, UgridReadOptions, UgridReport,
    UgridVariant, UgridWriteOptions, UgridWriter,
};
pub use write::{write_pvtu, write_vtu, WriteOptions};

use assemble::{assemble, Assembled, RawPiece};
use shellmarch_mesh::{Association, Component, Mesh};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Which arrays to load.
#[derive(Clone, Debug, Default, PartialEq)]
pub enum FieldSelection {
    /// Every point and cell array (except the ones consumed as global ids and ghost flags).
    #[default]
    All,
    /// No fields (geometry, global ids and ghost flags only).
    None,
    /// Exactly these; a name that no array has is an error listing the available ones.
    /// Arrays not listed are not decoded.
    Only(Vec<FieldRequest>),
}

/// One requested field.
#[derive(Clone, Debug, PartialEq)]
pub struct FieldRequest {
    pub name: String,
    /// `None`: keep all components. `Some(c)`: reduce to that component or the magnitude (the
    /// field keeps its name).
    pub component: Option<Component>,
}

impl FieldRequest {
    /// All components of `name`.
    pub fn new(name: impl Into<String>) -> Self {
        FieldRequest {
            name: name.into(),
            component: None,
        }
    }
}

/// Which time step of a `.pvd` to read.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum TimeStep {
    /// The largest time value.
    #[default]
    Last,
    /// The i-th distinct time value in increasing order.
    Index(usize),
    /// The time value equal to this (relative tolerance 1e-9).
    Value(f64),
}

/// How to read.
#[derive(Clone, Debug, PartialEq)]
pub struct ReadOptions {
    /// Which arrays to load.
    pub fields: FieldSelection,
    /// A cell array whose distinct values split each file into clusters (ids in increasing value
    /// order). Only when set.
    pub clusters_by: Option<String>,
    /// For `.pvd`.
    pub time_step: TimeStep,
    /// Read only these clusters: PVTU piece indices (other piece files are not opened), or,
    /// with `clusters_by`, cluster ids. `None` = all.
    pub pieces: Option<Vec<usize>>,
    /// Skip (and count) quadratic/higher-order cells and polyhedra instead of failing.
    pub skip_unsupported: bool,
    /// Show a progress bar on large inputs.
    pub progress: bool,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            fields: FieldSelection::All,
            clusters_by: None,
            time_step: TimeStep::Last,
            pieces: None,
            skip_unsupported: false,
            progress: false,
        }
    }
}

/// What [`read`] gives.
#[derive(Clone, Debug, PartialEq)]
pub struct ReadResult {
    pub mesh: Mesh,
    /// Cells that are not volume cells (and unsupported ones with `skip_unsupported`).
    pub skipped_cells: usize,
    /// The same, per kind (`"triangle"`, `"quad"`, `"line"`, `"vertex"`, `"quadratic_tetra"`, …).
    pub skipped_by_kind: BTreeMap<String, usize>,
    /// Ghost cells (`vtkGhostType & 1`) dropped.
    pub ghost_cells_dropped: usize,
    /// The format and encoding read, e.g. `"vtu (appended raw, zlib, UInt64 header)"`.
    pub format: String,
}

impl ReadResult {
    fn empty(format: String) -> Self {
        ReadResult {
            mesh: Mesh::default(),
            skipped_cells: 0,
            skipped_by_kind: BTreeMap::new(),
            ghost_cells_dropped: 0,
            format,
        }
    }
    fn absorb(&mut self, a: Assembled) {
        self.mesh.clusters.extend(a.clusters);
        self.skipped_cells += a.skipped_cells;
        for (k, v) in a.skipped_by_kind {
            *self.skipped_by_kind.entry(k).or_default() += v;
        }
        self.ghost_cells_dropped += a.ghost_cells_dropped;
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Vtu,
    Pvtu,
    Vtk,
    Pvd,
    /// Binary AFLR3 UGRID (`*.<variant>.ugrid`, `*.ugrid64`).
    Ugrid,
    /// A Fun3D partitioned dump (`<prefix>` or `<prefix>_mesh.lb4.<i>`).
    Fun3d,
}

fn kind_of(path: &Path) -> Result<Kind, IngestError> {
    if ugrid::UgridVariant::from_path(path).is_some() {
        return Ok(Kind::Ugrid);
    }
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    match ext.as_deref() {
        Some("vtu") => Ok(Kind::Vtu),
        Some("pvtu") => Ok(Kind::Pvtu),
        Some("vtk") => Ok(Kind::Vtk),
        Some("pvd") => Ok(Kind::Pvd),
        _ if fun3d::find_dump(path).is_some() => Ok(Kind::Fun3d),
        _ => Err(IngestError::UnsupportedFormat {
            path: path.into(),
            msg: "unknown extension (expected .vtu, .pvtu, .vtk, .pvd, a binary UGRID such as .lb8.ugrid, or a Fun3D dump prefix with <prefix>_mesh.lb4.<i> files)".into(),
        }),
    }
}

pub(crate) fn read_bytes(path: &Path) -> Result<Vec<u8>, IngestError> {
    std::fs::read(path).map_err(|source| IngestError::Io {
        path: path.into(),
        source,
    })
}

/// Reads a mesh file; the format follows from the extension (`.vtu`, `.pvtu`, `.vtk`, `.pvd`,
/// binary UGRID `.<variant>.ugrid` / `.ugrid64` via [`read_ugrid`]).
pub fn read(path: &Path, opts: &ReadOptions) -> Result<ReadResult, IngestError> {
    read_kind(path, opts, true)
}

fn read_kind(path: &Path, opts: &ReadOptions, allow_pvd: bool) -> Result<ReadResult, IngestError> {
    match kind_of(path)? {
        Kind::Vtu | Kind::Vtk => read_single(path, opts),
        Kind::Pvtu => read_pvtu(path, opts),
        Kind::Pvd if allow_pvd => read_pvd(path, opts),
        Kind::Pvd => Err(IngestError::UnsupportedFormat {
            path: path.into(),
            msg: "a .pvd inside a .pvd".into(),
        }),
        Kind::Ugrid => Ok(ugrid::read_ugrid(path, None, opts)?.0),
        Kind::Fun3d => Ok(fun3d::read_fun3d(path, opts)?.0),
    }
}

/// Reads and decodes one `.vtu`/`.vtk` file; `bar`: show a progress spinner for a large file
/// (not inside a PVTU, whose bar counts pieces).
fn raw_single(
    path: &Path,
    opts: &ReadOptions,
    bar: bool,
) -> Result<(RawPiece, String), IngestError> {
    let data = read_bytes(path)?;
    let bar = if bar {
        progress::file(opts, data.len() as u64, path)
    } else {
        None
    };
    let r = match kind_of(path)? {
        Kind::Vtk => vtk::read_vtk_raw(path, &data, opts),
        _ => vtu::read_vtu_raw(path, &data, opts),
    };
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    r
}

/// A spinner for one large file (UGRID and other single-file readers).
pub(crate) fn progress_bar(
    opts: &ReadOptions,
    len: u64,
    path: &Path,
) -> Option<indicatif::ProgressBar> {
    progress::file(opts, len, path)
}

fn keep(opts: &ReadOptions, id: usize) -> bool {
    opts.pieces.as_ref().is_none_or(|p| p.contains(&id))
}

fn read_single(path: &Path, opts: &ReadOptions) -> Result<ReadResult, IngestError> {
    if opts.clusters_by.is_none() && !keep(opts, 0) {
        let label = match kind_of(path)? {
            Kind::Vtk => "vtk".to_string(),
            _ => "vtu".to_string(),
        };
        return Ok(ReadResult::empty(label));
    }
    let (raw, label) = raw_single(path, opts, true)?;
    let mut a = assemble(path, raw, 0, opts.skip_unsupported)?;
    if opts.clusters_by.is_some() {
        a.clusters.retain(|c| keep(opts, c.id as usize));
    }
    let mut r = ReadResult::empty(label);
    r.absorb(a);
    Ok(r)
}

/// Resolves a piece or data-set file name relative to the directory of `index`.
fn relative(index: &Path, name: &str) -> PathBuf {
    let p = Path::new(name);
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        index.parent().unwrap_or(Path::new("")).join(p)
    }
}

/// Reads the selected pieces of a `.pvtu` in parallel (rayon, one piece per task; each task
/// reads, decodes and assembles its file), then gathers the clusters in piece order.
fn read_pvtu(path: &Path, opts: &ReadOptions) -> Result<ReadResult, IngestError> {
    use rayon::prelude::*;
    let data = read_bytes(path)?;
    let d = vtu::parse_pvtu(path, &data)?;
    let n = d.sources.len();
    let mut todo: Vec<(usize, PathBuf)> = Vec::new();
    for (i, src) in d.sources.iter().enumerate() {
        let piece_path = relative(path, src);
        if kind_of(&piece_path)? != Kind::Vtu {
            return Err(IngestError::UnsupportedFormat {
                path: path.into(),
                msg: format!("piece {i} ({src}) is not a .vtu"),
            });
        }
        if opts.clusters_by.is_none() && !keep(opts, i) {
            continue;
        }
        todo.push((i, piece_path));
    }
    let bar = progress::pieces(opts, path, &todo);
    let split = opts.clusters_by.is_some();
    let done: Vec<Result<(Assembled, String), IngestError>> = todo
        .par_iter()
        .map(|(i, piece_path)| {
            let (raw, label) = raw_single(piece_path, opts, false)?;
            // with clusters_by, ids are renumbered in piece order below
            let base = if split { 0 } else { *i as u32 };
            let a = assemble(piece_path, raw, base, opts.skip_unsupported)?;
            if let Some(b) = &bar {
                b.inc(std::fs::metadata(piece_path).map_or(0, |m| m.len()));
            }
            Ok((a, label))
        })
        .collect();
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    let mut res = ReadResult::empty(String::new());
    let mut inner = String::new();
    let mut next_id: u32 = 0;
    for r in done {
        let (mut a, label) = r?;
        inner = label;
        if split {
            let k = a.clusters.len() as u32;
            for c in &mut a.clusters {
                c.id = c.id.saturating_add(next_id);
            }
            next_id = next_id.saturating_add(k);
            a.clusters.retain(|c| keep(opts, c.id as usize));
        }
        res.absorb(a);
    }
    res.format = format!("pvtu ({n} pieces; {inner})");
    Ok(res)
}

fn pvd_select(
    path: &Path,
    sets: &[(f64, u64, String)],
    ts: TimeStep,
) -> Result<(f64, Vec<String>), IngestError> {
    let mut times: Vec<f64> = sets.iter().map(|s| s.0).collect();
    times.sort_by(f64::total_cmp);
    times.dedup();
    let avail = || times.iter().map(|t| t.to_string()).collect::<Vec<_>>();
    let t = match ts {
        TimeStep::Last => times.last().copied(),
        TimeStep::Index(i) => times.get(i).copied(),
        TimeStep::Value(v) => times
            .iter()
            .copied()
            .find(|&t| (t - v).abs() <= 1e-9 * v.abs().max(t.abs()).max(1e-300)),
    }
    .ok_or_else(|| IngestError::TimeStep {
        path: path.into(),
        requested: match ts {
            TimeStep::Last => "last".into(),
            TimeStep::Index(i) => format!("index {i}"),
            TimeStep::Value(v) => format!("value {v}"),
        },
        available: avail(),
    })?;
    let mut files: Vec<(u64, String)> = sets
        .iter()
        .filter(|s| s.0 == t)
        .map(|s| (s.1, s.2.clone()))
        .collect();
    files.sort_by_key(|f| f.0);
    Ok((t, files.into_iter().map(|f| f.1).collect()))
}

fn read_pvd(path: &Path, opts: &ReadOptions) -> Result<ReadResult, IngestError> {
    let data = read_bytes(path)?;
    let sets = vtu::parse_pvd(path, &data)?;
    let (t, files) = pvd_select(path, &sets, opts.time_step)?;
    let mut res = ReadResult::empty(String::new());
    let mut labels = Vec::new();
    for f in files {
        let fp = relative(path, &f);
        let mut r = read_kind(&fp, opts, false)?;
        // several parts per time step: renumber clusters after the ones before
        let base = res.mesh.clusters.len() as u32;
        if base > 0 {
            for c in &mut r.mesh.clusters {
                c.id = c.id.saturating_add(base);
            }
        }
        labels.push(r.format.clone());
        let a = Assembled {
            clusters: std::mem::take(&mut r.mesh.clusters),
            skipped_cells: r.skipped_cells,
            skipped_by_kind: r.skipped_by_kind,
            ghost_cells_dropped: r.ghost_cells_dropped,
        };
        res.absorb(a);
    }
    res.format = format!("pvd (time {t}; {})", labels.join("; "));
    Ok(res)
}

/// How many clusters [`read`] with default options gives, without loading the mesh: the number
/// of pieces of a `.pvtu`, 1 for a `.vtu`/`.vtk`, and for a `.pvd` that of its last time step.
/// (With [`ReadOptions::clusters_by`] see [`count_clusters`].)
pub fn count_pieces(path: &Path) -> Result<usize, IngestError> {
    match kind_of(path)? {
        Kind::Vtu | Kind::Vtk => {
            // make sure it is a file we can read at all
            std::fs::metadata(path).map_err(|source| IngestError::Io {
                path: path.into(),
                source,
            })?;
            Ok(1)
        }
        Kind::Pvtu => Ok(vtu::parse_pvtu(path, &read_bytes(path)?)?.sources.len()),
        Kind::Ugrid => {
            ugrid::check_header(path, None)?;
            Ok(1)
        }
        Kind::Fun3d => fun3d::count_ranks(path),
        Kind::Pvd => {
            let sets = vtu::parse_pvd(path, &read_bytes(path)?)?;
            let (_, files) = pvd_select(path, &sets, TimeStep::Last)?;
            let mut n = 0;
            for f in files {
                let fp = relative(path, &f);
                if kind_of(&fp)? == Kind::Pvd {
                    return Err(IngestError::UnsupportedFormat {
                        path: path.into(),
                        msg: "a .pvd inside a .pvd".into(),
                    });
                }
                n += count_pieces(&fp)?;
            }
            Ok(n)
        }
    }
}

/// How many clusters [`read`] with these options gives. Without `clusters_by` this is
/// [`count_pieces`] (for a `.pvd`, at `opts.time_step`); with it, only the split array is
/// decoded.
pub fn count_clusters(path: &Path, opts: &ReadOptions) -> Result<usize, IngestError> {
    let light = ReadOptions {
        fields: FieldSelection::None,
        progress: false,
        pieces: None,
        ..opts.clone()
    };
    if opts.clusters_by.is_none() && kind_of(path)? != Kind::Pvd {
        return count_pieces(path);
    }
    Ok(read(path, &light)?.mesh.clusters.len())
}

/// The arrays a file offers: `(name, association, components)`. Decodes nothing (for a
/// `.pvtu` the index's own list, or the first piece's when the index lists none).
pub fn field_names(path: &Path) -> Result<Vec<(String, Association, usize)>, IngestError> {
    let infos = match kind_of(path)? {
        Kind::Vtu => vtu::vtu_field_names(path, &read_bytes(path)?)?,
        Kind::Vtk => vtk::vtk_field_names(path, &read_bytes(path)?)?,
        Kind::Ugrid => Vec::new(),
        Kind::Fun3d => fun3d::variable_names(path)?
            .into_iter()
            .map(|name| select::ArrayInfo {
                name,
                assoc: Association::Point,
                components: 1,
            })
            .collect(),
        Kind::Pvtu => {
            let d = vtu::parse_pvtu(path, &read_bytes(path)?)?;
            if !d.arrays.is_empty() || d.sources.is_empty() {
                d.arrays
            } else {
                let first = relative(path, &d.sources[0]);
                vtu::vtu_field_names(&first, &read_bytes(&first)?)?
            }
        }
        Kind::Pvd => {
            let sets = vtu::parse_pvd(path, &read_bytes(path)?)?;
            let (_, files) = pvd_select(path, &sets, TimeStep::Last)?;
            match files.first() {
                None => Vec::new(),
                Some(f) => {
                    let fp = relative(path, f);
                    if kind_of(&fp)? == Kind::Pvd {
                        return Err(IngestError::UnsupportedFormat {
                            path: path.into(),
                            msg: "a .pvd inside a .pvd".into(),
                        });
                    }
                    return field_names(&fp);
                }
            }
        }
    };
    Ok(infos
        .into_iter()
        .map(|a| (a.name, a.assoc, a.components))
        .collect())
}

/// Entry points for fuzzing: the single-file parsers on in-memory bytes. Not a stable API.
#[doc(hidden)]
pub mod fuzzing {
    use super::*;

    /// Parses `data` as a `.vtu` (`vtk == false`) or legacy `.vtk` and assembles clusters.
    pub fn read_bytes(
        data: &[u8],
        vtk: bool,
        opts: &ReadOptions,
    ) -> Result<ReadResult, IngestError> {
        let path = Path::new(if vtk { "fuzz.vtk" } else { "fuzz.vtu" });
        let (raw, label) = if vtk {
            vtk::read_vtk_raw(path, data, opts)?
        } else {
            vtu::read_vtu_raw(path, data, opts)?
        };
        let mut r = ReadResult::empty(label);
        r.absorb(assemble(path, raw, 0, opts.skip_unsupported)?);
        Ok(r)
    }

    /// Parses `data` as a binary UGRID of `variant` (conventions detected).
    pub fn read_ugrid_bytes(
        data: &[u8],
        variant: ugrid::UgridVariant,
        opts: &ReadOptions,
    ) -> Result<(ReadResult, ugrid::UgridReport), IngestError> {
        let path = Path::new("fuzz.ugrid");
        ugrid::read_from(
            std::io::Cursor::new(data),
            data.len() as u64,
            path,
            variant,
            &ugrid::UgridReadOptions::default(),
            opts,
        )
    }
}
