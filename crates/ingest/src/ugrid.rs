//! AFLR3 UGRID: reader for every binary variant (byte order, f32/f64 reals, i32/i64 integers,
//! C stream or Fortran unformatted records), a streaming writer, and per-type detection of the
//! pyramid and prism vertex conventions.
//!
//! Layout (the AFLR3 UGRID convention): 7 counts `nnodes ntri nquad ntet npyr nprism nhex`; `xyz`
//! interleaved; boundary triangles (×3) and quads (×4), 1-based; one surface id per boundary
//! face; tets (×4), pyramids (×5), prisms (×6), hexes (×8), 1-based; optional trailing data.
//!
//! ## Conventions
//! Tets and hexes are in VTK order in every tool. Pyramids and prisms are not:
//!
//! | convention | pyramid (VTK ← UGRID) | prism (VTK ← UGRID) |
//! |---|---|---|
//! | [`UgridConvention::Refine`] (NASA refine, AFLR3, meshio, Fun3D) | `[u1,u0,u3,u4,u2]` | `[u1,u0,u2,u4,u3,u5]` |
//! | [`UgridConvention::Umesh`] | `[u0,u1,u2,u3,u4]` | `[u3,u4,u5,u0,u1,u2]` |
//! | [`UgridConvention::Identity`] | `[u0,u1,u2,u3,u4]` | `[u0,u1,u2,u3,u4,u5]` |
//!
//! The reader detects the convention per type on each file. A signed volume cannot tell
//! pyramid maps apart (a wrong apex can keep the volume positive), so the test is the *corner
//! Jacobians*: an element counts as valid under a map when the scaled Jacobian (the triple
//! product of the three edges leaving a corner, divided by their lengths) is above
//! [`CORNER_JACOBIAN_MIN`] at every base corner of a pyramid (which also requires a planar-ish
//! base: with a wrong map one "base" corner lies in the plane of the true base and gives 0) and at
//! all six corners of a prism. The map under which most elements are valid wins (ties: the sum of
//! the per-element minimum scaled Jacobians, then refine). Refine's and umesh's prism maps give
//! the same prism (relabelled), so for prisms they always tie and refine is named; what can be
//! told apart, and matters, is refine/umesh versus the identity map, which inverts every prism.

use crate::{FieldSelection, IngestError, ReadOptions, ReadResult};
use shellmarch_mesh::{Cluster, ElemType, GlobalIdSource, Mesh};
use std::collections::HashMap;
use std::fmt;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Smallest scaled corner Jacobian for a corner to count as positive in convention detection.
pub const CORNER_JACOBIAN_MIN: f64 = 1e-6;

/// A binary UGRID variant: byte order, real and integer width, record framing.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct UgridVariant {
    pub big_endian: bool,
    /// f64 reals (`8`); f32 otherwise (`4`).
    pub double: bool,
    /// i64 integers everywhere (header, faces, surface ids, elements).
    pub int64: bool,
    /// Fortran unformatted sequential records (4-byte markers), `.r8` / `.lr8`.
    pub fortran: bool,
}

impl UgridVariant {
    pub const LB8: Self = Self::new(false, true, false, false);
    pub const B8: Self = Self::new(true, true, false, false);
    pub const LB4: Self = Self::new(false, false, false, false);
    pub const B4: Self = Self::new(true, false, false, false);
    pub const LB8L: Self = Self::new(false, true, true, false);
    pub const B8L: Self = Self::new(true, true, true, false);
    pub const LR8: Self = Self::new(false, true, false, true);
    pub const R8: Self = Self::new(true, true, false, true);
    pub const LR4: Self = Self::new(false, false, false, true);
    pub const R4: Self = Self::new(true, false, false, true);
    /// Every variant with a conventional suffix (the ones the tests write and read).
    pub const ALL: [Self; 10] = [
        Self::LB8,
        Self::B8,
        Self::LB4,
        Self::B4,
        Self::LB8L,
        Self::B8L,
        Self::LR8,
        Self::R8,
        Self::LR4,
        Self::R4,
    ];

    const fn new(big_endian: bool, double: bool, int64: bool, fortran: bool) -> Self {
        UgridVariant {
            big_endian,
            double,
            int64,
            fortran,
        }
    }

