// Shell traversal with RAY QUERIES in a compute shader (paper §III-B, the two-ray scheme), the
// twin of shaders/traverse_rt.wgsl (ray-tracing pipeline) and shaders/traverse_bvh.wgsl (BVH
// walk): per pixel ray and per cluster (one TLAS per cluster, bound per dispatch, so a query only
// ever sees that cluster's shell: the backward ray cannot find a coincident seam face of a
// neighbour), the nearest EXIT crossing with t > t_prev is found by a query from the eye with
// RAY_FLAG_CULL_FRONT_FACING (only exit faces remain), the farthest ENTRY crossing in
// [t_prev - eps, t_exit - eps) by a query BACK from just past the exit toward the eye, again
// culling front faces (only entry faces remain), bounded by the previous exit or the eye.
//
// Exact re-test of candidates: queries use RAY_FLAG_FORCE_NO_OPAQUE, so every hardware triangle
// hit comes back to the shader as a candidate. Each candidate is re-decided with the exact
// crossing test (shellmarch_march::crossing in f32 with global-id ranks, shared.wgsl's edge_pos)
// on the candidate triangle and its three edge neighbours (a ray through a shell edge is owned by
// exactly one of the two triangles; a neighbour's crossing counts only within slack of the
// candidate's own t). A candidate that yields a better exact crossing is confirmed
// (rayQueryConfirmIntersection), so farther candidates are pruned. A candidate with no exact owner
// among those four is remembered as a hardware-only crossing when its plane t lies in the wanted
// range and its vertex fans (walked through the same table) have no owner either; it wins only if
// it lies clearly before (EXIT) / after (ENTRY) the best exact crossing. A failed entry search
// also tries the fans of the previous exit face (a fold of the shell at a grazed edge, where the
// hardware sees the ray on the culled face's side).
//
// Two passes as the walk: count_segments writes counts[pixel * n_clusters + cluster] (+
// total[0]); the host scans; write_segments stores the segments at the offsets, in increasing t.
// total[1] counts queries whose ray naga's initialization guard would have rejected, and
// candidate loops cut off by tp.max_iters (both must stay 0).
//
// Host twins: BvhTri in crates/shell-bvh/src/gpu.rs, TravParams in crates/gpu/src/traverse.rs;
// the edge-neighbour table in crates/gpu/src/traverse_rt.rs; the host side in
// crates/gpu/src/traverse_rq.rs.

enable wgpu_ray_query;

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

const NONE: u32 = 0xffffffffu;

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

struct Best {
    t: f32,
    // Leaf-order index of the triangle, or NONE.
    tri: u32,
    shell: u32,
}

// Whether a crossing (t, shell) improves `best` in `mode` (EXIT: nearest with t > t_lo; ENTRY:
// farthest with t_lo <= t < t_hi; ties to the smaller shell index).
fn better(best: Best, t: f32, shell: u32, mode: u32, t_lo: f32, t_hi: f32) -> bool {
    if mode == KIND_EXIT {
        return t > t_lo && (t < best.t || (t == best.t && shell < best.shell));
    }
    return t >= t_lo && t < t_hi && (t > best.t || (t == best.t && shell < best.shell));
}

fn valid_ray(o: vec3<f32>, d: vec3<f32>, tmin: f32, tmax: f32) -> bool {
    // naga's ray-query initialization guard (tmin <= tmax, tmin >= 0, finite origin and
    // direction) skips a query silently; check here and count instead.
    let big = 1e30;
    let fin = all(abs(o) < vec3<f32>(big)) && all(abs(d) < vec3<f32>(big));
    return fin && tmin >= 0.0 && tmin <= tmax;
}

