//! Byte-level decoding shared by the readers: numeric types, base64 (chunk-tolerant), VTK's
//! binary headers and zlib block compression.
//!
//! Every function here checks sizes against the bytes actually present before it allocates, and
//! reports failures as a [`DecodeError`] (a message plus a byte offset relative to the input it
//! was given); callers add the file path and the absolute offset.
//!
//! (Over 800 lines with its unit tests, which exercise the private decoders directly.)

use std::io::Read;

/// A decoding failure at `offset` bytes into the input of the failing function.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct DecodeError {
    pub offset: usize,
    pub msg: String,
}

impl DecodeError {
    pub fn new(offset: usize, msg: impl Into<String>) -> Self {
        DecodeError {
            offset,
            msg: msg.into(),
        }
    }
}

pub(crate) type DResult<T> = Result<T, DecodeError>;

/// Numeric element types of VTK arrays.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum DType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl DType {
    pub fn size(self) -> usize {
        match self {
            DType::I8 | DType::U8 => 1,
            DType::I16 | DType::U16 => 2,
            DType::I32 | DType::U32 | DType::F32 => 4,
            DType::I64 | DType::U64 | DType::F64 => 8,
        }
    }
    /// XML names (`type="Float32"`).
    pub fn from_vtu(s: &str) -> Option<DType> {
        Some(match s {
            "Int8" | "Char" => DType::I8,
            "UInt8" => DType::U8,
            "Int16" => DType::I16,
            "UInt16" => DType::U16,
            "Int32" => DType::I32,
            "UInt32" => DType::U32,
            "Int64" | "IdType" => DType::I64,
            "UInt64" => DType::U64,
            "Float32" => DType::F32,
            "Float64" => DType::F64,
            _ => return None,
        })
    }
    /// Legacy VTK names (`POINTS n double`).
    pub fn from_legacy(s: &str) -> Option<DType> {
        Some(match s.to_ascii_lowercase().as_str() {
            "char" | "signed_char" | "vtktypeint8" => DType::I8,
            "unsigned_char" | "vtktypeuint8" => DType::U8,
            "short" | "vtktypeint16" => DType::I16,
            "unsigned_short" | "vtktypeuint16" => DType::U16,
            "int" | "vtktypeint32" => DType::I32,
            "unsigned_int" | "vtktypeuint32" => DType::U32,
            "long" | "vtktypeint64" | "vtkidtype" | "long_long" => DType::I64,
            "unsigned_long" | "vtktypeuint64" | "unsigned_long_long" => DType::U64,
            "float" | "vtktypefloat32" => DType::F32,
            "double" | "vtktypefloat64" => DType::F64,
            _ => return None,
        })
    }
}

macro_rules! rd {
    ($t:ty, $c:expr, $big:expr) => {{
        let a: [u8; std::mem::size_of::<$t>()] = match $c.try_into() {
            Ok(a) => a,
            Err(_) => unreachable!("chunks_exact gives exact sizes"),
        };
        if $big {
            <$t>::from_be_bytes(a)
        } else {
            <$t>::from_le_bytes(a)
        }
    }};
}

/// Appends the values of `bytes` (whole elements only; the caller checks the length) as f64.
pub(crate) fn bytes_to_f64(bytes: &[u8], dt: DType, big: bool, out: &mut Vec<f64>) {
    let n = dt.size();
    let it = bytes.chunks_exact(n);
    match dt {
        DType::I8 => out.extend(it.map(|c| rd!(i8, c, big) as f64)),
        DType::U8 => out.extend(it.map(|c| rd!(u8, c, big) as f64)),
        DType::I16 => out.extend(it.map(|c| rd!(i16, c, big) as f64)),
        DType::U16 => out.extend(it.map(|c| rd!(u16, c, big) as f64)),
        DType::I32 => out.extend(it.map(|c| rd!(i32, c, big) as f64)),
        DType::U32 => out.extend(it.map(|c| rd!(u32, c, big) as f64)),
        DType::I64 => out.extend(it.map(|c| rd!(i64, c, big) as f64)),
        DType::U64 => out.extend(it.map(|c| rd!(u64, c, big) as f64)),
        DType::F32 => out.extend(it.map(|c| rd!(f32, c, big) as f64)),
        DType::F64 => out.extend(it.map(|c| rd!(f64, c, big))),
    }
}

