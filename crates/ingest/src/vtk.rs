//! Legacy `.vtk` `UNSTRUCTURED_GRID`, ASCII and BINARY (big-endian), file versions 2.0–4.2
//! (`CELLS n size` with a count before each cell) and 5.1 (`CELLS n+1 m` followed by `OFFSETS`
//! and `CONNECTIVITY`). Attributes: `SCALARS` (+`LOOKUP_TABLE`), `COLOR_SCALARS`, `VECTORS`,
//! `NORMALS`, `TEXTURE_COORDINATES`, `TENSORS`, `GLOBAL_IDS`, `PEDIGREE_IDS`, `FIELD`;
//! `METADATA` blocks are skipped.

use crate::assemble::RawPiece;
use crate::binary::{bytes_to_f64, bytes_to_u64, parse_f64_token, parse_u64_token, DType};
use crate::select::{self, ArrayInfo, GHOST_ARRAY, ID_ARRAYS};
use crate::{FieldSelection, IngestError, ReadOptions};
use shellmarch_mesh::Association;
use std::path::Path;

struct Lex<'a> {
    path: &'a Path,
    d: &'a [u8],
    pos: usize,
    binary: bool,
}

/// One array as found, decoded or not.
struct Found {
    info: ArrayInfo,
    values: Option<Vec<f64>>,
    ids: Option<Vec<u64>>,
    global_ids_attr: bool,
}

impl<'a> Lex<'a> {
    fn err(&self, offset: usize, msg: impl Into<String>) -> IngestError {
        IngestError::Malformed {
            path: self.path.into(),
            offset: offset as u64,
            msg: msg.into(),
        }
    }

    /// The raw next line (without its newline), advancing past it; `None` at the end.
    fn raw_line(&mut self) -> Option<(usize, &'a [u8])> {
        if self.pos >= self.d.len() {
            return None;
        }
        let start = self.pos;
        let end = self.d[start..]
            .iter()
            .position(|&c| c == b'\n')
            .map_or(self.d.len(), |k| start + k);
        self.pos = if end < self.d.len() { end + 1 } else { end };
        Some((start, &self.d[start..end]))
    }

    /// The next non-empty line (trimmed), with its offset; `None` at the end.
    fn line(&mut self) -> Option<(usize, &'a str)> {
        loop {
            let (start, raw) = self.raw_line()?;
            if raw.iter().all(|c| c.is_ascii_whitespace()) {
                continue;
            }
            // Keyword lines are ASCII in valid files; anything else is reported as garbage.
            let Ok(st) = std::str::from_utf8(raw) else {
                return Some((start, "\u{FFFD}"));
            };
            let lead = st.len() - st.trim_start().len();
            return Some((start + lead, st.trim()));
        }
    }

    /// Peeks at the next non-empty line without consuming it.
    fn peek_line(&mut self) -> Option<(usize, &'a str)> {
        let save = self.pos;
        let l = self.line();
        self.pos = save;
        l
    }

