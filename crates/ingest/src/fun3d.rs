//! Fun3D partitioned dumps (the NASA Mars Lander data) and a writer for Fun3D-style dumps.
//!
//! Per rank `i` (1-based), next to each other:
//! - `<prefix>_mesh.lb4.<i>`: a UGRID (little-endian f32/i32; other variant tokens such as
//!   `lb8` are read too) with the rank's owned elements first in each type block, then its
//!   ghost elements;
//! - `<prefix>_meta.<i>`: ASCII `n_owned_tetrahedra N`, `n_owned_pyramids N`,
//!   `n_owned_prisms N`, `n_owned_hexahedra N`;
//! - `<ts>unsteadyiters/<prefix>_volume_data.<i>` (in the prefix's directory or its parent):
//!   u32 magic; string version; u32 (unused); u32 nverts; u32 nvars; nvars strings; u64 global
//!   vertex id × nverts; then time-step blocks to the end: u32 id, f32 × nverts × nvars
//!   interleaved per vertex. A string is an i32 length and the bytes.
//!
//! Every rank becomes one cluster (id = rank − 1). Ghost elements are dropped and so are the
//! vertices only they use; global ids come from the volume data ([`GlobalIdSource::File`]),
//! or from positions when there is none.
//!
//! (Over 800 lines: the dump reader and writer share the file layout, kept in one place.)

use crate::ugrid::{self, UgridConvention, UgridReadOptions, UgridReport, UgridVariant};
use crate::{FieldSelection, IngestError, ReadOptions, ReadResult, TimeStep};
use shellmarch_mesh::{Association, Cluster, Component, ElemType, Field, GlobalIdSource, Mesh};
use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// The magic number the writer puts first in a volume-data file (the reader ignores it).
pub const VOLUME_DATA_MAGIC: u32 = 0x00F3_D0DA;

fn mal(path: &Path, offset: u64, msg: impl Into<String>) -> IngestError {
    IngestError::Malformed {
        path: path.into(),
        offset,
        msg: msg.into(),
    }
}

fn io(path: &Path, source: std::io::Error) -> IngestError {
    IngestError::Io {
        path: path.into(),
        source,
    }
}

/// The files of one dump.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Fun3dDump {
    /// `dir/name`: files are `dir/name_mesh.<variant>.<i>`, `dir/name_meta.<i>`.
    pub prefix: PathBuf,
    /// Mesh variant token of the mesh files (`lb4` for Fun3D's own dumps).
    pub variant: String,
    /// Ranks found, 1-based, increasing.
    pub ranks: Vec<u32>,
}

impl Fun3dDump {
    fn dir(&self) -> &Path {
        self.prefix.parent().unwrap_or(Path::new(""))
    }
    fn name(&self) -> String {
        self.prefix
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    }
    pub fn mesh_path(&self, rank: u32) -> PathBuf {
        self.dir()
            .join(format!("{}_mesh.{}.{rank}", self.name(), self.variant))
    }
    pub fn meta_path(&self, rank: u32) -> PathBuf {
        self.dir().join(format!("{}_meta.{rank}", self.name()))
    }
    /// The volume-data file of `rank` in the data directory `dir`.
    pub fn data_path(&self, dir: &Path, rank: u32) -> PathBuf {
        dir.join(format!("{}_volume_data.{rank}", self.name()))
    }

    /// The `<N>unsteadyiters` directories (in the prefix's directory and its parent) that hold
    /// a volume-data file for the first rank, largest N last.
    pub fn data_dirs(&self) -> Vec<(u64, PathBuf)> {
        let mut out = Vec::new();
        let first = self.ranks.first().copied().unwrap_or(1);
        let mut bases = vec![self.dir().to_path_buf()];
        if let Some(p) = self.dir().parent() {
            bases.push(p.to_path_buf());
        }
        for base in bases {
            let base = if base.as_os_str().is_empty() {
                PathBuf::from(".")
            } else {
                base
            };
            let Ok(rd) = std::fs::read_dir(&base) else {
                continue;
            };
            for e in rd.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                let Some(num) = name.strip_suffix("unsteadyiters") else {
                    continue;
                };
                let Ok(n) = num.parse::<u64>() else {
                    continue;
                };
                let d = e.path();
                if self.data_path(&d, first).is_file() && !out.iter().any(|(_, p)| p == &d) {
                    out.push((n, d));
                }
            }
        }
        out.sort();
        out
    }
}