/// Appends the values of `bytes` as u64. Negative or non-integral values are an error naming
/// the element index (relative to `bytes`).
pub(crate) fn bytes_to_u64(bytes: &[u8], dt: DType, big: bool, out: &mut Vec<u64>) -> DResult<()> {
    let n = dt.size();
    let base = out.len();
    let bad = |i: usize, v: String| {
        DecodeError::new(
            i * n,
            format!("element {i}: {v} is not a non-negative integer"),
        )
    };
    for (i, c) in bytes.chunks_exact(n).enumerate() {
        let v: u64 = match dt {
            DType::U8 => rd!(u8, c, big) as u64,
            DType::U16 => rd!(u16, c, big) as u64,
            DType::U32 => rd!(u32, c, big) as u64,
            DType::U64 => rd!(u64, c, big),
            DType::I8 => {
                let x = rd!(i8, c, big);
                u64::try_from(x).map_err(|_| bad(i, x.to_string()))?
            }
            DType::I16 => {
                let x = rd!(i16, c, big);
                u64::try_from(x).map_err(|_| bad(i, x.to_string()))?
            }
            DType::I32 => {
                let x = rd!(i32, c, big);
                u64::try_from(x).map_err(|_| bad(i, x.to_string()))?
            }
            DType::I64 => {
                let x = rd!(i64, c, big);
                u64::try_from(x).map_err(|_| bad(i, x.to_string()))?
            }
            DType::F32 => {
                float_to_u64(rd!(f32, c, big) as f64).ok_or_else(|| bad(i, "float".into()))?
            }
            DType::F64 => float_to_u64(rd!(f64, c, big)).ok_or_else(|| bad(i, "float".into()))?,
        };
        let _ = base;
        out.push(v);
    }
    Ok(())
}

fn float_to_u64(x: f64) -> Option<u64> {
    (x.is_finite() && x >= 0.0 && x.fract() == 0.0 && x < 1.8446744073709552e19).then_some(x as u64)
}

/// Parses one ASCII number token as f64.
pub(crate) fn parse_f64_token(t: &[u8]) -> Option<f64> {
    let s = std::str::from_utf8(t).ok()?;
    s.parse::<f64>().ok()
}

/// Parses one ASCII token as a non-negative integer (integral floats accepted).
pub(crate) fn parse_u64_token(t: &[u8]) -> Option<u64> {
    let s = std::str::from_utf8(t).ok()?;
    if let Ok(v) = s.parse::<u64>() {
        return Some(v);
    }
    if let Ok(v) = s.parse::<i64>() {
        return u64::try_from(v).ok();
    }
    float_to_u64(s.parse::<f64>().ok()?)
}

/// Iterator over whitespace-separated tokens of `text`, with their byte offsets.
pub(crate) fn tokens(text: &[u8]) -> impl Iterator<Item = (usize, &[u8])> + '_ {
    let mut pos = 0usize;
    std::iter::from_fn(move || {
        while pos < text.len() && text[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if pos >= text.len() {
            return None;
        }
        let start = pos;
        while pos < text.len() && !text[pos].is_ascii_whitespace() {
            pos += 1;
        }
        Some((start, &text[start..pos]))
    })
}

// ---------------------------------------------------------------- base64

const B64_INVALID: u8 = 0xFF;
const B64_PAD: u8 = 0xFE;
const B64_WS: u8 = 0xFD;

