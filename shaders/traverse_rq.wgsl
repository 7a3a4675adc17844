// Shell traversal with RAY QUERIES in a compute shader (paper §III-B, the two-ray scheme), the
// twin of shaders/traverse_rt.wgsl (ray-tracing pipeline) and shaders/traverse_bvh.wgsl (BVH
// walk): per pixel ray and per cluster (one TLAS per cluster, bound per dispatch, so a query only
// ever sees that cluster's shell: the backward ray cannot find a coincident seam face of a
// neighbour), the nearest EXIT crossing with t > t_prev is found by a query from the eye with
// RAY_FLAG_CULL_FRONT_FACING (only exit faces remain), the farthest ENTRY crossing in
// [t_prev - eps, t_exit - eps) by a query BACK from just past the exit toward the eye, again
// culling front faces (only entry faces remain), bounded by the previous exit or the eye.
//
// Exact decisions: queries use RAY_FLAG_FORCE_NO_OPAQUE, so every hardware triangle hit comes
// back to the shader as a candidate, and each is only a hint: the exact walk of
// traverse_common.wgsl over the window between the search's start and the candidate (plus
// slack) decides, with the exact crossing test (shellmarch_march::crossing in f32 with global-id
// ranks) on whichever triangle owns the crossing; the first candidate whose window holds an
// exact crossing ends the query. A failed entry search walks the whole window exactly (a fold of
// the shell at a grazed edge, where the hardware sees the ray on the culled face's side). (Until
// then candidates were re-decided on their edge neighbours and vertex fans, with the flaw that
// lost whole segments in the RT pipeline on the 10 M lander.)
//
// Passes, the per-pixel loop and the segment rule are traverse_common.wgsl's (`pass_pixel`,
// `trace_pixel`), as for the walk. total[1] counts queries whose ray naga's initialization
// guard would have rejected, and candidate loops cut off by tp.max_iters (both must stay 0).
//
// Host twins: BvhTri in crates/shell-bvh/src/gpu.rs, TravParams in crates/gpu/src/shell.rs;
// the host side in crates/gpu/src/traverse_rq.rs.

enable wgpu_ray_query;

@group(0) @binding(0) var tlas: acceleration_structure;
@group(0) @binding(1) var<storage, read> tris: array<BvhTri>;
// The cluster's flat shell BVH, for the exact walk that confirms each candidate.
@group(0) @binding(2) var<storage, read> nodes: array<BvhNode>;
// The frame's pixel rule (shared.wgsl's pixel_dir).
@group(0) @binding(3) var<storage, read> camera: RayCamera;
@group(0) @binding(4) var<storage, read_write> counts: array<u32>;
@group(0) @binding(5) var<storage, read_write> segments: array<Segment>;
@group(0) @binding(6) var<storage, read_write> total: array<atomic<u32>>;
// The count pass's kept segments and per slot the index of its first one (traverse_common.wgsl).
@group(0) @binding(7) var<storage, read_write> hits: array<Segment>;
@group(0) @binding(8) var<storage, read_write> hit_at: array<u32>;

var<immediate> tp: TravParams;

const HW_HINTS: bool = true;
const TOTAL_MISMATCH: u32 = 14u;
const TOTAL_HITS: u32 = 15u;

fn diag(event: u32) {}
fn count_begin(pixel: u32) {}
fn count_end(slot: u32) {}


fn valid_ray(o: vec3<f32>, d: vec3<f32>, tmin: f32, tmax: f32) -> bool {
    // naga's ray-query initialization guard (tmin <= tmax, tmin >= 0, finite origin and
    // direction) skips a query silently; check here and count instead.
    let big = 1e30;
    let fin = all(abs(o) < vec3<f32>(big)) && all(abs(d) < vec3<f32>(big));
    return fin && tmin >= 0.0 && tmin <= tmax;
}


// EXIT mode: the nearest exit crossing with t > t_lo, querying forward from the eye. ENTRY
// mode: the farthest entry crossing in [t_lo, t_hi), querying back from just past t_hi.
fn search(r: Ray, mode: u32, t_lo: f32, t_hi: f32, whole: bool) -> Best {
    var best = Best(INF, NONE, NONE);
    if mode == KIND_ENTRY {
        best.t = -INF;
    }
    let w = hint_ray(r, mode, t_lo, t_hi);
    // The exact walk over the whole window: asked for, or the rescue after the candidates ran
    // out with a far hint skipped (hint_window's reason). One exact_walk call site below.
    var wide = whole;
    var far_skip = false;
    var rq: ray_query;
    var done = true;
    var found = false;
    if !wide {
        if !valid_ray(w.o, w.d, w.tmin, w.tmax) {
            if w.tmin <= w.tmax {
                atomicAdd(&total[1], 1u);
            }
            return best;
        }
        rayQueryInitialize(&rq, tlas, RayDesc(RAY_FLAG_CULL_FRONT_FACING | RAY_FLAG_FORCE_NO_OPAQUE, 0xFFu, w.tmin, w.tmax, w.o, w.d));
        done = false;
    }
    for (var it = 0u; it <= tp.max_iters; it++) {
        var lo = t_lo;
        var hi = t_hi;
        var hw_t = 0.0;
        if !wide {
            if it == tp.max_iters {
                break;
            }
            if !rayQueryProceed(&rq) {
                done = true;
                if !far_skip {
                    break;
                }
                wide = true;
            } else {
                let cand = rayQueryGetCandidateIntersection(&rq);
                if cand.kind != RAY_QUERY_INTERSECTION_TRIANGLE || cand.primitive_index >= tp.tri_count {
                    continue;
                }
                // The candidate only says where to look (hint_window): the exact walk there
                // finds the nearest exit (farthest entry), which is then the answer; a candidate
                // with none is skipped.
                let win = hint_window(mode, w, cand.t, t_lo, t_hi);
                lo = win.x;
                hi = win.y;
                hw_t = win.z;
            }
        }
        let b = exact_walk(r, mode, lo, hi);
        if b.tri != NONE {
            best = b;
            found = true;
            break;
        }
        if wide {
            break;
        }
        far_skip = far_skip || far_hint(mode, hw_t, t_lo, t_hi);
    }
    if !done {
        rayQueryTerminate(&rq);
        if !found {
            atomicAdd(&total[1], 1u);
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

// Both passes through one entry point (the write pass has tp.capacity > 0), as the walk's;
// count_segments and write_segments remain for A/B runs (TraversalOptions::split_passes).
@compute @workgroup_size(64)
fn traverse_segments(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let pixel = dispatch_pixel(linear_workgroup(wg, nwg) * 64u + li);
    if pixel >= tp.pixel_count {
        return;
    }
    pass_pixel(pixel, tp.capacity != 0u);
}

@compute @workgroup_size(64)
fn count_segments(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let pixel = dispatch_pixel(linear_workgroup(wg, nwg) * 64u + li);
    if pixel >= tp.pixel_count {
        return;
    }
    pass_pixel(pixel, false);
}

@compute @workgroup_size(64)
fn write_segments(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let pixel = dispatch_pixel(linear_workgroup(wg, nwg) * 64u + li);
    if pixel >= tp.pixel_count {
        return;
    }
    pass_pixel(pixel, true);
}
