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
// a segment that way), then on the triangles around its vertices (fan walks through the same
// table). A hit whose triangles the exact test all reject is skipped when its plane t is outside
// the wanted range (e.g. the previous exit found again), and accepted as is otherwise: counts then
// follow the hardware, rec/face may differ from the compute walk. A failed entry search also tries
// the fans of the previous exit face (a fold of the shell at a grazed edge, where the hardware
// sees the ray on the culled face's side).
//
// Two passes as the walk: count_rg writes counts[pixel * n_clusters + cluster] (+ total[0]);
// the host scans; write_rg stores the segments at the offsets, in increasing t. total[1] counts
// traces that naga's argument guard skipped (must stay 0).
//
// Diagnostics (count pass only, so every event is counted once): total[2..16] are event counters
// (DIAG_* below: searches that gave up at max_iters, exits dropped with no entry, hits accepted
// without an exact owner, ...), and total[16 + pixel * n_clusters + cluster] ORs the DIAG bits of
// that (pixel, cluster) when tp.pad0 != 0 (the host allocates them only then). The host (crates/gpu/src/traverse_rt.rs, RtDiag) reads them back; dropped
// exits and give-ups are reported as lost segments.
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

// Diagnostic events: bit b of a slot's flags, counter total[2 + b].
// An exit search that ended at max_iters (hardware hits skipped, none accepted).
const DIAG_EXIT_GAVE_UP: u32 = 0u;
// An entry search that ended at max_iters.
const DIAG_ENTRY_GAVE_UP: u32 = 1u;
// An exit after the first with no entry between it and the previous exit: dropped (lost).
const DIAG_DROPPED_EXIT: u32 = 2u;
// A first exit with no entry, no touch, and eye_inside false: dropped (lost).
const DIAG_DROPPED_FIRST: u32 = 3u;
// A hardware hit accepted without an exact owner (plane t of the hit).
const DIAG_AS_IS: u32 = 4u;
// An entry found only by the fans of the previous exit.
const DIAG_FAN_RESCUE: u32 = 5u;
// A skip (tmin = next_up(t)) after which the hardware reported the SAME primitive again.
const DIAG_SAME_AGAIN: u32 = 6u;
// A skip after which the hardware reported a hit at t below the new tmin.
const DIAG_BELOW_TMIN: u32 = 7u;
// An exit search that broke on tmin > tmax or a miss after at least one skip.
const DIAG_SKIPPED_TO_MISS: u32 = 8u;
// A first exit with no entry taken as eye inside.
const DIAG_EYE_INSIDE: u32 = 9u;
// An exit search that met two exact entries (after the previous exit) before any exit: an exit
// between them was missed (lost).
const DIAG_MISSED_EXIT: u32 = 10u;
// A hit skipped because its exact owner is a crossing of the other kind (uncull traces).
const DIAG_OTHER_KIND: u32 = 11u;
const DIAG_BASE: u32 = 16u;

// tp.pad0 bits: per-slot diagnostic flags (and the trace log); uncull traces (experimental).
const OPT_DIAG: u32 = 1u;
const OPT_UNCULL: u32 = 2u;

// Set by count_rg: diagnostics are counted in the count pass only.
var<private> diag_on: bool;
// This (pixel, cluster)'s DIAG bits.
var<private> diag_bits: u32;

// Trace log of one pixel (tp.pad1 = pixel + 1, per-slot flags on): after the flags, a counter
// and LOG_CAP entries of 8 words: (cluster, code, tmin, tmax, t, prim, kind, iteration) with code
// = mode for a hardware trace (t, prim, kind: its hit), 16 + mode for the search's result (t,
// prim: the accepted crossing and triangle, NONE if none), floats as bits.
const LOG_CAP: u32 = 4096u;
var<private> log_on: bool;

fn log_event(code: u32, tmin: f32, tmax: f32, t: f32, prim: u32, kind: u32, it: u32) {
    if !log_on {
        return;
    }
    let base = DIAG_BASE + tp.pixel_count * tp.n_clusters + 1u;
    let k = atomicAdd(&total[base], 1u);
    if k < LOG_CAP {
        let at = base + 1u + 8u * k;
        atomicStore(&total[at], tp.cluster);
        atomicStore(&total[at + 1u], code);
        atomicStore(&total[at + 2u], bitcast<u32>(tmin));
        atomicStore(&total[at + 3u], bitcast<u32>(tmax));
        atomicStore(&total[at + 4u], bitcast<u32>(t));
        atomicStore(&total[at + 5u], prim);
        atomicStore(&total[at + 6u], kind);
        atomicStore(&total[at + 7u], it);
    }
}