/// Splits `name_mesh.<tok>.<i>` into (`name`, `tok`, i).
fn split_mesh_name(file: &str) -> Option<(&str, &str, u32)> {
    let (rest, num) = file.rsplit_once('.')?;
    let i: u32 = num.parse().ok()?;
    let (rest, tok) = rest.rsplit_once('.')?;
    let name = rest.strip_suffix("_mesh")?;
    UgridVariant::from_suffix(tok)?;
    Some((name, tok, i))
}

/// The dump `path` names: a prefix (`dir/name`, with `dir/name_mesh.lb4.1` … present) or one of
/// its mesh files (which still means the whole dump; choose ranks with
/// [`ReadOptions::pieces`]). `None` if there is no such dump.
pub fn find_dump(path: &Path) -> Option<Fun3dDump> {
    let file = path.file_name()?.to_str()?;
    let dir = path.parent().unwrap_or(Path::new(""));
    let name = match split_mesh_name(file) {
        Some((n, _, _)) => n.to_string(),
        None => file.to_string(),
    };
    let list = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    let mut ranks = Vec::new();
    let mut variant: Option<String> = None;
    for e in std::fs::read_dir(list).ok()?.flatten() {
        let f = e.file_name();
        let Some(f) = f.to_str() else { continue };
        if let Some((n, tok, i)) = split_mesh_name(f) {
            if n == name && variant.as_deref().is_none_or(|v| v == tok) {
                variant = Some(tok.to_string());
                ranks.push(i);
            }
        }
    }
    if ranks.is_empty() {
        return None;
    }
    ranks.sort_unstable();
    ranks.dedup();
    Some(Fun3dDump {
        prefix: dir.join(&name),
        variant: variant.unwrap_or_else(|| "lb4".into()),
        ranks,
    })
}

fn open_dump(path: &Path) -> Result<Fun3dDump, IngestError> {
    let d = find_dump(path).ok_or_else(|| IngestError::UnsupportedFormat {
        path: path.into(),
        msg: "no Fun3D dump here (expected <prefix>_mesh.lb4.<i> files)".into(),
    })?;
    // ranks must be 1..=N
    if let Some(k) = d
        .ranks
        .iter()
        .enumerate()
        .find(|(k, &r)| r != *k as u32 + 1)
        .map(|(k, _)| k as u32 + 1)
    {
        return Err(IngestError::Malformed {
            path: d.mesh_path(k),
            offset: 0,
            msg: format!(
                "rank {k} of the dump is missing (found ranks {:?})",
                d.ranks
            ),
        });
    }
    Ok(d)
}

/// Number of ranks of the dump `path` names.
pub fn count_ranks(path: &Path) -> Result<usize, IngestError> {
    Ok(open_dump(path)?.ranks.len())
}

/// Fun3D reading options beyond [`ReadOptions`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Fun3dReadOptions {
    /// The directory holding the volume-data files; default: the `<N>unsteadyiters` directory
    /// with the largest N.
    pub data_dir: Option<PathBuf>,
    /// Forced conventions for the mesh files (default: detected per rank).
    pub pyramid: Option<UgridConvention>,
    pub prism: Option<UgridConvention>,
}

/// Per rank, what was read.
#[derive(Clone, Debug, PartialEq)]
pub struct Fun3dRankReport {
    pub rank: u32,
    pub ugrid: UgridReport,
    /// Owned elements per type (tets, pyramids, prisms, hexes), from the meta file.
    pub owned: [u64; 4],
    /// Ghost elements dropped per type.
    pub ghosts: [u64; 4],
    /// Vertices used only by ghost elements (dropped).
    pub ghost_only_vertices: u64,
}

/// What [`read_fun3d`] found.
#[derive(Clone, Debug, PartialEq)]
pub struct Fun3dReport {
    pub dump: Fun3dDump,
    pub data_dir: Option<PathBuf>,
    /// Variables in the volume data.
    pub variables: Vec<String>,
    /// Time-step ids in the volume data (of the first rank read), in file order.
    pub time_steps: Vec<u32>,
    /// The id read.
    pub time_step: Option<u32>,
    pub ranks: Vec<Fun3dRankReport>,
}

