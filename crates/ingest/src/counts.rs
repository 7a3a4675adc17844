//! What a file holds, from its headers only, before anything is decoded: per piece (cluster)
//! the points, cells and connectivity length, for sizing memory ahead of a load.
//!
//! A `.vtu` piece is read up to its `<AppendedData>` mark (at most [`HEAD`] bytes) and, for
//! appended arrays, the few header bytes of its `connectivity` array; inline files small enough
//! are parsed whole; a binary UGRID's seven header integers give exact counts; a `.pvd` gives
//! the counts of its chosen time step's files. Formats without such headers (legacy `.vtk`,
//! Fun3D dumps — one entry per rank file —, inline `.vtu` larger than [`HEAD`]) report only
//! their file size (`from_header == false`).

use crate::binary::{B64Stream, DType, HeaderFmt};
use crate::{kind_of, relative, vtu, IngestError, Kind, ReadOptions};
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// The most bytes of a `.vtu` read to find its piece headers.
pub const HEAD: usize = 1 << 20;

/// One piece as its headers describe it.
#[derive(Clone, Debug, PartialEq)]
pub struct PieceCounts {
    pub file: PathBuf,
    /// Bytes of the file this piece is read from (the whole file for a single-file format).
    pub file_bytes: u64,
    pub points: u64,
    pub cells: u64,
    /// Vertex ids over all cells (the connectivity length), where the header tells it.
    pub connectivity: Option<u64>,
    /// `points` and `cells` come from the file's headers (else they are 0 and only
    /// `file_bytes` is known).
    pub from_header: bool,
    /// The arrays are compressed (a VTU's `compressor`): decoding holds the inflated arrays
    /// beside the file's bytes.
    pub compressed: bool,
}

fn io(path: &Path, source: std::io::Error) -> IngestError {
    IngestError::Io {
        path: path.into(),
        source,
    }
}

/// The pieces [`crate::read`] with these options would read (PVTU pieces in `opts.pieces`, or
/// the one file), described from their headers. `clusters_by` splits are not known here: the
/// file is one entry.
pub fn piece_counts(path: &Path, opts: &ReadOptions) -> Result<Vec<PieceCounts>, IngestError> {
    let size = |p: &Path| std::fs::metadata(p).map(|m| m.len()).map_err(|e| io(p, e));
    let unknown = |p: &Path| -> Result<PieceCounts, IngestError> {
        Ok(PieceCounts {
            file: p.into(),
            file_bytes: size(p)?,
            points: 0,
            cells: 0,
            connectivity: None,
            from_header: false,
            compressed: false,
        })
    };
    let kind = kind_of(path)?;
    let several = matches!(kind, Kind::Pvtu | Kind::Pvd | Kind::Fun3d);
    if !several && opts.clusters_by.is_none() && !crate::keep(opts, 0) {
        return Ok(Vec::new());
    }
    match kind {
        Kind::Vtu => Ok(vec![vtu_counts(path)?]),
        Kind::Pvtu => {
            let d = vtu::parse_pvtu(path, &crate::read_bytes(path)?)?;
            let mut out = Vec::new();
            for (i, src) in d.sources.iter().enumerate() {
                if opts.clusters_by.is_none() && !crate::keep(opts, i) {
                    continue;
                }
                out.push(vtu_counts(&relative(path, src))?);
            }
            Ok(out)
        }
        Kind::Ugrid => Ok(vec![ugrid_counts(path).or_else(|_| unknown(path))?]),
        Kind::Vtk => Ok(vec![unknown(path)?]),
        Kind::Pvd => {
            // the files of the chosen time step, each as `read` reads it
            let sets = vtu::parse_pvd(path, &crate::read_bytes(path)?)?;
            let (_, files) = crate::pvd_select(path, &sets, opts.time_step)?;
            let mut out = Vec::new();
            for f in files {
                let fp = relative(path, &f);
                if kind_of(&fp)? == Kind::Pvd {
                    return Err(IngestError::UnsupportedFormat {
                        path: path.into(),
                        msg: "a .pvd inside a .pvd".into(),
                    });
                }
                out.extend(piece_counts(&fp, opts)?);
            }
            Ok(out)
        }
        Kind::Fun3d => {
            // the selected ranks' mesh files, sizes only
            let Some(dump) = crate::fun3d::find_dump(path) else {
                return Ok(Vec::new());
            };
            let mut out = Vec::new();
            for &r in &dump.ranks {
                if crate::keep(opts, r as usize - 1) {
                    out.push(unknown(&dump.mesh_path(r))?);
                }
            }
            Ok(out)
        }
    }
}

/// Counts of a binary UGRID from its header: nodes, then tri, quad, tet, pyramid, prism, hex.
fn ugrid_counts(path: &Path) -> Result<PieceCounts, IngestError> {
    let v = crate::ugrid::UgridVariant::from_path(path).ok_or_else(|| {
        IngestError::UnsupportedFormat {
            path: path.into(),
            msg: "not a UGRID name".into(),
        }
    })?;
    crate::ugrid::check_header(path, Some(v))?;
    let mut f = std::fs::File::open(path).map_err(|e| io(path, e))?;
    let len = f.metadata().map_err(|e| io(path, e))?.len();
    let is = v.int_size();
    let off = if v.fortran { 4 } else { 0 };
    let mut head = vec![0u8; off + 7 * is];
    f.read_exact(&mut head).map_err(|e| io(path, e))?;
    let int = |k: usize| -> u64 {
        let b = &head[off + k * is..off + (k + 1) * is];
        let mut a = [0u8; 8];
        if v.big_endian {
            a[8 - is..].copy_from_slice(b);
            u64::from_be_bytes(a)
        } else {
            a[..is].copy_from_slice(b);
            u64::from_le_bytes(a)
        }
    };
    let (tet, pyr, wedge, hex) = (int(3), int(4), int(5), int(6));
    let cells = tet + pyr + wedge + hex;
    Ok(PieceCounts {
        file: path.into(),
        file_bytes: len,
        points: int(0),
        cells,
        connectivity: Some(4 * tet + 5 * pyr + 6 * wedge + 8 * hex),
        from_header: true,
        compressed: false,
    })
}