fn diag(event: u32) {
    if diag_on {
        diag_bits |= 1u << event;
        atomicAdd(&total[2u + event], 1u);
    }
}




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
    var last_prim = NONE;
    var gave_up = true;
    // Traces cull front faces, unless OPT_UNCULL (experimental, for A/B runs: no culling, the
    // exact test decides the kind, in case the hardware's facing of a grazing triangle disagrees
    // with it; other-kind hits are skipped, two entries in a row count as a missed exit).
    let cull = (tp.pad0 & OPT_UNCULL) == 0u;
    var other_mode = KIND_EXIT;
    if mode == KIND_EXIT {
        other_mode = KIND_ENTRY;
    }
    // Exact entries met by an exit search after the previous exit (2: an exit was missed).
    var entries = 0u;
    var entry_t = 0.0;
    for (var it = 0u; it < tp.max_iters; it++) {
        if tmin > tmax {
            gave_up = false;
            break;
        }
        var h: HitPayload;
        if cull {
            h = trace_hw(o, d, tmin, tmax);
        } else {
            h = trace_flags(0u, o, d, tmin, tmax);
        }
        log_event(mode, tmin, tmax, h.t, h.prim, h.kind, it);
        if h.prim >= tp.tri_count {
            if it > 0u && mode == KIND_EXIT {
                diag(DIAG_SKIPPED_TO_MISS);
            }
            gave_up = false;
            break;
        }
        if it > 0u {
            if h.prim == last_prim {
                diag(DIAG_SAME_AGAIN);
            }
            if h.t < tmin {
                diag(DIAG_BELOW_TMIN);
            }
        }
        last_prim = h.prim;
        // The hardware hit's ray parameter along r: the edge neighbours only decide who owns
        // THIS crossing, so their exact crossings count only near it (a sliver neighbour may be
        // crossed much farther on, past crossings the hardware has not reported yet).
        var hw_t = h.t;
        if mode == KIND_ENTRY {
            hw_t = t_o - h.t;
        }
        var other = false;
        var other_t = 0.0;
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
            if c.kind == other_mode && abs(c.t - hw_t) <= slack(hw_t) {
                other = true;
                other_t = c.t;
            }
        }
        if best.tri != NONE {
            gave_up = false;
            break;
        }
        if other && !cull {
            // A crossing of the other kind (the entry before the wanted exit, the exit the entry
            // search starts from): skip it.
            diag(DIAG_OTHER_KIND);
            // Distinct entries only (one crossing can be reported through two triangles).
            if mode == KIND_EXIT && other_t > t_lo + guard && (entries == 0u || other_t > entry_t + slack(entry_t)) {
                entries += 1u;
                entry_t = other_t;
                if entries == 2u {
                    diag(DIAG_MISSED_EXIT);
                }
            }
            tmin = next_up(h.t);
            continue;
        }
        // No exact owner among the hit and its edge neighbours. If its plane lies in the range
        // (not the previous exit found again), try its vertex fans, else take the hit as is;
        // otherwise skip it.
        let tri = tris[h.prim];
        let pt = plane_t(r, tri);
        var in_range = pt >= t_lo && pt < t_hi;
        if mode == KIND_EXIT {
            in_range = pt > t_lo + guard;
        }
        // Uncull traces: a front-facing hit (0xFE; an entry face for the forward ray, an exit face
        // for the backward one) with no exact owner is what the culled trace never reported.
        if in_range && !cull && h.kind != 0xFFu {
            best = fan_search(r, h.prim, mode, t_lo, t_hi, hw_t, best);
            if best.tri != NONE {
                gave_up = false;
                break;
            }
            in_range = false;
        }
        if in_range {
            best = fan_search(r, h.prim, mode, t_lo, t_hi, hw_t, best);
            if best.tri == NONE {
                // No owner found: the hardware's hit stands (skipping it could skip a real
                // crossing whose owner the neighbour table cannot reach).
                best = Best(pt, h.prim, tri.shell);
                diag(DIAG_AS_IS);
            }
            gave_up = false;
            break;
        }
        tmin = next_up(h.t);
    }
    log_event(16u + mode, t_lo, t_hi, best.t, best.tri, 0u, 0u);
    if gave_up && tp.max_iters > 0u {
        if mode == KIND_EXIT {
            diag(DIAG_EXIT_GAVE_UP);
        } else {
            diag(DIAG_ENTRY_GAVE_UP);
        }
    }
    return best;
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
            if en.tri != NONE {
                diag(DIAG_FAN_RESCUE);
            }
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
                diag(DIAG_EYE_INSIDE);
            } else if touch.tri == NONE {
                // Neither an entry, nor a touch, nor the eye inside: lost.
                diag(DIAG_DROPPED_FIRST);
            }
        } else {
            // No entry between two exits (a hole in the shell, or a missed entry): lost.
            diag(DIAG_DROPPED_EXIT);
        }
        // else (first exit, touch found): a zero-length touch, not a segment.
        t_prev = ex.t;
        prev_exit = ex.tri;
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
    diag_on = true;
    diag_bits = 0u;
    log_on = (tp.pad0 & OPT_DIAG) != 0u && tp.pad1 == pixel + 1u;
    let n = trace_pixel(pixel, false, 0u, 0u);
    counts[pixel * tp.n_clusters + tp.cluster] = n;
    if diag_bits != 0u && (tp.pad0 & OPT_DIAG) != 0u {
        atomicOr(&total[DIAG_BASE + pixel * tp.n_clusters + tp.cluster], diag_bits);
    }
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
