//! shellmarch-composite (to be written)
