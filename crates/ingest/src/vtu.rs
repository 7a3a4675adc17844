//! VTK XML formats: `.vtu` (every encoding), and the XML skeletons of `.pvtu` and `.pvd`.
//!
//! The XML part is scanned once with quick-xml into array *descriptors* (attributes plus where
//! the bytes are); arrays are decoded afterwards and only when the read plan needs them, so
//! unrequested fields cost no decoding. Appended data is never handed to the XML parser.
//!
//! (Over 800 lines: the scanner, the array descriptors and their decoding share private
//! state; the piece assembly from decoded arrays is in `vtu_piece.rs`.)

use crate::assemble::RawPiece;
use crate::binary::{
    bytes_to_f64, bytes_to_u64, inflate_blocks, parse_f64_token, parse_u64_token, tokens,
    B64Stream, BlockHeader, DType, DecodeError, HeaderFmt,
};
use crate::select::ArrayInfo;
use crate::xmltree::Tree;
use crate::{IngestError, ReadOptions};
use quick_xml::events::{BytesStart, Event};
use quick_xml::Reader;
use shellmarch_mesh::Association;
use std::borrow::Cow;
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Fmt {
    Ascii,
    Binary,
    Appended(u64),
}

#[derive(Clone, Debug)]
pub(crate) struct ArrDesc {
    pub name: String,
    pub type_str: String,
    pub components: usize,
    pub format: Fmt,
    /// Byte ranges of the element's own text (inline arrays).
    pub text: Vec<(usize, usize)>,
    /// Byte offset of the `<DataArray` tag.
    pub pos: usize,
}

#[derive(Clone, Debug, Default)]
pub(crate) struct PieceDesc {
    pub npoints: u64,
    pub ncells: u64,
    pub points: Option<ArrDesc>,
    pub cells: Vec<ArrDesc>,
    pub pdata: Vec<ArrDesc>,
    pub cdata: Vec<ArrDesc>,
    pub fdata: Vec<ArrDesc>,
}

#[derive(Clone, Debug)]
pub(crate) struct VtuDesc {
    pub header: HeaderFmt,
    pub zlib: bool,
    pub pieces: Vec<PieceDesc>,
    /// Start of the appended data (just after `_`) and whether it is base64.
    pub appended: Option<(usize, bool)>,
    /// End of the appended data: where its `</AppendedData>` starts (0 without appended data).
    pub appended_end: usize,
    /// Field data of the grid (outside pieces).
    pub fdata: Vec<ArrDesc>,
}

pub(crate) use crate::xmltree::xml_error as xml_err;

/// Attributes of a tag as (name, value) strings.
pub(crate) fn attrs(
    path: &Path,
    pos: u64,
    e: &BytesStart,
) -> Result<Vec<(String, String)>, IngestError> {
    let mut v = Vec::new();
    for a in e.attributes() {
        let a = a.map_err(|er| IngestError::Malformed {
            path: path.into(),
            offset: pos,
            msg: format!("bad attribute: {er}"),
        })?;
        let k = String::from_utf8_lossy(a.key.as_ref()).into_owned();
        let val = match a.unescape_value() {
            Ok(s) => s.into_owned(),
            Err(_) => String::from_utf8_lossy(&a.value).into_owned(),
        };
        v.push((k, val));
    }
    Ok(v)
}

pub(crate) fn get<'a>(a: &'a [(String, String)], k: &str) -> Option<&'a str> {
    a.iter().find(|(n, _)| n == k).map(|(_, v)| v.trim())
}

fn num_attr(
    path: &Path,
    pos: usize,
    a: &[(String, String)],
    k: &str,
) -> Result<Option<u64>, IngestError> {
    match get(a, k) {
        None => Ok(None),
        Some(s) => s
            .parse::<u64>()
            .map(Some)
            .map_err(|_| IngestError::Malformed {
                path: path.into(),
                offset: pos as u64,
                msg: format!("attribute {k}=\"{s}\" is not a non-negative integer"),
            }),
    }
}

