//! Fragment dumps: one rank's [`PixelLists`] in a file, for replaying the compositor without a
//! GPU or MPI. The format is described in the crate documentation.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use crate::fragment::{Encoding, Fragment};
use crate::store::PixelLists;

/// First 8 bytes of a dump.
pub const DUMP_MAGIC: [u8; 8] = *b"SMFRAGS\0";
/// Format version written and read.
pub const DUMP_VERSION: u32 = 1;
/// Bytes before the offsets.
pub const DUMP_HEADER_BYTES: usize = 48;

/// A dump as read ([`load_with_info`]): the lists and the header information.
#[derive(Clone, Debug, PartialEq)]
pub struct Dump {
    /// The fragment lists.
    pub lists: PixelLists,
    /// Where they came from and how they were stored.
    pub info: DumpInfo,
}

/// Where a dump came from and how its fragments are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DumpInfo {
    /// Rank that produced the lists.
    pub rank: u32,
    /// Number of ranks of the run.
    pub nranks: u32,
    /// How the fragments are stored ([`Encoding::Compact8`] loses cluster ids and precision).
    pub encoding: Encoding,
}

impl Default for DumpInfo {
    fn default() -> Self {
        Self {
            rank: 0,
            nranks: 1,
            encoding: Encoding::Full,
        }
    }
}

