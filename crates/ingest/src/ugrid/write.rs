//! The streaming UGRID writer: clusters appended one at a time into temporary section files,
//! joined into the final file (any variant) on finish.

use super::convention::UgridConvention;
use super::read::{resolve_variant, CHUNK};
use super::variant::UgridVariant;
use crate::IngestError;
use shellmarch_mesh::{Cluster, Mesh};
use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

// ------------------------------------------------------------------ writing

/// How to write a UGRID.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct UgridWriteOptions {
    /// `None`: from the file name.
    pub variant: Option<UgridVariant>,
    /// Pyramid convention written (default refine's).
    pub pyramid: UgridConvention,
    /// Prism convention written (default refine's).
    pub prism: UgridConvention,
    /// Merge vertices of different clusters that have the same global id (seams); otherwise
    /// every cluster's vertices are written separately.
    pub merge_by_global_id: bool,
}

impl Default for UgridWriteOptions {
    fn default() -> Self {
        UgridWriteOptions {
            variant: None,
            pyramid: UgridConvention::Refine,
            prism: UgridConvention::Refine,
            merge_by_global_id: true,
        }
    }
}

/// What a UGRID writer wrote.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct UgridWriteReport {
    pub nodes: u64,
    pub tets: u64,
    pub pyramids: u64,
    pub prisms: u64,
    pub hexes: u64,
    pub bytes: u64,
}

/// Largest Fortran subrecord gfortran writes.
pub(crate) const MAX_SUBRECORD: u64 = (1 << 31) - 9;

/// Writes a UGRID cluster by cluster: node coordinates and the four element sections go to
/// temporary files next to the output as clusters arrive, and [`UgridWriter::finish`] writes
/// the header and concatenates them, so memory holds one cluster plus, when merging, a map of
/// global id → node number (16 bytes per node in a hash map).
pub struct UgridWriter {
    path: PathBuf,
    v: UgridVariant,
    opts: UgridWriteOptions,
    tmp: [PathBuf; 5],
    files: Option<[BufWriter<File>; 5]>,
    ids: HashMap<u64, u64>,
    rep: UgridWriteReport,
}

pub(crate) fn werr(path: &Path, msg: impl Into<String>) -> IngestError {
    IngestError::Write {
        path: path.into(),
        msg: msg.into(),
    }
}

pub(crate) fn ioe(path: &Path, e: std::io::Error) -> IngestError {
    IngestError::Io {
        path: path.into(),
        source: e,
    }
}

pub(crate) fn tmp_name(path: &Path, tag: &str) -> Result<PathBuf, IngestError> {
    let name = path.file_name().ok_or_else(|| werr(path, "no file name"))?;
    let mut t = std::ffi::OsString::from(".");
    t.push(name);
    t.push(format!(".{tag}.tmp{}", std::process::id()));
    Ok(path.with_file_name(t))
}

impl UgridWriter {
    pub fn new(path: &Path, opts: &UgridWriteOptions) -> Result<Self, IngestError> {
        let (v, _) = resolve_variant(path, opts.variant)?;
        let tags = ["xyz", "tet", "pyr", "pri", "hex"];
        let mut tmp: Vec<PathBuf> = Vec::new();
        for t in tags {
            tmp.push(tmp_name(path, t)?);
        }
        let tmp: [PathBuf; 5] = tmp.try_into().map_err(|_| werr(path, "temp names"))?;
        let mut files = Vec::new();
        for t in &tmp {
            let f = File::create(t).map_err(|source| IngestError::Io {
                path: t.clone(),
                source,
            })?;
            files.push(BufWriter::with_capacity(1 << 20, f));
        }
        let files: [BufWriter<File>; 5] = files.try_into().map_err(|_| werr(path, "temp files"))?;
        Ok(UgridWriter {
            path: path.into(),
            v,
            opts: *opts,
            tmp,
            files: Some(files),
            ids: HashMap::new(),
            rep: UgridWriteReport::default(),
        })
    }