/// Checks `<VTKFile type=...>` and returns the header format and compression.
fn vtkfile_attrs(
    path: &Path,
    pos: usize,
    a: &[(String, String)],
    want: &str,
) -> Result<(HeaderFmt, bool), IngestError> {
    let ty = get(a, "type").unwrap_or("");
    if ty != want {
        return Err(IngestError::UnsupportedFormat {
            path: path.into(),
            msg: format!("VTKFile type=\"{ty}\", expected \"{want}\""),
        });
    }
    let big = match get(a, "byte_order") {
        None | Some("LittleEndian") => false,
        Some("BigEndian") => true,
        Some(o) => {
            return Err(IngestError::Malformed {
                path: path.into(),
                offset: pos as u64,
                msg: format!("byte_order=\"{o}\""),
            })
        }
    };
    let word = match get(a, "header_type") {
        None | Some("UInt32") => 4,
        Some("UInt64") => 8,
        Some(o) => {
            return Err(IngestError::Malformed {
                path: path.into(),
                offset: pos as u64,
                msg: format!("header_type=\"{o}\""),
            })
        }
    };
    let zlib = match get(a, "compressor") {
        None | Some("") => false,
        Some("vtkZLibDataCompressor") => true,
        Some(o) => {
            return Err(IngestError::UnsupportedFormat {
                path: path.into(),
                msg: format!("compressor \"{o}\" (only vtkZLibDataCompressor is supported)"),
            })
        }
    };
    Ok((HeaderFmt { word, big }, zlib))
}

fn arr_desc(path: &Path, pos: usize, a: &[(String, String)]) -> Result<ArrDesc, IngestError> {
    let format = match get(a, "format").unwrap_or("ascii") {
        "ascii" => Fmt::Ascii,
        "binary" => Fmt::Binary,
        "appended" => Fmt::Appended(num_attr(path, pos, a, "offset")?.ok_or_else(|| {
            IngestError::Malformed {
                path: path.into(),
                offset: pos as u64,
                msg: "appended DataArray without offset".into(),
            }
        })?),
        o => {
            return Err(IngestError::Malformed {
                path: path.into(),
                offset: pos as u64,
                msg: format!("DataArray format=\"{o}\""),
            })
        }
    };
    let components = num_attr(path, pos, a, "NumberOfComponents")?.unwrap_or(1);
    if components == 0 || components > 1 << 20 {
        return Err(IngestError::Malformed {
            path: path.into(),
            offset: pos as u64,
            msg: format!("NumberOfComponents={components}"),
        });
    }
    Ok(ArrDesc {
        name: get(a, "Name").unwrap_or("").to_string(),
        type_str: get(a, "type").unwrap_or("").to_string(),
        components: components as usize,
        format,
        text: Vec::new(),
        pos,
    })
}

/// Scans the XML of a `.vtu` up to `<AppendedData>`.
pub(crate) fn parse_vtu(path: &Path, data: &[u8]) -> Result<VtuDesc, IngestError> {
    parse_vtu_with(path, data, true)
}

/// [`parse_vtu`] of the beginning of a file up to and including the `_` that starts its
/// appended data (the tail is not there to check); `None` if that is not a valid head.
pub(crate) fn parse_vtu_head(path: &Path, head: &[u8]) -> Option<VtuDesc> {
    let d = parse_vtu_with(path, head, false).ok()?;
    d.appended.is_some().then_some(d)
}

