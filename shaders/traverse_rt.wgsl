// Shell traversal as a ray-tracing pipeline (paper §III-B, the two-ray scheme), the twin of
// shaders/traverse_bvh.wgsl: per pixel ray and per cluster (one TLAS per cluster, bound per
// dispatch), the nearest EXIT crossing with t > t_prev is found by tracing from the eye with
// RAY_FLAG_CULL_FRONT_FACING (only exit faces remain), the farthest ENTRY crossing in
// [t_prev - eps, t_exit - eps) by tracing BACK from just past the exit toward the eye, again
// culling front faces (only entry faces remain), bounded by the previous exit or the eye.
//
// The hardware triangle test does not follow shellmarch's tie rule, so the raygen re-decides
// every hardware hit with the exact crossing test of traverse_bvh.wgsl (shellmarch_march::crossing
// in f32 with global-id ranks), on the hit triangle and its three edge neighbours (a ray through a
// shell edge is owned by exactly one of the two triangles); a neighbour's crossing counts only
// within slack of the hit's own t (a sliver neighbour can be crossed far beyond the hit, past
// nearer crossings not reported yet: the interleaved lander of tests/path_length_offset.rs lost
// a segment that way). A hit whose triangles the exact test
// all reject is skipped when its plane t is outside the wanted range (e.g. the previous exit found
// again), and accepted as is otherwise (a ray through a vertex whose owner is not an edge
// neighbour): counts then follow the hardware, rec/face may differ from the compute walk.
//
// Two passes as the walk: count_rg writes counts[pixel * n_clusters + cluster] (+ total[0]);
// the host scans; write_rg stores the segments at the offsets, in increasing t. total[1] counts
// traces that naga's argument guard skipped (must stay 0).
//
// Host twins: BvhTri in crates/shell-bvh/src/gpu.rs, TravParams in crates/gpu/src/traverse.rs;
// the edge-neighbour table in crates/gpu/src/traverse_rt.rs.

enable wgpu_ray_tracing_pipeline;
enable primitive_index;






@group(0) @binding(0) var tlas: acceleration_structure;
@group(0) @binding(1) var<storage, read> tris: array<BvhTri>;
// Per triangle (leaf order = BLAS primitive order) the triangles across edges v0v1, v1v2, v2v0
// (0xffffffff: none), and a pad.
@group(0) @binding(2) var<storage, read> nbrs: array<u32>;
@group(0) @binding(3) var<storage, read> dirs: array<f32>;
@group(0) @binding(4) var<storage, read_write> counts: array<u32>;
@group(0) @binding(5) var<storage, read_write> segments: array<Segment>;
@group(0) @binding(6) var<storage, read_write> total: array<atomic<u32>>;

var<immediate> tp: TravParams;

struct HitPayload {
    // Hardware distance of the closest (non-culled) hit.
    t: f32,
    // Its primitive index; NONE on a miss, SKIPPED if the trace did not run.
    prim: u32,
    // hit_kind: 0xFE front-facing, 0xFF back-facing.
    kind: u32,
    pad: u32,
}

var<ray_payload> hit: HitPayload;
var<incoming_ray_payload> inc: HitPayload;

const NONE: u32 = 0xffffffffu;
const SKIPPED: u32 = 0xfffffffeu;




// The ray parameter of the triangle's plane along r (the crossing formula without edge tests).
fn plane_t(r: Ray, tri: BvhTri) -> f32 {
    let a = project(r, tri.v0);
    let b = project(r, tri.v1);
    let c = project(r, tri.v2);
    let wa = b.x * c.y - b.y * c.x;
    let wb = c.x * a.y - c.y * a.x;
    let wc = a.x * b.y - a.y * b.x;
    let s = wa + wb + wc;
    if s != 0.0 {
        return (wa * a.z + wb * b.z + wc * c.z) / s;
    }
    return min(a.z, min(b.z, c.z));
}

fn slack(t: f32) -> f32 {
    return abs(t) * 1e-5 + tp.ray_pad;
}