const fn b64_table() -> [u8; 256] {
    let mut t = [B64_INVALID; 256];
    let mut i = 0u8;
    while i < 26 {
        t[(b'A' + i) as usize] = i;
        t[(b'a' + i) as usize] = i + 26;
        i += 1;
    }
    let mut d = 0u8;
    while d < 10 {
        t[(b'0' + d) as usize] = d + 52;
        d += 1;
    }
    t[b'+' as usize] = 62;
    t[b'/' as usize] = 63;
    t[b'=' as usize] = B64_PAD;
    t[b' ' as usize] = B64_WS;
    t[b'\n' as usize] = B64_WS;
    t[b'\r' as usize] = B64_WS;
    t[b'\t' as usize] = B64_WS;
    t
}
static B64: [u8; 256] = b64_table();

/// Incremental base64 decoder over a byte slice that tolerates whitespace anywhere and several
/// padded chunks one after the other (VTK and meshio encode a binary header and its data either
/// as one base64 stream or as two, each padded): decoding runs quantum by quantum (4 symbols),
/// and a quantum with padding simply yields fewer bytes. So the decoded bytes are the header
/// followed by the data in both layouts.
pub(crate) struct B64Stream<'a> {
    src: &'a [u8],
    pos: usize,
    /// Decoded bytes of the last quantum not yet handed out (a boundary inside a quantum,
    /// which happens when header and data are one stream).
    pending: Vec<u8>,
}

impl<'a> B64Stream<'a> {
    pub fn new(src: &'a [u8]) -> Self {
        B64Stream {
            src,
            pos: 0,
            pending: Vec::new(),
        }
    }
    /// Offset in `src` of the next unread symbol.
    pub fn position(&self) -> usize {
        self.pos
    }
    /// Decodes until `out` has grown by `n` bytes. Errors on invalid symbols or if the input
    /// ends first. Never allocates more than 3 bytes beyond what the input supports.
    pub fn read_exact(&mut self, n: usize, out: &mut Vec<u8>) -> DResult<()> {
        let target = out
            .len()
            .checked_add(n)
            .ok_or_else(|| DecodeError::new(self.pos, "size overflow"))?;
        // `n` comes from an untrusted header: the input must hold at least 4 symbols per 3 bytes
        // (less padding), so anything larger is a truncation, checked before decoding.
        let remaining = self.src.len() - self.pos;
        if n > remaining / 4 * 3 + 3 {
            return Err(DecodeError::new(
                self.pos,
                format!("base64 data needs {n} bytes but only {remaining} symbols remain"),
            ));
        }
        let take = self.pending.len().min(n);
        out.extend(self.pending.drain(..take));
        if self.pending.is_empty() {
            self.plain_in_parallel(target - out.len(), out);
        }
        while out.len() < target {
            match self.quantum()? {
                None => {
                    return Err(DecodeError::new(
                        self.pos,
                        format!("base64 data ends {} bytes short", target - out.len()),
                    ))
                }
                Some((buf, k)) => {
                    let need = target - out.len();
                    if k <= need {
                        out.extend_from_slice(&buf[..k]);
                    } else {
                        out.extend_from_slice(&buf[..need]);
                        self.pending.extend_from_slice(&buf[need..k]);
                    }
                }
            }
        }
        Ok(())
    }

