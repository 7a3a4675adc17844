//! Conversion between every format this crate reads and writes, cluster by cluster.
//!
//! Inputs: anything [`crate::read`] reads (VTU, PVTU, legacy VTK, PVD, UGRID, Fun3D dumps).
//! Outputs: `.pvtu` (one `.vtu` piece per cluster), `.vtu` (one cluster; several are merged by
//! global id), binary UGRID (`.lb8.ugrid`, `.b8.ugrid`, … — one file, seams merged by global id
//! unless asked otherwise) and Fun3D-style dumps ([`OutputFormat::Fun3d`], given explicitly).
//!
//! Memory: PVTU and Fun3D inputs are read one piece/rank at a time (only that piece's files are
//! opened), and PVTU and UGRID outputs are written as clusters arrive, so those conversions hold
//! one cluster at a time (UGRID output adds a global id → node map, 16 bytes a node, and
//! section files on disk). Where that is not possible the whole mesh is held, and
//! [`ConvertReport::streamed`] says so: `.pvd` inputs and `clusters_by` splits (the file is
//! decoded once, whole), `.vtu` output of several clusters (merging), Fun3D output (ghost
//! elements come from the neighbours).

use crate::fun3d::{write_fun3d_dump, Fun3dWriteOptions};
use crate::ugrid::{UgridVariant, UgridWriteOptions, UgridWriter};
use crate::{kind_of, read, IngestError, Kind, ReadOptions, WriteOptions};
use shellmarch_mesh::{Association, Cluster, ElemType, Field, GlobalIdSource, Mesh};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// What to write.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputFormat {
    Vtu,
    Pvtu,
    /// A binary UGRID of this variant.
    Ugrid(UgridVariant),
    /// A Fun3D-style dump; the output path is the prefix.
    Fun3d,
}

impl OutputFormat {
    /// The format an output file name implies (`None` for a Fun3D prefix or anything else).
    pub fn from_path(path: &Path) -> Option<OutputFormat> {
        if let Some(v) = UgridVariant::from_path(path) {
            return Some(OutputFormat::Ugrid(v));
        }
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref()
        {
            Some("vtu") => Some(OutputFormat::Vtu),
            Some("pvtu") => Some(OutputFormat::Pvtu),
            _ => None,
        }
    }
}

/// How to convert.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ConvertOptions {
    /// How to read the input (fields, time step, pieces/ranks, `clusters_by`, …).
    pub read: ReadOptions,
    /// Output format; `None`: from the output name.
    pub format: Option<OutputFormat>,
    /// VTU/PVTU output: zlib-compress the arrays.
    pub zlib: bool,
    /// UGRID output: conventions, merging (the variant comes from `format` or the name).
    pub ugrid: UgridWriteOptions,
    /// Fun3D output.
    pub fun3d: Fun3dWriteOptions,
    /// A progress bar over clusters on stderr.
    pub progress: bool,
}

/// What [`convert`] did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ConvertReport {
    /// The input's format label(s) as [`crate::ReadResult::format`] gives them.
    pub input_format: String,
    pub output_format: String,
    /// Clusters read.
    pub clusters: usize,
    /// Points summed over the clusters read (seam vertices counted per cluster).
    pub points: usize,
    pub elements: usize,
    pub skipped_cells: usize,
    pub ghost_cells_dropped: usize,
    /// Elements with negative volume in the input, as read (reported, not fixed).
    pub inverted: usize,
    /// Files written (pieces and index; all files of a dump).
    pub files: Vec<PathBuf>,
    /// Whether at most one cluster was held at a time.
    pub streamed: bool,
    /// Largest [`Cluster::bytes`] of one cluster held.
    pub max_cluster_bytes: usize,
}

fn werr(path: &Path, msg: impl Into<String>) -> IngestError {
    IngestError::Write {
        path: path.into(),
        msg: msg.into(),
    }
}