fn parse_vtu_with(path: &Path, data: &[u8], whole: bool) -> Result<VtuDesc, IngestError> {
    let mut r = Reader::from_reader(data);
    r.config_mut().trim_text(false);
    let mut tree = Tree::new(path, data);
    let mut stack: Vec<Vec<u8>> = Vec::new();
    let mut desc: Option<VtuDesc> = None;
    let mut grid_fdata: Vec<ArrDesc> = Vec::new();
    let mut cur: Option<(ArrDesc, usize, u8)> = None; // (array, depth, where)
    loop {
        let before = r.buffer_position() as usize;
        let ev = r
            .read_event()
            .map_err(|e| xml_err(path, data, r.error_position(), e))?;
        let after = r.buffer_position() as usize;
        match ev {
            Event::Start(ref e) | Event::Empty(ref e) => {
                let empty = matches!(ev, Event::Empty(_));
                let name = e.local_name().as_ref().to_vec();
                let parent = stack.last().map(|v| v.as_slice());
                tree.start(&name, before, empty)?;
                match name.as_slice() {
                    b"VTKFile" => {
                        let a = attrs(path, before as u64, e)?;
                        let (header, zlib) = vtkfile_attrs(path, before, &a, "UnstructuredGrid")?;
                        desc = Some(VtuDesc {
                            header,
                            zlib,
                            pieces: Vec::new(),
                            appended: None,
                            appended_end: 0,
                            fdata: Vec::new(),
                        });
                    }
                    b"Piece" if parent == Some(b"UnstructuredGrid") => {
                        let d = desc.as_mut().ok_or_else(|| {
                            xml_err(path, data, before as u64, "<Piece> outside <VTKFile>")
                        })?;
                        let a = attrs(path, before as u64, e)?;
                        let npoints = num_attr(path, before, &a, "NumberOfPoints")?.unwrap_or(0);
                        let ncells = num_attr(path, before, &a, "NumberOfCells")?.unwrap_or(0);
                        d.pieces.push(PieceDesc {
                            npoints,
                            ncells,
                            ..Default::default()
                        });
                    }
                    b"DataArray" => {
                        let a = attrs(path, before as u64, e)?;
                        let ad = arr_desc(path, before, &a)?;
                        let wh = match parent {
                            Some(b"Points") => 1,
                            Some(b"Cells") => 2,
                            Some(b"PointData") => 3,
                            Some(b"CellData") => 4,
                            Some(b"FieldData") => 5,
                            _ => 0,
                        };
                        if empty {
                            store(&mut desc, &mut grid_fdata, &stack, ad, wh, path, before)?;
                        } else {
                            cur = Some((ad, stack.len() + 1, wh));
                        }
                    }
                    b"AppendedData" => {
                        let a = attrs(path, before as u64, e)?;
                        let b64 = match get(&a, "encoding").unwrap_or("raw") {
                            "raw" => false,
                            "base64" => true,
                            o => {
                                return Err(IngestError::Malformed {
                                    path: path.into(),
                                    offset: before as u64,
                                    msg: format!("AppendedData encoding=\"{o}\""),
                                })
                            }
                        };
                        let d = desc.as_mut().ok_or_else(|| {
                            xml_err(
                                path,
                                data,
                                before as u64,
                                "<AppendedData> outside <VTKFile>",
                            )
                        })?;
                        tree.check_appended_parent(before)?;
                        if empty {
                            // `<AppendedData/>`: no data; the rest is ordinary XML
                            continue;
                        }
                        {
                            let mut k = after;
                            while k < data.len() && data[k].is_ascii_whitespace() {
                                k += 1;
                            }
                            if data.get(k) != Some(&b'_') {
                                return Err(IngestError::Malformed {
                                    path: path.into(),
                                    offset: k as u64,
                                    msg: "AppendedData does not start with '_'".into(),
                                });
                            }
                            d.appended = Some((k + 1, b64));
                            d.appended_end = if whole {
                                crate::xmltree::appended_end(path, data, k + 1)?
                            } else {
                                data.len()
                            };
                        }
                        break;
                    }
                    _ => {}
                }
                if !empty {
                    stack.push(name);
                }
            }
            Event::End(_) => {
                tree.end(before)?;
                if let Some((_, depth, _)) = &cur {
                    if *depth == stack.len() {
                        let (ad, _, wh) = cur.take().unwrap_or_else(|| unreachable!());
                        stack.pop();
                        store(&mut desc, &mut grid_fdata, &stack, ad, wh, path, before)?;
                        continue;
                    }
                }
                stack.pop();
            }
            Event::Text(ref t) => {
                tree.text(t, before)?;
                if let Some((ad, depth, _)) = &mut cur {
                    if *depth == stack.len() {
                        ad.text.push((before, after));
                    }
                }
            }
            Event::CData(ref t) => {
                tree.text(t, before)?;
                if let Some((ad, depth, _)) = &mut cur {
                    if *depth == stack.len() && after >= before + 12 {
                        ad.text.push((before + 9, after - 3));
                    }
                }
            }
            Event::Eof => {
                tree.finish(data.len())?;
                break;
            }
            _ => {}
        }
    }
    let mut d = desc.ok_or_else(|| IngestError::UnsupportedFormat {
        path: path.into(),
        msg: "no <VTKFile> element".into(),
    })?;
    d.fdata = grid_fdata;
    if d.pieces.is_empty() {
        return Err(IngestError::Malformed {
            path: path.into(),
            offset: 0,
            msg: "no <Piece> in <UnstructuredGrid>".into(),
        });
    }
    Ok(d)
}