// Exact crossings (kind `mode`, within slack of hw_t, improving `best_in`) of the triangles around
// each vertex of triangle x, walked both ways through the edge-neighbour table (16 steps each):
// the owner of a ray through a shell vertex need not share an edge with the hardware's hit, and a
// ray-tracing hit reports one triangle per point (skipping past it skips its vertex fan too).
fn fan_search(r: Ray, x: u32, mode: u32, t_lo: f32, t_hi: f32, hw_t: f32, best_in: Best) -> Best {
    var best = best_in;
    let tx = tris[x];
    var gx = array<u32, 3>(tx.g0, tx.g1, tx.g2);
    for (var walk = 0u; walk < 6u; walk++) {
        let vi = walk % 3u;
        let v = gx[vi];
        // Edge vi = (g[vi], g[vi+1]) and edge vi+2 = (g[vi+2], g[vi]) both contain v.
        var out_edge = vi;
        if walk >= 3u {
            out_edge = (vi + 2u) % 3u;
        }
        var cur = x;
        for (var step = 0u; step < 16u; step++) {
            let nb = nbrs[4u * cur + out_edge];
            if nb >= tp.tri_count || nb == x {
                break;
            }
            let tn = tris[nb];
            let c = crossing(r, tn);
            if c.kind == mode && abs(c.t - hw_t) <= slack(hw_t) && better(best, c.t, tn.shell, mode, t_lo, t_hi) {
                best = Best(c.t, nb, tn.shell);
            }
            let tc = tris[cur];
            var gc = array<u32, 3>(tc.g0, tc.g1, tc.g2);
            // The far end of the edge just crossed, then nb's other edge at v.
            var w = gc[out_edge];
            if w == v {
                w = gc[(out_edge + 1u) % 3u];
            }
            var gn = array<u32, 3>(tn.g0, tn.g1, tn.g2);
            var next_edge = 3u;
            for (var j = 0u; j < 3u; j++) {
                let a = gn[j];
                let b = gn[(j + 1u) % 3u];
                if (a == v || b == v) && a != w && b != w {
                    next_edge = j;
                }
            }
            if next_edge == 3u {
                break;
            }
            cur = nb;
            out_edge = next_edge;
        }
    }
    return best;
}

// EXIT mode: the nearest exit crossing with t > t_lo, querying forward from the eye. ENTRY
// mode: the farthest entry crossing in [t_lo, t_hi), querying back from just past t_hi.
fn search(r: Ray, mode: u32, t_lo: f32, t_hi: f32) -> Best {
    var best = Best(INF, NONE, NONE);
    var hw = Best(INF, NONE, NONE);
    var o = r.o;
    var d = r.d;
    var tmin = max(t_lo - slack(t_lo), 0.0);
    var tmax = INF;
    var t_o = 0.0;
    if mode == KIND_ENTRY {
        best.t = -INF;
        hw.t = -INF;
        t_o = t_hi + slack(t_hi);
        o = r.o + r.d * t_o;
        d = -r.d;
        tmin = 0.0;
        // Bounded by the previous exit (less the slack) or by the eye.
        tmax = t_o - max(t_lo - slack(t_lo), 0.0);
    }
    if !valid_ray(o, d, tmin, tmax) {
        if tmin <= tmax {
            atomicAdd(&total[1], 1u);
        }
        return best;
    }
    // The guard below which a hardware-only exit counts as the previous exit found again.
    let guard = 2.5e-7 * max(abs(t_lo), 1.0);
    var rq: ray_query;
    rayQueryInitialize(&rq, tlas, RayDesc(RAY_FLAG_CULL_FRONT_FACING | RAY_FLAG_FORCE_NO_OPAQUE, 0xFFu, tmin, tmax, o, d));
    var done = false;
    for (var it = 0u; it < tp.max_iters; it++) {
        if !rayQueryProceed(&rq) {
            done = true;
            break;
        }
        let cand = rayQueryGetCandidateIntersection(&rq);
        if cand.kind != RAY_QUERY_INTERSECTION_TRIANGLE || cand.primitive_index >= tp.tri_count {
            continue;
        }
        let p = cand.primitive_index;
        // The candidate's ray parameter along r: the edge neighbours only decide who owns THIS
        // crossing, so their exact crossings count only near it (a sliver neighbour may be
        // crossed much farther on; confirming this candidate would then prune nearer ones).
        var hw_t = cand.t;
        if mode == KIND_ENTRY {
            hw_t = t_o - cand.t;
        }
        var improved = false;
        for (var j = 0u; j < 4u; j++) {
            var k = p;
            if j > 0u {
                k = nbrs[4u * p + j - 1u];
                if k >= tp.tri_count {
                    continue;
                }
            }
            let tri = tris[k];
            let c = crossing(r, tri);
            if c.kind == mode && abs(c.t - hw_t) <= slack(hw_t) && better(best, c.t, tri.shell, mode, t_lo, t_hi) {
                best = Best(c.t, k, tri.shell);
                improved = true;
            }
        }
        if improved {
            // Prunes candidates beyond this one's hardware distance.
            rayQueryConfirmIntersection(&rq);
            continue;
        }
        // No exact owner among the candidate and its edge neighbours. If its plane lies in the
        // range (not the previous exit found again) and beats the best so far, try its vertex
        // fans (the hardware may miss a vertex's owner), else remember it.
        let tri = tris[p];
        let pt = plane_t(r, tri);
        var in_range = pt >= t_lo && pt < t_hi;
        if mode == KIND_EXIT {
            in_range = pt > t_lo + guard;
        }
        if in_range && better(best, pt, tri.shell, mode, t_lo, INF) {
            let before = best.tri;
            best = fan_search(r, p, mode, t_lo, t_hi, hw_t, best);
            if best.tri != before {
                rayQueryConfirmIntersection(&rq);
                continue;
            }
        }
        if in_range && better(hw, pt, tri.shell, mode, t_lo, INF) {
            hw = Best(pt, p, tri.shell);
        }
    }
    if !done {
        rayQueryTerminate(&rq);
        atomicAdd(&total[1], 1u);
    }
    if hw.tri != NONE {
        // A hardware-only crossing wins only where it is clearly nearer (EXIT) / farther
        // (ENTRY) than the best exact one: the same crossing seen by both tests differs by ulps.
        let tol = 2.5e-7 * max(abs(hw.t), 1.0);
        if best.tri == NONE || (mode == KIND_EXIT && hw.t < best.t - tol) || (mode == KIND_ENTRY && hw.t > best.t + tol) {
            return hw;
        }
    }
    return best;
}