// The next f32 up (finite, non-negative inputs).
fn next_up(x: f32) -> f32 {
    if x <= 0.0 {
        return bitcast<f32>(1u);
    }
    return bitcast<f32>(bitcast<u32>(x) + 1u);
}

fn trace_hw(o: vec3<f32>, d: vec3<f32>, tmin: f32, tmax: f32) -> HitPayload {
    return trace_flags(RAY_FLAG_CULL_FRONT_FACING, o, d, tmin, tmax);
}

fn trace_flags(flags: u32, o: vec3<f32>, d: vec3<f32>, tmin: f32, tmax: f32) -> HitPayload {
    hit = HitPayload(0.0, SKIPPED, 0u, 0u);
    traceRay(tlas, RayDesc(flags, 0xFFu, tmin, tmax, o, d), &hit);
    if hit.prim == SKIPPED {
        atomicAdd(&total[1], 1u);
        hit.prim = NONE;
    }
    return hit;
}

struct Best {
    t: f32,
    // Leaf-order index of the triangle, or NONE.
    tri: u32,
    shell: u32,
}

// Whether an exact crossing (t, kind) of triangle k improves `best` in `mode` (EXIT: nearest with
// t > t_lo; ENTRY: farthest with t_lo <= t < t_hi; ties to the smaller shell index).
fn better(best: Best, t: f32, shell: u32, mode: u32, t_lo: f32, t_hi: f32) -> bool {
    if mode == KIND_EXIT {
        return t > t_lo && (t < best.t || (t == best.t && shell < best.shell));
    }
    return t >= t_lo && t < t_hi && (t > best.t || (t == best.t && shell < best.shell));
}

// EXIT mode: the nearest exit crossing with t > t_lo, tracing forward from the eye. ENTRY mode:
// the farthest entry crossing in [t_lo, t_hi), tracing back from just past t_hi.
fn search(r: Ray, mode: u32, t_lo: f32, t_hi: f32) -> Best {
    var best = Best(INF, NONE, NONE);
    var o = r.o;
    var d = r.d;
    var tmin = max(t_lo - slack(t_lo), 0.0);
    var tmax = INF;
    var t_o = 0.0;
    if mode == KIND_ENTRY {
        best.t = -INF;
        t_o = t_hi + slack(t_hi);
        o = r.o + r.d * t_o;
        d = -r.d;
        tmin = 0.0;
        // Bounded by the previous exit (less the slack) or by the eye.
        tmax = t_o - max(t_lo - slack(t_lo), 0.0);
    }
    // The guard below which a hardware-only exit counts as the previous exit found again.
    let guard = 2.5e-7 * max(abs(t_lo), 1.0);
    for (var it = 0u; it < tp.max_iters; it++) {
        if tmin > tmax {
            break;
        }
        let h = trace_hw(o, d, tmin, tmax);
        if h.prim >= tp.tri_count {
            break;
        }
        // The hardware hit's ray parameter along r: the edge neighbours only decide who owns
        // THIS crossing, so their exact crossings count only near it (a sliver neighbour may be
        // crossed much farther on, past crossings the hardware has not reported yet).
        var hw_t = h.t;
        if mode == KIND_ENTRY {
            hw_t = t_o - h.t;
        }
        for (var j = 0u; j < 4u; j++) {
            var k = h.prim;
            if j > 0u {
                k = nbrs[4u * h.prim + j - 1u];
                if k >= tp.tri_count {
                    continue;
                }
            }
            let tri = tris[k];
            let c = crossing(r, tri);
            if c.kind == mode && abs(c.t - hw_t) <= slack(hw_t) && better(best, c.t, tri.shell, mode, t_lo, t_hi) {
                best = Best(c.t, k, tri.shell);
            }
        }
        if best.tri != NONE {
            break;
        }
        // No exact owner among the hit and its edge neighbours: the hardware's hit stands if its
        // plane lies in the range (a vertex, or a graze the two tests decide differently).
        let tri = tris[h.prim];
        let pt = plane_t(r, tri);
        var in_range = pt >= t_lo && pt < t_hi;
        if mode == KIND_EXIT {
            in_range = pt > t_lo + guard;
        }
        if in_range {
            best = Best(pt, h.prim, tri.shell);
            break;
        }
        tmin = next_up(h.t);
    }
    return best;
}

