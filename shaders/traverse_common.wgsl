// Included in front of every `traverse_*.wgsl` shader (after shared.wgsl) by crates/gpu/build.rs:
// what the compute-BVH walk, the ray-tracing pipeline and ray queries share — the BVH node and
// triangle layouts, the push constants, the ray-centric frame, the exact crossing test, the
// exact BVH walk (`exact_walk`), and the per-pixel loop and passes (`trace_pixel`,
// `pass_pixel`, at the end).
//
// Every shader declares the bindings `nodes`, `tris`, `camera` (RayCamera), `counts`,
// `segments`, `total`, `hits`, `hit_at` and the push constants `tp`, and defines what differs:
//   search(r, mode, t_lo, t_hi, whole) -> Best   the exit / entry search (exact walk, or
//                                         hardware hits confirmed by the exact walk; whole: the
//                                         exact walk over the whole window);
//   eye_inside(r) -> bool                 confirms an entry-less first exit as the eye inside;
//   HW_HINTS                              whether `search` can miss an entry (then a failed
//                                         entry search after an exit walks the window exactly);
//   diag(event), count_begin(pixel), count_end(slot)   diagnostics (traverse_rt.wgsl only);
//   TOTAL_MISMATCH, TOTAL_HITS            its words of `total` for pass mismatches and the
//                                         hit-list cursor.

struct BvhNode {
    lo: vec3<f32>,
    // Triangles in this leaf; 0 for an inner node.
    count: u32,
    hi: vec3<f32>,
    // Inner: left child (right = first + 1). Leaf: first triangle.
    first: u32,
}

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
    // Slot order of counts/offsets: 0 = (pixel, cluster), pixel-major; 1 = (cluster, pixel),
    // cluster-major (the device frame: each cluster's segments contiguous, by pixel).
    slot_layout: u32,
    // The pixels this dispatch traces: rect_width = 0 for all of them, else the rectangle of
    // rect_width × rect_height pixels from (rect_x0, rect_y0) (the cluster's projected box),
    // one invocation each.
    rect_x0y0: u32,
    rect_width: u32,
    rect_height: u32,
}

// The pixel of invocation `local` (or NONE past the dispatch's pixels).
fn dispatch_pixel(local: u32) -> u32 {
    if tp.rect_width == 0u {
        return select(0xffffffffu, local, local < tp.pixel_count);
    }
    if local >= tp.rect_width * tp.rect_height {
        return 0xffffffffu;
    }
    let x = (tp.rect_x0y0 & 0xffffu) + local % tp.rect_width;
    let y = (tp.rect_x0y0 >> 16u) + local / tp.rect_width;
    return y * tp.width + x;
}

// The counts/offsets slot of (pixel, this dispatch's cluster) in the layout tp.slot_layout.
fn slot_of(pixel: u32) -> u32 {
    if tp.slot_layout == 1u {
        return tp.cluster * tp.pixel_count + pixel;
    }
    return pixel * tp.n_clusters + tp.cluster;
}

const INF: f32 = 3.0e38;
// KIND_NONE / KIND_EXIT / KIND_ENTRY (a search's result), EYE_INSIDE and NONE (no triangle) come
// from the generated prelude (`consts`).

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

struct Best {
    t: f32,
    // Leaf-order index of the triangle, or NONE.
    tri: u32,
    shell: u32,
}

// The f32 slack of a ray parameter: relative 1e-5 plus the absolute box padding.
fn slack(t: f32) -> f32 {
    return abs(t) * 1e-5 + tp.ray_pad;
}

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

