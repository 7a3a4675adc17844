//! VTU/PVTU writer: `format="appended"` raw binary, `header_type="UInt64"`, little-endian,
//! Float64 points and fields, Int64 connectivity/offsets, UInt8 types, global ids as
//! `vtkOriginalPointIds` (Int64; UInt64 if an id does not fit) when they came from a file,
//! optional zlib blocks. Files are written to a temporary name and renamed into place.

use crate::select::{GHOST_ARRAY, ID_ARRAYS};
use crate::vtu::CLUSTER_ID_ARRAY;
use crate::IngestError;
use shellmarch_mesh::{Association, Cluster, ElemType, GlobalIdSource, Mesh};
use std::io::Write;
use std::path::{Path, PathBuf};

/// How to write.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct WriteOptions {
    /// Compress every array with zlib (`vtkZLibDataCompressor`, 32 KiB blocks).
    pub zlib: bool,
}

const BLOCK: usize = 32768;

fn werr(path: &Path, msg: impl Into<String>) -> IngestError {
    IngestError::Write {
        path: path.into(),
        msg: msg.into(),
    }
}

fn esc(s: &str) -> String {
    quick_xml::escape::escape(s).into_owned()
}

/// Appended-data builder: array payloads with their headers, and the XML tags that point at them.
struct Appended {
    zlib: bool,
    data: Vec<u8>,
}

impl Appended {
    /// Adds an array's bytes and returns its offset.
    fn add(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        let off = self.data.len();
        if self.zlib {
            let mut comp: Vec<Vec<u8>> = Vec::new();
            for c in bytes.chunks(BLOCK) {
                let mut e =
                    flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
                e.write_all(c)?;
                comp.push(e.finish()?);
            }
            let last = bytes.len() % BLOCK;
            for v in [comp.len() as u64, BLOCK as u64, last as u64] {
                self.data.extend_from_slice(&v.to_le_bytes());
            }
            for c in &comp {
                self.data.extend_from_slice(&(c.len() as u64).to_le_bytes());
            }
            for c in &comp {
                self.data.extend_from_slice(c);
            }
        } else {
            self.data
                .extend_from_slice(&(bytes.len() as u64).to_le_bytes());
            self.data.extend_from_slice(bytes);
        }
        Ok(off)
    }
}

fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn check_cluster(path: &Path, c: &Cluster) -> Result<(), IngestError> {
    let n = c.positions.len();
    if c.global_id_source == GlobalIdSource::File && c.global_ids.len() != n {
        return Err(werr(
            path,
            format!(
                "cluster {}: {} global ids for {n} vertices",
                c.id,
                c.global_ids.len()
            ),
        ));
    }
    for (t, i, v) in c.elements.iter() {
        if v.iter().any(|&x| x as usize >= n) {
            return Err(werr(
                path,
                format!(
                    "cluster {}: {} {i} has a vertex index out of range",
                    c.id,
                    t.name()
                ),
            ));
        }
    }
    let ne = c.elements.total();
    for f in &c.fields {
        let tuples = match f.association {
            Association::Point => n,
            Association::Cell => ne,
        };
        if f.components == 0 || Some(f.values.len()) != tuples.checked_mul(f.components) {
            return Err(werr(
                path,
                format!(
                    "field '{}': {} values for {tuples} tuples of {} components",
                    f.name,
                    f.values.len(),
                    f.components
                ),
            ));
        }
        let reserved = f.name == GHOST_ARRAY
            || f.name == CLUSTER_ID_ARRAY
            || (f.association == Association::Point
                && f.components == 1
                && ID_ARRAYS.contains(&f.name.as_str()));
        if reserved {
            return Err(werr(
                path,
                format!(
                    "field name '{}' is reserved (it would be read back as ids/ghost flags)",
                    f.name
                ),
            ));
        }
        if c.fields
            .iter()
            .filter(|g| g.name == f.name && g.association == f.association)
            .count()
            > 1
        {
            return Err(werr(
                path,
                format!("two {:?} fields named '{}'", f.association, f.name),
            ));
        }
    }
    Ok(())
}

