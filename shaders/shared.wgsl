// Host/device structs shared by every shader in this folder. crates/gpu/build.rs pastes this file
// in front of each shader (naga has no #include). The Rust twins live in crates/gpu/src/shared.rs,
// in the same order, with the same fields and asserted sizes; crates/gpu/tests/stages.rs
// (struct_roundtrip) writes every field from a shader and compares on the host. Change both
// files together.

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

// ---- The exact edge test shared by shell traversal (traverse_*.wgsl) and marching (march.wgsl).

// |x| as (24-bit mantissa with the implicit bit, biased exponent); zero and subnormals (which
// GPUs may flush anyway) give (0, 0).
fn mant_exp(x: f32) -> vec2<u32> {
    let bits = bitcast<u32>(x) & 0x7fffffffu;
    let e = bits >> 23u;
    if e == 0u {
        return vec2<u32>(0u);
    }
    return vec2<u32>((bits & 0x7fffffu) | 0x800000u, e);
}

// The exact magnitude of x·y as (effective exponent, high 24 bits, low 24 bits) of the
// normalised 48-bit mantissa product; zero is (0, 0, 0).
fn mag_prod(x: f32, y: f32) -> vec3<u32> {
    let mx = mant_exp(x);
    let my = mant_exp(y);
    if mx.x == 0u || my.x == 0u {
        return vec3<u32>(0u);
    }
    let a1 = mx.x >> 12u;
    let a0 = mx.x & 0xfffu;
    let b1 = my.x >> 12u;
    let b0 = my.x & 0xfffu;
    let p0 = a0 * b0;
    let p1 = a1 * b0 + a0 * b1;
    let p2 = a1 * b1;
    var lo = p0 + ((p1 & 0xfffu) << 12u);
    var hi = p2 + (p1 >> 12u) + (lo >> 24u);
    lo = lo & 0xffffffu;
    // The product is in [2^46, 2^48): normalise to a leading bit at 47.
    var e = mx.y + my.y + 1u;
    if hi < 0x800000u {
        hi = (hi << 1u) | (lo >> 23u);
        lo = (lo << 1u) & 0xffffffu;
        e -= 1u;
    }
    return vec3<u32>(e, hi, lo);
}

// Sign of x·y − z·w computed exactly (−1, 0, 1); only called when the rounded products are
// equal, which says nothing about the exact ones.
fn cmp_prod(x: f32, y: f32, z: f32, w: f32) -> i32 {
    let m1 = mag_prod(x, y);
    let m2 = mag_prod(z, w);
    let neg1 = (m1.y != 0u) && ((x < 0.0) != (y < 0.0));
    let neg2 = (m2.y != 0u) && ((z < 0.0) != (w < 0.0));
    // Compare magnitudes lexicographically (exponent, high, low).
    var c = 0;
    if m1.x != m2.x {
        c = select(-1, 1, m1.x > m2.x);
    } else if m1.y != m2.y {
        c = select(-1, 1, m1.y > m2.y);
    } else if m1.z != m2.z {
        c = select(-1, 1, m1.z > m2.z);
    }
    let z1 = m1.y == 0u;
    let z2 = m2.y == 0u;
    if z1 && z2 {
        return 0;
    }
    if z1 {
        return select(-1, 1, neg2);
    }
    if z2 {
        return select(1, -1, neg1);
    }
    if neg1 != neg2 {
        return select(1, -1, neg1);
    }
    return select(c, -c, neg1);
}

// Is the ray on the positive (left) side of directed edge a→b of projected points, i.e. is
// E(a, b) = a.x·b.y − a.y·b.x > 0? Decided exactly, so E(a, b) = −E(b, a) and every decision is
// the one the (f32) projected points really have: if the correctly rounded products differ, so
// do the exact ones, in the same order (rounding is monotonic, and nothing is subtracted that a
// compiler could contract into an FMA); if they are equal, the exact 48-bit products are
// compared. A true zero (ray through the edge or a vertex) goes to the symbolic perturbation of
// `shellmarch_march::edge_pos`, then the gid ranks.
fn edge_pos(a: vec3<f32>, b: vec3<f32>, ra: u32, rb: u32) -> bool {
    let l = a.x * b.y;
    let r = a.y * b.x;
    if l != r {
        return l > r;
    }
    let c = cmp_prod(a.x, b.y, a.y, b.x);
    if c != 0 {
        return c > 0;
    }
    if b.y != a.y {
        return b.y < a.y;
    }
    if b.x != a.x {
        return b.x > a.x;
    }
    return ra < rb;
}

// Per-segment diagnostics (Rust twin: `MarchResult` in crates/gpu/src/march.rs), written by
// march.wgsl per segment and read by composite_frame.wgsl.
struct MarchResult {
    // Elements visited.
    steps: u32,
    // 0 ok, else LOST_* below.
    lost: u32,
    // Ray parameter where the march left the cluster (or stopped).
    t_out: f32,
    // Exits taken within rounding of a missed face (see `exit_face`).
    nudges: u32,
    // Elements left through a neighbour found by `recover` (no exit face at all).
    recovered: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

// ---- Primary rays, generated here for the traversal shaders and the marcher alike (Rust twin:
// `RayCamera` in crates/gpu/src/rays.rs, whose `RayCamera::dir` is `pixel_dir` bit for bit where
// +, ·, / and sqrt are correctly rounded). The eye is not here: it is relative to each cluster's
// origin, computed in f64 on the host, and comes with each dispatch's push constants.

struct RayCamera {
    // Direction of the image centre (not necessarily unit).
    forward: vec3<f32>,
    width: u32,
    // The right vector over the width: pixel i adds (2i + 1 − width) of it.
    right_step: vec3<f32>,
    height: u32,
    // The up vector over the height: pixel j adds (height − 2j − 1) of it.
    up_step: vec3<f32>,
    // Always 0 (see `ray_keep`).
    zero: u32,
}

// x unchanged, but opaque to the compiler (XOR with a zero it cannot see): a product passed
// through here is rounded before it is added (no fused multiply-add), and a square root is not
// folded into a division as a reciprocal square root, so every shader rounds the same way.
fn ray_keep(x: vec3<f32>, zero: u32) -> vec3<f32> {
    return bitcast<vec3<f32>>(bitcast<vec3<u32>>(x) ^ vec3<u32>(zero));
}

// The f32 unit direction of pixel y · width + x: normalize(forward + (2x + 1 − w) right_step +
// (h − 2y − 1) up_step), the pixel rule of the CPU's RayGen::dir with the divisions by the image
// size folded into the steps on the host.
fn pixel_dir(cam: RayCamera, pixel: u32) -> vec3<f32> {
    let w = max(cam.width, 1u);
    let i = pixel % w;
    let j = pixel / w;
    let a = f32(i32(2u * i + 1u) - i32(cam.width));
    let b = f32(i32(cam.height) - i32(2u * j + 1u));
    let d = cam.forward + ray_keep(a * cam.right_step, cam.zero) + ray_keep(b * cam.up_step, cam.zero);
    let sq = ray_keep(d * d, cam.zero);
    let l = ray_keep(vec3<f32>(sqrt(sq.x + sq.y + sq.z)), cam.zero).x;
    return d / l;
}
