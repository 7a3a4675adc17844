//! shellmarch-generate (to be written)
