// Shell traversal as a compute-shader BVH walk (paper §III-B), the GPU twin of the CPU loop in
// crates/render/src/frame.rs: per pixel ray and per cluster, find the nearest EXIT crossing with
// t > t_prev, then the nearest ENTRY crossing in [t_prev, t_exit) (the "trace back"), emit a
// Segment, continue past the exit. One dispatch per cluster; two passes:
//   count_segments: counts[pixel * n_clusters + cluster] = segments of that ray in that cluster
//                   (and their sum into total[0]);
//   (host: exclusive scan of counts, which gives offsets in (pixel, cluster) order)
//   write_segments: writes them at offsets[pixel * n_clusters + cluster], in increasing t.
// (Both run as the one entry point traverse_segments, see there.)
// So the list comes out sorted by (pixel, cluster, t_in) with no sort.
//
// The crossing test is shellmarch_march::crossing in f32: ray-centric projection (Duff et al.'s
// basis), edge functions with the symbolic-perturbation tie rule (edge_pos) broken by global-id
// ranks. Edge signs are decided by COMPARING the two products instead of subtracting them, so a
// compiler's fused multiply-add cannot break the exact antisymmetry E(a,b) = −E(b,a) that makes
// neighbouring shell triangles agree on rays through their shared edge.
//
// Host twins: BvhNode, BvhTri in crates/shell-bvh/src/gpu.rs; TravParams in crates/gpu/src/traverse.rs.




// Push constants, 64 bytes.


@group(0) @binding(0) var<storage, read> nodes: array<BvhNode>;
@group(0) @binding(1) var<storage, read> tris: array<BvhTri>;
// One unit direction per pixel, 3 f32 each (the host's f64 RayGen::dir rounded to f32).
@group(0) @binding(2) var<storage, read> dirs: array<f32>;
// Count pass: counts. Write pass: exclusive offsets (pixel_count * n_clusters + 1 entries).
@group(0) @binding(3) var<storage, read_write> counts: array<u32>;
@group(0) @binding(4) var<storage, read_write> segments: array<Segment>;
@group(0) @binding(5) var<storage, read_write> total: array<atomic<u32>>;

var<immediate> tp: TravParams;

const STACK: u32 = 64u;
// Segment.face flag: the eye is inside the cluster; t_in = 0, rec/face are the exit's.



// EXIT mode: the nearest exit crossing with t > t_lo. ENTRY mode: the farthest entry crossing with
// t_lo <= t < t_hi. traverse_common.wgsl's exact walk.
fn walk(r: Ray, mode: u32, t_lo: f32, t_hi: f32) -> Best {
    return exact_walk(r, mode, t_lo, t_hi);
}

// Walks one ray through this dispatch's cluster; returns the number of segments. With `write`,
// stores them from `base` on, at most `room` of them.
fn trace_pixel(pixel: u32, write: bool, base: u32, room: u32) -> u32 {
    let d = vec3<f32>(dirs[3u * pixel], dirs[3u * pixel + 1u], dirs[3u * pixel + 2u]);
    let r = make_ray(tp.eye, d);
    var t_prev = 0.0;
    var n = 0u;
    for (var s = 0u; s < tp.max_segments; s++) {
        let ex = walk(r, KIND_EXIT, t_prev, INF);
        if ex.tri == 0xffffffffu {
            break;
        }
        // Crossings at one point (a ray through a shell vertex or edge where the shell touches
        // itself) get t values from different triangles that differ by a few ulps: an entry
        // within eps of this exit is a zero-length touch, never a segment's start; one within
        // eps before the previous exit still counts (the CPU rule, eps 2-4 f32 ulps of t: segments
        // shorter than that are dropped).
        let eps = 2.5e-7 * max(abs(ex.t), 1.0);
        let en = walk(r, KIND_ENTRY, t_prev - eps, ex.t - eps);
        if en.tri != 0xffffffffu {
            if write && n < room && base + n < tp.capacity {
                let tri = tris[en.tri];
                let t_in = min(max(en.t, t_prev), ex.t);
                segments[base + n] = Segment(pixel, tp.cluster, tri.rec, tri.face, t_in, ex.t, 0u, 0u);
            }
            n += 1u;
        } else if t_prev == 0.0 {
            // No entry before the first exit: unless that is a touch, the eye is inside the
            // cluster. Emit a segment from t = 0 flagged EYE_INSIDE, carrying the EXIT triangle's
            // element and face, from which the marcher locates the eye's element (as the CPU's
            // locate_origin walks back from the exit).
            let touch = walk(r, KIND_ENTRY, ex.t - eps, ex.t + eps);
            if touch.tri == 0xffffffffu {
                if write && n < room && base + n < tp.capacity {
                    let tri = tris[ex.tri];
                    segments[base + n] = Segment(pixel, tp.cluster, tri.rec, EYE_INSIDE | tri.face, 0.0, ex.t, 0u, 0u);
                }
                n += 1u;
            }
        }
        // else: a touch, or no entry between two exits (a hole in the shell): lost.
        t_prev = ex.t;
    }
    return n;
}

// One pass for one pixel: count (counts[slot] = n, total[0] += n) or write (at the scanned
// offset; total[1] counts slots where the write pass found a different number of segments than
// the count pass: the two passes must compute bit for bit the same walk).
fn pass_pixel(pixel: u32, write: bool) {
    let slot = slot_of(pixel);
    if !write {
        let n = trace_pixel(pixel, false, 0u, 0u);
        counts[slot] = n;
        if n > 0u {
            atomicAdd(&total[0], n);
        }
        return;
    }
    let base = counts[slot];
    let room = counts[slot + 1u] - base;
    if room == 0u {
        return;
    }
    let n = trace_pixel(pixel, true, base, room);
    if n != room {
        atomicAdd(&total[1], 1u);
    }
}

// Both passes through ONE entry point (the write pass has tp.capacity > 0): the same machine code
// computes the count and the segments. With two entry points a compiler may round them
// differently (fused multiply-adds contracted in one and not the other), and a ray decided
// differently in the two passes gets its segments shifted or dropped; count_segments and
// write_segments remain for A/B runs (SHELLMARCH_TRAVERSE_SPLIT=1).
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
    let pixel = linear_workgroup(wg, nwg) * 64u + li;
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
    let pixel = linear_workgroup(wg, nwg) * 64u + li;
    if pixel >= tp.pixel_count {
        return;
    }
    pass_pixel(pixel, true);
}