/// The VTU document for a cluster.
fn vtu_bytes(path: &Path, c: &Cluster, opts: &WriteOptions) -> Result<Vec<u8>, IngestError> {
    check_cluster(path, c)?;
    let io = |e: std::io::Error| IngestError::Io {
        path: path.into(),
        source: e,
    };
    let mut ap = Appended {
        zlib: opts.zlib,
        data: Vec::new(),
    };
    let mut xml = String::new();
    let comp = if opts.zlib {
        " compressor=\"vtkZLibDataCompressor\""
    } else {
        ""
    };
    xml.push_str(&format!(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"UnstructuredGrid\" version=\"1.0\" byte_order=\"LittleEndian\" header_type=\"UInt64\"{comp}>\n  <UnstructuredGrid>\n"
    ));
    let off = ap.add(&(c.id as i64).to_le_bytes()).map_err(io)?;
    xml.push_str(&format!(
        "    <FieldData>\n      <DataArray type=\"Int64\" Name=\"{CLUSTER_ID_ARRAY}\" NumberOfTuples=\"1\" format=\"appended\" offset=\"{off}\"/>\n    </FieldData>\n"
    ));
    let ne = c.elements.total();
    xml.push_str(&format!(
        "    <Piece NumberOfPoints=\"{}\" NumberOfCells=\"{ne}\">\n",
        c.positions.len()
    ));
    // point data
    xml.push_str("      <PointData>\n");
    for f in c
        .fields
        .iter()
        .filter(|f| f.association == Association::Point)
    {
        let off = ap.add(&f64_bytes(&f.values)).map_err(io)?;
        xml.push_str(&format!(
            "        <DataArray type=\"Float64\" Name=\"{}\" NumberOfComponents=\"{}\" format=\"appended\" offset=\"{off}\"/>\n",
            esc(&f.name),
            f.components
        ));
    }
    if c.global_id_source == GlobalIdSource::File {
        let signed = c.global_ids.iter().all(|&g| g <= i64::MAX as u64);
        let b: Vec<u8> = c.global_ids.iter().flat_map(|g| g.to_le_bytes()).collect();
        let off = ap.add(&b).map_err(io)?;
        xml.push_str(&format!(
            "        <DataArray type=\"{}\" Name=\"vtkOriginalPointIds\" format=\"appended\" offset=\"{off}\"/>\n",
            if signed { "Int64" } else { "UInt64" }
        ));
    }
    xml.push_str("      </PointData>\n      <CellData>\n");
    for f in c
        .fields
        .iter()
        .filter(|f| f.association == Association::Cell)
    {
        let off = ap.add(&f64_bytes(&f.values)).map_err(io)?;
        xml.push_str(&format!(
            "        <DataArray type=\"Float64\" Name=\"{}\" NumberOfComponents=\"{}\" format=\"appended\" offset=\"{off}\"/>\n",
            esc(&f.name),
            f.components
        ));
    }
    xml.push_str("      </CellData>\n");
    let pts: Vec<u8> = c
        .positions
        .iter()
        .flat_map(|p| p.iter().flat_map(|x| x.to_le_bytes()))
        .collect();
    let off = ap.add(&pts).map_err(io)?;
    xml.push_str(&format!(
        "      <Points>\n        <DataArray type=\"Float64\" Name=\"Points\" NumberOfComponents=\"3\" format=\"appended\" offset=\"{off}\"/>\n      </Points>\n"
    ));
    let mut conn: Vec<u8> = Vec::new();
    let mut offs: Vec<u8> = Vec::new();
    let mut types: Vec<u8> = Vec::new();
    let mut end: i64 = 0;
    for t in ElemType::ALL {
        for i in 0..c.elements.count(t) {
            let v = c.elements.vertices(t, i);
            for &x in v {
                conn.extend_from_slice(&(x as i64).to_le_bytes());
            }
            end += v.len() as i64;
            offs.extend_from_slice(&end.to_le_bytes());
            types.push(t.vtk_id());
        }
    }
    let oc = ap.add(&conn).map_err(io)?;
    let oo = ap.add(&offs).map_err(io)?;
    let ot = ap.add(&types).map_err(io)?;
    xml.push_str(&format!(
        "      <Cells>\n        <DataArray type=\"Int64\" Name=\"connectivity\" format=\"appended\" offset=\"{oc}\"/>\n        <DataArray type=\"Int64\" Name=\"offsets\" format=\"appended\" offset=\"{oo}\"/>\n        <DataArray type=\"UInt8\" Name=\"types\" format=\"appended\" offset=\"{ot}\"/>\n      </Cells>\n"
    ));
    xml.push_str("    </Piece>\n  </UnstructuredGrid>\n  <AppendedData encoding=\"raw\">\n   _");
    let mut out = xml.into_bytes();
    out.extend_from_slice(&ap.data);
    out.extend_from_slice(b"\n  </AppendedData>\n</VTKFile>\n");
    Ok(out)
}