fn store(
    desc: &mut Option<VtuDesc>,
    grid_fdata: &mut Vec<ArrDesc>,
    stack: &[Vec<u8>],
    ad: ArrDesc,
    wh: u8,
    path: &Path,
    pos: usize,
) -> Result<(), IngestError> {
    let d = desc.as_mut().ok_or_else(|| IngestError::Malformed {
        path: path.into(),
        offset: pos as u64,
        msg: "<DataArray> outside <VTKFile>".into(),
    })?;
    let in_piece = stack.iter().any(|s| s == b"Piece");
    if !in_piece {
        if wh == 5 {
            grid_fdata.push(ad);
        }
        return Ok(());
    }
    let Some(p) = d.pieces.last_mut() else {
        return Ok(());
    };
    match wh {
        1 => {
            if p.points.is_some() {
                return Err(IngestError::Malformed {
                    path: path.into(),
                    offset: pos as u64,
                    msg: "two Points arrays".into(),
                });
            }
            p.points = Some(ad)
        }
        2 => p.cells.push(ad),
        3 => p.pdata.push(ad),
        4 => p.cdata.push(ad),
        5 => p.fdata.push(ad),
        _ => {}
    }
    Ok(())
}

/// Decoded array contents: raw bytes in file byte order (borrowed from the file where they
/// are stored raw and uncompressed), or ASCII text.
enum Content<'a> {
    Bytes(Cow<'a, [u8]>),
    Text(Cow<'a, [u8]>),
}

impl VtuDesc {
    /// A human-readable encoding label.
    pub fn label(&self) -> String {
        let all: Vec<&ArrDesc> = self
            .pieces
            .iter()
            .flat_map(|p| {
                p.points
                    .iter()
                    .chain(&p.cells)
                    .chain(&p.pdata)
                    .chain(&p.cdata)
            })
            .collect();
        let any = |f: &dyn Fn(&Fmt) -> bool| all.iter().any(|a| f(&a.format));
        let mut parts: Vec<String> = Vec::new();
        if any(&|f| matches!(f, Fmt::Appended(_))) {
            parts.push(match self.appended {
                Some((_, true)) => "appended base64".into(),
                _ => "appended raw".into(),
            });
        }
        if any(&|f| *f == Fmt::Binary) {
            parts.push("binary base64".into());
        }
        if any(&|f| *f == Fmt::Ascii) {
            parts.push("ascii".into());
        }
        let binary = any(&|f| *f != Fmt::Ascii);
        if binary && self.zlib {
            parts.push("zlib".into());
        }
        if binary {
            parts.push(format!("UInt{} header", self.header.word * 8));
        }
        if self.header.big {
            parts.push("big-endian".into());
        }
        format!("vtu ({})", parts.join(", "))
    }

    fn content<'a>(
        &self,
        path: &Path,
        data: &'a [u8],
        a: &ArrDesc,
        expected_bytes: u64,
    ) -> Result<Content<'a>, IngestError> {
        let aerr = |offset: usize, msg: String| IngestError::Array {
            path: path.into(),
            array: a.name.clone(),
            offset: offset as u64,
            msg,
        };
        match a.format {
            Fmt::Ascii => {
                let mut text: Cow<'a, [u8]> = Cow::Borrowed(&[]);
                for &(s, e) in &a.text {
                    let piece = data
                        .get(s..e)
                        .ok_or_else(|| aerr(s, "text range outside the file".into()))?;
                    if text.is_empty() {
                        text = Cow::Borrowed(piece);
                    } else {
                        let mut v = text.into_owned();
                        v.push(b' ');
                        v.extend_from_slice(piece);
                        text = Cow::Owned(v);
                    }
                }
                Ok(Content::Text(text))
            }
            Fmt::Binary => {
                let start = a.text.first().map_or(a.pos, |t| t.0);
                let text: Cow<[u8]> = if a.text.len() == 1 {
                    let (s, e) = a.text[0];
                    Cow::Borrowed(
                        data.get(s..e)
                            .ok_or_else(|| aerr(s, "text range outside the file".into()))?,
                    )
                } else {
                    let mut v = Vec::new();
                    for &(s, e) in &a.text {
                        v.extend_from_slice(
                            data.get(s..e)
                                .ok_or_else(|| aerr(s, "text range outside the file".into()))?,
                        );
                    }
                    Cow::Owned(v)
                };
                let mut st = B64Stream::new(&text);
                let b = self
                    .stream_array(&mut st, expected_bytes)
                    .map_err(|e| aerr(start + e.offset, e.msg))?;
                Ok(Content::Bytes(Cow::Owned(b)))
            }
            Fmt::Appended(off) => {
                let (start, b64) = self.appended.ok_or_else(|| {
                    aerr(
                        a.pos,
                        "format=\"appended\" but the file has no <AppendedData>".into(),
                    )
                })?;
                let end = self.appended_end.min(data.len());
                let abs = usize::try_from(off)
                    .ok()
                    .and_then(|o| start.checked_add(o))
                    .filter(|&x| x <= end)
                    .ok_or_else(|| {
                        aerr(
                            a.pos,
                            format!(
                                "appended offset {off} is past the end of the appended data ({} bytes, ending at byte {end})",
                                end.saturating_sub(start)
                            ),
                        )
                    })?;
                let region = &data[abs..end];
                let b = if b64 {
                    let mut st = B64Stream::new(region);
                    self.stream_array(&mut st, expected_bytes).map(Cow::Owned)
                } else {
                    self.raw_array(region, expected_bytes)
                }
                .map_err(|e| aerr(abs + e.offset, e.msg))?;
                Ok(Content::Bytes(b))
            }
        }
    }

    /// One array from a base64 stream: header, then (compressed) data.
    fn stream_array(&self, st: &mut B64Stream, expected: u64) -> Result<Vec<u8>, DecodeError> {
        let f = self.header;
        let w = f.word;
        let at = |st: &B64Stream, e: DecodeError| DecodeError::new(st.position(), e.msg);
        let mut hb = Vec::new();
        if self.zlib {
            st.read_exact(3 * w, &mut hb).map_err(|e| at(st, e))?;
            let nb = f.read(&hb);
            let rest = BlockHeader::size_for(nb, f)
                .map(|h| h - 3 * w)
                .ok_or_else(|| {
                    DecodeError::new(st.position(), format!("zlib header: {nb} blocks"))
                })?;
            st.read_exact(rest, &mut hb).map_err(|e| at(st, e))?;
            let (h, _) = BlockHeader::parse(&hb, f).map_err(|e| at(st, e))?;
            check_expected(h.uncompressed_total()?, expected, st.position())?;
            let ct = h.compressed_total()?;
            let ct = usize::try_from(ct)
                .map_err(|_| DecodeError::new(st.position(), "compressed size overflow"))?;
            let mut comp = Vec::new();
            st.read_exact(ct, &mut comp).map_err(|e| at(st, e))?;
            let mut out = Vec::new();
            inflate_blocks(&h, &comp, &mut out).map_err(|e| at(st, e))?;
            Ok(out)
        } else {
            st.read_exact(w, &mut hb).map_err(|e| at(st, e))?;
            let n = f.read(&hb);
            check_expected(n, expected, st.position())?;
            let n =
                usize::try_from(n).map_err(|_| DecodeError::new(st.position(), "size overflow"))?;
            let mut out = Vec::new();
            st.read_exact(n, &mut out).map_err(|e| at(st, e))?;
            Ok(out)
        }
    }

    /// One array from raw appended bytes (borrowed when not compressed).
    fn raw_array<'r>(&self, region: &'r [u8], expected: u64) -> Result<Cow<'r, [u8]>, DecodeError> {
        let f = self.header;
        let w = f.word;
        if self.zlib {
            let (h, hs) = BlockHeader::parse(region, f)?;
            check_expected(h.uncompressed_total()?, expected, 0)?;
            let mut out = Vec::new();
            inflate_blocks(&h, &region[hs..], &mut out)
                .map_err(|e| DecodeError::new(e.offset + hs, e.msg))?;
            Ok(Cow::Owned(out))
        } else {
            if region.len() < w {
                return Err(DecodeError::new(0, "truncated size header"));
            }
            let n = f.read(region);
            check_expected(n, expected, 0)?;
            let end = usize::try_from(n)
                .ok()
                .and_then(|n| n.checked_add(w))
                .filter(|&e| e <= region.len())
                .ok_or_else(|| {
                    DecodeError::new(
                        0,
                        format!(
                            "array claims {n} bytes, only {} left in the file",
                            region.len() - w
                        ),
                    )
                })?;
            Ok(Cow::Borrowed(&region[w..end]))
        }
    }

    fn dtype(&self, path: &Path, a: &ArrDesc) -> Result<DType, IngestError> {
        DType::from_vtu(&a.type_str).ok_or_else(|| IngestError::Array {
            path: path.into(),
            array: a.name.clone(),
            offset: a.pos as u64,
            msg: format!("unsupported data type \"{}\"", a.type_str),
        })
    }

    /// Decodes `a` as `count` f64 values.
    pub fn f64s(
        &self,
        path: &Path,
        data: &[u8],
        a: &ArrDesc,
        count: u64,
    ) -> Result<Vec<f64>, IngestError> {
        self.values(
            path,
            data,
            a,
            count,
            |b, dt, big, v| {
                bytes_to_f64(b, dt, big, v);
                Ok(())
            },
            parse_f64_token,
            "a number",
        )
    }

    /// Decodes `a` as `count` non-negative integers.
    pub fn u64s(
        &self,
        path: &Path,
        data: &[u8],
        a: &ArrDesc,
        count: u64,
    ) -> Result<Vec<u64>, IngestError> {
        self.values(
            path,
            data,
            a,
            count,
            |b, dt, big, v| bytes_to_u64(b, dt, big, v).map_err(|e| e.msg),
            parse_u64_token,
            "a non-negative integer",
        )
    }

    /// Decodes `a` as exactly `count` values: binary content by `from_bytes`, text tokens by
    /// `parse` (a token it refuses is "not `what`"); too many or too few values are errors
    /// naming the array and the offset.
    /// Large binary arrays are converted in parallel, [`PAR_BYTES`] at a time.
    #[allow(clippy::too_many_arguments)]
    fn values<T: Send>(
        &self,
        path: &Path,
        data: &[u8],
        a: &ArrDesc,
        count: u64,
        from_bytes: impl Fn(&[u8], DType, bool, &mut Vec<T>) -> Result<(), String> + Sync,
        parse: impl Fn(&[u8]) -> Option<T>,
        what: &str,
    ) -> Result<Vec<T>, IngestError> {
        let dt = self.dtype(path, a)?;
        let aerr = |offset: usize, msg: String| IngestError::Array {
            path: path.into(),
            array: a.name.clone(),
            offset: offset as u64,
            msg,
        };
        let eb = count
            .checked_mul(dt.size() as u64)
            .ok_or_else(|| aerr(a.pos, "size overflow".into()))?;
        match self.content(path, data, a, eb)? {
            Content::Bytes(b) => {
                let big = self.header.big;
                let sequential = |b: &[u8]| {
                    let mut v = Vec::with_capacity(b.len() / dt.size());
                    from_bytes(b, dt, big, &mut v).map(|_| v)
                };
                if b.len() < 2 * PAR_BYTES {
                    return sequential(&b).map_err(|m| aerr(a.pos, m));
                }
                use rayon::prelude::*;
                let per = PAR_BYTES / dt.size() * dt.size();
                let parts: Result<Vec<Vec<T>>, String> =
                    b.par_chunks(per).map(&sequential).collect();
                match parts {
                    Ok(parts) => {
                        let mut v = Vec::with_capacity(b.len() / dt.size());
                        for p in parts {
                            v.extend(p);
                        }
                        Ok(v)
                    }
                    // the whole array again, for the message's element index
                    Err(_) => sequential(&b).map_err(|m| aerr(a.pos, m)),
                }
            }
            Content::Text(t) => {
                let base = a.text.first().map_or(a.pos, |t| t.0);
                let mut v = Vec::new();
                for (off, tok) in tokens(&t) {
                    if v.len() as u64 >= count {
                        return Err(aerr(
                            base + off,
                            format!("more than the expected {count} values"),
                        ));
                    }
                    v.push(parse(tok).ok_or_else(|| {
                        aerr(
                            base + off,
                            format!("\"{}\" is not {what}", String::from_utf8_lossy(tok)),
                        )
                    })?);
                }
                if (v.len() as u64) < count {
                    return Err(aerr(base, format!("{} values, expected {count}", v.len())));
                }
                Ok(v)
            }
        }
    }
}