/// Why a dump could not be written or read.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DumpError {
    /// The file could not be opened, read or written.
    #[error("{}", path.display())]
    Io {
        /// The dump.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not a well-formed dump.
    #[error("{}: byte {offset}: {reason}", path.display())]
    Format {
        /// The dump.
        path: PathBuf,
        /// Byte offset of the offending field.
        offset: u64,
        /// What is wrong.
        reason: String,
    },
    /// The lists (being saved, or as read) break an invariant of [`PixelLists::validate`], or
    /// the [`DumpInfo`] is inconsistent.
    #[error("{}: invalid fragment lists: {reason}", path.display())]
    Invalid {
        /// The dump.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// Writes `lists` as rank 0 of 1 with full-precision fragments.
pub fn save(path: impl AsRef<Path>, lists: &PixelLists) -> Result<(), DumpError> {
    save_with(path, lists, &DumpInfo::default())
}

/// Writes `lists` with `info` in its header.
pub fn save_with(
    path: impl AsRef<Path>,
    lists: &PixelLists,
    info: &DumpInfo,
) -> Result<(), DumpError> {
    let path = path.as_ref();
    let invalid = |reason: String| DumpError::Invalid {
        path: path.to_owned(),
        reason,
    };
    lists.validate().map_err(|e| invalid(e.to_string()))?;
    if info.nranks == 0 || info.rank >= info.nranks {
        return Err(invalid(format!(
            "rank {} of {} ranks",
            info.rank, info.nranks
        )));
    }
    let io = |source| DumpError::Io {
        path: path.to_owned(),
        source,
    };
    let mut w = BufWriter::new(File::create(path).map_err(io)?);
    let mut head = Vec::with_capacity(DUMP_HEADER_BYTES);
    head.extend_from_slice(&DUMP_MAGIC);
    for v in [
        DUMP_VERSION,
        lists.width,
        lists.height,
        info.rank,
        info.nranks,
        info.encoding.code(),
    ] {
        head.extend_from_slice(&v.to_le_bytes());
    }
    head.extend_from_slice(&lists.overflowed.to_le_bytes());
    head.extend_from_slice(&(lists.frags.len() as u64).to_le_bytes());
    debug_assert_eq!(head.len(), DUMP_HEADER_BYTES);
    w.write_all(&head).map_err(io)?;
    let mut buf = Vec::with_capacity(1 << 16);
    for chunk in lists.offsets.chunks(1 << 14) {
        buf.clear();
        chunk
            .iter()
            .for_each(|o| buf.extend_from_slice(&o.to_le_bytes()));
        w.write_all(&buf).map_err(io)?;
    }
    for chunk in lists.frags.chunks(1 << 12) {
        buf.clear();
        info.encoding.encode_into(chunk, &mut buf);
        w.write_all(&buf).map_err(io)?;
    }
    w.flush().map_err(io)
}

/// Reads a dump written by [`save`] or [`save_with`].
pub fn load(path: impl AsRef<Path>) -> Result<PixelLists, DumpError> {
    load_with_info(path).map(|d| d.lists)
}

/// Reads a dump and its header information. Every size in the header is checked against the
/// file's length before anything is allocated, and the lists are validated.
pub fn load_with_info(path: impl AsRef<Path>) -> Result<Dump, DumpError> {
    let path = path.as_ref();
    let io = |source| DumpError::Io {
        path: path.to_owned(),
        source,
    };
    let bad = |offset: u64, reason: String| DumpError::Format {
        path: path.to_owned(),
        offset,
        reason,
    };
    let file = File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    let mut r = BufReader::new(file);
    if len < DUMP_HEADER_BYTES as u64 {
        return Err(bad(
            len,
            format!("{len} bytes: shorter than the {DUMP_HEADER_BYTES}-byte header"),
        ));
    }
    let mut head = [0u8; DUMP_HEADER_BYTES];
    r.read_exact(&mut head).map_err(io)?;
    if head[..8] != DUMP_MAGIC {
        return Err(bad(0, "not a shellmarch fragment dump (bad magic)".into()));
    }
    let u32_at = |i: usize| u32::from_le_bytes(head[i..i + 4].try_into().unwrap());
    let u64_at = |i: usize| u64::from_le_bytes(head[i..i + 8].try_into().unwrap());
    let version = u32_at(8);
    if version != DUMP_VERSION {
        return Err(bad(
            8,
            format!("version {version}, this reader knows {DUMP_VERSION}"),
        ));
    }
    let (width, height, rank, nranks) = (u32_at(12), u32_at(16), u32_at(20), u32_at(24));
    if nranks == 0 || rank >= nranks {
        return Err(bad(20, format!("rank {rank} of {nranks} ranks")));
    }
    let encoding = Encoding::from_code(u32_at(28))
        .ok_or_else(|| bad(28, format!("unknown encoding {}", u32_at(28))))?;
    let overflowed = u64_at(32);
    let n = u64_at(40);
    if n > u32::MAX as u64 {
        return Err(bad(
            40,
            format!("{n} fragments: more than u32 offsets address"),
        ));
    }
    let pixels = width as u64 * height as u64;
    let expected = (pixels + 1)
        .checked_mul(4)
        .and_then(|o| {
            n.checked_mul(encoding.bytes_per_fragment() as u64)?
                .checked_add(o)
        })
        .and_then(|b| b.checked_add(DUMP_HEADER_BYTES as u64));
    match expected {
        Some(e) if e == len => {}
        Some(e) => {
            return Err(bad(
                len.min(e),
                format!(
                "{width}x{height} pixels and {n} fragments need {e} bytes, the file has {len} ({})",
                if len < e {
                    "truncated"
                } else {
                    "trailing bytes"
                }
            ),
            ))
        }
        None => return Err(bad(12, "sizes in the header overflow".into())),
    }
    // Sizes now match the file, so these allocations are bounded by its length.
    let mut raw = vec![0u8; (pixels as usize + 1) * 4];
    r.read_exact(&mut raw).map_err(io)?;
    let offsets: Vec<u32> = raw
        .chunks_exact(4)
        .map(|b| u32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    drop(raw);
    let bpf = encoding.bytes_per_fragment();
    let mut frags = vec![Fragment::new(0.0, [0.0; 4], 0); n as usize];
    let mut buf = vec![0u8; (1 << 12) * bpf];
    for chunk in frags.chunks_mut(1 << 12) {
        let b = &mut buf[..chunk.len() * bpf];
        r.read_exact(b).map_err(io)?;
        encoding.decode_into(b, chunk);
    }
    let lists = PixelLists {
        width,
        height,
        offsets,
        frags,
        overflowed,
    };
    lists.validate().map_err(|e| DumpError::Invalid {
        path: path.to_owned(),
        reason: e.to_string(),
    })?;
    Ok(Dump {
        lists,
        info: DumpInfo {
            rank,
            nranks,
            encoding,
        },
    })
}
