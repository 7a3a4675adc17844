//! The UGRID reader: framed input (plain streams and Fortran records), variant resolution from
//! the file name and size, parsing with size checks before every allocation, convention
//! detection and the cluster.

use super::convention::{
    apply_map, choose, prism_corners, pyramid_corners, ConventionCheck, UgridConvention,
};
use super::variant::{UgridCounts, UgridVariant};
use crate::{FieldSelection, IngestError, ReadOptions, ReadResult};
use shellmarch_mesh::{Cluster, ElemType, GlobalIdSource};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;

/// What [`read_ugrid`] found beyond the mesh.
#[derive(Clone, Debug, PartialEq)]
pub struct UgridReport {
    pub variant: UgridVariant,
    /// Whether the variant came from the file name (false: given by the caller).
    pub variant_from_name: bool,
    pub counts: UgridCounts,
    pub pyramids: ConventionCheck,
    pub prisms: ConventionCheck,
    /// Bytes after the element sections (optional trailing records), ignored.
    pub trailing_bytes: u64,
    /// Nodes used by no volume element (dropped from the cluster).
    pub unused_nodes: u64,
}

/// UGRID reading options beyond [`ReadOptions`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct UgridReadOptions {
    /// Overrides the variant implied by the file name.
    pub variant: Option<UgridVariant>,
    /// Forces the pyramid convention instead of detecting it.
    pub pyramid: Option<UgridConvention>,
    /// Forces the prism convention instead of detecting it.
    pub prism: Option<UgridConvention>,
}

pub(crate) fn mal(path: &Path, offset: u64, msg: impl Into<String>) -> IngestError {
    IngestError::Malformed {
        path: path.into(),
        offset,
        msg: msg.into(),
    }
}

// ------------------------------------------------------------------ framed input

/// Reads the payload of a UGRID file: a plain stream, or the contents of Fortran records with
/// the markers checked and removed. Tracks the file offset for error messages.
pub(crate) struct Input<'a, R: Read> {
    r: R,
    path: &'a Path,
    len: u64,
    pos: u64,
    fortran: bool,
    /// Bytes left in the current (sub)record; `None` before the first one.
    rec_left: u64,
    rec_len: Option<u64>,
}

pub(crate) const CHUNK: usize = 1 << 20;
/// Bytes read at a time by [`Input::items`], and items per parallel run within them.
pub(crate) const PAR_CHUNK: usize = 16 << 20;
pub(crate) const PAR_RUN: usize = 8192;

impl<'a, R: Read> Input<'a, R> {
    pub(crate) fn new(r: R, path: &'a Path, len: u64, fortran: bool) -> Self {
        Input {
            r,
            path,
            len,
            pos: 0,
            fortran,
            rec_left: 0,
            rec_len: None,
        }
    }

    pub(crate) fn raw(&mut self, buf: &mut [u8]) -> Result<(), IngestError> {
        if (buf.len() as u64) > self.len.saturating_sub(self.pos) {
            return Err(mal(
                self.path,
                self.pos,
                format!(
                    "unexpected end of file: {} bytes needed, {} left",
                    buf.len(),
                    self.len.saturating_sub(self.pos)
                ),
            ));
        }
        self.r.read_exact(buf).map_err(|e| {
            if e.kind() == std::io::ErrorKind::UnexpectedEof {
                mal(self.path, self.pos, "unexpected end of file")
            } else {
                IngestError::Io {
                    path: self.path.into(),
                    source: e,
                }
            }
        })?;
        self.pos += buf.len() as u64;
        Ok(())
    }

    pub(crate) fn marker(&mut self, big: bool) -> Result<i32, IngestError> {
        let mut m = [0u8; 4];
        self.raw(&mut m)?;
        Ok(if big {
            i32::from_be_bytes(m)
        } else {
            i32::from_le_bytes(m)
        })
    }