fn check_expected(claimed: u64, expected: u64, pos: usize) -> Result<(), DecodeError> {
    if claimed != expected {
        return Err(DecodeError::new(
            pos,
            format!("holds {claimed} bytes, expected {expected}"),
        ));
    }
    Ok(())
}

impl PieceDesc {
    pub fn infos(&self) -> Vec<ArrayInfo> {
        let p = self.pdata.iter().map(|a| ArrayInfo {
            name: a.name.clone(),
            assoc: Association::Point,
            components: a.components,
        });
        let c = self.cdata.iter().map(|a| ArrayInfo {
            name: a.name.clone(),
            assoc: Association::Cell,
            components: a.components,
        });
        p.chain(c).collect()
    }
    pub(crate) fn arr(&self, i: usize) -> &ArrDesc {
        if i < self.pdata.len() {
            &self.pdata[i]
        } else {
            &self.cdata[i - self.pdata.len()]
        }
    }
}

pub(crate) const CLUSTER_ID_ARRAY: &str = "ShellmarchClusterId";

/// Binary arrays from twice this size on are converted in parallel, this many bytes a task.
const PAR_BYTES: usize = 1 << 20;

/// Reads a whole `.vtu` into one raw piece (several `<Piece>`s are merged).
pub(crate) fn read_vtu_raw(
    path: &Path,
    data: &[u8],
    opts: &ReadOptions,
) -> Result<(RawPiece, String), IngestError> {
    let d = parse_vtu(path, data)?;
    let mut merged = RawPiece::default();
    for p in &d.pieces {
        let raw = crate::vtu_piece::decode_piece(path, data, &d, p, opts)?;
        merged.merge(path, raw)?;
    }
    if merged.offsets.is_empty() {
        merged.offsets.push(0);
    }
    Ok((merged, d.label()))
}

