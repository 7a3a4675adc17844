// Shell traversal as a compute-shader BVH walk (paper §III-B), the GPU twin of the CPU loop in
// crates/render/src/frame.rs: per pixel ray and per cluster, find the nearest EXIT crossing with
// t > t_prev, then the nearest ENTRY crossing in [t_prev, t_exit) (the "trace back"), emit a
// Segment, continue past the exit. One dispatch per cluster; two passes:
//   count_segments: counts[pixel * n_clusters + cluster] = segments of that ray in that cluster
//                   (and their sum into total[0]);
//   (host: exclusive scan of counts, which gives offsets in (pixel, cluster) order)
//   write_segments: writes them at offsets[pixel * n_clusters + cluster], in increasing t.
// So the list comes out sorted by (pixel, cluster, t_in) with no sort.
//
// The crossing test is shellmarch_march::crossing in f32: ray-centric projection (Duff et al.'s
// basis), edge functions with the symbolic-perturbation tie rule (edge_pos) broken by global-id
// ranks. Edge signs are decided by COMPARING the two products instead of subtracting them, so a
// compiler's fused multiply-add cannot break the exact antisymmetry E(a,b) = −E(b,a) that makes
// neighbouring shell triangles agree on rays through their shared edge.
//
// Host twins: BvhNode, BvhTri in crates/shell-bvh/src/gpu.rs; TravParams in crates/gpu/src/traverse.rs.

struct BvhNode {
    lo: vec3<f32>,
    // Triangles in this leaf; 0 for an inner node.
    count: u32,
    hi: vec3<f32>,
    // Inner: left child (right = first + 1). Leaf: first triangle.
    first: u32,
}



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



// Slab test against a padded box: the entry distance, or INF when the box is missed or lies
// wholly outside [lo, hi].
fn slab(r: Ray, n: BvhNode, lo: f32, hi: f32) -> f32 {
    let t0 = (n.lo - vec3<f32>(tp.ray_pad) - r.o) * r.inv;
    let t1 = (n.hi + vec3<f32>(tp.ray_pad) - r.o) * r.inv;
    let tn = min(t0, t1);
    let tf = max(t0, t1);
    let a = max(tn.x, max(tn.y, tn.z));
    let b = min(tf.x, min(tf.y, tf.z));
    if b >= a && b >= lo && a <= hi {
        return a;
    }
    return INF;
}

struct Best {
    t: f32,
    // Leaf-order index of the triangle, or 0xffffffff.
    tri: u32,
    shell: u32,
}

fn slack(t: f32) -> f32 {
    return abs(t) * 1e-5 + tp.ray_pad;
}

// EXIT mode: the nearest exit crossing with t > t_lo. ENTRY mode: the farthest entry crossing with
// t_lo <= t < t_hi. Ties go to the smaller shell index. Ordered stack walk, bounded.
fn walk(r: Ray, mode: u32, t_lo: f32, t_hi: f32) -> Best {
    var best = Best(INF, 0xffffffffu, 0xffffffffu);
    if mode == KIND_ENTRY {
        best.t = -INF;
    }
    if tp.node_count == 0u {
        return best;
    }
    var stack_node: array<u32, STACK>;
    var stack_t: array<f32, STACK>;
    var sp = 0u;
    let box_lo = t_lo - slack(t_lo);
    let root = slab(r, nodes[0], box_lo, t_hi + slack(t_hi));
    if root < INF {
        stack_node[0] = 0u;
        stack_t[0] = root;
        sp = 1u;
    }
    for (var it = 0u; it < tp.max_iters; it++) {
        if sp == 0u {
            break;
        }
        sp -= 1u;
        let ni = stack_node[sp];
        // Bound on the box entry: past the best exit (EXIT) or past t_hi (ENTRY).
        var hi = t_hi;
        var lo = box_lo;
        if mode == KIND_EXIT {
            hi = best.t;
        } else if best.tri != 0xffffffffu {
            lo = best.t - slack(best.t);
        }
        let hi_pad = hi + slack(hi);
        if stack_t[sp] > hi_pad {
            continue;
        }
        let n = nodes[ni];
        if n.count > 0u {
            let end = min(n.first + n.count, tp.tri_count);
            for (var k = n.first; k < end; k++) {
                let tri = tris[k];
                let c = crossing(r, tri);
                if c.kind != mode {
                    continue;
                }
                if mode == KIND_EXIT {
                    if c.t > t_lo && (c.t < best.t || (c.t == best.t && tri.shell < best.shell)) {
                        best = Best(c.t, k, tri.shell);
                    }
                } else {
                    if c.t >= t_lo && c.t < t_hi && (c.t > best.t || (c.t == best.t && tri.shell < best.shell)) {
                        best = Best(c.t, k, tri.shell);
                    }
                }
            }
            continue;
        }
        let l = n.first;
        let tl = slab(r, nodes[l], lo, hi_pad);
        let tr = slab(r, nodes[l + 1u], lo, hi_pad);
        // Push the farther first so the nearer pops first (EXIT); the reverse for ENTRY, which
        // looks for the farthest crossing.
        var first = l;
        var tfirst = tl;
        var second = l + 1u;
        var tsecond = tr;
        let swap = select((tl < tr), (tl > tr), mode == KIND_ENTRY);
        if swap {
            first = l + 1u;
            tfirst = tr;
            second = l;
            tsecond = tl;
        }
        if tfirst < INF && sp < STACK {
            stack_node[sp] = first;
            stack_t[sp] = tfirst;
            sp += 1u;
        }
        if tsecond < INF && sp < STACK {
            stack_node[sp] = second;
            stack_t[sp] = tsecond;
            sp += 1u;
        }
    }
    return best;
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
