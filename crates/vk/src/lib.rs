//! shellmarch-vk (to be written)
