//! shellmarch-ingest (to be written)