fn trace_pixel(pixel: u32, write: bool, base: u32, room: u32) -> u32 {
    let d = vec3<f32>(dirs[3u * pixel], dirs[3u * pixel + 1u], dirs[3u * pixel + 2u]);
    let r = make_ray(tp.eye, d);
    var t_prev = 0.0;
    var n = 0u;
    for (var s = 0u; s < tp.max_segments; s++) {
        let ex = search(r, KIND_EXIT, t_prev, INF);
        if ex.tri == NONE {
            break;
        }
        let eps = 2.5e-7 * max(abs(ex.t), 1.0);
        let en = search(r, KIND_ENTRY, t_prev - eps, ex.t - eps);
        if en.tri != NONE {
            if write && n < room && base + n < tp.capacity {
                let tri = tris[en.tri];
                let t_in = min(max(en.t, t_prev), ex.t);
                segments[base + n] = Segment(pixel, tp.cluster, tri.rec, tri.face, t_in, ex.t, 0u, 0u);
            }
            n += 1u;
        } else if t_prev == 0.0 {
            let touch = search(r, KIND_ENTRY, ex.t - eps, ex.t + eps);
            if touch.tri == NONE && eye_inside(r) {
                if write && n < room && base + n < tp.capacity {
                    let tri = tris[ex.tri];
                    segments[base + n] = Segment(pixel, tp.cluster, tri.rec, EYE_INSIDE | tri.face, 0.0, ex.t, 0u, 0u);
                }
                n += 1u;
            }
        }
        t_prev = ex.t;
    }
    return n;
}

// Confirms that the eye is inside the cluster when the primary ray finds an exit with no entry
// before it: the hardware may miss the entry of a ray grazing a shell vertex or edge (where the
// exact test sees a touch). A second ray from the eye in a generic direction, without culling,
// must hit a back face (an exit) first.
fn eye_inside(r: Ray) -> bool {
    let d2 = normalize(r.u + 0.37 * r.v + 0.11 * r.d);
    let h = trace_flags(0u, r.o, d2, 0.0, INF);
    return h.prim < tp.tri_count && h.kind == 0xFFu;
}

fn pixel_of(id: vec3<u32>, size: vec3<u32>) -> u32 {
    return id.x + id.y * size.x;
}

@ray_generation
fn count_rg(@builtin(ray_invocation_id) id: vec3<u32>, @builtin(num_ray_invocations) size: vec3<u32>) {
    let pixel = pixel_of(id, size);
    if pixel >= tp.pixel_count {
        return;
    }
    let n = trace_pixel(pixel, false, 0u, 0u);
    counts[pixel * tp.n_clusters + tp.cluster] = n;
    if n > 0u {
        atomicAdd(&total[0], n);
    }
}

@ray_generation
fn write_rg(@builtin(ray_invocation_id) id: vec3<u32>, @builtin(num_ray_invocations) size: vec3<u32>) {
    let pixel = pixel_of(id, size);
    if pixel >= tp.pixel_count {
        return;
    }
    let slot = pixel * tp.n_clusters + tp.cluster;
    let base = counts[slot];
    let room = counts[slot + 1u] - base;
    if room == 0u {
        return;
    }
    trace_pixel(pixel, true, base, room);
}

@miss
@incoming_payload(inc)
fn miss() {
    inc.prim = NONE;
}

@closest_hit
@incoming_payload(inc)
fn closest(
    @builtin(primitive_index) prim: u32,
    @builtin(ray_t_current_max) t: f32,
    @builtin(hit_kind) kind: u32,
) {
    inc.t = t;
    inc.prim = prim;
    inc.kind = kind;
}