    fn token(&mut self) -> Option<(usize, &'a [u8])> {
        let d = self.d;
        while self.pos < d.len() && d[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        if self.pos >= d.len() {
            return None;
        }
        let s = self.pos;
        while self.pos < d.len() && !d[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        Some((s, &d[s..self.pos]))
    }

    fn binary_block(&mut self, n: u64, dt: DType, what: &str) -> Result<&'a [u8], IngestError> {
        let len = n
            .checked_mul(dt.size() as u64)
            .and_then(|l| usize::try_from(l).ok());
        let avail = self.d.len() - self.pos;
        match len {
            Some(l) if l <= avail => {
                let s = &self.d[self.pos..self.pos + l];
                self.pos += l;
                Ok(s)
            }
            _ => Err(self.err(
                self.pos,
                format!(
                    "{what}: {n} values of {} bytes, only {avail} bytes left",
                    dt.size()
                ),
            )),
        }
    }

    fn f64s(&mut self, n: u64, dt: DType, what: &str) -> Result<Vec<f64>, IngestError> {
        let mut v = Vec::new();
        if self.binary {
            let b = self.binary_block(n, dt, what)?;
            bytes_to_f64(b, dt, true, &mut v);
        } else {
            for _ in 0..n {
                let (o, t) = self.token().ok_or_else(|| {
                    self.err(
                        self.pos,
                        format!("{what}: file ends after {} of {n} values", v.len()),
                    )
                })?;
                v.push(parse_f64_token(t).ok_or_else(|| {
                    self.err(
                        o,
                        format!("{what}: \"{}\" is not a number", String::from_utf8_lossy(t)),
                    )
                })?);
            }
        }
        Ok(v)
    }

    fn u64s(&mut self, n: u64, dt: DType, what: &str) -> Result<Vec<u64>, IngestError> {
        let mut v = Vec::new();
        if self.binary {
            let start = self.pos;
            let b = self.binary_block(n, dt, what)?;
            bytes_to_u64(b, dt, true, &mut v)
                .map_err(|e| self.err(start + e.offset, format!("{what}: {}", e.msg)))?;
        } else {
            for _ in 0..n {
                let (o, t) = self.token().ok_or_else(|| {
                    self.err(
                        self.pos,
                        format!("{what}: file ends after {} of {n} values", v.len()),
                    )
                })?;
                v.push(parse_u64_token(t).ok_or_else(|| {
                    self.err(
                        o,
                        format!(
                            "{what}: \"{}\" is not a non-negative integer",
                            String::from_utf8_lossy(t)
                        ),
                    )
                })?);
            }
        }
        Ok(v)
    }

    fn skip(&mut self, n: u64, dt: DType, what: &str) -> Result<(), IngestError> {
        if self.binary {
            self.binary_block(n, dt, what)?;
        } else {
            for k in 0..n {
                if self.token().is_none() {
                    return Err(self.err(
                        self.pos,
                        format!("{what}: file ends after {k} of {n} values"),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Skips a `METADATA` block: lines up to the next empty line.
    fn skip_metadata(&mut self) {
        while let Some((_, l)) = self.raw_line() {
            if l.iter().all(|c| c.is_ascii_whitespace()) {
                return;
            }
        }
    }

    fn maybe_metadata(&mut self) {
        if let Some((_, l)) = self.peek_line() {
            if l == "METADATA" {
                self.line();
                // INFORMATION / NAME / DATA lines up to the empty line
                self.skip_metadata();
            }
        }
    }
}

fn num(lx: &Lex, off: usize, s: Option<&str>, what: &str) -> Result<u64, IngestError> {
    let s = s.ok_or_else(|| lx.err(off, format!("{what}: missing number")))?;
    s.parse::<u64>().map_err(|_| {
        lx.err(
            off,
            format!("{what}: \"{s}\" is not a non-negative integer"),
        )
    })
}

fn dtype(lx: &Lex, off: usize, s: Option<&str>, what: &str) -> Result<DType, IngestError> {
    let s = s.ok_or_else(|| lx.err(off, format!("{what}: missing data type")))?;
    DType::from_legacy(s).ok_or_else(|| IngestError::UnsupportedFormat {
        path: lx.path.into(),
        msg: format!("{what} at byte {off}: data type \"{s}\" is not supported"),
    })
}

struct Parsed {
    version: String,
    binary: bool,
    points: Vec<[f64; 3]>,
    offsets: Vec<usize>,
    conn: Vec<u64>,
    types: Vec<u32>,
    found: Vec<Found>,
}

/// Whether to decode an array found under `assoc` named `name`.
fn wanted(opts: &ReadOptions, name: &str, assoc: Association) -> bool {
    let special = match assoc {
        Association::Point => ID_ARRAYS.contains(&name),
        Association::Cell => name == GHOST_ARRAY || opts.clusters_by.as_deref() == Some(name),
    };
    special
        || match &opts.fields {
            FieldSelection::All => true,
            FieldSelection::None => false,
            FieldSelection::Only(r) => r.iter().any(|r| r.name == name),
        }
}

fn parse(
    path: &Path,
    data: &[u8],
    opts: &ReadOptions,
    decode: bool,
) -> Result<Parsed, IngestError> {
    let mut lx = Lex {
        path,
        d: data,
        pos: 0,
        binary: false,
    };
    let (o, l1) = lx.line().ok_or_else(|| lx.err(0, "empty file"))?;
    let version = l1
        .strip_prefix("# vtk DataFile Version")
        .map(|v| v.trim().to_string())
        .ok_or_else(|| IngestError::UnsupportedFormat {
            path: path.into(),
            msg: format!("byte {o}: not a legacy VTK file (no '# vtk DataFile Version' header)"),
        })?;
    // title: the next line, whatever it is (may be empty)
    lx.raw_line();
    let (o, fmt) = lx
        .line()
        .ok_or_else(|| lx.err(lx.pos, "missing ASCII/BINARY line"))?;
    lx.binary = match fmt.to_ascii_uppercase().as_str() {
        "ASCII" => false,
        "BINARY" => true,
        _ => return Err(lx.err(o, format!("expected ASCII or BINARY, found \"{fmt}\""))),
    };
    let mut p = Parsed {
        version,
        binary: lx.binary,
        points: Vec::new(),
        offsets: vec![0],
        conn: Vec::new(),
        types: Vec::new(),
        found: Vec::new(),
    };
    let mut assoc: Option<(Association, u64)> = None;
    let mut dataset = false;
    while let Some((o, line)) = lx.line() {
        let mut it = line.split_ascii_whitespace();
        let kw = it.next().unwrap_or("").to_ascii_uppercase();
        match kw.as_str() {
            "DATASET" => {
                let t = it.next().unwrap_or("");
                if !t.eq_ignore_ascii_case("UNSTRUCTURED_GRID") {
                    return Err(IngestError::UnsupportedFormat {
                        path: path.into(),
                        msg: format!("DATASET {t} (only UNSTRUCTURED_GRID is read)"),
                    });
                }
                dataset = true;
            }
            "POINTS" => {
                let n = num(&lx, o, it.next(), "POINTS")?;
                let dt = dtype(&lx, o, it.next(), "POINTS")?;
                if n > u32::MAX as u64 {
                    return Err(IngestError::TooLarge {
                        path: path.into(),
                        msg: format!("{n} points (max 2^32-1)"),
                    });
                }
                let count = n
                    .checked_mul(3)
                    .ok_or_else(|| lx.err(o, "POINTS: size overflow"))?;
                let v = lx.f64s(count, dt, "POINTS")?;
                p.points = v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
                lx.maybe_metadata();
            }
            "CELLS" => {
                let a = num(&lx, o, it.next(), "CELLS")?;
                let b = num(&lx, o, it.next(), "CELLS")?;
                let next_is_offsets = lx
                    .peek_line()
                    .is_some_and(|(_, l)| l.to_ascii_uppercase().starts_with("OFFSETS"));
                if next_is_offsets {
                    // 5.x: OFFSETS (a values) and CONNECTIVITY (b values)
                    let (o2, l2) = lx
                        .line()
                        .ok_or_else(|| lx.err(lx.pos, "OFFSETS expected"))?;
                    let dt = dtype(&lx, o2, l2.split_ascii_whitespace().nth(1), "OFFSETS")?;
                    let offs = lx.u64s(a, dt, "OFFSETS")?;
                    lx.maybe_metadata();
                    let (o3, l3) = lx
                        .line()
                        .ok_or_else(|| lx.err(lx.pos, "CONNECTIVITY expected"))?;
                    let mut t3 = l3.split_ascii_whitespace();
                    if !t3.next().unwrap_or("").eq_ignore_ascii_case("CONNECTIVITY") {
                        return Err(lx.err(o3, format!("expected CONNECTIVITY, found \"{l3}\"")));
                    }
                    let dt = dtype(&lx, o3, t3.next(), "CONNECTIVITY")?;
                    p.conn = lx.u64s(b, dt, "CONNECTIVITY")?;
                    lx.maybe_metadata();
                    if offs.first().is_some_and(|&f| f != 0) {
                        return Err(IngestError::Cell {
                            path: path.into(),
                            cell: 0,
                            msg: "OFFSETS do not start at 0".into(),
                        });
                    }
                    p.offsets = Vec::new();
                    for (i, &x) in offs.iter().enumerate() {
                        p.offsets
                            .push(usize::try_from(x).map_err(|_| IngestError::Cell {
                                path: path.into(),
                                cell: i,
                                msg: "offset overflow".into(),
                            })?);
                    }
                    if p.offsets.is_empty() {
                        p.offsets.push(0);
                    }
                } else {
                    // ≤ 4.2: b integers, "count id id ..." per cell
                    let v = lx.u64s(b, DType::I32, "CELLS")?;
                    lx.maybe_metadata();
                    let mut k = 0usize;
                    p.offsets = vec![0];
                    p.conn = Vec::new();
                    for i in 0..a {
                        let cnt = *v.get(k).ok_or_else(|| IngestError::Cell {
                            path: path.into(),
                            cell: i as usize,
                            msg: format!("CELLS list ends before cell {i} of {a}"),
                        })? as usize;
                        let end = k
                            .checked_add(1)
                            .and_then(|s| s.checked_add(cnt))
                            .filter(|&e| e <= v.len())
                            .ok_or_else(|| IngestError::Cell {
                                path: path.into(),
                                cell: i as usize,
                                msg: format!("{cnt} vertices run past the CELLS list"),
                            })?;
                        p.conn.extend_from_slice(&v[k + 1..end]);
                        p.offsets.push(p.conn.len());
                        k = end;
                    }
                    if k != v.len() {
                        return Err(lx.err(
                            o,
                            format!("CELLS size {b} but the {a} cells use {k} integers"),
                        ));
                    }
                }
            }
            "CELL_TYPES" => {
                let n = num(&lx, o, it.next(), "CELL_TYPES")?;
                let v = lx.u64s(n, DType::I32, "CELL_TYPES")?;
                lx.maybe_metadata();
                p.types = Vec::new();
                for (i, t) in v.into_iter().enumerate() {
                    p.types
                        .push(u32::try_from(t).map_err(|_| IngestError::Cell {
                            path: path.into(),
                            cell: i,
                            msg: format!("cell type {t}"),
                        })?);
                }
            }
            "POINT_DATA" | "CELL_DATA" => {
                let n = num(&lx, o, it.next(), &kw)?;
                let a = if kw == "POINT_DATA" {
                    Association::Point
                } else {
                    Association::Cell
                };
                assoc = Some((a, n));
            }
            "METADATA" => lx.skip_metadata(),
            "FIELD" => {
                let _name = it.next();
                let narr = num(&lx, o, it.next(), "FIELD")?;
                for _ in 0..narr {
                    let (oa, la) = lx
                        .line()
                        .ok_or_else(|| lx.err(lx.pos, "FIELD: file ends before an array"))?;
                    let mut ta = la.split_ascii_whitespace();
                    let name = ta.next().unwrap_or("").to_string();
                    if name == "NULL_ARRAY" {
                        continue;
                    }
                    let nc = num(&lx, oa, ta.next(), "FIELD array components")?;
                    let nt = num(&lx, oa, ta.next(), "FIELD array tuples")?;
                    let dt = dtype(&lx, oa, ta.next(), "FIELD array")?;
                    let count = nc
                        .checked_mul(nt)
                        .ok_or_else(|| lx.err(oa, "FIELD array: size overflow"))?;
                    let usable = match assoc {
                        Some((a, n)) if nt == n && nc >= 1 => Some(a),
                        _ => None,
                    };
                    read_attr(
                        &mut lx,
                        &mut p,
                        opts,
                        decode,
                        usable,
                        name,
                        nc as usize,
                        count,
                        dt,
                        false,
                    )?;
                    lx.maybe_metadata();
                }
            }
            "SCALARS"
            | "VECTORS"
            | "NORMALS"
            | "TENSORS"
            | "TENSORS6"
            | "GLOBAL_IDS"
            | "PEDIGREE_IDS"
            | "TEXTURE_COORDINATES"
            | "COLOR_SCALARS"
            | "LOOKUP_TABLE" => {
                let Some((a, n)) = assoc else {
                    return Err(lx.err(o, format!("{kw} before POINT_DATA/CELL_DATA")));
                };
                let name = it
                    .next()
                    .ok_or_else(|| lx.err(o, format!("{kw}: missing name")))?
                    .to_string();
                let (nc, dt): (u64, DType) = match kw.as_str() {
                    "SCALARS" => {
                        let dt = dtype(&lx, o, it.next(), "SCALARS")?;
                        let nc = match it.next() {
                            Some(s) => num(&lx, o, Some(s), "SCALARS components")?,
                            None => 1,
                        };
                        if lx.peek_line().is_some_and(|(_, l)| {
                            l.to_ascii_uppercase().starts_with("LOOKUP_TABLE")
                        }) {
                            lx.line();
                        }
                        (nc, dt)
                    }
                    "VECTORS" | "NORMALS" => (3, dtype(&lx, o, it.next(), &kw)?),
                    "TENSORS" => (9, dtype(&lx, o, it.next(), &kw)?),
                    "TENSORS6" => (6, dtype(&lx, o, it.next(), &kw)?),
                    "GLOBAL_IDS" | "PEDIGREE_IDS" => (1, dtype(&lx, o, it.next(), &kw)?),
                    "TEXTURE_COORDINATES" => {
                        let dim = num(&lx, o, it.next(), &kw)?;
                        (dim, dtype(&lx, o, it.next(), &kw)?)
                    }
                    "COLOR_SCALARS" => {
                        let nc = num(&lx, o, it.next(), &kw)?;
                        (nc, if lx.binary { DType::U8 } else { DType::F32 })
                    }
                    _ => {
                        // LOOKUP_TABLE name size: size RGBA entries, not a field
                        let size = num(&lx, o, it.next(), &kw)?;
                        let count = size
                            .checked_mul(4)
                            .ok_or_else(|| lx.err(o, "LOOKUP_TABLE: size overflow"))?;
                        lx.skip(
                            count,
                            if lx.binary { DType::U8 } else { DType::F32 },
                            "LOOKUP_TABLE",
                        )?;
                        continue;
                    }
                };
                if nc == 0 || nc > 1 << 20 {
                    return Err(lx.err(o, format!("{kw} {name}: {nc} components")));
                }
                let count = n
                    .checked_mul(nc)
                    .ok_or_else(|| lx.err(o, format!("{kw}: size overflow")))?;
                read_attr(
                    &mut lx,
                    &mut p,
                    opts,
                    decode,
                    Some(a),
                    name,
                    nc as usize,
                    count,
                    dt,
                    kw == "GLOBAL_IDS",
                )?;
                lx.maybe_metadata();
            }
            _ => {
                return Err(lx.err(
                    o,
                    format!(
                        "unknown keyword \"{}\"",
                        line.chars().take(40).collect::<String>()
                    ),
                ))
            }
        }
    }
    if !dataset {
        return Err(lx.err(0, "no DATASET UNSTRUCTURED_GRID"));
    }
    Ok(p)
}

#[allow(clippy::too_many_arguments)]
fn read_attr(
    lx: &mut Lex,
    p: &mut Parsed,
    opts: &ReadOptions,
    decode: bool,
    usable: Option<Association>,
    name: String,
    nc: usize,
    count: u64,
    dt: DType,
    global_ids_attr: bool,
) -> Result<(), IngestError> {
    let Some(a) = usable else {
        return lx.skip(count, dt, &name);
    };
    let info = ArrayInfo {
        name: name.clone(),
        assoc: a,
        components: nc,
    };
    let is_id = a == Association::Point
        && nc == 1
        && (global_ids_attr || ID_ARRAYS.contains(&name.as_str()));
    let mut f = Found {
        info,
        values: None,
        ids: None,
        global_ids_attr,
    };
    if decode && (wanted(opts, &name, a) || global_ids_attr) {
        if is_id {
            let v = lx.u64s(count, dt, &name)?;
            f.values = Some(v.iter().map(|&x| x as f64).collect());
            f.ids = Some(v);
        } else {
            f.values = Some(lx.f64s(count, dt, &name)?);
        }
    } else {
        lx.skip(count, dt, &name)?;
    }
    p.found.push(f);
    Ok(())
}

pub(crate) fn read_vtk_raw(
    path: &Path,
    data: &[u8],
    opts: &ReadOptions,
) -> Result<(RawPiece, String), IngestError> {
    let p = parse(path, data, opts, true)?;
    let label = format!(
        "legacy vtk {} ({})",
        p.version,
        if p.binary { "binary" } else { "ascii" }
    );
    let npts = p.points.len() as u64;
    let mut raw = RawPiece {
        points: p.points,
        offsets: p.offsets,
        types: p.types,
        ..Default::default()
    };
    raw.conn = Vec::new();
    for (k, &v) in p.conn.iter().enumerate() {
        if v >= npts {
            return Err(IngestError::Malformed {
                path: path.into(),
                offset: 0,
                msg: format!("connectivity entry {k} = {v} is not below the point count {npts}"),
            });
        }
        raw.conn.push(v as u32);
    }
    let infos: Vec<ArrayInfo> = p.found.iter().map(|f| f.info.clone()).collect();
    let mut plan = select::plan(path, &infos, opts)?;
    if plan.ids.is_none() {
        // a GLOBAL_IDS attribute on points, whatever its name
        plan.ids = p.found.iter().position(|f| {
            f.global_ids_attr && f.info.assoc == Association::Point && f.ids.is_some()
        });
        if let (Some(i), FieldSelection::All) = (plan.ids, &opts.fields) {
            plan.outputs[i].clear();
        }
    }
    for (i, f) in p.found.into_iter().enumerate() {
        if plan.ids == Some(i) {
            raw.global_ids = f.ids.clone();
        }
        let Some(v) = f.values else { continue };
        if plan.ghost == Some(i) {
            raw.ghost = Some(
                v.iter()
                    .map(|&g| g.is_finite() && (g as i64) & 1 == 1)
                    .collect(),
            );
        }
        if plan.split == Some(i) {
            raw.split = Some(v.chunks_exact(f.info.components).map(|c| c[0]).collect());
        }
        if !plan.outputs[i].is_empty() {
            raw.arrays
                .extend(select::outputs(&f.info, &plan.outputs[i], v));
        }
    }
    Ok((raw, label))
}

pub(crate) fn vtk_field_names(path: &Path, data: &[u8]) -> Result<Vec<ArrayInfo>, IngestError> {
    let p = parse(
        path,
        data,
        &ReadOptions {
            fields: FieldSelection::None,
            ..Default::default()
        },
        false,
    )?;
    Ok(p.found.into_iter().map(|f| f.info).collect())
}