// Confirms that the eye is inside the cluster when the primary ray finds an exit with no entry
// before it: the hardware may miss the entry of a ray grazing a shell vertex or edge (where the
// exact test sees a touch). A second ray from the eye in a generic direction, without culling,
// must hit a back face (an exit) first.
fn eye_inside(r: Ray) -> bool {
    let d2 = normalize(r.u + 0.37 * r.v + 0.11 * r.d);
    if !valid_ray(r.o, d2, 0.0, INF) {
        atomicAdd(&total[1], 1u);
        return false;
    }
    var rq: ray_query;
    rayQueryInitialize(&rq, tlas, RayDesc(RAY_FLAG_FORCE_OPAQUE, 0xFFu, 0.0, INF, r.o, d2));
    // Opaque: no candidates come back; one call runs the whole traversal.
    for (var it = 0u; it < 4u; it++) {
        if !rayQueryProceed(&rq) {
            break;
        }
    }
    let h = rayQueryGetCommittedIntersection(&rq);
    return h.kind == RAY_QUERY_INTERSECTION_TRIANGLE && h.primitive_index < tp.tri_count && !h.front_face;
}

fn trace_pixel(pixel: u32, write: bool, base: u32, room: u32) -> u32 {
    let d = vec3<f32>(dirs[3u * pixel], dirs[3u * pixel + 1u], dirs[3u * pixel + 2u]);
    let r = make_ray(tp.eye, d);
    var t_prev = 0.0;
    var prev_exit = NONE;
    var n = 0u;
    for (var s = 0u; s < tp.max_segments; s++) {
        let ex = search(r, KIND_EXIT, t_prev, INF);
        if ex.tri == NONE {
            break;
        }
        let eps = 2.5e-7 * max(abs(ex.t), 1.0);
        var en = search(r, KIND_ENTRY, t_prev - eps, ex.t - eps);
        if en.tri == NONE && prev_exit != NONE {
            // The hardware can miss an entry face hinged on the previous exit face (a fold of the
            // shell at an edge the ray grazes, where it sees the ray on the culled face's side):
            // the exact test on that exit face's edge neighbours and vertex fans, near t_prev.
            en = fan_search(r, prev_exit, KIND_ENTRY, t_prev - eps, ex.t - eps, t_prev, Best(-INF, NONE, NONE));
        }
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
        // else: a touch, or no entry between two exits (a hole in the shell): lost.
        t_prev = ex.t;
        prev_exit = ex.tri;
    }
    return n;
}

@compute @workgroup_size(64)
fn count_segments(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let pixel = linear_workgroup(wg, nwg) * 64u + li;
    if pixel >= tp.pixel_count {
        return;
    }
    let n = trace_pixel(pixel, false, 0u, 0u);
    counts[pixel * tp.n_clusters + tp.cluster] = n;
    if n > 0u {
        atomicAdd(&total[0], n);
    }
}

@compute @workgroup_size(64)
fn write_segments(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let pixel = linear_workgroup(wg, nwg) * 64u + li;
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
