// Shell traversal as a ray-tracing pipeline (paper §III-B, the two-ray scheme), the twin of
// shaders/traverse_bvh.wgsl: per pixel ray and per cluster (one TLAS per cluster, bound per
// dispatch), the nearest EXIT crossing with t > t_prev is found by tracing from the eye with
// RAY_FLAG_CULL_FRONT_FACING (only exit faces remain), the farthest ENTRY crossing in
// [t_prev - eps, t_exit - eps) by tracing BACK from just past the exit toward the eye, again
// culling front faces (only entry faces remain), bounded by the previous exit or the eye.
//
// The hardware triangle test does not follow shellmarch's tie rule, so the raygen only takes
// each hardware hit as a hint: the exact walk of traverse_bvh.wgsl (copied here as exact_walk,
// over the same flat BVH, bound at binding 2) confirms it over the window between the search's
// start and the hit plus slack; a hit with no exact crossing there is skipped. A failed entry
// search runs the exact walk over the whole window (a fold of the shell at a grazed edge, where
// the hardware sees the ray on the culled face's side). The RT pipeline therefore returns the
// compute walk's segments; the hardware prunes the exact walk to short windows.
//
// Passes, the per-pixel loop and the segment rule are traverse_common.wgsl's (`pass_pixel`,
// `trace_pixel`), as for the walk, through one raygen. total[1] counts traces that naga's
// argument guard skipped (must stay 0).
//
// Diagnostics (count pass only, so every event is counted once): total[2..13] are event counters
// (DIAG_* in traverse_common.wgsl: searches that gave up at max_iters, exits dropped with no entry, hits accepted
// without an exact owner, ...), and total[16 + pixel * n_clusters + cluster] ORs the DIAG bits of
// that (pixel, cluster) when tp.pad0 != 0 (the host allocates them only then). The host (crates/gpu/src/traverse_rt.rs, RtDiag) reads them back; dropped
// exits and give-ups are reported as lost segments.
//
// Host twins: BvhTri in crates/shell-bvh/src/gpu.rs, TravParams in crates/gpu/src/shell.rs.

enable wgpu_ray_tracing_pipeline;
enable primitive_index;


@group(0) @binding(0) var tlas: acceleration_structure;
@group(0) @binding(1) var<storage, read> tris: array<BvhTri>;
// The cluster's flat shell BVH (the compute walk's, crates/shell-bvh/src/gpu.rs), for the exact
// walk that confirms each hardware hit.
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
// total[14] (counter 12): slots where the write pass found a different number of segments than
// the count pass (the two must compute bit for bit the same traversal).
const TOTAL_MISMATCH: u32 = 14u;
const TOTAL_HITS: u32 = 15u;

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

const SKIPPED: u32 = 0xfffffffeu;

// Diagnostic events (DIAG_*, the prelude): bit b of a slot's flags, counter total[2 + b]; the
// per-slot flags start at DIAG_BASE. tp.pad0 bits (the prelude): OPT_DIAG per-slot diagnostic
// flags (and the trace log), OPT_UNCULL uncull traces (experimental).

// Set by count_rg: diagnostics are counted in the count pass only.
var<private> diag_on: bool;
// This (pixel, cluster)'s DIAG bits.
var<private> diag_bits: u32;

// Trace log of one pixel (tp.pad1 = pixel + 1, per-slot flags on): after the flags, a counter
// and LOG_CAP entries of 8 words: (cluster, code, tmin, tmax, t, prim, kind, iteration) with code
// = mode for a hardware trace (t, prim, kind: its hit), 16 + mode for the search's result (t,
// prim: the accepted crossing and triangle, NONE if none), floats as bits. LOG_CAP: the prelude.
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