fn parse_meta(path: &Path) -> Result<[u64; 4], IngestError> {
    let text = std::fs::read(path).map_err(|e| io(path, e))?;
    if text.len() > 1 << 16 {
        return Err(mal(path, 0, "meta file larger than 64 KiB"));
    }
    let text = String::from_utf8_lossy(&text);
    const KEYS: [&str; 4] = [
        "n_owned_tetrahedra",
        "n_owned_pyramids",
        "n_owned_prisms",
        "n_owned_hexahedra",
    ];
    let mut out = [None; 4];
    let mut off = 0u64;
    for line in text.split_inclusive('\n') {
        let mut it = line.split_whitespace();
        if let (Some(k), Some(v)) = (it.next(), it.next()) {
            if let Some(i) = KEYS.iter().position(|&x| x == k) {
                let n: u64 = v
                    .parse()
                    .map_err(|_| mal(path, off, format!("{k}: '{v}' is not a count")))?;
                out[i] = Some(n);
            }
        }
        off += line.len() as u64;
    }
    let mut r = [0u64; 4];
    for i in 0..4 {
        r[i] = out[i].ok_or_else(|| mal(path, 0, format!("no line '{} N'", KEYS[i])))?;
    }
    Ok(r)
}

/// The header of a volume-data file.
#[derive(Clone, Debug)]
struct VolumeHeader {
    version: String,
    nverts: u64,
    names: Vec<String>,
    /// Byte offset of the global ids.
    ids_at: u64,
    /// Byte offset of the first time-step block.
    blocks_at: u64,
    block_len: u64,
    nblocks: u64,
}

struct LeReader<R> {
    r: R,
    pos: u64,
    len: u64,
}

impl<R: Read + Seek> LeReader<R> {
    fn bytes(&mut self, path: &Path, n: u64, what: &str) -> Result<Vec<u8>, IngestError> {
        if n > self.len.saturating_sub(self.pos) {
            return Err(mal(
                path,
                self.pos,
                format!(
                    "{what}: {n} bytes needed, {} left",
                    self.len.saturating_sub(self.pos)
                ),
            ));
        }
        let mut b = vec![0u8; n as usize];
        self.r.read_exact(&mut b).map_err(|e| io(path, e))?;
        self.pos += n;
        Ok(b)
    }
    fn u32(&mut self, path: &Path, what: &str) -> Result<u32, IngestError> {
        let b = self.bytes(path, 4, what)?;
        Ok(u32::from_le_bytes(b[..4].try_into().unwrap_or([0; 4])))
    }
    fn string(&mut self, path: &Path, what: &str) -> Result<String, IngestError> {
        let at = self.pos;
        let n = self.u32(path, what)? as i32;
        if !(0..=1 << 16).contains(&n) {
            return Err(mal(path, at, format!("{what}: string length {n}")));
        }
        let b = self.bytes(path, n as u64, what)?;
        Ok(String::from_utf8_lossy(&b)
            .trim_end_matches(['\0', ' '])
            .to_string())
    }
}

fn volume_header<R: Read + Seek>(
    path: &Path,
    r: &mut LeReader<R>,
) -> Result<VolumeHeader, IngestError> {
    let _magic = r.u32(path, "magic")?;
    let version = r.string(path, "version string")?;
    let _unused = r.u32(path, "header word")?;
    let nverts = r.u32(path, "nverts")? as u64;
    let at = r.pos;
    let nvars = r.u32(path, "nvars")? as u64;
    // every name takes at least 4 bytes, every id 8
    if nvars.saturating_mul(4) > r.len.saturating_sub(r.pos) {
        return Err(mal(
            path,
            at,
            format!("nvars {nvars}: more variable names than the file can hold"),
        ));
    }
    let mut names = Vec::with_capacity(nvars as usize);
    for k in 0..nvars {
        names.push(r.string(path, &format!("variable name {k}"))?);
    }
    let ids_at = r.pos;
    let ids = nverts * 8;
    if ids > r.len.saturating_sub(ids_at) {
        return Err(mal(
            path,
            ids_at,
            format!(
                "{nverts} global ids need {ids} bytes, {} left",
                r.len.saturating_sub(ids_at)
            ),
        ));
    }
    let blocks_at = ids_at + ids;
    let block_len = 4 + 4 * nverts * nvars;
    let rest = r.len - blocks_at;
    if rest % block_len != 0 {
        return Err(mal(
            path,
            blocks_at + rest / block_len * block_len,
            format!(
                "time-step blocks of {block_len} bytes ({nverts} vertices × {nvars} variables): the last one is truncated ({} bytes)",
                rest % block_len
            ),
        ));
    }
    Ok(VolumeHeader {
        version,
        nverts,
        names,
        ids_at,
        blocks_at,
        block_len,
        nblocks: rest / block_len,
    })
}

/// Reads the volume data of one rank: global ids, the ids of all time steps, and the chosen
/// variables of the chosen step.
struct VolumeData {
    ids: Vec<u64>,
    steps: Vec<u32>,
    step: Option<u32>,
    names: Vec<String>,
    fields: Vec<Field>,
}