/// Arrays of a `.vtu` without decoding anything.
pub(crate) fn vtu_field_names(path: &Path, data: &[u8]) -> Result<Vec<ArrayInfo>, IngestError> {
    let d = parse_vtu(path, data)?;
    Ok(d.pieces.first().map(|p| p.infos()).unwrap_or_default())
}

// ---------------------------------------------------------------- PVTU / PVD

/// What a `.pvtu` lists.
pub(crate) struct PvtuDesc {
    pub sources: Vec<String>,
    pub arrays: Vec<ArrayInfo>,
}

pub(crate) fn parse_pvtu(path: &Path, data: &[u8]) -> Result<PvtuDesc, IngestError> {
    let mut r = Reader::from_reader(data);
    let mut tree = Tree::new(path, data);
    let mut stack: Vec<Vec<u8>> = Vec::new();
    let mut seen_root = false;
    let mut out = PvtuDesc {
        sources: Vec::new(),
        arrays: Vec::new(),
    };
    loop {
        let before = r.buffer_position();
        let ev = r
            .read_event()
            .map_err(|e| xml_err(path, data, r.error_position(), e))?;
        match ev {
            Event::Start(ref e) | Event::Empty(ref e) => {
                let name = e.local_name().as_ref().to_vec();
                let parent = stack.last().map(|v| v.as_slice());
                tree.start(&name, before as usize, matches!(ev, Event::Empty(_)))?;
                match name.as_slice() {
                    b"VTKFile" => {
                        let a = attrs(path, before, e)?;
                        vtkfile_attrs(path, before as usize, &a, "PUnstructuredGrid")?;
                        seen_root = true;
                    }
                    b"Piece" => {
                        let a = attrs(path, before, e)?;
                        let s = get(&a, "Source").ok_or_else(|| IngestError::Malformed {
                            path: path.into(),
                            offset: before,
                            msg: "<Piece> without Source".into(),
                        })?;
                        out.sources.push(s.to_string());
                    }
                    b"PDataArray" => {
                        let a = attrs(path, before, e)?;
                        let assoc = match parent {
                            Some(b"PPointData") => Some(Association::Point),
                            Some(b"PCellData") => Some(Association::Cell),
                            _ => None,
                        };
                        if let Some(assoc) = assoc {
                            let components = get(&a, "NumberOfComponents")
                                .and_then(|s| s.parse().ok())
                                .unwrap_or(1);
                            out.arrays.push(ArrayInfo {
                                name: get(&a, "Name").unwrap_or("").into(),
                                assoc,
                                components,
                            });
                        }
                    }
                    _ => {}
                }
                if matches!(ev, Event::Start(_)) {
                    stack.push(name);
                }
            }
            Event::End(_) => {
                tree.end(before as usize)?;
                stack.pop();
            }
            Event::Text(ref t) => tree.text(t, before as usize)?,
            Event::CData(ref t) => tree.text(t, before as usize)?,
            Event::Eof => {
                tree.finish(data.len())?;
                break;
            }
            _ => {}
        }
    }
    if !seen_root {
        return Err(IngestError::UnsupportedFormat {
            path: path.into(),
            msg: "no <VTKFile type=\"PUnstructuredGrid\">".into(),
        });
    }
    Ok(out)
}