    /// Fast path for long runs: when the next `need / 3` quanta are plain symbols (no
    /// whitespace, no padding), they are decoded in parallel chunks straight into `out` (sized
    /// once: at most 3 bytes per 4 symbols present). Anything else (whitespace, padding inside,
    /// an invalid symbol) leaves `out` and the position as they were for the quantum-by-quantum
    /// path, which also produces the error messages.
    fn plain_in_parallel(&mut self, need: usize, out: &mut Vec<u8>) {
        use rayon::prelude::*;
        const CHUNK_Q: usize = 1 << 16;
        let full = need / 3;
        if full < 4 * CHUNK_Q || self.src.len() - self.pos < 4 * full {
            return;
        }
        let syms = &self.src[self.pos..self.pos + 4 * full];
        let before = out.len();
        out.resize(before + 3 * full, 0);
        let ok = out[before..]
            .par_chunks_mut(3 * CHUNK_Q)
            .zip(syms.par_chunks(4 * CHUNK_Q))
            .all(|(o, s)| {
                for (q, b) in s.chunks_exact(4).zip(o.chunks_exact_mut(3)) {
                    let v = [
                        B64[q[0] as usize],
                        B64[q[1] as usize],
                        B64[q[2] as usize],
                        B64[q[3] as usize],
                    ];
                    if v.iter().any(|&x| x >= 64) {
                        return false;
                    }
                    let w = (v[0] as u32) << 18
                        | (v[1] as u32) << 12
                        | (v[2] as u32) << 6
                        | v[3] as u32;
                    b.copy_from_slice(&w.to_be_bytes()[1..]);
                }
                true
            });
        if ok {
            self.pos += 4 * full;
        } else {
            out.truncate(before);
        }
    }

    /// Decodes everything that is left.
    #[cfg(test)]
    pub fn read_to_end(&mut self, out: &mut Vec<u8>) -> DResult<()> {
        out.append(&mut self.pending);
        while let Some((buf, k)) = self.quantum()? {
            out.extend_from_slice(&buf[..k]);
        }
        Ok(())
    }

    /// Next quantum: up to 3 bytes. `None` at the end of the input. A final quantum of 2 or 3
    /// symbols without padding is accepted.
    fn quantum(&mut self) -> DResult<Option<([u8; 3], usize)>> {
        let mut sym = [0u8; 4];
        let mut ns = 0usize;
        let mut npad = 0usize;
        let start = self.pos;
        while ns < 4 {
            let Some(&c) = self.src.get(self.pos) else {
                break;
            };
            let v = B64[c as usize];
            match v {
                B64_WS => {
                    self.pos += 1;
                    continue;
                }
                B64_INVALID => {
                    return Err(DecodeError::new(
                        self.pos,
                        format!("invalid base64 symbol 0x{c:02x}"),
                    ))
                }
                B64_PAD => {
                    if ns < 2 {
                        return Err(DecodeError::new(self.pos, "misplaced base64 padding"));
                    }
                    npad += 1;
                    sym[ns] = 0;
                }
                _ => {
                    if npad > 0 {
                        return Err(DecodeError::new(self.pos, "base64 symbol after padding"));
                    }
                    sym[ns] = v;
                }
            }
            ns += 1;
            self.pos += 1;
        }
        if ns == 0 {
            return Ok(None);
        }
        let k = match (ns, npad) {
            (4, 0) => 3,
            (4, 1) | (3, 0) => 2,
            (4, 2) | (2, 0) => 1,
            _ => return Err(DecodeError::new(start, "truncated base64 quantum")),
        };
        let w =
            (sym[0] as u32) << 18 | (sym[1] as u32) << 12 | (sym[2] as u32) << 6 | sym[3] as u32;
        Ok(Some(([(w >> 16) as u8, (w >> 8) as u8, w as u8], k)))
    }
}

/// Decodes a whole base64 text (whitespace and concatenated padded chunks allowed).
#[cfg(test)]
pub(crate) fn b64_decode_all(src: &[u8]) -> DResult<Vec<u8>> {
    let mut out = Vec::new();
    B64Stream::new(src).read_to_end(&mut out)?;
    Ok(out)
}

// ---------------------------------------------------------------- VTK binary headers

/// Word size and byte order of VTK XML binary headers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct HeaderFmt {
    pub word: usize, // 4 (UInt32) or 8 (UInt64)
    pub big: bool,
}