fn select_step(path: &Path, steps: &[u32], ts: TimeStep) -> Result<Option<usize>, IngestError> {
    if steps.is_empty() {
        return Ok(None);
    }
    let k = match ts {
        TimeStep::Last => Some(steps.len() - 1),
        TimeStep::Index(i) => (i < steps.len()).then_some(i),
        TimeStep::Value(v) => steps.iter().position(|&s| s as f64 == v),
    };
    k.map(Some).ok_or_else(|| IngestError::TimeStep {
        path: path.into(),
        requested: match ts {
            TimeStep::Last => "last".into(),
            TimeStep::Index(i) => format!("index {i}"),
            TimeStep::Value(v) => format!("id {v}"),
        },
        available: steps.iter().map(|s| s.to_string()).collect(),
    })
}

fn read_volume(
    path: &Path,
    nverts_mesh: u64,
    opts: &ReadOptions,
) -> Result<VolumeData, IngestError> {
    let f = File::open(path).map_err(|e| io(path, e))?;
    let len = f.metadata().map_err(|e| io(path, e))?.len();
    let mut r = LeReader {
        r: BufReader::with_capacity(1 << 20, f),
        pos: 0,
        len,
    };
    let h = volume_header(path, &mut r)?;
    let _ = &h.version;
    if h.nverts != nverts_mesh {
        return Err(mal(
            path,
            0,
            format!("{} vertices, the rank's mesh has {nverts_mesh}", h.nverts),
        ));
    }
    // which variables
    let nvars = h.names.len();
    let mut wanted: Vec<usize> = Vec::new();
    match &opts.fields {
        FieldSelection::All => wanted = (0..nvars).collect(),
        FieldSelection::None => {}
        FieldSelection::Only(reqs) => {
            for q in reqs {
                let k = h.names.iter().position(|n| *n == q.name).ok_or_else(|| {
                    IngestError::MissingField {
                        path: path.into(),
                        what: "variable",
                        name: q.name.clone(),
                        available: h.names.clone(),
                    }
                })?;
                if let Some(Component::Index(c)) = q.component {
                    if c > 0 {
                        return Err(IngestError::BadComponent {
                            path: path.into(),
                            name: q.name.clone(),
                            components: 1,
                            requested: format!("component {c}"),
                        });
                    }
                }
                if !wanted.contains(&k) {
                    wanted.push(k);
                }
            }
        }
    }
    // ids
    let mut ids = Vec::with_capacity(h.nverts as usize);
    let mut left = h.nverts;
    while left > 0 {
        let k = left.min(1 << 17);
        let b = r.bytes(path, k * 8, "global ids")?;
        ids.extend(
            b.chunks_exact(8)
                .map(|c| u64::from_le_bytes(c.try_into().unwrap_or([0; 8]))),
        );
        left -= k;
    }
    // step ids
    let mut steps = Vec::with_capacity(h.nblocks.min(1 << 20) as usize);
    for b in 0..h.nblocks {
        let at = h.blocks_at + b * h.block_len;
        r.r.seek(SeekFrom::Start(at)).map_err(|e| io(path, e))?;
        r.pos = at;
        steps.push(r.u32(path, "time step id")?);
    }
    let chosen = select_step(path, &steps, opts.time_step)?;
    let mut fields = Vec::new();
    if let (Some(k), false) = (chosen, wanted.is_empty()) {
        let at = h.blocks_at + k as u64 * h.block_len + 4;
        r.r.seek(SeekFrom::Start(at)).map_err(|e| io(path, e))?;
        r.pos = at;
        let mut vals: Vec<Vec<f64>> = wanted
            .iter()
            .map(|_| Vec::with_capacity(h.nverts as usize))
            .collect();
        let mut left = h.nverts;
        let row = 4 * nvars as u64;
        while left > 0 {
            let k = left.min((1 << 20) / row.max(1) + 1);
            let b = r.bytes(path, k * row, "time step values")?;
            for v in b.chunks_exact(row as usize) {
                for (o, &w) in vals.iter_mut().zip(&wanted) {
                    let x = f32::from_le_bytes(v[4 * w..4 * w + 4].try_into().unwrap_or([0; 4]));
                    o.push(x as f64);
                }
            }
            left -= k;
        }
        for (v, &w) in vals.into_iter().zip(&wanted) {
            fields.push(Field::scalar(h.names[w].clone(), Association::Point, v));
        }
    }
    let _ = h.ids_at;
    Ok(VolumeData {
        ids,
        step: chosen.map(|k| steps[k]),
        steps,
        names: h.names,
        fields,
    })
}