    /// Parses a suffix token such as `lb8`, `b4`, `lb8l`, `r8`, `lr4`.
    pub fn from_suffix(s: &str) -> Option<Self> {
        let s = s.to_ascii_lowercase();
        let mut b = s.as_bytes();
        let mut v = UgridVariant::LB8;
        v.big_endian = true;
        if b.first() == Some(&b'l') {
            v.big_endian = false;
            b = &b[1..];
        }
        match b.first()? {
            b'b' => v.fortran = false,
            b'r' => v.fortran = true,
            _ => return None,
        }
        match b.get(1)? {
            b'8' => v.double = true,
            b'4' => v.double = false,
            _ => return None,
        }
        match &b[2..] {
            [] => {}
            [b'l'] => v.int64 = true,
            _ => return None,
        }
        Some(v)
    }

    /// The variant a file name implies: `<name>.<suffix>.ugrid` or `<name>.<suffix>.ugrid64`
    /// (the latter with 64-bit integers). `None` for anything else (including plain `.ugrid`,
    /// AFLR3's ASCII form, which is not supported).
    pub fn from_path(path: &Path) -> Option<Self> {
        let name = path.file_name()?.to_str()?.to_ascii_lowercase();
        let (rest, i64_ext) = if let Some(r) = name.strip_suffix(".ugrid64") {
            (r, true)
        } else {
            (name.strip_suffix(".ugrid")?, false)
        };
        let tok = rest.rsplit('.').next()?;
        if tok.len() == rest.len() {
            return None; // no suffix token
        }
        let mut v = Self::from_suffix(tok)?;
        v.int64 |= i64_ext;
        Some(v)
    }

    /// The conventional suffix token (`lb8`, `b8l`, `lr4`, …).
    pub fn suffix(&self) -> String {
        format!(
            "{}{}{}{}",
            if self.big_endian { "" } else { "l" },
            if self.fortran { "r" } else { "b" },
            if self.double { "8" } else { "4" },
            if self.int64 { "l" } else { "" }
        )
    }

    /// Integer size in bytes.
    pub const fn int_size(&self) -> usize {
        if self.int64 {
            8
        } else {
            4
        }
    }
    /// Real size in bytes.
    pub const fn real_size(&self) -> usize {
        if self.double {
            8
        } else {
            4
        }
    }

    #[inline]
    fn int(&self, b: &[u8]) -> i64 {
        if self.int64 {
            let a: [u8; 8] = b[..8].try_into().unwrap_or([0; 8]);
            if self.big_endian {
                i64::from_be_bytes(a)
            } else {
                i64::from_le_bytes(a)
            }
        } else {
            let a: [u8; 4] = b[..4].try_into().unwrap_or([0; 4]);
            (if self.big_endian {
                i32::from_be_bytes(a)
            } else {
                i32::from_le_bytes(a)
            }) as i64
        }
    }

    #[inline]
    fn real(&self, b: &[u8]) -> f64 {
        if self.double {
            let a: [u8; 8] = b[..8].try_into().unwrap_or([0; 8]);
            if self.big_endian {
                f64::from_be_bytes(a)
            } else {
                f64::from_le_bytes(a)
            }
        } else {
            let a: [u8; 4] = b[..4].try_into().unwrap_or([0; 4]);
            (if self.big_endian {
                f32::from_be_bytes(a)
            } else {
                f32::from_le_bytes(a)
            }) as f64
        }
    }

    fn put_int(&self, out: &mut Vec<u8>, x: i64) {
        match (self.int64, self.big_endian) {
            (true, true) => out.extend_from_slice(&x.to_be_bytes()),
            (true, false) => out.extend_from_slice(&x.to_le_bytes()),
            (false, true) => out.extend_from_slice(&(x as i32).to_be_bytes()),
            (false, false) => out.extend_from_slice(&(x as i32).to_le_bytes()),
        }
    }

    fn put_real(&self, out: &mut Vec<u8>, x: f64) {
        match (self.double, self.big_endian) {
            (true, true) => out.extend_from_slice(&x.to_be_bytes()),
            (true, false) => out.extend_from_slice(&x.to_le_bytes()),
            (false, true) => out.extend_from_slice(&(x as f32).to_be_bytes()),
            (false, false) => out.extend_from_slice(&(x as f32).to_le_bytes()),
        }
    }
}

impl fmt::Display for UgridVariant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}: {}-endian, f{}, i{}{}",
            self.suffix(),
            if self.big_endian { "big" } else { "little" },
            self.real_size() * 8,
            self.int_size() * 8,
            if self.fortran {
                ", Fortran records"
            } else {
                ""
            }
        )
    }
}

