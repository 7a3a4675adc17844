//! shellmarch-march (to be written)