/// Reads a Fun3D dump (see the module docs): every rank is a cluster, unless
/// [`ReadOptions::pieces`] picks some (0-based: rank − 1); the other ranks' files are not
/// opened. `time_step`: the last block, the i-th block, or the block whose id equals the value.
pub fn read_fun3d(
    path: &Path,
    opts: &ReadOptions,
) -> Result<(ReadResult, Fun3dReport), IngestError> {
    read_fun3d_with(path, &Fun3dReadOptions::default(), opts)
}

/// [`read_fun3d`] with a data directory or forced conventions.
pub fn read_fun3d_with(
    path: &Path,
    f: &Fun3dReadOptions,
    opts: &ReadOptions,
) -> Result<(ReadResult, Fun3dReport), IngestError> {
    let dump = open_dump(path)?;
    if let Some(by) = &opts.clusters_by {
        return Err(IngestError::MissingField {
            path: path.into(),
            what: "cell array (clusters_by)",
            name: by.clone(),
            available: Vec::new(),
        });
    }
    let data_dir = match &f.data_dir {
        Some(d) => Some(d.clone()),
        None => dump.data_dirs().pop().map(|(_, d)| d),
    };
    if data_dir.is_none() {
        if let FieldSelection::Only(reqs) = &opts.fields {
            if let Some(q) = reqs.first() {
                return Err(IngestError::MissingField {
                    path: path.into(),
                    what: "variable (no <N>unsteadyiters/…_volume_data files found)",
                    name: q.name.clone(),
                    available: Vec::new(),
                });
            }
        }
    }
    let variant = UgridVariant::from_suffix(&dump.variant).unwrap_or(UgridVariant::LB4);
    let uopts = UgridReadOptions {
        variant: Some(variant),
        pyramid: f.pyramid,
        prism: f.prism,
    };
    let mut res = ReadResult::empty(String::new());
    let mut rep = Fun3dReport {
        dump: dump.clone(),
        data_dir: data_dir.clone(),
        variables: Vec::new(),
        time_steps: Vec::new(),
        time_step: None,
        ranks: Vec::new(),
    };
    let chosen: Vec<u32> = dump
        .ranks
        .iter()
        .copied()
        .filter(|&r| {
            opts.pieces
                .as_ref()
                .is_none_or(|p| p.contains(&(r as usize - 1)))
        })
        .collect();
    // The rank files are independent: each is read, checked and turned into its cluster in a
    // rayon task; the results are gathered (and the time steps compared) in rank order.
    use rayon::prelude::*;
    let one = |rank: u32| -> Result<RankRead, IngestError> {
        let mp = dump.mesh_path(rank);
        let meta = parse_meta(&dump.meta_path(rank))?;
        let fh = File::open(&mp).map_err(|e| io(&mp, e))?;
        let len = fh.metadata().map_err(|e| io(&mp, e))?.len();
        let parsed = ugrid::parse(
            BufReader::with_capacity(1 << 20, fh),
            len,
            &mp,
            variant,
            &uopts,
            Some(meta),
        )?;
        let c = &parsed.report.counts;
        let total = [c.tets, c.pyramids, c.prisms, c.hexes];
        for t in 0..4 {
            if meta[t] > total[t] {
                return Err(mal(
                    &dump.meta_path(rank),
                    0,
                    format!(
                        "{} owned {}s, the mesh file has {}",
                        meta[t],
                        ElemType::ALL[t].name(),
                        total[t]
                    ),
                ));
            }
        }
        let nverts = c.nodes;
        let vd = match &data_dir {
            Some(d) => Some(read_volume(&dump.data_path(d, rank), nverts, opts)?),
            None => None,
        };
        let mut cl = Cluster::new(rank - 1);
        cl.positions = parsed.positions;
        cl.elements.tets = parsed.tets;
        cl.elements.pyramids = parsed.pyramids;
        cl.elements.wedges = parsed.prisms;
        cl.elements.hexes = parsed.hexes;
        let mut names = None;
        match vd {
            Some(v) => {
                cl.global_ids = v.ids;
                cl.global_id_source = GlobalIdSource::File;
                cl.fields = v.fields;
                names = Some((v.names, v.steps, v.step));
            }
            None => cl.derive_global_ids_from_positions(),
        }
        let dropped = ugrid::compact(&mut cl) as u64;
        let ghosts = [
            total[0] - meta[0],
            total[1] - meta[1],
            total[2] - meta[2],
            total[3] - meta[3],
        ];
        Ok(RankRead {
            cl,
            names,
            skipped: [parsed.skipped_tris as usize, parsed.skipped_quads as usize],
            report: Fun3dRankReport {
                rank,
                ugrid: parsed.report,
                owned: meta,
                ghosts,
                ghost_only_vertices: dropped,
            },
        })
    };
    let bar = (opts.progress && chosen.len() > 1)
        .then(|| indicatif::ProgressBar::new(chosen.len() as u64));
    let done: Vec<Result<RankRead, IngestError>> = chosen
        .par_iter()
        .map(|&rank| {
            let r = one(rank);
            if let Some(b) = &bar {
                b.inc(1);
            }
            r
        })
        .collect();
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    for r in done {
        let r = r?;
        let rank = r.report.rank;
        if let Some((names, steps, step)) = r.names {
            if rep.ranks.is_empty() {
                rep.variables = names;
                rep.time_steps = steps;
                rep.time_step = step;
            } else if rep.time_step != step {
                return Err(IngestError::TimeStep {
                    path: dump.data_path(data_dir.as_deref().unwrap_or(Path::new("")), rank),
                    requested: format!("{:?} (as for the first rank read)", rep.time_step),
                    available: steps.iter().map(|s| s.to_string()).collect(),
                });
            }
        }
        res.ghost_cells_dropped += r.report.ghosts.iter().sum::<u64>() as usize;
        for (k, n) in [("triangle", r.skipped[0]), ("quad", r.skipped[1])] {
            if n > 0 {
                res.skipped_cells += n;
                *res.skipped_by_kind.entry(k.into()).or_default() += n;
            }
        }
        rep.ranks.push(r.report);
        res.mesh.clusters.push(r.cl);
    }
    res.format = format_label(&rep);
    Ok((res, rep))
}