    /// Closes the current record (reads and checks its trailing marker) and opens the next.
    pub(crate) fn next_record(&mut self, big: bool) -> Result<(), IngestError> {
        if let Some(n) = self.rec_len.take() {
            let at = self.pos;
            let t = self.marker(big)?;
            if t.unsigned_abs() as u64 != n {
                return Err(mal(
                    self.path,
                    at,
                    format!("Fortran record: trailing marker {t} does not match length {n}"),
                ));
            }
        }
        let at = self.pos;
        let h = self.marker(big)?;
        let n = h.unsigned_abs() as u64;
        if n > self.len.saturating_sub(self.pos).saturating_sub(4) {
            return Err(mal(
                self.path,
                at,
                format!(
                    "Fortran record marker {h}: longer than the {} bytes left (wrong byte order or not a Fortran file?)",
                    self.len.saturating_sub(self.pos)
                ),
            ));
        }
        self.rec_left = n;
        self.rec_len = Some(n);
        Ok(())
    }

    /// Reads exactly `buf.len()` payload bytes.
    pub(crate) fn read(&mut self, buf: &mut [u8], big: bool) -> Result<(), IngestError> {
        if !self.fortran {
            return self.raw(buf);
        }
        let mut done = 0;
        while done < buf.len() {
            if self.rec_left == 0 {
                self.next_record(big)?;
                continue;
            }
            let k = (buf.len() - done).min(self.rec_left as usize);
            self.raw(&mut buf[done..done + k])?;
            self.rec_left -= k as u64;
            done += k;
        }
        Ok(())
    }

    /// Reads `n` items of `size` bytes, converting them on the current rayon pool: up to
    /// [`PAR_CHUNK`] bytes are read at a time and cut into runs of [`PAR_RUN`] items converted
    /// in parallel; `f(index, bytes, file_offset)`. The items come back in file order and the
    /// error returned is the first item's in file order.
    pub(crate) fn items<T: Send>(
        &mut self,
        n: u64,
        size: usize,
        big: bool,
        f: impl Fn(u64, &[u8], u64) -> Result<T, IngestError> + Sync,
    ) -> Result<Vec<T>, IngestError> {
        use rayon::prelude::*;
        let per = (PAR_CHUNK / size).max(1) as u64;
        let mut out = Vec::with_capacity(n as usize);
        let mut buf = vec![0u8; (per.min(n) as usize) * size];
        let mut i = 0u64;
        while i < n {
            let k = per.min(n - i) as usize;
            let b = &mut buf[..k * size];
            let start = self.pos;
            self.read(b, big)?;
            let runs: Vec<Result<Vec<T>, IngestError>> = b
                .par_chunks(PAR_RUN * size)
                .enumerate()
                .map(|(r, run)| {
                    let first = (r * PAR_RUN) as u64;
                    run.chunks_exact(size)
                        .enumerate()
                        .map(|(j, item)| {
                            let at = first + j as u64;
                            // file offset of the item (exact for streams, approximate across
                            // Fortran markers)
                            f(i + at, item, start + at * size as u64)
                        })
                        .collect()
                })
                .collect();
            for r in runs {
                out.extend(r?);
            }
            i += k as u64;
        }
        Ok(out)
    }

