//! Structural checks of the VTK XML files (`.vtu`, `.pvtu`, `.pvd`) on top of quick-xml's own
//! (which checks end-tag names but not what is left open at the end of the input): exactly one
//! root element, every element closed, nothing but whitespace, comments and processing
//! instructions after the root, and the `</AppendedData></VTKFile>` tail of files with appended
//! data. Errors name the file, the line and the byte offset.

use crate::IngestError;
use std::path::Path;

/// 1-based line of byte `offset` in `data`.
pub(crate) fn line_of(data: &[u8], offset: u64) -> u64 {
    let end = (offset as usize).min(data.len());
    data[..end].iter().filter(|&&b| b == b'\n').count() as u64 + 1
}

/// An [`IngestError::Xml`] at byte `offset` of `data` (the line is counted from `data`).
pub(crate) fn xml_error(
    path: &Path,
    data: &[u8],
    offset: u64,
    msg: impl std::fmt::Display,
) -> IngestError {
    IngestError::Xml {
        path: path.into(),
        line: line_of(data, offset),
        offset,
        msg: msg.to_string(),
    }
}

fn show(name: &[u8]) -> String {
    String::from_utf8_lossy(name).into_owned()
}

/// The open elements while scanning, and whether the root has been closed.
pub(crate) struct Tree<'a> {
    path: &'a Path,
    data: &'a [u8],
    /// (local name, byte offset of its start tag)
    open: Vec<(Vec<u8>, usize)>,
    root_seen: bool,
    root_closed: bool,
}

impl<'a> Tree<'a> {
    pub fn new(path: &'a Path, data: &'a [u8]) -> Self {
        Tree {
            path,
            data,
            open: Vec::new(),
            root_seen: false,
            root_closed: false,
        }
    }

    fn err(&self, offset: usize, msg: impl std::fmt::Display) -> IngestError {
        xml_error(self.path, self.data, offset as u64, msg)
    }

    /// A start (or empty, `empty == true`) tag at `pos`.
    pub fn start(&mut self, name: &[u8], pos: usize, empty: bool) -> Result<(), IngestError> {
        if self.root_closed {
            return Err(self.err(
                pos,
                format!(
                    "trailing content after the root element: <{}> after </VTKFile>",
                    show(name)
                ),
            ));
        }
        if self.open.is_empty() {
            if self.root_seen {
                return Err(self.err(pos, "a second root element"));
            }
            self.root_seen = true;
            if empty {
                self.root_closed = true;
            }
        }
        if !empty {
            self.open.push((name.to_vec(), pos));
        }
        Ok(())
    }

    /// An end tag at `pos` (quick-xml has checked that its name matches).
    pub fn end(&mut self, pos: usize) -> Result<(), IngestError> {
        if self.open.pop().is_none() {
            return Err(self.err(pos, "an end tag with no open element"));
        }
        if self.open.is_empty() {
            self.root_closed = true;
        }
        Ok(())
    }

    /// Text or CDATA at `pos`: outside the root only whitespace is allowed.
    pub fn text(&self, bytes: &[u8], pos: usize) -> Result<(), IngestError> {
        if !self.open.is_empty() {
            return Ok(());
        }
        if let Some(k) = bytes.iter().position(|b| !b.is_ascii_whitespace()) {
            let what = if self.root_closed {
                "trailing garbage after </VTKFile>"
            } else {
                "text before the root element"
            };
            return Err(self.err(pos + k, what));
        }
        Ok(())
    }

    /// Everything opened is closed (at the end of the input, `end` = its length).
    pub fn finish(&self, end: usize) -> Result<(), IngestError> {
        if let Some((name, pos)) = self.open.last() {
            let what = if self.open.len() == 1 {
                format!(
                    "missing </{}>: the input ends with <{}> (line {}) still open",
                    show(name),
                    show(name),
                    line_of(self.data, *pos as u64)
                )
            } else {
                let names: Vec<String> = self
                    .open
                    .iter()
                    .map(|(n, p)| format!("<{}> (line {})", show(n), line_of(self.data, *p as u64)))
                    .collect();
                format!(
                    "unclosed elements at the end of the input: {}",
                    names.join(" > ")
                )
            };
            return Err(self.err(end, what));
        }
        if !self.root_seen {
            return Err(self.err(end, "no root element"));
        }
        Ok(())
    }

    /// Before `<AppendedData>` at `pos` only `<VTKFile>` may be open: a `<Piece>` or any other
    /// element still open there was never closed.
    pub fn check_appended_parent(&self, pos: usize) -> Result<(), IngestError> {
        // the <AppendedData> start tag itself may already be on the stack
        let open = match self.open.split_last() {
            Some((last, rest)) if last.0 == b"AppendedData" => rest,
            _ => &self.open[..],
        };
        if open.len() == 1 && open[0].0 == b"VTKFile" {
            return Ok(());
        }
        let names: Vec<String> = open
            .iter()
            .skip(1)
            .map(|(n, p)| format!("<{}> (line {})", show(n), line_of(self.data, *p as u64)))
            .collect();
        Err(self.err(
            pos,
            if names.is_empty() {
                "<AppendedData> outside <VTKFile>".to_string()
            } else {
                format!(
                    "<AppendedData> inside unclosed elements: {} never closed",
                    names.join(" > ")
                )
            },
        ))
    }
}

/// Where the appended data of a file ends: the byte offset of its `</AppendedData>`, checked to
/// be followed only by whitespace, `</VTKFile>` and whitespace. The appended bytes themselves
/// are binary and never parsed as XML, so the tail is found from the end of the file.
pub(crate) fn appended_end(path: &Path, data: &[u8], start: usize) -> Result<usize, IngestError> {
    let trim_end = |mut e: usize| {
        while e > start && data[e - 1].is_ascii_whitespace() {
            e -= 1;
        }
        e
    };
    let e = trim_end(data.len());
    const ROOT: &[u8] = b"</VTKFile>";
    const APP: &[u8] = b"</AppendedData>";
    if e < start + ROOT.len() || &data[e - ROOT.len()..e] != ROOT {
        // Name what is there: garbage after a </VTKFile>, or no </VTKFile> at all.
        let tail = &data[start..e];
        if let Some(k) = find_last(tail, ROOT) {
            let at = start + k + ROOT.len();
            return Err(xml_error(
                path,
                data,
                at as u64,
                "trailing garbage after </VTKFile>",
            ));
        }
        return Err(xml_error(
            path,
            data,
            data.len() as u64,
            "missing </VTKFile> at the end of the file (truncated?)",
        ));
    }
    let e2 = trim_end(e - ROOT.len());
    if e2 < start + APP.len() || &data[e2 - APP.len()..e2] != APP {
        return Err(xml_error(
            path,
            data,
            (e - ROOT.len()) as u64,
            "missing </AppendedData> before </VTKFile>",
        ));
    }
    Ok(e2 - APP.len())
}

fn find_last(hay: &[u8], needle: &[u8]) -> Option<usize> {
    if hay.len() < needle.len() {
        return None;
    }
    // Only the last MiB: enough to name garbage after a `</VTKFile>`, bounded on huge files.
    let lo = hay.len().saturating_sub(1 << 20);
    (lo..=hay.len() - needle.len())
        .rev()
        .find(|&i| &hay[i..i + needle.len()] == needle)
}