/// One rank file read: its cluster, its volume data's (names, time steps, chosen step), the
/// skipped surface triangles and quads, and its report.
struct RankRead {
    cl: Cluster,
    names: Option<(Vec<String>, Vec<u32>, Option<u32>)>,
    skipped: [usize; 2],
    report: Fun3dRankReport,
}

/// The variable names of the dump's volume data (first rank, newest data directory).
pub fn variable_names(path: &Path) -> Result<Vec<String>, IngestError> {
    let dump = open_dump(path)?;
    let Some((_, d)) = dump.data_dirs().pop() else {
        return Ok(Vec::new());
    };
    let p = dump.data_path(&d, dump.ranks[0]);
    let f = File::open(&p).map_err(|e| io(&p, e))?;
    let len = f.metadata().map_err(|e| io(&p, e))?.len();
    let mut r = LeReader {
        r: BufReader::new(f),
        pos: 0,
        len,
    };
    Ok(volume_header(&p, &mut r)?.names)
}

fn format_label(rep: &Fun3dReport) -> String {
    let conv = |f: fn(&UgridReport) -> UgridConvention| {
        let mut v: Vec<&str> = rep.ranks.iter().map(|r| f(&r.ugrid).name()).collect();
        v.sort_unstable();
        v.dedup();
        if v.is_empty() {
            "-".to_string()
        } else {
            v.join("/")
        }
    };
    format!(
        "fun3d dump ({} of {} ranks; mesh {}; time step {}; variables [{}]; pyramids: {}; prisms: {})",
        rep.ranks.len(),
        rep.dump.ranks.len(),
        rep.dump.variant,
        rep.time_step.map_or("none".into(), |s| s.to_string()),
        rep.variables.join(", "),
        conv(|u| u.pyramids.chosen),
        conv(|u| u.prisms.chosen),
    )
}

// ------------------------------------------------------------------ writer

/// One time step to write: per cluster (in mesh order), its scalar point fields, the same
/// names in the same order for every cluster and step.
#[derive(Clone, Debug, PartialEq)]
pub struct Fun3dStep {
    pub id: u32,
    pub clusters: Vec<Vec<Field>>,
}

/// How to write a Fun3D-style dump.
#[derive(Clone, Debug, PartialEq)]
pub struct Fun3dWriteOptions {
    /// Append one layer of ghost elements per rank: every element of another cluster that
    /// shares a vertex (by global id) with this one, with the vertices it needs.
    pub ghosts: bool,
    /// The `<N>` of the `<N>unsteadyiters` data directory (next to the mesh files).
    pub iterations: u64,
}

impl Default for Fun3dWriteOptions {
    fn default() -> Self {
        Fun3dWriteOptions {
            ghosts: true,
            iterations: 10000,
        }
    }
}

/// What the writer wrote.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Fun3dWriteReport {
    pub ranks: usize,
    /// Ghost elements appended, summed over ranks.
    pub ghost_elements: u64,
    /// Ghost-only vertices appended, summed over ranks.
    pub ghost_vertices: u64,
    pub files: Vec<PathBuf>,
}

