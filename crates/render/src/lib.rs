//! shellmarch-render (to be written)
