//! shellmarch-shell-bvh (to be written)