    pub(crate) fn io(&self, e: std::io::Error) -> IngestError {
        ioe(&self.path, e)
    }

    /// Appends one cluster.
    pub fn add_cluster(&mut self, c: &Cluster) -> Result<(), IngestError> {
        let n = c.positions.len();
        for (t, i, vs) in c.elements.iter() {
            if vs.iter().any(|&x| x as usize >= n) {
                return Err(werr(
                    &self.path,
                    format!(
                        "cluster {}: {} {i} has a vertex index out of range",
                        c.id,
                        t.name()
                    ),
                ));
            }
        }
        let merge = self.opts.merge_by_global_id && c.global_ids.len() == n;
        let path = self.path.clone();
        let v = self.v;
        let mut local = Vec::with_capacity(n);
        let mut buf = Vec::with_capacity(CHUNK + 64);
        let files = self
            .files
            .as_mut()
            .ok_or_else(|| werr(&self.path, "writer finished"))?;
        let mut io_err = None;
        for i in 0..n {
            let id = if merge {
                let next = self.rep.nodes;
                let e = *self.ids.entry(c.global_ids[i]).or_insert(next);
                if e != next {
                    local.push(e);
                    continue;
                }
                e
            } else {
                self.rep.nodes
            };
            self.rep.nodes += 1;
            local.push(id);
            for &x in &c.positions[i] {
                v.put_real(&mut buf, x);
            }
            if buf.len() >= CHUNK {
                if let Err(e) = files[0].write_all(&buf) {
                    io_err = Some(e);
                    break;
                }
                buf.clear();
            }
        }
        if let Some(e) = io_err {
            return Err(ioe(&path, e));
        }
        if let Err(e) = files[0].write_all(&buf) {
            return Err(ioe(&path, e));
        }
        if !v.int64 && self.rep.nodes > i32::MAX as u64 {
            return Err(werr(
                &self.path,
                format!(
                    "{} nodes do not fit 32-bit UGRID integers; use a 64-bit variant (.lb8l.ugrid)",
                    self.rep.nodes
                ),
            ));
        }
        let pm = self.opts.pyramid.pyramid_map();
        let wm = self.opts.prism.prism_map();
        let mut res = Ok(());
        let mut put = |file: &mut BufWriter<File>, verts: &[u32], map: Option<&[usize]>| {
            buf.clear();
            let mut u = [0u64; 8];
            for (k, &x) in verts.iter().enumerate() {
                let dst = map.map_or(k, |m| m[k]);
                u[dst] = local[x as usize] + 1;
            }
            for &x in &u[..verts.len()] {
                v.put_int(&mut buf, x as i64);
            }
            if res.is_ok() {
                res = file.write_all(&buf);
            }
        };
        let [_, ft, fp, fw, fh] = files;
        for e in &c.elements.tets {
            put(ft, e, None);
        }
        for e in &c.elements.pyramids {
            put(fp, e, Some(&pm));
        }
        for e in &c.elements.wedges {
            put(fw, e, Some(&wm));
        }
        for e in &c.elements.hexes {
            put(fh, e, None);
        }
        res.map_err(|e| ioe(&path, e))?;
        self.rep.tets += c.elements.tets.len() as u64;
        self.rep.pyramids += c.elements.pyramids.len() as u64;
        self.rep.prisms += c.elements.wedges.len() as u64;
        self.rep.hexes += c.elements.hexes.len() as u64;
        Ok(())
    }

    /// Writes the file (to a temporary name, then renamed into place) and removes the
    /// temporary section files.
    pub fn finish(mut self) -> Result<UgridWriteReport, IngestError> {
        let r = self.finish_inner();
        self.cleanup();
        r
    }

