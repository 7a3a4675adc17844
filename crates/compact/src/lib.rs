//! shellmarch-compact (to be written)