/// A vertex-order convention for UGRID pyramids and prisms (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum UgridConvention {
    /// NASA refine's maps (also AFLR3's documentation, meshio and Fun3D).
    Refine,
    /// Ingo Wald's umesh: pyramids copied, prism triangles swapped.
    Umesh,
    /// UGRID order taken as VTK order.
    Identity,
}

impl UgridConvention {
    pub const fn name(self) -> &'static str {
        match self {
            UgridConvention::Refine => "refine",
            UgridConvention::Umesh => "umesh",
            UgridConvention::Identity => "identity",
        }
    }
    /// `vtk[k] = ugrid[map[k]]` for pyramids.
    pub const fn pyramid_map(self) -> [usize; 5] {
        match self {
            UgridConvention::Refine => [1, 0, 3, 4, 2],
            UgridConvention::Umesh | UgridConvention::Identity => [0, 1, 2, 3, 4],
        }
    }
    /// `vtk[k] = ugrid[map[k]]` for prisms.
    pub const fn prism_map(self) -> [usize; 6] {
        match self {
            UgridConvention::Refine => [1, 0, 2, 4, 3, 5],
            UgridConvention::Umesh => [3, 4, 5, 0, 1, 2],
            UgridConvention::Identity => [0, 1, 2, 3, 4, 5],
        }
    }
}

impl fmt::Display for UgridConvention {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The seven header counts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct UgridCounts {
    pub nodes: u64,
    pub triangles: u64,
    pub quads: u64,
    pub tets: u64,
    pub pyramids: u64,
    pub prisms: u64,
    pub hexes: u64,
}

impl UgridCounts {
    fn from_header(h: &[i64; 7]) -> Self {
        let u = |i: usize| h[i] as u64;
        UgridCounts {
            nodes: u(0),
            triangles: u(1),
            quads: u(2),
            tets: u(3),
            pyramids: u(4),
            prisms: u(5),
            hexes: u(6),
        }
    }
    /// Bytes of everything after the header, if it does not overflow.
    fn body_bytes(&self, v: UgridVariant) -> Option<u64> {
        let is = v.int_size() as u64;
        let rs = v.real_size() as u64;
        let ints = self
            .triangles
            .checked_mul(4)?
            .checked_add(self.quads.checked_mul(5)?)?
            .checked_add(self.tets.checked_mul(4)?)?
            .checked_add(self.pyramids.checked_mul(5)?)?
            .checked_add(self.prisms.checked_mul(6)?)?
            .checked_add(self.hexes.checked_mul(8)?)?;
        self.nodes
            .checked_mul(3 * rs)?
            .checked_add(ints.checked_mul(is)?)
    }
}

/// How one candidate convention scored on the elements of one type.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CandidateScore {
    pub convention: UgridConvention,
    /// Elements whose scaled corner Jacobians are all above [`CORNER_JACOBIAN_MIN`].
    pub valid_corners: usize,
    /// Elements with positive signed volume (what VTK's measure checks; not enough on its own).
    pub positive_volume: usize,
    /// Sum over elements of the smallest scaled corner Jacobian (tie-breaker).
    pub min_jacobian_sum: f64,
}

/// The convention used for one element type, and why.
#[derive(Clone, Debug, PartialEq)]
pub struct ConventionCheck {
    pub elem: ElemType,
    /// Elements of this type in the file.
    pub count: usize,
    /// The convention the elements were read with.
    pub chosen: UgridConvention,
    /// Whether it was forced by [`UgridReadOptions`] rather than detected.
    pub forced: bool,
    /// Scores of every candidate (empty when forced or when there are no such elements).
    pub candidates: Vec<CandidateScore>,
}

impl ConventionCheck {
    fn score_of(&self, c: UgridConvention) -> Option<&CandidateScore> {
        self.candidates.iter().find(|s| s.convention == c)
    }
    /// Short text: `refine (25/25 valid; identity 0/25)`.
    pub fn summary(&self) -> String {
        if self.count == 0 {
            return format!("none (default {})", self.chosen);
        }
        if self.forced {
            return format!("{} (forced)", self.chosen);
        }
        let mut s = match self.score_of(self.chosen) {
            Some(c) => format!("{} ({}/{} valid", self.chosen, c.valid_corners, self.count),
            None => format!("{} (", self.chosen),
        };
        for c in &self.candidates {
            if c.convention != self.chosen {
                s.push_str(&format!(
                    "; {} {}/{}",
                    c.convention, c.valid_corners, self.count
                ));
            }
        }
        s.push(')');
        s
    }
}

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