    pub(crate) fn finish_inner(&mut self) -> Result<UgridWriteReport, IngestError> {
        let files = self
            .files
            .take()
            .ok_or_else(|| werr(&self.path, "writer finished"))?;
        for f in files {
            let f = f.into_inner().map_err(|e| self.io(e.into_error()))?;
            f.sync_all().map_err(|e| self.io(e))?;
        }
        let v = self.v;
        let mut header = Vec::new();
        for x in [
            self.rep.nodes,
            0,
            0,
            self.rep.tets,
            self.rep.pyramids,
            self.rep.prisms,
            self.rep.hexes,
        ] {
            if !v.int64 && x > i32::MAX as u64 {
                return Err(werr(
                    &self.path,
                    format!("count {x} does not fit 32-bit UGRID integers; use a 64-bit variant"),
                ));
            }
            v.put_int(&mut header, x as i64);
        }
        let out = tmp_name(&self.path, "out")?;
        let res = (|| -> std::io::Result<u64> {
            let mut w = BufWriter::with_capacity(1 << 20, File::create(&out)?);
            let body: u64 = self
                .tmp
                .iter()
                .map(|t| std::fs::metadata(t).map(|m| m.len()))
                .sum::<std::io::Result<u64>>()?;
            let marker = |w: &mut BufWriter<File>, m: i32| -> std::io::Result<()> {
                if v.big_endian {
                    w.write_all(&m.to_be_bytes())
                } else {
                    w.write_all(&m.to_le_bytes())
                }
            };
            if v.fortran {
                marker(&mut w, header.len() as i32)?;
                w.write_all(&header)?;
                marker(&mut w, header.len() as i32)?;
                // the body as one record, in gfortran subrecords of at most 2^31-9 bytes
                let mut left = body;
                let mut first = true;
                let mut srcs = self.tmp.iter();
                let mut cur: Option<BufReader<File>> = None;
                while left > 0 || first {
                    let n = left.min(MAX_SUBRECORD);
                    let more = left > n;
                    marker(&mut w, if more { -(n as i32) } else { n as i32 })?;
                    let mut need = n;
                    while need > 0 {
                        if cur.is_none() {
                            match srcs.next() {
                                Some(p) => cur = Some(BufReader::new(File::open(p)?)),
                                None => break,
                            }
                        }
                        let r = cur.as_mut().expect("open");
                        let k = std::io::copy(&mut (&mut *r).take(need), &mut w)?;
                        if k == 0 {
                            cur = None;
                        }
                        need -= k;
                    }
                    marker(&mut w, if first { n as i32 } else { -(n as i32) })?;
                    left -= n;
                    first = false;
                }
            } else {
                w.write_all(&header)?;
                for t in &self.tmp {
                    std::io::copy(&mut BufReader::new(File::open(t)?), &mut w)?;
                }
            }
            let f = w.into_inner().map_err(|e| e.into_error())?;
            f.sync_all()?;
            let len = f.metadata()?.len();
            std::fs::rename(&out, &self.path)?;
            Ok(len)
        })();
        match res {
            Ok(len) => {
                self.rep.bytes = len;
                Ok(self.rep)
            }
            Err(e) => {
                let _ = std::fs::remove_file(&out);
                Err(self.io(e))
            }
        }
    }

    pub(crate) fn cleanup(&mut self) {
        self.files = None;
        for t in &self.tmp {
            let _ = std::fs::remove_file(t);
        }
    }
}

impl Drop for UgridWriter {
    fn drop(&mut self) {
        self.cleanup();
    }
}

/// Writes a mesh as one UGRID (all clusters; seam vertices merged by global id unless
/// `merge_by_global_id` is off). No boundary faces are written (`ntri = nquad = 0`).
pub fn write_ugrid(
    path: &Path,
    mesh: &Mesh,
    opts: &UgridWriteOptions,
) -> Result<UgridWriteReport, IngestError> {
    let mut w = UgridWriter::new(path, opts)?;
    for c in &mesh.clusters {
        w.add_cluster(c)?;
    }
    w.finish()
}