    /// Checks the trailing marker of the record the data ended in (when it ended exactly there).
    pub(crate) fn close(&mut self, big: bool) -> Result<(), IngestError> {
        if self.fortran && self.rec_left == 0 {
            if let Some(n) = self.rec_len.take() {
                let at = self.pos;
                let t = self.marker(big)?;
                if t.unsigned_abs() as u64 != n {
                    return Err(mal(
                        self.path,
                        at,
                        format!("Fortran record: trailing marker {t} does not match length {n}"),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Reads past `n` payload bytes ([`CHUNK`] at a time; Fortran markers checked on the way).
    pub(crate) fn skip(&mut self, n: u64, big: bool) -> Result<(), IngestError> {
        let mut buf = vec![0u8; n.min(CHUNK as u64) as usize];
        let mut left = n;
        while left > 0 {
            let k = left.min(CHUNK as u64) as usize;
            self.read(&mut buf[..k], big)?;
            left -= k as u64;
        }
        Ok(())
    }
}

// ------------------------------------------------------------------ reading

/// Reads a binary UGRID file. The variant comes from the file name (`.lb8.ugrid`, `.b8.ugrid`,
/// `.lb4.ugrid`, `.b4.ugrid`, `.lb8l.ugrid`, `.b8l.ugrid`, `.lb8.ugrid64`, `.b8.ugrid64`,
/// `.r8.ugrid`, `.lr8.ugrid`, `.r4.ugrid`, `.lr4.ugrid`) unless `variant` overrides it. The
/// file is one cluster (id 0) whose global ids are the 0-based node numbers
/// ([`GlobalIdSource::File`]); boundary faces are skipped and counted; nodes no volume element
/// uses are dropped.
pub fn read_ugrid(
    path: &Path,
    variant: Option<UgridVariant>,
    opts: &ReadOptions,
) -> Result<(ReadResult, UgridReport), IngestError> {
    read_ugrid_with(
        path,
        &UgridReadOptions {
            variant,
            ..Default::default()
        },
        opts,
    )
}

/// [`read_ugrid`] with forced conventions.
pub fn read_ugrid_with(
    path: &Path,
    u: &UgridReadOptions,
    opts: &ReadOptions,
) -> Result<(ReadResult, UgridReport), IngestError> {
    let (variant, from_name) = resolve_variant(path, u.variant)?;
    let f = File::open(path).map_err(|source| IngestError::Io {
        path: path.into(),
        source,
    })?;
    let len = f
        .metadata()
        .map_err(|source| IngestError::Io {
            path: path.into(),
            source,
        })?
        .len();
    let bar = crate::progress_bar(opts, len, path);
    let r = read_from(
        BufReader::with_capacity(CHUNK, f),
        len,
        path,
        variant,
        u,
        opts,
    );
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    let (mut res, mut rep) = r?;
    rep.variant_from_name = from_name;
    res.format = format_label(&rep);
    Ok((res, rep))
}

pub(crate) fn resolve_variant(
    path: &Path,
    v: Option<UgridVariant>,
) -> Result<(UgridVariant, bool), IngestError> {
    match (v, UgridVariant::from_path(path)) {
        (Some(v), _) => Ok((v, false)),
        (None, Some(v)) => Ok((v, true)),
        (None, None) => Err(IngestError::UnsupportedFormat {
            path: path.into(),
            msg: "no binary UGRID variant in the file name (expected .lb8.ugrid, .b8.ugrid, .lb4.ugrid, .b4.ugrid, .lb8l.ugrid, .b8l.ugrid, .lb8.ugrid64, .r8.ugrid, .lr8.ugrid, ...; ASCII .ugrid is not supported); pass a variant to override".into(),
        }),
    }
}

pub(crate) fn format_label(rep: &UgridReport) -> String {
    format!(
        "ugrid ({}; pyramids: {}; prisms: {})",
        rep.variant,
        rep.pyramids.summary(),
        rep.prisms.summary()
    )
}

/// The variants whose header is consistent with a file of `len` bytes starting with `head`.
pub(crate) fn plausible_variants(head: &[u8], len: u64) -> Vec<UgridVariant> {
    UgridVariant::ALL
        .iter()
        .chain(
            [
                UgridVariant::new(false, true, true, true),
                UgridVariant::new(true, true, true, true),
            ]
            .iter(),
        )
        .copied()
        .filter(|v| {
            let is = v.int_size();
            let off = if v.fortran { 4 } else { 0 };
            if head.len() < off + 7 * is {
                return false;
            }
            let mut h = [0i64; 7];
            for (k, x) in h.iter_mut().enumerate() {
                *x = v.int(&head[off + k * is..]);
            }
            if h.iter().any(|&x| x < 0) {
                return false;
            }
            let c = UgridCounts::from_header(&h);
            let hdr = (7 * is) as u64 + if v.fortran { 16 } else { 0 };
            c.body_bytes(*v)
                .and_then(|b| b.checked_add(hdr))
                .is_some_and(|need| need <= len && c.nodes > 0)
        })
        .collect()
}

/// Parses a UGRID from any reader of a `len`-byte file.
pub(crate) fn read_from<R: Read>(
    r: R,
    len: u64,
    path: &Path,
    v: UgridVariant,
    u: &UgridReadOptions,
    opts: &ReadOptions,
) -> Result<(ReadResult, UgridReport), IngestError> {
    let parsed = parse(r, len, path, v, u, None)?;
    finish_read(path, parsed, opts)
}

/// A parsed UGRID before it becomes a cluster: node positions, elements in VTK order with
/// 0-based node indices, and the report.
pub(crate) struct Parsed {
    pub positions: Vec<[f64; 3]>,
    pub tets: Vec<[u32; 4]>,
    pub pyramids: Vec<[u32; 5]>,
    pub prisms: Vec<[u32; 6]>,
    pub hexes: Vec<[u32; 8]>,
    pub report: UgridReport,
    pub skipped_tris: u64,
    pub skipped_quads: u64,
}

/// Parses the file. With `keep`, only the first `keep[t]` elements of each type are kept
/// (Fun3D's owned elements); the rest are still index-checked, then dropped.
pub(crate) fn parse<R: Read>(
    r: R,
    len: u64,
    path: &Path,
    v: UgridVariant,
    u: &UgridReadOptions,
    keep: Option<[u64; 4]>,
) -> Result<Parsed, IngestError> {
    let big = v.big_endian;
    let mut inp = Input::new(r, path, len, v.fortran);
    let is = v.int_size();
    let rs = v.real_size();
    // header
    let mut hb = vec![0u8; 7 * is];
    let head_err = |e: IngestError, len: u64| -> IngestError {
        match e {
            IngestError::Malformed { offset, msg, .. } => mal(
                path,
                offset,
                format!("{msg} (reading the 7-integer header of a {len}-byte file as {v})"),
            ),
            e => e,
        }
    };
    inp.read(&mut hb, big).map_err(|e| head_err(e, len))?;
    let mut h = [0i64; 7];
    for (k, x) in h.iter_mut().enumerate() {
        *x = v.int(&hb[k * is..]);
    }
    let names = ["nnodes", "ntri", "nquad", "ntet", "npyr", "nprism", "nhex"];
    let header_offset = if v.fortran { 4 } else { 0 };
    let suggest = |len: u64| -> String {
        // re-read the first bytes to see which variants would fit
        let others: Vec<String> = plausible_variants_from_path(path, len)
            .into_iter()
            .filter(|o| *o != v)
            .map(|o| format!(".{}.ugrid", o.suffix()))
            .collect();
        if others.is_empty() {
            String::new()
        } else {
            format!(
                "; the header would be consistent as {} (wrong variant in the file name?)",
                others.join(" or ")
            )
        }
    };
    for (k, &x) in h.iter().enumerate() {
        if x < 0 {
            return Err(mal(
                path,
                header_offset + (k * is) as u64,
                format!(
                    "header count {} = {x} is negative (read as {v}){}",
                    names[k],
                    suggest(len)
                ),
            ));
        }
    }
    let counts = UgridCounts::from_header(&h);
    let header_end = inp.pos;
    let body = counts.body_bytes(v);
    // Fortran: the header record's trailing marker and the body record's two markers
    let avail = len
        .saturating_sub(header_end)
        .saturating_sub(if v.fortran { 12 } else { 0 });
    match body {
        Some(b) if b <= avail => {}
        _ => {
            return Err(mal(
                path,
                header_offset,
                format!(
                    "header counts (nnodes {}, ntri {}, nquad {}, ntet {}, npyr {}, nprism {}, nhex {}) need {} bytes after the header, the file has {avail} (read as {v}){}",
                    counts.nodes,
                    counts.triangles,
                    counts.quads,
                    counts.tets,
                    counts.pyramids,
                    counts.prisms,
                    counts.hexes,
                    body.map_or("more than 2^64".to_string(), |b| b.to_string()),
                    suggest(len)
                ),
            ))
        }
    }
    if counts.nodes > u32::MAX as u64 {
        return Err(IngestError::TooLarge {
            path: path.into(),
            msg: format!("{} nodes (a cluster indexes at most 2^32)", counts.nodes),
        });
    }
    for (t, n) in [
        (ElemType::Tet, counts.tets),
        (ElemType::Pyramid, counts.pyramids),
        (ElemType::Wedge, counts.prisms),
        (ElemType::Hex, counts.hexes),
    ] {
        if n > ElemType::MAX_PER_TYPE as u64 {
            return Err(IngestError::TooLarge {
                path: path.into(),
                msg: format!(
                    "{n} {}s (max {} per cluster)",
                    t.name(),
                    ElemType::MAX_PER_TYPE
                ),
            });
        }
    }
    // nodes
    let nn = counts.nodes as usize;
    let positions = inp.items(counts.nodes, 3 * rs, big, |_, b, _| {
        Ok([v.real(b), v.real(&b[rs..]), v.real(&b[2 * rs..])])
    })?;
    debug_assert_eq!(positions.len(), nn);
    // boundary faces and their ids: skipped
    let face_ints = counts
        .triangles
        .saturating_mul(4)
        .saturating_add(counts.quads.saturating_mul(5));
    inp.skip(face_ints.saturating_mul(is as u64), big)?;
    // volume elements
    let nnodes = counts.nodes;
    let node = |x: i64, kind: &str, e: u64, k: usize, off: u64| -> Result<u32, IngestError> {
        if x < 1 || x as u64 > nnodes {
            return Err(mal(
                path,
                off,
                format!("{kind} {e} vertex {k}: node id {x} is outside 1..={nnodes}"),
            ));
        }
        Ok((x - 1) as u32)
    };
    macro_rules! block {
        ($n:expr, $nv:expr, $kind:expr, $slot:expr) => {{
            let n: u64 = $n;
            let kept = keep.map_or(n, |k| k[$slot].min(n)) as usize;
            let mut out: Vec<[u32; $nv]> = inp.items(n, $nv * is, big, |e, b, off| {
                let mut a = [0u32; $nv];
                for k in 0..$nv {
                    a[k] = node(v.int(&b[k * is..]), $kind, e, k, off + (k * is) as u64)?;
                }
                Ok(a)
            })?;
            out.truncate(kept);
            out.shrink_to_fit();
            out
        }};
    }
    let tets = block!(counts.tets, 4, "tet", 0);
    let mut pyramids = block!(counts.pyramids, 5, "pyramid", 1);
    let mut prisms = block!(counts.prisms, 6, "prism", 2);
    let hexes = block!(counts.hexes, 8, "hex", 3);
    inp.close(big)?;
    let consumed = inp.pos;
    // conventions
    let pyr = choose(
        ElemType::Pyramid,
        &positions,
        &pyramids,
        u.pyramid,
        &[UgridConvention::Refine, UgridConvention::Umesh],
        |c| c.pyramid_map(),
        pyramid_corners,
    );
    let pri = choose(
        ElemType::Wedge,
        &positions,
        &prisms,
        u.prism,
        &[
            UgridConvention::Refine,
            UgridConvention::Umesh,
            UgridConvention::Identity,
        ],
        |c| c.prism_map(),
        prism_corners,
    );
    apply_map(&mut pyramids, pyr.chosen.pyramid_map());
    apply_map(&mut prisms, pri.chosen.prism_map());
    let report = UgridReport {
        variant: v,
        variant_from_name: true,
        counts,
        pyramids: pyr,
        prisms: pri,
        trailing_bytes: len.saturating_sub(consumed),
        unused_nodes: 0,
    };
    Ok(Parsed {
        positions,
        tets,
        pyramids,
        prisms,
        hexes,
        report,
        skipped_tris: counts.triangles,
        skipped_quads: counts.quads,
    })
}

pub(crate) fn plausible_variants_from_path(path: &Path, len: u64) -> Vec<UgridVariant> {
    let mut head = [0u8; 64];
    let n = File::open(path)
        .and_then(|mut f| {
            let mut n = 0;
            while n < head.len() {
                let k = f.read(&mut head[n..])?;
                if k == 0 {
                    break;
                }
                n += k;
            }
            Ok(n)
        })
        .unwrap_or(0);
    plausible_variants(&head[..n], len)
}

/// From parsed arrays to the cluster and result.
pub(crate) fn finish_read(
    path: &Path,
    p: Parsed,
    opts: &ReadOptions,
) -> Result<(ReadResult, UgridReport), IngestError> {
    if let Some(by) = &opts.clusters_by {
        return Err(IngestError::MissingField {
            path: path.into(),
            what: "cell array (clusters_by)",
            name: by.clone(),
            available: Vec::new(),
        });
    }
    if let FieldSelection::Only(reqs) = &opts.fields {
        if let Some(r) = reqs.first() {
            return Err(IngestError::MissingField {
                path: path.into(),
                what: "field",
                name: r.name.clone(),
                available: Vec::new(),
            });
        }
    }
    let mut res = ReadResult::empty(String::new());
    let mut report = p.report;
    for (k, n) in [("triangle", p.skipped_tris), ("quad", p.skipped_quads)] {
        if n > 0 {
            res.skipped_cells += n as usize;
            *res.skipped_by_kind.entry(k.to_string()).or_default() += n as usize;
        }
    }
    let keep0 = opts.pieces.as_ref().is_none_or(|l| l.contains(&0));
    if keep0 {
        let mut c = Cluster::new(0);
        c.positions = p.positions;
        c.global_ids = (0..c.positions.len() as u64).collect();
        c.global_id_source = GlobalIdSource::File;
        c.elements.tets = p.tets;
        c.elements.pyramids = p.pyramids;
        c.elements.wedges = p.prisms;
        c.elements.hexes = p.hexes;
        report.unused_nodes = compact(&mut c) as u64;
        res.mesh.clusters.push(c);
    }
    res.format = format_label(&report);
    Ok((res, report))
}

/// Drops vertices no element uses (keeping the order of the others), remapping elements,
/// global ids and point fields. Returns how many were dropped.
pub(crate) fn compact(c: &mut Cluster) -> usize {
    let n = c.positions.len();
    let mut used = vec![false; n];
    for (_, _, v) in c.elements.iter() {
        for &x in v {
            used[x as usize] = true;
        }
    }
    let dropped = used.iter().filter(|u| !**u).count();
    if dropped == 0 {
        return 0;
    }
    let mut map = vec![u32::MAX; n];
    let mut k = 0u32;
    for i in 0..n {
        if used[i] {
            map[i] = k;
            k += 1;
        }
    }
    pub(crate) fn keep<T>(v: &mut Vec<T>, used: &[bool]) {
        let mut i = 0;
        v.retain(|_| {
            i += 1;
            used[i - 1]
        });
    }
    keep(&mut c.positions, &used);
    if c.global_ids.len() == n {
        keep(&mut c.global_ids, &used);
    }
    for f in &mut c.fields {
        if f.association == shellmarch_mesh::Association::Point {
            let nc = f.components.max(1);
            let mut out = Vec::with_capacity(k as usize * nc);
            for (i, _) in used.iter().enumerate().filter(|(_, u)| **u) {
                out.extend_from_slice(&f.values[i * nc..i * nc + nc]);
            }
            f.values = out;
        }
    }
    pub(crate) fn remap<const N: usize>(v: &mut [[u32; N]], map: &[u32]) {
        for e in v {
            for x in e.iter_mut() {
                *x = map[*x as usize];
            }
        }
    }
    remap(&mut c.elements.tets, &map);
    remap(&mut c.elements.pyramids, &map);
    remap(&mut c.elements.wedges, &map);
    remap(&mut c.elements.hexes, &map);
    dropped
}

/// Reads the header and checks it against the file size (for `count_pieces`).
pub(crate) fn check_header(path: &Path, variant: Option<UgridVariant>) -> Result<(), IngestError> {
    let (v, _) = resolve_variant(path, variant)?;
    let f = File::open(path).map_err(|source| IngestError::Io {
        path: path.into(),
        source,
    })?;
    let len = f
        .metadata()
        .map_err(|source| IngestError::Io {
            path: path.into(),
            source,
        })?
        .len();
    let mut r = BufReader::new(f);
    let _ = r.seek(SeekFrom::Start(0));
    // parse only the header: a reader limited to the header makes `parse` stop early; simpler
    // to re-check the size arithmetic here
    let is = v.int_size();
    let off = if v.fortran { 4 } else { 0 };
    let mut head = vec![0u8; off + 7 * is];
    r.read_exact(&mut head)
        .map_err(|_| mal(path, 0, format!("file too short for a UGRID header ({v})")))?;
    if !plausible_variants(&head, len).contains(&v) {
        return Err(mal(
            path,
            off as u64,
            format!("the header is not consistent with the file size read as {v}"),
        ));
    }
    Ok(())
}
