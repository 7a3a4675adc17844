//! shellmarch-topology (to be written)