fn werr(path: &Path, msg: impl Into<String>) -> IngestError {
    IngestError::Write {
        path: path.into(),
        msg: msg.into(),
    }
}

/// Writes `mesh` as a Fun3D-style dump under `prefix` (`dir/name`): per cluster `i` (rank
/// `i + 1`) the mesh (`lb4`, refine's convention; owned elements first, then ghosts), the meta
/// file, and `dir/<iterations>unsteadyiters/name_volume_data.<rank>` with the clusters'
/// global ids and the time steps (f32). With no steps, one step (id 0) of the mesh's scalar
/// point fields is written. Positions and values are stored as f32. Needs the whole mesh in
/// memory (ghosts come from the neighbours).
pub fn write_fun3d_dump(
    prefix: &Path,
    mesh: &Mesh,
    steps: &[Fun3dStep],
    opts: &Fun3dWriteOptions,
) -> Result<Fun3dWriteReport, IngestError> {
    let own;
    let steps: &[Fun3dStep] = if steps.is_empty() {
        own = vec![Fun3dStep {
            id: 0,
            clusters: mesh
                .clusters
                .iter()
                .map(|c| {
                    c.fields
                        .iter()
                        .filter(|f| f.association == Association::Point && f.components == 1)
                        .cloned()
                        .collect()
                })
                .collect(),
        }];
        &own
    } else {
        steps
    };
    let names: Vec<String> = steps[0]
        .clusters
        .first()
        .map(|fs| fs.iter().map(|f| f.name.clone()).collect())
        .unwrap_or_default();
    for s in steps {
        if s.clusters.len() != mesh.clusters.len() {
            return Err(werr(
                prefix,
                format!(
                    "time step {}: fields for {} clusters, the mesh has {}",
                    s.id,
                    s.clusters.len(),
                    mesh.clusters.len()
                ),
            ));
        }
        for (c, fs) in mesh.clusters.iter().zip(&s.clusters) {
            let n: Vec<String> = fs.iter().map(|f| f.name.clone()).collect();
            if n != names
                || fs.iter().any(|f| {
                    f.association != Association::Point
                        || f.components != 1
                        || f.values.len() != c.positions.len()
                })
            {
                return Err(werr(
                    prefix,
                    format!(
                        "time step {}, cluster {}: need scalar point fields [{}] of {} values",
                        s.id,
                        c.id,
                        names.join(", "),
                        c.positions.len()
                    ),
                ));
            }
        }
    }
    for c in &mesh.clusters {
        if c.global_ids.len() != c.positions.len() {
            return Err(werr(
                prefix,
                format!("cluster {}: no global id per vertex", c.id),
            ));
        }
    }
    let dir = prefix.parent().unwrap_or(Path::new("")).to_path_buf();
    let name = prefix
        .file_name()
        .and_then(|s| s.to_str())
        .ok_or_else(|| werr(prefix, "no usable prefix name"))?
        .to_string();
    let data_dir = dir.join(format!("{}unsteadyiters", opts.iterations));
    std::fs::create_dir_all(&data_dir).map_err(|e| io(&data_dir, e))?;
    // seam vertices: global id -> clusters that have it
    let mut seam: HashMap<u64, Vec<u32>> = HashMap::new();
    if opts.ghosts {
        let mut first: HashMap<u64, u32> = HashMap::new();
        for (ci, c) in mesh.clusters.iter().enumerate() {
            for &g in &c.global_ids {
                match first.get(&g) {
                    None => {
                        first.insert(g, ci as u32);
                    }
                    Some(&f0) if f0 != ci as u32 => {
                        let e = seam.entry(g).or_insert_with(|| vec![f0]);
                        if !e.contains(&(ci as u32)) {
                            e.push(ci as u32);
                        }
                    }
                    _ => {}
                }
            }
        }
    }
    // ghosts[r] = (source cluster, type, index)
    let mut ghosts: Vec<Vec<(u32, ElemType, usize)>> = vec![Vec::new(); mesh.clusters.len()];
    if opts.ghosts {
        let mut touched: Vec<u32> = Vec::new();
        for (si, s) in mesh.clusters.iter().enumerate() {
            for (t, i, vs) in s.elements.iter() {
                touched.clear();
                for &v in vs {
                    if let Some(cs) = seam.get(&s.global_ids[v as usize]) {
                        for &r in cs {
                            if r != si as u32 && !touched.contains(&r) {
                                touched.push(r);
                            }
                        }
                    }
                }
                for &r in &touched {
                    ghosts[r as usize].push((si as u32, t, i));
                }
            }
        }
    }
    let mut rep = Fun3dWriteReport {
        ranks: mesh.clusters.len(),
        ..Default::default()
    };
    for (ri, c) in mesh.clusters.iter().enumerate() {
        let rank = ri as u32 + 1;
        // local vertices: the cluster's, then the ghost-only ones (source cluster, index)
        let mut local: HashMap<u64, u32> = c
            .global_ids
            .iter()
            .enumerate()
            .map(|(i, &g)| (g, i as u32))
            .collect();
        let mut extra: Vec<(u32, u32)> = Vec::new();
        let mut out = Cluster::new(c.id);
        out.positions = c.positions.clone();
        out.global_ids = c.global_ids.clone();
        out.global_id_source = GlobalIdSource::File;
        out.elements = c.elements.clone();
        let mut by_type: [Vec<(u32, usize)>; 4] = Default::default();
        for &(s, t, i) in &ghosts[ri] {
            by_type[t as usize].push((s, i));
        }
        for t in ElemType::ALL {
            for &(s, i) in &by_type[t as usize] {
                let src = &mesh.clusters[s as usize];
                let mut buf = [0u32; 8];
                let vs = src.elements.vertices(t, i);
                for (k, &v) in vs.iter().enumerate() {
                    let g = src.global_ids[v as usize];
                    let n = local.len() as u32;
                    let id = *local.entry(g).or_insert_with(|| {
                        extra.push((s, v));
                        n
                    });
                    if id == n {
                        out.positions.push(src.positions[v as usize]);
                        out.global_ids.push(g);
                    }
                    buf[k] = id;
                }
                out.elements.push(t, &buf[..vs.len()]);
            }
        }
        rep.ghost_elements += ghosts[ri].len() as u64;
        rep.ghost_vertices += extra.len() as u64;
        // mesh
        let mp = dir.join(format!("{name}_mesh.lb4.{rank}"));
        let mut w = ugrid::UgridWriter::new(
            &mp,
            &ugrid::UgridWriteOptions {
                variant: Some(UgridVariant::LB4),
                merge_by_global_id: false,
                ..Default::default()
            },
        )?;
        w.add_cluster(&out)?;
        w.finish()?;
        // meta
        let meta = dir.join(format!("{name}_meta.{rank}"));
        let text = format!(
            "n_owned_tetrahedra {}\nn_owned_pyramids {}\nn_owned_prisms {}\nn_owned_hexahedra {}\n",
            c.elements.tets.len(),
            c.elements.pyramids.len(),
            c.elements.wedges.len(),
            c.elements.hexes.len()
        );
        std::fs::write(&meta, text).map_err(|e| io(&meta, e))?;
        // volume data
        let vp = data_dir.join(format!("{name}_volume_data.{rank}"));
        let nverts = out.positions.len();
        let res = (|| -> std::io::Result<()> {
            let mut f = BufWriter::with_capacity(1 << 20, File::create(&vp)?);
            let put_str = |f: &mut BufWriter<File>, s: &str| -> std::io::Result<()> {
                f.write_all(&(s.len() as i32).to_le_bytes())?;
                f.write_all(s.as_bytes())
            };
            f.write_all(&VOLUME_DATA_MAGIC.to_le_bytes())?;
            put_str(&mut f, "shellmarch fun3d-style dump 1")?;
            f.write_all(&0u32.to_le_bytes())?;
            f.write_all(&(nverts as u32).to_le_bytes())?;
            f.write_all(&(names.len() as u32).to_le_bytes())?;
            for n in &names {
                put_str(&mut f, n)?;
            }
            for g in &out.global_ids {
                f.write_all(&g.to_le_bytes())?;
            }
            let n_own = c.positions.len();
            for s in steps {
                f.write_all(&s.id.to_le_bytes())?;
                let mut row = Vec::with_capacity(4 * names.len());
                for v in 0..nverts {
                    row.clear();
                    for k in 0..names.len() {
                        let x = if v < n_own {
                            s.clusters[ri][k].values[v]
                        } else {
                            let (sc, sv) = extra[v - n_own];
                            s.clusters[sc as usize][k].values[sv as usize]
                        };
                        row.extend_from_slice(&(x as f32).to_le_bytes());
                    }
                    f.write_all(&row)?;
                }
            }
            f.into_inner().map_err(|e| e.into_error())?.sync_all()
        })();
        res.map_err(|e| io(&vp, e))?;
        rep.files.extend([mp, meta, vp]);
    }
    Ok(rep)
}
