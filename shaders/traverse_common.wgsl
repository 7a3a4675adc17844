// Included in front of every `traverse_*.wgsl` shader (after shared.wgsl) by crates/vk/build.rs:
// what the compute-BVH walk and the ray-tracing pipeline share — the triangle layout, the
// push constants, the ray-centric frame and the exact crossing test.

struct BvhTri {
    v0: vec3<f32>,
    g0: u32,
    v1: vec3<f32>,
    g1: u32,
    v2: vec3<f32>,
    g2: u32,
    rec: u32,
    face: u32,
    shell: u32,
    pad: u32,
}

struct TravParams {
    width: u32,
    height: u32,
    pixel_count: u32,
    // This dispatch's cluster (index in the frame's list) and the number of clusters.
    cluster: u32,
    n_clusters: u32,
    // Bound on exit crossings visited per ray and cluster.
    max_segments: u32,
    // Bound on nodes popped per BVH walk.
    max_iters: u32,
    // Number of segments the output holds (write pass); writes past it are dropped.
    capacity: u32,
    // The eye relative to this cluster's origin (computed in f64 on the host).
    eye: vec3<f32>,
    // Absolute padding of every box against rounding of the f32 ray.
    ray_pad: f32,
    node_count: u32,
    tri_count: u32,
    pad0: u32,
    pad1: u32,
}

const KIND_NONE: u32 = 0u;
const KIND_EXIT: u32 = 1u;
const KIND_ENTRY: u32 = 2u;
const INF: f32 = 3.0e38;
const EYE_INSIDE: u32 = 0x80000000u;

struct Ray {
    o: vec3<f32>,
    d: vec3<f32>,
    u: vec3<f32>,
    v: vec3<f32>,
    inv: vec3<f32>,
}

fn make_ray(o: vec3<f32>, d: vec3<f32>) -> Ray {
    // Duff et al.'s branchless orthonormal basis, as RayFrame::new.
    var sign = 1.0;
    if d.z < 0.0 {
        sign = -1.0;
    }
    let a = -1.0 / (sign + d.z);
    let b = d.x * d.y * a;
    let u = vec3<f32>(1.0 + sign * d.x * d.x * a, sign * b, -sign * d.x);
    let v = vec3<f32>(b, sign + d.y * d.y * a, -d.y);
    // Zero components become tiny ones so slabs never compute 0 * inf.
    var dd = d;
    for (var k = 0u; k < 3u; k++) {
        if dd[k] == 0.0 {
            dd[k] = 1e-30;
        }
    }
    return Ray(o, d, u, v, 1.0 / dd);
}

fn project(r: Ray, p: vec3<f32>) -> vec3<f32> {
    let q = p - r.o;
    return vec3<f32>(
        q.x * r.u.x + q.y * r.u.y + q.z * r.u.z,
        q.x * r.v.x + q.y * r.v.y + q.z * r.v.z,
        q.x * r.d.x + q.y * r.d.y + q.z * r.d.z,
    );
}

// `edge_pos` (exact, shellmarch_march::edge_pos's rule) comes from shared.wgsl.


struct Cross {
    t: f32,
    kind: u32,
}

// shellmarch_march::crossing.
fn crossing(r: Ray, tri: BvhTri) -> Cross {
    let a = project(r, tri.v0);
    let b = project(r, tri.v1);
    let c = project(r, tri.v2);
    var kind = KIND_NONE;
    if edge_pos(a, b, tri.g0, tri.g1) && edge_pos(b, c, tri.g1, tri.g2) && edge_pos(c, a, tri.g2, tri.g0) {
        kind = KIND_EXIT;
    } else if edge_pos(b, a, tri.g1, tri.g0) && edge_pos(c, b, tri.g2, tri.g1) && edge_pos(a, c, tri.g0, tri.g2) {
        kind = KIND_ENTRY;
    } else {
        return Cross(0.0, KIND_NONE);
    }
    let wa = b.x * c.y - b.y * c.x;
    let wb = c.x * a.y - c.y * a.x;
    let wc = a.x * b.y - a.y * b.x;
    let s = wa + wb + wc;
    var t: f32;
    if s != 0.0 {
        t = (wa * a.z + wb * b.z + wc * c.z) / s;
    } else {
        t = min(a.z, min(b.z, c.z));
    }
    return Cross(t, kind);
}
