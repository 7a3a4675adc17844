use std::path::PathBuf;

/// Everything that can go wrong while reading or writing. Every variant names the file; where
/// it applies, the byte offset in that file or the cell (element) index in file order.
#[non_exhaustive]
#[derive(thiserror::Error, Debug)]
pub enum IngestError {
    #[error("{}: I/O error", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file extension or the file's declared type is not one this crate reads.
    #[error("{}: unsupported format: {msg}", path.display())]
    UnsupportedFormat { path: PathBuf, msg: String },
    /// Malformed XML (VTU/PVTU/PVD): bad syntax, unbalanced or unclosed elements, a missing
    /// `</VTKFile>`, trailing garbage. `line` is 1-based.
    #[error("{}: XML error at line {line} (byte {offset}): {msg}", path.display())]
    Xml {
        path: PathBuf,
        line: u64,
        offset: u64,
        msg: String,
    },
    /// Malformed or inconsistent content at a byte offset (headers, sizes, tokens).
    #[error("{}: at byte {offset}: {msg}", path.display())]
    Malformed {
        path: PathBuf,
        offset: u64,
        msg: String,
    },
    /// A data array could not be decoded or has the wrong size.
    #[error("{}: array '{array}' (data at byte {offset}): {msg}", path.display())]
    Array {
        path: PathBuf,
        array: String,
        offset: u64,
        msg: String,
    },
    /// A cell is inconsistent (vertex count, index out of range, offsets).
    #[error("{}: cell {cell}: {msg}", path.display())]
    Cell {
        path: PathBuf,
        cell: usize,
        msg: String,
    },
    /// A cell type this crate cannot represent (quadratic, higher order, polyhedron, …).
    #[error(
        "{}: cell {cell} has unsupported VTK type {vtk_type} ({kind}); set ReadOptions::skip_unsupported to skip and count such cells",
        path.display()
    )]
    UnsupportedCell {
        path: PathBuf,
        cell: usize,
        vtk_type: u32,
        kind: String,
    },
    /// A requested field (or the `clusters_by` array) is not in the file.
    #[error("{}: no {what} named '{name}'; available: [{}]", path.display(), available.join(", "))]
    MissingField {
        path: PathBuf,
        what: &'static str,
        name: String,
        available: Vec<String>,
    },
    /// A component was requested that the field does not have.
    #[error("{}: field '{name}' has {components} components; {requested} is out of range", path.display())]
    BadComponent {
        path: PathBuf,
        name: String,
        components: usize,
        requested: String,
    },
    /// No time step of a .pvd matches the request.
    #[error("{}: time step {requested} not found; available: [{}]", path.display(), available.join(", "))]
    TimeStep {
        path: PathBuf,
        requested: String,
        available: Vec<String>,
    },
    /// A cluster exceeds what the data model can index (u32 vertices, 2^30-1 elements per type).
    #[error("{}: too large: {msg}", path.display())]
    TooLarge { path: PathBuf, msg: String },
    /// The data handed to a writer cannot be written consistently.
    #[error("{}: cannot write: {msg}", path.display())]
    Write { path: PathBuf, msg: String },
}

impl IngestError {
    /// The file the error is about.
    pub fn path(&self) -> &std::path::Path {
        match self {
            IngestError::Io { path, .. }
            | IngestError::UnsupportedFormat { path, .. }
            | IngestError::Xml { path, .. }
            | IngestError::Malformed { path, .. }
            | IngestError::Array { path, .. }
            | IngestError::Cell { path, .. }
            | IngestError::UnsupportedCell { path, .. }
            | IngestError::MissingField { path, .. }
            | IngestError::BadComponent { path, .. }
            | IngestError::TimeStep { path, .. }
            | IngestError::TooLarge { path, .. }
            | IngestError::Write { path, .. } => path,
        }
    }
}