/// Writes `bytes` to `path` atomically (temporary file in the same directory, then rename).
fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), IngestError> {
    let io = |e: std::io::Error| IngestError::Io {
        path: path.into(),
        source: e,
    };
    let name = path.file_name().ok_or_else(|| werr(path, "no file name"))?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(".tmp{}", std::process::id()));
    let tmp: PathBuf = path.with_file_name(tmp_name);
    let res = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = res {
        let _ = std::fs::remove_file(&tmp);
        return Err(io(e));
    }
    Ok(())
}

/// Writes one cluster as a `.vtu` (see the module docs for the layout). The cluster id is kept
/// in a `FieldData` array so that reading the file back gives the same id.
pub fn write_vtu(path: &Path, cluster: &Cluster, opts: &WriteOptions) -> Result<(), IngestError> {
    let b = vtu_bytes(path, cluster, opts)?;
    atomic_write(path, &b)
}

/// Writes a mesh as a `.pvtu` with one piece per cluster, `<stem>_<i>.vtu` next to it.
pub fn write_pvtu(path: &Path, mesh: &Mesh, opts: &WriteOptions) -> Result<(), IngestError> {
    let stem = path
        .file_stem()
        .and_then(|s| s.to_str())
        .ok_or_else(|| werr(path, "no usable file stem"))?;
    let mut pieces = Vec::new();
    for (i, c) in mesh.clusters.iter().enumerate() {
        let name = format!("{stem}_{i}.vtu");
        let pp = path.with_file_name(&name);
        write_vtu(&pp, c, opts)?;
        pieces.push(name);
    }
    let mut xml = String::from(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"PUnstructuredGrid\" version=\"1.0\" byte_order=\"LittleEndian\" header_type=\"UInt64\">\n  <PUnstructuredGrid GhostLevel=\"0\">\n",
    );
    let first = mesh.clusters.first();
    for (tag, assoc) in [
        ("PPointData", Association::Point),
        ("PCellData", Association::Cell),
    ] {
        xml.push_str(&format!("    <{tag}>\n"));
        for f in first
            .iter()
            .flat_map(|c| c.fields.iter())
            .filter(|f| f.association == assoc)
        {
            xml.push_str(&format!(
                "      <PDataArray type=\"Float64\" Name=\"{}\" NumberOfComponents=\"{}\"/>\n",
                esc(&f.name),
                f.components
            ));
        }
        if assoc == Association::Point
            && first.is_some_and(|c| c.global_id_source == GlobalIdSource::File)
        {
            xml.push_str("      <PDataArray type=\"Int64\" Name=\"vtkOriginalPointIds\"/>\n");
        }
        xml.push_str(&format!("    </{tag}>\n"));
    }
    xml.push_str("    <PPoints>\n      <PDataArray type=\"Float64\" NumberOfComponents=\"3\"/>\n    </PPoints>\n");
    for p in &pieces {
        xml.push_str(&format!("    <Piece Source=\"{}\"/>\n", esc(p)));
    }
    xml.push_str("  </PUnstructuredGrid>\n</VTKFile>\n");
    atomic_write(path, xml.as_bytes())
}
