//! Progress bars for long reads: drawn on stderr, only when [`ReadOptions::progress`] asks for
//! them, stderr is a terminal and the input is large enough to take more than about a second
//! ([`LARGE`] bytes); never otherwise (pipes, `--json`, tests).

use crate::ReadOptions;
use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};

/// Inputs from this size on get a bar (about a second's reading on one core).
pub const LARGE: u64 = 64 << 20;

fn wanted(opts: &ReadOptions, bytes: u64) -> bool {
    opts.progress && bytes >= LARGE && std::io::stderr().is_terminal()
}

/// A spinner for one large file.
pub(crate) fn file(opts: &ReadOptions, len: u64, path: &Path) -> Option<ProgressBar> {
    if !wanted(opts, len) {
        return None;
    }
    let b = ProgressBar::new_spinner();
    b.set_message(format!("reading {} ({} MiB)", path.display(), len >> 20));
    b.enable_steady_tick(std::time::Duration::from_millis(200));
    Some(b)
}

/// A bar over the bytes of the pieces of a `.pvtu` (advanced as each piece is done).
pub(crate) fn pieces(
    opts: &ReadOptions,
    index: &Path,
    todo: &[(usize, PathBuf)],
) -> Option<ProgressBar> {
    let total: u64 = todo
        .iter()
        .map(|(_, p)| std::fs::metadata(p).map_or(0, |m| m.len()))
        .sum();
    if todo.len() < 2 || !wanted(opts, total) {
        return None;
    }
    let b = ProgressBar::new(total);
    b.set_style(
        ProgressStyle::with_template(
            "{msg} [{bar:30}] {bytes}/{total_bytes} {bytes_per_sec} {elapsed} (eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    b.set_message(format!(
        "reading {} ({} pieces)",
        index
            .file_name()
            .map_or(String::new(), |n| n.to_string_lossy().into_owned()),
        todo.len()
    ));
    b.enable_steady_tick(std::time::Duration::from_millis(200));
    Some(b)
}