// The exact walk over the cluster's flat shell BVH (`nodes`, `tris`, declared by each shader):
// EXIT mode, the nearest exit crossing with t_lo < t <= t_hi; ENTRY mode, the farthest entry
// crossing with t_lo <= t < t_hi. Ties go to the smaller shell index. Ordered stack walk (nearer
// child first for EXIT, farther first for ENTRY), boxes and t bounds padded by `slack`, at most
// node_count pops. The compute walk is this alone; the ray-tracing pipeline and ray queries call
// it on the window a hardware hit stands for.
fn exact_walk(r: Ray, mode: u32, t_lo: f32, t_hi: f32) -> Best {
    var best = Best(INF, NONE, NONE);
    if mode == KIND_ENTRY {
        best.t = -INF;
    }
    if tp.node_count == 0u {
        return best;
    }
    var stack_node: array<u32, 64>;
    var stack_t: array<f32, 64>;
    var sp = 0u;
    let box_lo = t_lo - slack(t_lo);
    let root = slab(r, nodes[0], box_lo, t_hi + slack(t_hi));
    if root < INF {
        stack_node[0] = 0u;
        stack_t[0] = root;
        sp = 1u;
    }
    for (var it = 0u; it < tp.node_count; it++) {
        if sp == 0u {
            break;
        }
        sp -= 1u;
        let ni = stack_node[sp];
        var hi = t_hi;
        var lo = box_lo;
        if mode == KIND_EXIT {
            hi = min(best.t, t_hi);
        } else if best.tri != NONE {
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
                    if c.t > t_lo && c.t <= t_hi && (c.t < best.t || (c.t == best.t && tri.shell < best.shell)) {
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
        if tfirst < INF && sp < 64u {
            stack_node[sp] = first;
            stack_t[sp] = tfirst;
            sp += 1u;
        }
        if tsecond < INF && sp < 64u {
            stack_node[sp] = second;
            stack_t[sp] = tsecond;
            sp += 1u;
        }
    }
    return best;
}


// ---- The per-pixel loop and the two passes, shared by the three traversals.

// Diagnostic events DIAG_* (the prelude, `consts::diag`), counted by traverse_rt.wgsl, whose
// `diag` sets bit b of a slot's flags and counter total[2 + b]; a no-op elsewhere.

// Whether a skipped hardware hit at hw_t lies away from where its search starts (for exits past
// t_lo + slack, for entries before t_hi − slack): not the previous exit (entry) found again, but
// a crossing the exact test placed outside the hit's window or rejected.
fn far_hint(mode: u32, hw_t: f32, t_lo: f32, t_hi: f32) -> bool {
    if mode == KIND_EXIT {
        return hw_t > t_lo + slack(t_lo);
    }
    return hw_t < t_hi - slack(t_hi);
}

// The hardware ray of a hinted search (ray queries, RT pipeline). EXIT: forward from the eye over
// [t_lo − slack, ∞). ENTRY: backward from just past t_hi (t_o = t_hi + slack), bounded by the
// previous exit (less the slack) or by the eye.
struct HintRay {
    o: vec3<f32>,
    d: vec3<f32>,
    tmin: f32,
    tmax: f32,
    t_o: f32,
}

fn hint_ray(r: Ray, mode: u32, t_lo: f32, t_hi: f32) -> HintRay {
    let lo = max(t_lo - slack(t_lo), 0.0);
    if mode == KIND_ENTRY {
        let t_o = t_hi + slack(t_hi);
        return HintRay(r.o + r.d * t_o, -r.d, 0.0, t_o - lo, t_o);
    }
    return HintRay(r.o, r.d, lo, INF, 0.0);
}

// The exact walk's window for a hardware hit at distance h_t along hint ray w: EXIT from t_lo to
// the hit (plus slack), ENTRY from the hit (less slack) to t_hi; z is the hit's t along r. The
// hit only says where to look: the exact walk over that window decides. When every hit was
// skipped and one of them was a far hint, the search walks the whole window [t_lo, t_hi]
// instead (its "wide rescue"): at a grazing crossing the hardware's t and the exact t differ by
// about an ulp over the cosine of the angle between ray and face, which can exceed the slack (on
// lavapipe, 4.8e-4 at t = 37, 1.3e-5 relative), so the exact crossing lies outside the hit's
// window, the hit is skipped, and the hardware finds nothing further. Searches that accept a hit
// (nearly all) never walk the whole window.
fn hint_window(mode: u32, w: HintRay, h_t: f32, t_lo: f32, t_hi: f32) -> vec3<f32> {
    if mode == KIND_ENTRY {
        let t = w.t_o - h_t;
        return vec3<f32>(max(t_lo, t - slack(t)), t_hi, t);
    }
    return vec3<f32>(t_lo, h_t + slack(h_t), h_t);
}

// Segments one invocation keeps from its count pass for the write pass (a slot with more is
// walked again by the write pass).
const KEEP: u32 = 8u;
// tp.pad0 bit OPT_REWALK (the prelude): keep nothing, the write pass walks every ray again (A/B
// runs; bits 0 and 1 are traverse_rt.wgsl's diagnostics).
var<private> kept: array<Segment, KEEP>;

// Segment n of this ray: written at base + n (write pass; at most `room`, never past
// tp.capacity), or kept (count pass; the first KEEP).
fn emit(write: bool, n: u32, base: u32, room: u32, s: Segment) {
    if write {
        if n < room && base + n < tp.capacity {
            segments[base + n] = s;
        }
    } else if n < KEEP {
        kept[n] = s;
    }
}

// The searches of trace_pixel, one per iteration of its loop.
// The nearest exit past the previous one.
const STEP_EXIT: u32 = 0u;
// The farthest entry before that exit.
const STEP_ENTRY: u32 = 1u;
// The same window again with the exact walk (after a hardware entry search found nothing).
const STEP_FAN: u32 = 2u;
// A touch at the first exit (no entry before it).
const STEP_TOUCH: u32 = 3u;

// Shell traversal of one pixel ray through this dispatch's cluster (paper §III-B, the GPU twin
// of the CPU traversal in crates/shell-bvh/src/traverse.rs): the nearest EXIT crossing with
// t > t_prev, then the farthest ENTRY crossing in [t_prev − eps, t_exit − eps) (the "trace
// back"), one segment, on past the exit. Returns the number of segments (see `emit`).
//
// Written as a loop with ONE `search` call and ONE `emit` (each iteration runs the search of
// `step`): compilers that inline every call (lavapipe's RT pipelines, where each inlined copy of
// the search and its exact walk multiplied the JIT time) compile the search once.
fn trace_pixel(pixel: u32, write: bool, base: u32, room: u32) -> u32 {
    let r = make_ray(tp.eye, pixel_dir(camera, pixel));
    var t_prev = 0.0;
    var prev_exit = NONE;
    var n = 0u;
    var exits = 0u;
    var ex = Best(INF, NONE, NONE);
    var eps = 0.0;
    var step = STEP_EXIT;
    // At most 3 searches per exit (exit, entry, then fan or touch).
    let bound = select(4u * tp.max_segments + 4u, 0xffffffffu, tp.max_segments > 0x3fffffffu);
    for (var k = 0u; k < bound; k++) {
        var mode = KIND_ENTRY;
        var lo = t_prev - eps;
        var hi = ex.t - eps;
        if step == STEP_EXIT {
            if exits >= tp.max_segments {
                break;
            }
            mode = KIND_EXIT;
            lo = t_prev;
            hi = INF;
        } else if step == STEP_TOUCH {
            lo = ex.t - eps;
            hi = ex.t + eps;
        }
        let b = search(r, mode, lo, hi, step == STEP_FAN);
        if step == STEP_EXIT {
            if b.tri == NONE {
                break;
            }
            ex = b;
            exits += 1u;
            // Crossings at one point (a ray through a shell vertex or edge where the shell
            // touches itself) get t values from different triangles that differ by a few ulps:
            // an entry within eps of this exit is a zero-length touch, never a segment's start;
            // one within eps before the previous exit still counts (the CPU rule, eps 2-4 f32
            // ulps of t: segments shorter than that are dropped).
            eps = 2.5e-7 * max(abs(ex.t), 1.0);
            step = STEP_ENTRY;
            continue;
        }
        // Past the exit's entry (or its absence): the segment to emit, if any.
        var seg = Segment(pixel, tp.cluster, 0u, 0u, 0.0, ex.t, 0u, 0u);
        var has_seg = false;
        if step == STEP_TOUCH {
            if b.tri == NONE && eye_inside(r) {
                // No entry before the first exit and no touch: the eye is inside the cluster.
                // A segment from t = 0 flagged EYE_INSIDE, carrying the EXIT triangle's element
                // and face, from which the marcher locates the eye's element (as the CPU's
                // locate_origin walks back from the exit).
                let tri = tris[ex.tri];
                seg.rec = tri.rec;
                seg.face = EYE_INSIDE | tri.face;
                has_seg = true;
                diag(DIAG_EYE_INSIDE);
            } else if b.tri == NONE {
                // Neither an entry, nor a touch, nor the eye inside: lost.
                diag(DIAG_DROPPED_FIRST);
            }
            // else: a zero-length touch, not a segment.
        } else if b.tri != NONE {
            if step == STEP_FAN {
                diag(DIAG_FAN_RESCUE);
            }
            let tri = tris[b.tri];
            seg.rec = tri.rec;
            seg.face = tri.face;
            seg.t_in = min(max(b.t, t_prev), ex.t);
            has_seg = true;
        } else if HW_HINTS && step == STEP_ENTRY && prev_exit != NONE {
            // The hardware can miss an entry face hinged on the previous exit face (a fold of the
            // shell at an edge the ray grazes, where it sees the ray on the culled face's side):
            // the exact walk over the whole window.
            step = STEP_FAN;
            continue;
        } else if t_prev == 0.0 {
            // No entry before the first exit: unless that is a touch, the eye is inside.
            step = STEP_TOUCH;
            continue;
        } else {
            // No entry between two exits (a hole in the shell, or a missed entry): lost.
            diag(DIAG_DROPPED_EXIT);
        }
        if has_seg {
            emit(write, n, base, room, seg);
            n += 1u;
        }
        t_prev = ex.t;
        prev_exit = ex.tri;
        step = STEP_EXIT;
    }
    return n;
}

// One pass for one pixel, one walk per ray and cluster:
//   count (write = false): counts[slot] = n, total[0] += n; a ray with at most KEEP segments
//     stores them in `hits` (a list in no particular order: a cursor in total[TOTAL_HITS], at
//     most arrayLength(&hits)) and its first index in hit_at[slot], else hit_at[slot] = NONE;
//   write: at the scanned offset counts[slot], the kept segments copied from `hits`, or for
//     hit_at[slot] = NONE the walk again (total[TOTAL_MISMATCH] counts slots where it found a
//     different number of segments than the count pass: the two must compute bit for bit the
//     same walk).
// So the segment list comes out in slot order and, per slot, in increasing t, whatever order
// the count pass appended to `hits` in.
fn pass_pixel(pixel: u32, write: bool) {
    let slot = slot_of(pixel);
    if !write {
        count_begin(pixel);
        let n = trace_pixel(pixel, false, 0u, 0u);
        counts[slot] = n;
        count_end(slot);
        if n == 0u {
            return;
        }
        atomicAdd(&total[0], n);
        var at = NONE;
        if n <= KEEP && (tp.pad0 & OPT_REWALK) == 0u {
            let b = atomicAdd(&total[TOTAL_HITS], n);
            if b <= arrayLength(&hits) && n <= arrayLength(&hits) - b {
                for (var k = 0u; k < n; k++) {
                    hits[b + k] = kept[k];
                }
                at = b;
            }
        }
        hit_at[slot] = at;
        return;
    }
    let base = counts[slot];
    let room = counts[slot + 1u] - base;
    if room == 0u {
        return;
    }
    let at = hit_at[slot];
    if at != NONE {
        for (var k = 0u; k < room; k++) {
            if base + k < tp.capacity {
                segments[base + k] = hits[at + k];
            }
        }
        return;
    }
    let n = trace_pixel(pixel, true, base, room);
    if n != room {
        atomicAdd(&total[TOTAL_MISMATCH], 1u);
    }
}
