//! GPU shell traversal (being written).
