//! GPU element marching (being written).