/// `(timestep, part, file)` of each `<DataSet>` of a `.pvd`.
pub(crate) fn parse_pvd(path: &Path, data: &[u8]) -> Result<Vec<(f64, u64, String)>, IngestError> {
    let mut r = Reader::from_reader(data);
    let mut tree = Tree::new(path, data);
    let mut seen_root = false;
    let mut out = Vec::new();
    loop {
        let before = r.buffer_position();
        let ev = r
            .read_event()
            .map_err(|e| xml_err(path, data, r.error_position(), e))?;
        match ev {
            Event::Start(ref e) | Event::Empty(ref e) => {
                tree.start(
                    e.local_name().as_ref(),
                    before as usize,
                    matches!(ev, Event::Empty(_)),
                )?;
                match e.local_name().as_ref() {
                    b"VTKFile" => {
                        let a = attrs(path, before, e)?;
                        if get(&a, "type") != Some("Collection") {
                            return Err(IngestError::UnsupportedFormat {
                                path: path.into(),
                                msg: "a .pvd must be a VTKFile of type Collection".into(),
                            });
                        }
                        seen_root = true;
                    }
                    b"DataSet" => {
                        let a = attrs(path, before, e)?;
                        let mal = |msg: String| IngestError::Malformed {
                            path: path.into(),
                            offset: before,
                            msg,
                        };
                        let file =
                            get(&a, "file").ok_or_else(|| mal("<DataSet> without file".into()))?;
                        let t = match get(&a, "timestep") {
                            None => 0.0,
                            Some(s) => s
                                .parse::<f64>()
                                .map_err(|_| mal(format!("timestep=\"{s}\"")))?,
                        };
                        let part = get(&a, "part").and_then(|s| s.parse().ok()).unwrap_or(0);
                        out.push((t, part, file.to_string()));
                    }
                    _ => {}
                }
            }
            Event::End(_) => tree.end(before as usize)?,
            Event::Text(ref t) => tree.text(t, before as usize)?,
            Event::CData(ref t) => tree.text(t, before as usize)?,
            Event::Eof => {
                tree.finish(data.len())?;
                break;
            }
            _ => {}
        }
    }
    if !seen_root {
        return Err(IngestError::UnsupportedFormat {
            path: path.into(),
            msg: "no <VTKFile type=\"Collection\">".into(),
        });
    }
    Ok(out)
}