// EXIT mode: the nearest exit crossing with t > t_lo, tracing forward from the eye. ENTRY mode:
// the farthest entry crossing in [t_lo, t_hi), tracing back from just past t_hi. The hardware
// only says where to look: each hit at hw_t is confirmed by the exact walk over the window
// between the search's start and the hit (plus slack): (t_lo, hw_t + slack] for exits,
// [hw_t − slack, t_hi) for entries, so every exact crossing the hit could stand for — whichever
// triangle owns it under the tie rule, however far from the hit triangle in the shell — is
// found. A hit with no exact crossing in its window (the previous exit found again, a graze the
// exact test rejects) is skipped. (Before, the hit was re-decided on its edge neighbours and
// vertex fans only and accepted at its plane t when none owned it: on the 10 M lander that lost
// whole segments and cut others short, on lavapipe as on the H100.)
fn search(r: Ray, mode: u32, t_lo: f32, t_hi: f32, whole: bool) -> Best {
    var best = Best(INF, NONE, NONE);
    if mode == KIND_ENTRY {
        best.t = -INF;
    }
    let w = hint_ray(r, mode, t_lo, t_hi);
    var tmin = w.tmin;
    var last_prim = NONE;
    var gave_up = !whole;
    // A hit skipped away from the window's start (see far_hint).
    var far_skip = false;
    // The exact walk over the whole window: asked for, or the rescue after the hardware ran out
    // of hits with a far hint skipped (hint_window's reason). One exact_walk call site below, so
    // that compilers which inline every call (lavapipe's RT pipelines) see one copy.
    var wide = whole;
    // Traces cull front faces, unless OPT_UNCULL (experimental, for A/B runs: no culling, the
    // exact walk decides the kind).
    let cull = (tp.pad0 & OPT_UNCULL) == 0u;
    for (var it = 0u; it <= tp.max_iters; it++) {
        var lo = t_lo;
        var hi = t_hi;
        var h = HitPayload(0.0, NONE, 0u, 0u);
        var hw_t = 0.0;
        if !wide {
            if it == tp.max_iters {
                break;
            }
            var miss = tmin > w.tmax;
            if !miss {
                if cull {
                    h = trace_hw(w.o, w.d, tmin, w.tmax);
                } else {
                    h = trace_flags(0u, w.o, w.d, tmin, w.tmax);
                }
                log_event(mode, tmin, w.tmax, h.t, h.prim, h.kind, it);
                miss = h.prim >= tp.tri_count;
                if miss && it > 0u && mode == KIND_EXIT {
                    diag(DIAG_SKIPPED_TO_MISS);
                }
            }
            if miss {
                gave_up = false;
                if !far_skip {
                    break;
                }
                wide = true;
            } else {
                if it > 0u {
                    if h.prim == last_prim {
                        diag(DIAG_SAME_AGAIN);
                    }
                    if h.t < tmin {
                        diag(DIAG_BELOW_TMIN);
                    }
                }
                last_prim = h.prim;
                let win = hint_window(mode, w, h.t, t_lo, t_hi);
                lo = win.x;
                hi = win.y;
                hw_t = win.z;
            }
        }
        let b = exact_walk(r, mode, lo, hi);
        if b.tri != NONE {
            best = b;
            gave_up = false;
            if wide && !whole {
                diag(DIAG_WIDE_RESCUE);
            }
            break;
        }
        if wide {
            break;
        }
        far_skip = far_skip || far_hint(mode, hw_t, t_lo, t_hi);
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

// Count pass only: diagnostics on, this pixel's trace log if asked for (tp.pad1 = pixel + 1).
fn count_begin(pixel: u32) {
    diag_on = true;
    diag_bits = 0u;
    log_on = (tp.pad0 & OPT_DIAG) != 0u && tp.pad1 == pixel + 1u;
}

// Count pass only: the slot's DIAG bits into its per-slot flags (when allocated).
fn count_end(slot: u32) {
    if diag_bits != 0u && (tp.pad0 & OPT_DIAG) != 0u {
        atomicOr(&total[DIAG_BASE + slot], diag_bits);
    }
}

// Both passes through ONE raygen (the write pass has tp.capacity > 0), so the same machine code
// computes the count and the segments (with two, a compiler may round them differently and a
// ray decided differently in the two passes gets its segments shifted or dropped); count_rg and
// write_rg remain for A/B runs (TraversalOptions::split_passes).
@ray_generation
fn traverse_rg(@builtin(ray_invocation_id) id: vec3<u32>, @builtin(num_ray_invocations) size: vec3<u32>) {
    let pixel = dispatch_pixel(pixel_of(id, size));
    if pixel >= tp.pixel_count {
        return;
    }
    pass_pixel(pixel, tp.capacity != 0u);
}

@ray_generation
fn count_rg(@builtin(ray_invocation_id) id: vec3<u32>, @builtin(num_ray_invocations) size: vec3<u32>) {
    let pixel = dispatch_pixel(pixel_of(id, size));
    if pixel >= tp.pixel_count {
        return;
    }
    pass_pixel(pixel, false);
}

@ray_generation
fn write_rg(@builtin(ray_invocation_id) id: vec3<u32>, @builtin(num_ray_invocations) size: vec3<u32>) {
    let pixel = dispatch_pixel(pixel_of(id, size));
    if pixel >= tp.pixel_count {
        return;
    }
    pass_pixel(pixel, true);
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