type FieldList = (Vec<(String, Association, usize)>, bool);

/// Where converted clusters go.
enum Sink {
    Pvtu {
        index: PathBuf,
        stem: String,
        zlib: bool,
        pieces: Vec<String>,
        /// The first piece's fields and whether it has file ids (for the index).
        first: Option<FieldList>,
    },
    Ugrid(Box<UgridWriter>),
    /// Everything collected (VTU merge, Fun3D).
    Collect(Vec<Cluster>),
}

/// Converts `input` into `output` (see the module docs for formats and memory).
pub fn convert(
    input: &Path,
    output: &Path,
    opts: &ConvertOptions,
) -> Result<ConvertReport, IngestError> {
    let fmt = opts
        .format
        .or_else(|| OutputFormat::from_path(output))
        .ok_or_else(|| IngestError::UnsupportedFormat {
            path: output.into(),
            msg: "cannot tell the output format from the name (expected .vtu, .pvtu or a binary UGRID such as .lb8.ugrid; give OutputFormat::Fun3d for a dump prefix)".into(),
        })?;
    let kind = kind_of(input)?;
    let mut rep = ConvertReport {
        output_format: match fmt {
            OutputFormat::Vtu => "vtu".into(),
            OutputFormat::Pvtu => "pvtu".into(),
            OutputFormat::Ugrid(v) => format!("ugrid ({v})"),
            OutputFormat::Fun3d => "fun3d dump".into(),
        },
        streamed: true,
        ..Default::default()
    };
    let mut sink = match fmt {
        OutputFormat::Pvtu => Sink::Pvtu {
            index: output.into(),
            stem: output
                .file_stem()
                .and_then(|s| s.to_str())
                .ok_or_else(|| werr(output, "no usable file stem"))?
                .to_string(),
            zlib: opts.zlib,
            pieces: Vec::new(),
            first: None,
        },
        OutputFormat::Ugrid(v) => Sink::Ugrid(Box::new(UgridWriter::new(
            output,
            &UgridWriteOptions {
                variant: Some(v),
                ..opts.ugrid
            },
        )?)),
        OutputFormat::Vtu | OutputFormat::Fun3d => Sink::Collect(Vec::new()),
    };
    // the units to read: one piece at a time where the input has pieces we can open alone
    let per_piece = opts.read.clusters_by.is_none() && matches!(kind, Kind::Pvtu | Kind::Fun3d);
    let units: Vec<Option<usize>> = if per_piece {
        let n = crate::count_pieces(input)?;
        (0..n)
            .filter(|i| opts.read.pieces.as_ref().is_none_or(|p| p.contains(i)))
            .map(Some)
            .collect()
    } else {
        if matches!(kind, Kind::Pvd) || opts.read.clusters_by.is_some() {
            rep.streamed = false;
        }
        vec![None]
    };
    let bar = (opts.progress && units.len() > 1).then(|| {
        let b = indicatif::ProgressBar::new(units.len() as u64);
        b.set_message(format!("converting {}", input.display()));
        b
    });
    let mut labels: Vec<String> = Vec::new();
    for u in &units {
        let ro = ReadOptions {
            pieces: u.map(|i| vec![i]).or_else(|| opts.read.pieces.clone()),
            progress: opts.progress && units.len() == 1,
            ..opts.read.clone()
        };
        let r = read(input, &ro)?;
        if !labels.contains(&r.format) {
            labels.push(r.format.clone());
        }
        rep.skipped_cells += r.skipped_cells;
        rep.ghost_cells_dropped += r.ghost_cells_dropped;
        let held = r
            .mesh
            .clusters
            .iter()
            .map(|c| c.bytes().total())
            .sum::<usize>();
        rep.max_cluster_bytes = rep.max_cluster_bytes.max(held);
        if r.mesh.clusters.len() > 1 {
            rep.streamed = false;
        }
        for c in r.mesh.clusters {
            rep.clusters += 1;
            rep.points += c.positions.len();
            rep.elements += c.elements.total();
            rep.inverted += c.validate().inverted_total();
            accept(&mut sink, c, &mut rep)?;
        }
        if let Some(b) = &bar {
            b.inc(1);
        }
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    rep.input_format = labels.join("; ");
    finish(sink, fmt, output, opts, &mut rep)?;
    Ok(rep)
}

fn accept(sink: &mut Sink, c: Cluster, rep: &mut ConvertReport) -> Result<(), IngestError> {
    match sink {
        Sink::Pvtu {
            index,
            stem,
            zlib,
            pieces,
            first,
        } => {
            let name = format!("{stem}_{}.vtu", pieces.len());
            let p = index.with_file_name(&name);
            crate::write_vtu(&p, &c, &WriteOptions { zlib: *zlib })?;
            if first.is_none() {
                *first = Some((
                    c.fields
                        .iter()
                        .map(|f| (f.name.clone(), f.association, f.components))
                        .collect(),
                    c.global_id_source == GlobalIdSource::File,
                ));
            }
            pieces.push(name);
            rep.files.push(p);
        }
        Sink::Ugrid(w) => w.add_cluster(&c)?,
        Sink::Collect(v) => {
            v.push(c);
            if v.len() > 1 {
                rep.streamed = false;
            }
        }
    }
    Ok(())
}

fn esc(s: &str) -> String {
    quick_xml::escape::escape(s).into_owned()
}

fn finish(
    sink: Sink,
    fmt: OutputFormat,
    output: &Path,
    opts: &ConvertOptions,
    rep: &mut ConvertReport,
) -> Result<(), IngestError> {
    match sink {
        Sink::Pvtu {
            index,
            pieces,
            first,
            ..
        } => {
            let (fields, ids) = first.unwrap_or_default();
            let mut xml = String::from(
                "<?xml version=\"1.0\"?>\n<VTKFile type=\"PUnstructuredGrid\" version=\"1.0\" byte_order=\"LittleEndian\" header_type=\"UInt64\">\n  <PUnstructuredGrid GhostLevel=\"0\">\n",
            );
            for (tag, assoc) in [
                ("PPointData", Association::Point),
                ("PCellData", Association::Cell),
            ] {
                xml.push_str(&format!("    <{tag}>\n"));
                for (n, _, nc) in fields.iter().filter(|f| f.1 == assoc) {
                    xml.push_str(&format!(
                        "      <PDataArray type=\"Float64\" Name=\"{}\" NumberOfComponents=\"{nc}\"/>\n",
                        esc(n)
                    ));
                }
                if assoc == Association::Point && ids {
                    xml.push_str(
                        "      <PDataArray type=\"Int64\" Name=\"vtkOriginalPointIds\"/>\n",
                    );
                }
                xml.push_str(&format!("    </{tag}>\n"));
            }
            xml.push_str("    <PPoints>\n      <PDataArray type=\"Float64\" NumberOfComponents=\"3\"/>\n    </PPoints>\n");
            for p in &pieces {
                xml.push_str(&format!("    <Piece Source=\"{}\"/>\n", esc(p)));
            }
            xml.push_str("  </PUnstructuredGrid>\n</VTKFile>\n");
            let tmp = index.with_file_name(format!(
                ".{}.tmp{}",
                index
                    .file_name()
                    .and_then(|s| s.to_str())
                    .unwrap_or("index"),
                std::process::id()
            ));
            std::fs::write(&tmp, xml)
                .and_then(|_| std::fs::rename(&tmp, &index))
                .map_err(|source| IngestError::Io {
                    path: index.clone(),
                    source,
                })?;
            rep.files.push(index);
        }
        Sink::Ugrid(w) => {
            w.finish()?;
            rep.files.push(output.into());
        }
        Sink::Collect(clusters) => match fmt {
            OutputFormat::Fun3d => {
                let mesh = Mesh { clusters };
                let w = write_fun3d_dump(output, &mesh, &[], &opts.fun3d)?;
                rep.files.extend(w.files);
            }
            _ => {
                let c = if clusters.len() == 1 {
                    clusters.into_iter().next().expect("one")
                } else {
                    merge_clusters(output, clusters)?
                };
                crate::write_vtu(output, &c, &WriteOptions { zlib: opts.zlib })?;
                rep.files.push(output.into());
            }
        },
    }
    Ok(())
}

/// Merges clusters into one (id of the first): vertices with the same global id become one
/// (the first occurrence's position and point values), elements are concatenated per type in
/// cluster order, and fields present in every cluster (same name, association and component
/// count) are kept. Global ids stay of the first cluster's source.
pub fn merge_clusters(path: &Path, clusters: Vec<Cluster>) -> Result<Cluster, IngestError> {
    let Some(first) = clusters.first() else {
        return Err(werr(path, "nothing to write: no clusters"));
    };
    let mut out = Cluster::new(first.id);
    out.global_id_source = first.global_id_source;
    let keep: Vec<(String, Association, usize)> = first
        .fields
        .iter()
        .map(|f| (f.name.clone(), f.association, f.components))
        .filter(|k| {
            clusters.iter().all(|c| {
                c.fields
                    .iter()
                    .any(|f| f.name == k.0 && f.association == k.1 && f.components == k.2)
            })
        })
        .collect();
    let field_of = |c: &Cluster, k: &(String, Association, usize)| -> Option<Field> {
        c.fields
            .iter()
            .find(|f| f.name == k.0 && f.association == k.1 && f.components == k.2)
            .cloned()
    };
    let mut point_vals: Vec<Vec<f64>> = vec![Vec::new(); keep.len()];
    let mut cell_vals: Vec<[Vec<f64>; 4]> = vec![Default::default(); keep.len()];
    let mut ids: HashMap<u64, u32> = HashMap::new();
    for c in &clusters {
        if c.global_ids.len() != c.positions.len() {
            return Err(werr(
                path,
                format!("cluster {}: no global id per vertex", c.id),
            ));
        }
        let mut local = Vec::with_capacity(c.positions.len());
        let fields: Vec<Option<Field>> = keep.iter().map(|k| field_of(c, k)).collect();
        for (i, (&g, p)) in c.global_ids.iter().zip(&c.positions).enumerate() {
            let n = out.positions.len() as u32;
            let id = *ids.entry(g).or_insert(n);
            if id == n {
                out.positions.push(*p);
                out.global_ids.push(g);
                for (k, f) in fields.iter().enumerate() {
                    if let Some(f) = f.as_ref().filter(|f| f.association == Association::Point) {
                        let nc = f.components;
                        point_vals[k].extend_from_slice(&f.values[i * nc..i * nc + nc]);
                    }
                }
            }
            local.push(id);
        }
        for (t, _, vs) in c.elements.iter() {
            let m: Vec<u32> = vs.iter().map(|&v| local[v as usize]).collect();
            out.elements.push(t, &m);
        }
        for (k, f) in fields.iter().enumerate() {
            if let Some(f) = f.as_ref().filter(|f| f.association == Association::Cell) {
                let nc = f.components;
                for t in ElemType::ALL {
                    let s = c.elements.type_offset(t) * nc;
                    let e = s + c.elements.count(t) * nc;
                    cell_vals[k][t as usize].extend_from_slice(&f.values[s..e]);
                }
            }
        }
    }
    for (k, (name, assoc, nc)) in keep.into_iter().enumerate() {
        let values = match assoc {
            Association::Point => std::mem::take(&mut point_vals[k]),
            Association::Cell => std::mem::take(&mut cell_vals[k]).concat(),
        };
        out.fields.push(Field {
            name,
            association: assoc,
            components: nc,
            values,
        });
    }
    Ok(out)
}
