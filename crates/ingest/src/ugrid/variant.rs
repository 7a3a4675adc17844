//! The binary variants of UGRID (byte order, real and integer width, record framing) and the
//! seven header counts.

use std::fmt;
use std::path::Path;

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

    pub(crate) const fn new(big_endian: bool, double: bool, int64: bool, fortran: bool) -> Self {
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
    pub(crate) fn int(&self, b: &[u8]) -> i64 {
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
    pub(crate) fn real(&self, b: &[u8]) -> f64 {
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

    pub(crate) fn put_int(&self, out: &mut Vec<u8>, x: i64) {
        match (self.int64, self.big_endian) {
            (true, true) => out.extend_from_slice(&x.to_be_bytes()),
            (true, false) => out.extend_from_slice(&x.to_le_bytes()),
            (false, true) => out.extend_from_slice(&(x as i32).to_be_bytes()),
            (false, false) => out.extend_from_slice(&(x as i32).to_le_bytes()),
        }
    }

    pub(crate) fn put_real(&self, out: &mut Vec<u8>, x: f64) {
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
    pub(crate) fn from_header(h: &[i64; 7]) -> Self {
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
    pub(crate) fn body_bytes(&self, v: UgridVariant) -> Option<u64> {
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