impl HeaderFmt {
    pub fn read(&self, b: &[u8]) -> u64 {
        if self.word == 8 {
            let a: [u8; 8] = b[..8].try_into().unwrap_or([0; 8]);
            if self.big {
                u64::from_be_bytes(a)
            } else {
                u64::from_le_bytes(a)
            }
        } else {
            let a: [u8; 4] = b[..4].try_into().unwrap_or([0; 4]);
            (if self.big {
                u32::from_be_bytes(a)
            } else {
                u32::from_le_bytes(a)
            }) as u64
        }
    }
}

/// zlib block header: `nblocks, blocksize, lastblocksize, csize[nblocks]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct BlockHeader {
    pub block_size: u64,
    pub last_size: u64,
    pub csizes: Vec<u64>,
}

/// Largest expansion zlib's deflate can achieve (1032:1), plus slack; a claimed uncompressed
/// block size beyond this for its compressed size cannot be real.
const MAX_ZLIB_RATIO: u64 = 1100;

impl BlockHeader {
    /// Parses the header from the start of `b` (raw bytes). `avail_after` is an upper bound on
    /// the bytes available for the compressed blocks, checked before anything is allocated.
    /// Returns the header and its size in bytes.
    pub fn parse(b: &[u8], f: HeaderFmt) -> DResult<(BlockHeader, usize)> {
        let w = f.word;
        if b.len() < 3 * w {
            return Err(DecodeError::new(
                0,
                format!("zlib header needs {} bytes, {} left", 3 * w, b.len()),
            ));
        }
        let nb = f.read(&b[0..]);
        let block_size = f.read(&b[w..]);
        let last_size = f.read(&b[2 * w..]);
        let hsize = Self::size_for(nb, f)
            .filter(|&h| h <= b.len())
            .ok_or_else(|| {
                DecodeError::new(
                    0,
                    format!(
                        "zlib header claims {nb} blocks, more than the {} bytes left can hold",
                        b.len()
                    ),
                )
            })?;
        let mut csizes = Vec::new();
        for k in 0..nb as usize {
            csizes.push(f.read(&b[(3 + k) * w..]));
        }
        let h = BlockHeader {
            block_size,
            last_size,
            csizes,
        };
        h.check()?;
        Ok((h, hsize))
    }

    /// Header size in bytes for `nb` blocks, if it does not overflow.
    pub fn size_for(nb: u64, f: HeaderFmt) -> Option<usize> {
        let nb = usize::try_from(nb).ok()?;
        nb.checked_add(3)?.checked_mul(f.word)
    }

    fn check(&self) -> DResult<()> {
        let nb = self.csizes.len();
        if nb > 0 && self.block_size == 0 {
            return Err(DecodeError::new(0, "zlib header: block size 0"));
        }
        if self.last_size > self.block_size {
            return Err(DecodeError::new(
                0,
                format!(
                    "zlib header: last block size {} > block size {}",
                    self.last_size, self.block_size
                ),
            ));
        }
        Ok(())
    }

    pub fn uncompressed_block(&self, k: usize) -> u64 {
        if k + 1 == self.csizes.len() && self.last_size != 0 {
            self.last_size
        } else {
            self.block_size
        }
    }

    pub fn compressed_total(&self) -> DResult<u64> {
        self.csizes
            .iter()
            .try_fold(0u64, |a, &c| a.checked_add(c))
            .ok_or_else(|| DecodeError::new(0, "zlib header: compressed sizes overflow"))
    }

    pub fn uncompressed_total(&self) -> DResult<u64> {
        (0..self.csizes.len())
            .try_fold(0u64, |a, k| a.checked_add(self.uncompressed_block(k)))
            .ok_or_else(|| DecodeError::new(0, "zlib header: uncompressed sizes overflow"))
    }
}