/// Counts of one `.vtu` (all its `<Piece>`s summed) from its head.
fn vtu_counts(path: &Path) -> Result<PieceCounts, IngestError> {
    let mut f = std::fs::File::open(path).map_err(|e| io(path, e))?;
    let len = f.metadata().map_err(|e| io(path, e))?.len();
    // read 64 KiB at a time until the `_` that starts the appended data (a few KiB into a
    // file with appended data), the end of the file, or HEAD bytes
    let mut head = Vec::new();
    loop {
        let before = head.len();
        (&mut f)
            .take(64 << 10)
            .read_to_end(&mut head)
            .map_err(|e| io(path, e))?;
        let from = before.saturating_sub(16);
        let found =
            find(&head[from..], b"<AppendedData").is_some_and(|a| head[from + a..].contains(&b'_'));
        if found || head.len() == before || head.len() >= HEAD {
            break;
        }
    }
    let whole = head.len() as u64 == len;
    let mut out = PieceCounts {
        file: path.into(),
        file_bytes: len,
        points: 0,
        cells: 0,
        connectivity: None,
        from_header: false,
        compressed: false,
    };
    if whole {
        // small enough to parse as the reader does
        let d = vtu::parse_vtu(path, &head)?;
        out.compressed = d.zlib;
        out.points = d.pieces.iter().map(|p| p.npoints).sum();
        out.cells = d.pieces.iter().map(|p| p.ncells).sum();
        out.from_header = true;
        let mut k = 0u64;
        for p in &d.pieces {
            match conn_len(&d, p, &head, None) {
                Some(n) => k += n,
                None => return Ok(out),
            }
        }
        out.connectivity = Some(k);
        return Ok(out);
    }
    // A large file: its XML up to the `_` that starts the appended data.
    let Some(app) = find(&head, b"<AppendedData") else {
        return Ok(out);
    };
    let Some(us) = head[app..].iter().position(|&b| b == b'_').map(|k| app + k) else {
        return Ok(out);
    };
    let Some(d) = vtu::parse_vtu_head(path, &head[..us + 1]) else {
        return Ok(out);
    };
    out.compressed = d.zlib;
    out.points = d.pieces.iter().map(|p| p.npoints).sum();
    out.cells = d.pieces.iter().map(|p| p.ncells).sum();
    out.from_header = true;
    let mut k = 0u64;
    for p in &d.pieces {
        match conn_len(&d, p, &head, Some((&mut f, us + 1, len))) {
            Some(n) => k += n,
            None => return Ok(out),
        }
    }
    out.connectivity = Some(k);
    Ok(out)
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// The connectivity length of piece `p` from the size header of its `connectivity` array:
/// inline arrays from `data`, appended ones from the file (`file`: handle, start of the
/// appended data, file length) or `data` when it holds the whole file.
fn conn_len(
    d: &vtu::VtuDesc,
    p: &vtu::PieceDesc,
    data: &[u8],
    file: Option<(&mut std::fs::File, usize, u64)>,
) -> Option<u64> {
    let a = p.cells.iter().find(|a| a.name == "connectivity")?;
    let dt = DType::from_vtu(&a.type_str)?;
    let f = d.header;
    let want = if d.zlib { 3 * f.word } else { f.word };
    let bytes: Vec<u8> = match a.format {
        vtu::Fmt::Ascii => return None,
        vtu::Fmt::Binary => {
            let &(s, e) = a.text.first()?;
            let mut st = B64Stream::new(data.get(s..e)?);
            let mut b = Vec::new();
            st.read_exact(want, &mut b).ok()?;
            b
        }
        vtu::Fmt::Appended(off) => {
            let (start, b64) = d.appended?;
            // enough raw bytes for `want` header bytes, base64 or not
            let n = if b64 { want.div_ceil(3) * 4 + 8 } else { want };
            let at = (start as u64).checked_add(off)?;
            let raw = match file {
                Some((fh, _, len)) => {
                    if at >= len {
                        return None;
                    }
                    fh.seek(SeekFrom::Start(at)).ok()?;
                    let mut b = Vec::new();
                    fh.take(n as u64).read_to_end(&mut b).ok()?;
                    b
                }
                None => data.get(at as usize..)?.iter().take(n).copied().collect(),
            };
            if b64 {
                let mut st = B64Stream::new(&raw);
                let mut b = Vec::new();
                st.read_exact(want, &mut b).ok()?;
                b
            } else {
                raw
            }
        }
    };
    if bytes.len() < want {
        return None;
    }
    let total = uncompressed(f, d.zlib, &bytes)?;
    Some(total / dt.size() as u64)
}

/// Uncompressed byte count from the first header words of an array.
fn uncompressed(f: HeaderFmt, zlib: bool, b: &[u8]) -> Option<u64> {
    let w = f.word;
    if !zlib {
        return Some(f.read(&b[..w]));
    }
    let (nb, bs, last) = (
        f.read(&b[..w]),
        f.read(&b[w..2 * w]),
        f.read(&b[2 * w..3 * w]),
    );
    if nb == 0 {
        return Some(0);
    }
    let last = if last == 0 { bs } else { last };
    (nb - 1).checked_mul(bs)?.checked_add(last)
}