fn mal(path: &Path, offset: u64, msg: impl Into<String>) -> IngestError {
    IngestError::Malformed {
        path: path.into(),
        offset,
        msg: msg.into(),
    }
}

// ------------------------------------------------------------------ framed input

/// Reads the payload of a UGRID file: a plain stream, or the contents of Fortran records with
/// the markers checked and removed. Tracks the file offset for error messages.
struct Input<'a, R: Read> {
    r: R,
    path: &'a Path,
    len: u64,
    pos: u64,
    fortran: bool,
    /// Bytes left in the current (sub)record; `None` before the first one.
    rec_left: u64,
    rec_len: Option<u64>,
}

const CHUNK: usize = 1 << 20;

impl<'a, R: Read> Input<'a, R> {
    fn new(r: R, path: &'a Path, len: u64, fortran: bool) -> Self {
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

    fn raw(&mut self, buf: &mut [u8]) -> Result<(), IngestError> {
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

    fn marker(&mut self, big: bool) -> Result<i32, IngestError> {
        let mut m = [0u8; 4];
        self.raw(&mut m)?;
        Ok(if big {
            i32::from_be_bytes(m)
        } else {
            i32::from_le_bytes(m)
        })
    }

    /// Closes the current record (reads and checks its trailing marker) and opens the next.
    fn next_record(&mut self, big: bool) -> Result<(), IngestError> {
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
    fn read(&mut self, buf: &mut [u8], big: bool) -> Result<(), IngestError> {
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

    /// Reads `n` items of `size` bytes in chunks; `f(index, bytes, file_offset)`.
    fn items(
        &mut self,
        n: u64,
        size: usize,
        big: bool,
        mut f: impl FnMut(u64, &[u8], u64) -> Result<(), IngestError>,
    ) -> Result<(), IngestError> {
        let per = (CHUNK / size).max(1) as u64;
        let mut buf = vec![0u8; (per.min(n) as usize) * size];
        let mut i = 0u64;
        while i < n {
            let k = per.min(n - i) as usize;
            let b = &mut buf[..k * size];
            let start = self.pos;
            self.read(b, big)?;
            for (j, item) in b.chunks_exact(size).enumerate() {
                // file offset of the item (exact for streams, approximate across Fortran markers)
                f(i + j as u64, item, start + (j * size) as u64)?;
            }
            i += k as u64;
        }
        Ok(())
    }

    /// Checks the trailing marker of the record the data ended in (when it ended exactly there).
    fn close(&mut self, big: bool) -> Result<(), IngestError> {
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

    fn skip(&mut self, n: u64, big: bool) -> Result<(), IngestError> {
        self.items(n, 1, big, |_, _, _| Ok(()))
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

fn resolve_variant(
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
fn plausible_variants(head: &[u8], len: u64) -> Vec<UgridVariant> {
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
    let mut positions = vec![[0.0f64; 3]; nn];
    inp.items(counts.nodes, 3 * rs, big, |i, b, _| {
        positions[i as usize] = [v.real(b), v.real(&b[rs..]), v.real(&b[2 * rs..])];
        Ok(())
    })?;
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
            let mut out: Vec<[u32; $nv]> = Vec::with_capacity(kept);
            inp.items(n, $nv * is, big, |e, b, off| {
                let mut a = [0u32; $nv];
                for k in 0..$nv {
                    a[k] = node(v.int(&b[k * is..]), $kind, e, k, off + (k * is) as u64)?;
                }
                if (e as usize) < kept {
                    out.push(a);
                }
                Ok(())
            })?;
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

fn plausible_variants_from_path(path: &Path, len: u64) -> Vec<UgridVariant> {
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

fn apply_map<const N: usize>(els: &mut [[u32; N]], map: [usize; N]) {
    for e in els.iter_mut() {
        let u = *e;
        for k in 0..N {
            e[k] = u[map[k]];
        }
    }
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn scaled_det(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> f64 {
    let d = a[0] * (b[1] * c[2] - b[2] * c[1])
        + a[1] * (b[2] * c[0] - b[0] * c[2])
        + a[2] * (b[0] * c[1] - b[1] * c[0]);
    let n = |x: [f64; 3]| (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
    let l = n(a) * n(b) * n(c);
    if l > 0.0 && d.is_finite() {
        (d / l).clamp(-1.0, 1.0)
    } else {
        -1.0
    }
}

/// Smallest scaled Jacobian over the four base corners of a VTK-ordered pyramid.
pub(crate) fn pyramid_corners(p: &[[f64; 3]]) -> f64 {
    let mut m = f64::INFINITY;
    for i in 0..4 {
        let o = p[i];
        let j = scaled_det(sub(p[(i + 1) % 4], o), sub(p[(i + 3) % 4], o), sub(p[4], o));
        m = m.min(j);
    }
    m
}

/// Smallest scaled Jacobian over the six corners of a VTK-ordered wedge.
pub(crate) fn prism_corners(p: &[[f64; 3]]) -> f64 {
    const C: [[usize; 4]; 6] = [
        [0, 1, 2, 3],
        [1, 2, 0, 4],
        [2, 0, 1, 5],
        [3, 5, 4, 0],
        [4, 3, 5, 1],
        [5, 4, 3, 2],
    ];
    let mut m = f64::INFINITY;
    for c in C {
        let o = p[c[0]];
        m = m.min(scaled_det(
            sub(p[c[1]], o),
            sub(p[c[2]], o),
            sub(p[c[3]], o),
        ));
    }
    m
}

fn choose<const N: usize>(
    elem: ElemType,
    pos: &[[f64; 3]],
    els: &[[u32; N]],
    forced: Option<UgridConvention>,
    candidates: &[UgridConvention],
    map_of: impl Fn(UgridConvention) -> [usize; N],
    corners: fn(&[[f64; 3]]) -> f64,
) -> ConventionCheck {
    if let Some(c) = forced {
        return ConventionCheck {
            elem,
            count: els.len(),
            chosen: c,
            forced: true,
            candidates: Vec::new(),
        };
    }
    if els.is_empty() {
        return ConventionCheck {
            elem,
            count: 0,
            chosen: UgridConvention::Refine,
            forced: false,
            candidates: Vec::new(),
        };
    }
    let mut scores = Vec::new();
    let mut p = [[0.0f64; 3]; N];
    for &c in candidates {
        let map = map_of(c);
        let mut s = CandidateScore {
            convention: c,
            valid_corners: 0,
            positive_volume: 0,
            min_jacobian_sum: 0.0,
        };
        for e in els {
            for k in 0..N {
                p[k] = pos[e[map[k]] as usize];
            }
            let j = corners(&p);
            if j > CORNER_JACOBIAN_MIN {
                s.valid_corners += 1;
            }
            s.min_jacobian_sum += if j.is_finite() { j } else { -1.0 };
            if elem.signed_volume(&p) > 0.0 {
                s.positive_volume += 1;
            }
        }
        scores.push(s);
    }
    // candidates are listed in order of preference; strictly better scores replace
    let mut best = 0;
    for (i, s) in scores.iter().enumerate() {
        let b = &scores[best];
        let better = s.valid_corners > b.valid_corners
            || (s.valid_corners == b.valid_corners
                && s.min_jacobian_sum > b.min_jacobian_sum + 1e-9 * els.len() as f64);
        if better {
            best = i;
        }
    }
    ConventionCheck {
        elem,
        count: els.len(),
        chosen: scores[best].convention,
        forced: false,
        candidates: scores,
    }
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
    fn keep<T>(v: &mut Vec<T>, used: &[bool]) {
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
    fn remap<const N: usize>(v: &mut [[u32; N]], map: &[u32]) {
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
const MAX_SUBRECORD: u64 = (1 << 31) - 9;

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

fn werr(path: &Path, msg: impl Into<String>) -> IngestError {
    IngestError::Write {
        path: path.into(),
        msg: msg.into(),
    }
}

fn ioe(path: &Path, e: std::io::Error) -> IngestError {
    IngestError::Io {
        path: path.into(),
        source: e,
    }
}

fn tmp_name(path: &Path, tag: &str) -> Result<PathBuf, IngestError> {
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

    fn io(&self, e: std::io::Error) -> IngestError {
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

    fn finish_inner(&mut self) -> Result<UgridWriteReport, IngestError> {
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

    fn cleanup(&mut self) {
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