/// Inflates the blocks of `data` (the compressed bytes following the header, possibly more)
/// into `out`. Each block must inflate to exactly its announced size. The blocks are
/// independent zlib streams: they are inflated in parallel (rayon) into their places in `out`,
/// which is sized once from the header after every block's announced size has been checked
/// against what its compressed size can give.
pub(crate) fn inflate_blocks(h: &BlockHeader, data: &[u8], out: &mut Vec<u8>) -> DResult<()> {
    use rayon::prelude::*;
    let total = h.compressed_total()?;
    if total > data.len() as u64 {
        return Err(DecodeError::new(
            0,
            format!(
                "zlib blocks need {total} compressed bytes, {} available",
                data.len()
            ),
        ));
    }
    // (compressed start, compressed size, uncompressed start, uncompressed size) per block
    let mut blocks = Vec::with_capacity(h.csizes.len());
    let (mut pos, mut upos) = (0usize, 0usize);
    for (k, &cs) in h.csizes.iter().enumerate() {
        let cs = cs as usize; // <= total <= data.len()
        let want = h.uncompressed_block(k);
        if want
            > (cs as u64)
                .saturating_mul(MAX_ZLIB_RATIO)
                .saturating_add(64)
        {
            return Err(DecodeError::new(
                pos,
                format!("zlib block {k}: {want} bytes cannot come from {cs} compressed bytes"),
            ));
        }
        let want = want as usize; // bounded by cs * MAX_ZLIB_RATIO above
        blocks.push((pos, cs, upos, want));
        pos += cs;
        upos = upos
            .checked_add(want)
            .ok_or_else(|| DecodeError::new(pos, "zlib blocks: size overflow"))?;
    }
    let before = out.len();
    out.try_reserve_exact(upos)
        .map_err(|_| DecodeError::new(0, format!("zlib blocks: cannot allocate {upos} bytes")))?;
    out.resize(before + upos, 0);
    let dst = &mut out[before..];
    // split `dst` into the blocks' own slices
    let mut slices: Vec<(usize, &[u8], &mut [u8])> = Vec::with_capacity(blocks.len());
    let mut rest = dst;
    for (k, &(p, cs, _, want)) in blocks.iter().enumerate() {
        let (mine, r) = rest.split_at_mut(want);
        rest = r;
        slices.push((k, &data[p..p + cs], mine));
    }
    let r: DResult<()> = slices
        .into_par_iter()
        .with_min_len(4)
        .try_for_each(|(k, block, mine)| {
            let at = blocks[k].0;
            let mut dec = flate2::read::ZlibDecoder::new(block);
            let mut got = 0;
            while got < mine.len() {
                match dec.read(&mut mine[got..]) {
                    Ok(0) => break,
                    Ok(n) => got += n,
                    Err(e) => return Err(DecodeError::new(at, format!("zlib block {k}: {e}"))),
                }
            }
            // exactly: nothing more may follow
            let mut extra = [0u8; 1];
            let more = got == mine.len() && matches!(dec.read(&mut extra), Ok(n) if n > 0);
            if got != mine.len() || more {
                let got = if more { "more than" } else { "fewer than" };
                return Err(DecodeError::new(
                    at,
                    format!(
                        "zlib block {k} inflates to {got} the {} bytes the header says",
                        mine.len()
                    ),
                ));
            }
            Ok(())
        });
    if let Err(e) = r {
        out.truncate(before);
        return Err(e);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use base64::Engine;
    use std::io::Write;

    const LE4: HeaderFmt = HeaderFmt {
        word: 4,
        big: false,
    };
    const LE8: HeaderFmt = HeaderFmt {
        word: 8,
        big: false,
    };

    fn zlib(data: &[u8]) -> Vec<u8> {
        let mut e = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
        e.write_all(data).unwrap();
        e.finish().unwrap()
    }

    fn make_blocks(data: &[u8], bs: usize, f: HeaderFmt) -> Vec<u8> {
        let chunks: Vec<&[u8]> = data.chunks(bs).collect();
        let comp: Vec<Vec<u8>> = chunks.iter().map(|c| zlib(c)).collect();
        let mut h = Vec::new();
        let put = |h: &mut Vec<u8>, v: u64| {
            if f.word == 8 {
                h.extend_from_slice(&v.to_le_bytes())
            } else {
                h.extend_from_slice(&(v as u32).to_le_bytes())
            }
        };
        put(&mut h, chunks.len() as u64);
        put(&mut h, bs as u64);
        put(
            &mut h,
            chunks
                .last()
                .map_or(0, |c| if c.len() == bs { 0 } else { c.len() }) as u64,
        );
        for c in &comp {
            put(&mut h, c.len() as u64);
        }
        for c in &comp {
            h.extend_from_slice(c);
        }
        h
    }

    #[test]
    fn zlib_blocks_roundtrip_u32_and_u64() {
        let data: Vec<u8> = (0..10_000u32)
            .flat_map(|i| (i * 7 % 251).to_le_bytes())
            .collect();
        for f in [LE4, LE8] {
            for bs in [1000usize, 4096, 40_000, 40_000 * 4] {
                let buf = make_blocks(&data, bs, f);
                let (h, hs) = BlockHeader::parse(&buf, f).unwrap();
                assert_eq!(h.csizes.len(), data.len().div_ceil(bs));
                assert_eq!(h.uncompressed_total().unwrap(), data.len() as u64);
                let mut out = Vec::new();
                inflate_blocks(&h, &buf[hs..], &mut out).unwrap();
                assert_eq!(out, data);
            }
        }
    }

    #[test]
    fn zlib_last_block_zero_means_full() {
        let data = vec![5u8; 2048];
        let buf = make_blocks(&data, 1024, LE4);
        let (h, hs) = BlockHeader::parse(&buf, LE4).unwrap();
        assert_eq!(h.last_size, 0);
        assert_eq!(h.uncompressed_block(1), 1024);
        let mut out = Vec::new();
        inflate_blocks(&h, &buf[hs..], &mut out).unwrap();
        assert_eq!(out.len(), 2048);
    }

    #[test]
    fn zlib_rejects_lies() {
        let data: Vec<u8> = (0..3000u32).map(|i| (i % 13) as u8).collect();
        let mut buf = make_blocks(&data, 1000, LE4);
        // huge block count
        let mut b2 = buf.clone();
        b2[0..4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(BlockHeader::parse(&b2, LE4).is_err());
        // wrong uncompressed size
        let mut b3 = buf.clone();
        b3[4..8].copy_from_slice(&999u32.to_le_bytes());
        let (h, hs) = BlockHeader::parse(&b3, LE4).unwrap();
        assert!(inflate_blocks(&h, &b3[hs..], &mut Vec::new()).is_err());
        // compressed size beyond the data
        let mut b4 = buf.clone();
        b4[12..16].copy_from_slice(&1_000_000u32.to_le_bytes());
        let (h, hs) = BlockHeader::parse(&b4, LE4).unwrap();
        assert!(inflate_blocks(&h, &b4[hs..], &mut Vec::new()).is_err());
        // corrupt stream
        let n = buf.len();
        buf[n - 10] ^= 0xFF;
        let (h, hs) = BlockHeader::parse(&buf, LE4).unwrap();
        assert!(inflate_blocks(&h, &buf[hs..], &mut Vec::new()).is_err());
        // implausible expansion: 1 GB from a few bytes
        let mut b5 = make_blocks(&data, 1000, LE8);
        b5[8..16].copy_from_slice(&(1u64 << 30).to_le_bytes());
        b5[16..24].copy_from_slice(&0u64.to_le_bytes());
        let (h, hs) = BlockHeader::parse(&b5, LE8).unwrap();
        let e = inflate_blocks(&h, &b5[hs..], &mut Vec::new()).unwrap_err();
        assert!(e.msg.contains("cannot come from"), "{e:?}");
        // last block larger than block size
        let mut b6 = make_blocks(&data, 1000, LE4);
        b6[8..12].copy_from_slice(&5000u32.to_le_bytes());
        assert!(BlockHeader::parse(&b6, LE4).is_err());
    }

    #[test]
    fn base64_single_and_split_chunks() {
        let e = base64::engine::general_purpose::STANDARD;
        let header = 12u32.to_le_bytes();
        let data: Vec<u8> = (0u8..12).collect();
        let mut both = header.to_vec();
        both.extend_from_slice(&data);
        let one = e.encode(&both);
        let two = format!("{}{}", e.encode(header), e.encode(&data));
        assert_ne!(
            one, two,
            "the split form must differ (padding after the header)"
        );
        for text in [
            one.clone(),
            two.clone(),
            format!("  {}\n  ", two),
            one.replace('A', "A\n"),
        ] {
            assert_eq!(b64_decode_all(text.as_bytes()).unwrap(), both, "{text}");
            // incremental: header first, then the data
            let mut s = B64Stream::new(text.as_bytes());
            let mut h = Vec::new();
            if text.contains("==") {
                s.read_exact(4, &mut h).unwrap();
                assert_eq!(h, header);
            }
        }
        // UInt64 header
        let h8 = 5u64.to_le_bytes();
        let two8 = format!("{}{}", e.encode(h8), e.encode(b"hello"));
        let mut s = B64Stream::new(two8.as_bytes());
        let mut out = Vec::new();
        s.read_exact(8, &mut out).unwrap();
        assert_eq!(u64::from_le_bytes(out[..8].try_into().unwrap()), 5);
        s.read_exact(5, &mut out).unwrap();
        assert_eq!(&out[8..], b"hello");
    }

    #[test]
    fn base64_errors() {
        assert!(b64_decode_all(b"AAA*").is_err());
        assert!(b64_decode_all(b"A").is_err());
        assert!(b64_decode_all(b"=AAA").is_err());
        assert!(b64_decode_all(b"AA=A").is_err());
        let mut s = B64Stream::new(b"AAAA");
        assert!(s.read_exact(1_000_000_000, &mut Vec::new()).is_err());
        let mut s = B64Stream::new(b"AAAAAAAA");
        assert!(s.read_exact(7, &mut Vec::new()).is_err());
        // a boundary inside a quantum (one continuous stream) works
        let mut s = B64Stream::new(b"AAECAwQF");
        let mut o = Vec::new();
        s.read_exact(4, &mut o).unwrap();
        s.read_exact(2, &mut o).unwrap();
        assert_eq!(o, vec![0, 1, 2, 3, 4, 5]);
    }

    #[test]
    fn numeric_conversions() {
        let mut v = Vec::new();
        bytes_to_f64(&1.5f32.to_be_bytes(), DType::F32, true, &mut v);
        bytes_to_f64(&(-3i16).to_le_bytes(), DType::I16, false, &mut v);
        assert_eq!(v, vec![1.5, -3.0]);
        let mut u = Vec::new();
        bytes_to_u64(&7i64.to_be_bytes(), DType::I64, true, &mut u).unwrap();
        assert_eq!(u, vec![7]);
        assert!(bytes_to_u64(&(-1i32).to_le_bytes(), DType::I32, false, &mut u).is_err());
        assert_eq!(parse_u64_token(b"12"), Some(12));
        assert_eq!(parse_u64_token(b"12.0"), Some(12));
        assert_eq!(parse_u64_token(b"-1"), None);
        assert_eq!(parse_u64_token(b"1.5"), None);
        let t: Vec<_> = tokens(b"  a bb\n c ")
            .map(|(o, t)| (o, t.to_vec()))
            .collect();
        assert_eq!(
            t,
            vec![(2, b"a".to_vec()), (4, b"bb".to_vec()), (8, b"c".to_vec())]
        );
    }
}
