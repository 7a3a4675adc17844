// Host/device structs shared by every shader in this folder. build.rs pastes this file in front
// of each shader (naga has no #include). The Rust twins live in crates/vk/src/shared.rs, in the
// same order, with the same fields and asserted sizes; tests/gpu.rs::struct_roundtrip writes
// every field from a shader and compares on the host. Change both files together.

// One ray segment's integrated colour: `rgba` is premultiplied (associated) colour and opacity,
// `depth` the segment's entry distance along the ray, `cluster` the cluster that made it.
// vec4 forces 16-byte alignment, so the struct is padded to 32 bytes explicitly.
struct Fragment {
    rgba: vec4<f32>,
    depth: f32,
    cluster: u32,
    pad0: u32,
    pad1: u32,
}

// Per-frame parameters, passed as push constants (`var<immediate>`). 32 bytes.
struct FrameParams {
    width: u32,
    height: u32,
    // width * height, or the pixels of this rank's region.
    pixel_count: u32,
    // Length of the fragment array; offsets past it are clamped.
    fragment_count: u32,
    // Upper bound on fragments composited per pixel: every per-pixel loop stops here.
    max_steps: u32,
    // Stop compositing once accumulated alpha reaches this (1.0 is exact: later fragments
    // would add nothing).
    opaque_alpha: f32,
    pad0: u32,
    pad1: u32,
}

// Parameters of the scan / count dispatches (push constants). 16 bytes.
struct ScanParams {
    // Elements to scan (or fragments to count).
    count: u32,
    // Number of pixels (count pass only).
    pixels: u32,
    pad0: u32,
    pad1: u32,
}

// Parameters of a gather through a BigBuffer (a buffer split into chunks). 16 bytes.
struct BigParams {
    // Elements per chunk (every chunk but the last is full).
    chunk_elems: u32,
    chunk_count: u32,
    // Number of gathers.
    count: u32,
    pad0: u32,
}

// One ray segment through one cluster: what shell traversal hands to marching. 32 bytes.
struct Segment {
    // Pixel index y * width + x.
    pixel: u32,
    // Index of the cluster in the frame's cluster list (not its id).
    cluster: u32,
    // Packed element record behind the entry face: low 2 bits type, high 30 bits index.
    rec: u32,
    // Entry face of that element, in VTK face order.
    face: u32,
    // Ray parameter of the entry (distance from the eye along the unit direction).
    t_in: f32,
    // Ray parameter of the shell exit found by traversal.
    t_exit: f32,
    pad0: u32,
    pad1: u32,
}

// Dispatches are 2-D when one dimension would exceed the 65 535-group limit; this turns the
// workgroup id back into a linear index.
fn linear_workgroup(wg: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wg.x + wg.y * nwg.x;
}
