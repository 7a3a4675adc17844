// The device frame's deep compositor for one rank: per pixel, the fragments of every cluster
// merged in depth order and composited front to back, with the arithmetic of the CPU
// compositor (crates/composite: `over` as a separate multiply and add, the same order), so a
// single rank composited here and N ranks composited over MPI give the same bits.
//
// Order: depth by f32 total order (the bit key below), then cluster id; within one cluster the
// traversal's order (increasing t). That is FragmentStore's stable sort and the MPI merge's order.
//
// The lists ending (cp.lists = 1, under MPI): `list_count` counts each pixel's kept fragments,
// the host's scan turns the counts into offsets, and `composite` also writes the kept fragments
// in merge order at those offsets — the MPI compositor's exchange layout (PixelLists).
//
// Also per pixel: the march steps of its segments (saturating), and per frame, reduced per
// workgroup then added atomically: segments, element steps (64-bit as two words), lost and
// recovered segments, nudges (64-bit), and the most steps any one segment took.
//
// Host twins: CompositePush and PixelOut in crates/gpu/src/frame.rs.

struct CompositePush {
    pixel_count: u32,
    n_clusters: u32,
    capacity: u32,
    // Always 0 (see the `over` below).
    zero: u32,
    // 1: also write each pixel's kept fragments, in merge order, at list_offsets[p] (the lists
    // ending, for the MPI compositor); 0: only composite.
    lists: u32,
    // Fragments `lists` holds.
    list_capacity: u32,
    pad0: u32,
    pad1: u32,
}

struct PixelOut {
    rgba: vec4<f32>,
    depth: f32,
    fragments: u32,
    steps: u32,
    pad0: u32,
}

// Exclusive scan of the traversal's counts, cluster-major (offsets[c * pixel_count + p]).
@group(0) @binding(0) var<storage, read> offsets: array<u32>;
// Fragments and march results, in segment order.
@group(0) @binding(1) var<storage, read> fragments: array<Fragment>;
@group(0) @binding(2) var<storage, read> results: array<MarchResult>;
// The id of each cluster (by index): the second key of the depth order.
@group(0) @binding(3) var<storage, read> cluster_ids: array<u32>;
@group(0) @binding(4) var<storage, read_write> out_px: array<PixelOut>;
// [0] segments, [1..2] element steps (lo, hi), [3] lost, [4] recovered, [5..6] nudges (lo, hi),
// [7] most steps of one segment.
@group(0) @binding(5) var<storage, read_write> stats: array<atomic<u32>>;

// The lists ending: per pixel the count of kept fragments (list_count), scanned in place into
// offsets (width · height + 1 words); the fragments in shellmarch_composite::Fragment's layout,
// 6 words each: depth, rgba, cluster id. Unused (one-word buffers) when cp.lists = 0.
@group(0) @binding(6) var<storage, read_write> list_offsets: array<u32>;
@group(0) @binding(7) var<storage, read_write> lists: array<u32>;

var<immediate> cp: CompositePush;

// MAX_CLUSTERS (prelude): clusters one pixel merges (the host composites on the CPU beyond it).

var<workgroup> w_segments: atomic<u32>;
var<workgroup> w_steps: atomic<u32>;
var<workgroup> w_lost: atomic<u32>;
var<workgroup> w_recovered: atomic<u32>;
var<workgroup> w_nudges: atomic<u32>;
var<workgroup> w_max: atomic<u32>;

// f32 total order as u32 order (f32::total_cmp): negative values reversed, sign bit set on the rest.
fn depth_key(d: f32) -> u32 {
    let b = bitcast<u32>(d);
    if (b & 0x80000000u) != 0u {
        return ~b;
    }
    return b | 0x80000000u;
}

fn is_nan(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7fffffffu) > 0x7f800000u;
}

fn contributes(c: vec4<f32>) -> bool {
    let any_nan = is_nan(c.x) || is_nan(c.y) || is_nan(c.z) || is_nan(c.w);
    return !any_nan && (c.w > 0.0 || c.x > 0.0 || c.y > 0.0 || c.z > 0.0);
}

fn add64(lo: u32, v: u32) {
    if v == 0u {
        return;
    }
    let old = atomicAdd(&stats[lo], v);
    if old + v < old {
        atomicAdd(&stats[lo + 1u], 1u);
    }
}

@compute @workgroup_size(64)
fn composite(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    if li == 0u {
        atomicStore(&w_segments, 0u);
        atomicStore(&w_steps, 0u);
        atomicStore(&w_lost, 0u);
        atomicStore(&w_recovered, 0u);
        atomicStore(&w_nudges, 0u);
        atomicStore(&w_max, 0u);
    }
    workgroupBarrier();
    let p = linear_workgroup(wg, nwg) * 64u + li;
    if p < cp.pixel_count {
        var cur: array<u32, 64>;
        var end: array<u32, 64>;
        var head: array<u32, 64>;
        let nc = min(cp.n_clusters, MAX_CLUSTERS);
        var total = 0u;
        for (var c = 0u; c < nc; c++) {
            let s = c * cp.pixel_count + p;
            let a = min(offsets[s], cp.capacity);
            let b = max(min(offsets[s + 1u], cp.capacity), a);
            cur[c] = a;
            end[c] = b;
            if a < b {
                head[c] = depth_key(fragments[a].depth);
            }
            total += b - a;
        }
        var acc = vec4<f32>(0.0);
        var depth = bitcast<f32>(0x7f800000u);
        var steps = 0u;
        var seg_steps = 0u;
        var lost = 0u;
        var recovered = 0u;
        var nudges = 0u;
        var most = 0u;
        var kept = 0u;
        // One fragment per iteration: bounded by the pixel's fragment count.
        for (var k = 0u; k < total; k++) {
            var best = MAX_CLUSTERS;
            var bkey = 0u;
            var bid = 0u;
            for (var c = 0u; c < nc; c++) {
                if cur[c] < end[c] {
                    let id = cluster_ids[c];
                    if best == MAX_CLUSTERS || head[c] < bkey || (head[c] == bkey && id < bid) {
                        best = c;
                        bkey = head[c];
                        bid = id;
                    }
                }
            }
            if best == MAX_CLUSTERS {
                break;
            }
            let i = cur[best];
            cur[best] = i + 1u;
            if i + 1u < end[best] {
                head[best] = depth_key(fragments[i + 1u].depth);
            }
            let f = fragments[i];
            // Only fragments that contribute are kept (FragmentStore's rule): some channel > 0
            // and none NaN.
            if contributes(f.rgba) {
                // Front-to-back over, as shellmarch_composite::over: the product rounded to
                // f32 before the add. XOR with a zero the compiler cannot see (a push constant)
                // keeps it from contracting the multiply and add into one FMA, which the CPU
                // does not do (NVIDIA contracted them: other bits than the MPI compositor's).
                let t = 1.0 - acc.a;
                let prod = bitcast<vec4<f32>>(bitcast<vec4<u32>>(t * f.rgba) ^ vec4<u32>(cp.zero));
                acc = acc + prod;
                if depth_key(f.depth) < depth_key(depth) {
                    depth = f.depth;
                }
                if cp.lists != 0u {
                    let at = list_offsets[p] + kept;
                    if at < cp.list_capacity {
                        let w = 6u * at;
                        lists[w] = bitcast<u32>(f.depth);
                        lists[w + 1u] = bitcast<u32>(f.rgba.x);
                        lists[w + 2u] = bitcast<u32>(f.rgba.y);
                        lists[w + 3u] = bitcast<u32>(f.rgba.z);
                        lists[w + 4u] = bitcast<u32>(f.rgba.w);
                        lists[w + 5u] = bid;
                    }
                }
                kept += 1u;
            }
            let r = results[i];
            steps = select(steps + r.steps, 0xffffffffu, steps + r.steps < steps);
            seg_steps += r.steps;
            lost += u32(r.lost != 0u);
            recovered += u32(r.recovered != 0u);
            nudges += r.nudges;
            most = max(most, r.steps);
        }
        out_px[p] = PixelOut(acc, depth, kept, steps, 0u);
        atomicAdd(&w_segments, total);
        atomicAdd(&w_steps, seg_steps);
        atomicAdd(&w_lost, lost);
        atomicAdd(&w_recovered, recovered);
        atomicAdd(&w_nudges, nudges);
        atomicMax(&w_max, most);
    }
    workgroupBarrier();
    if li == 0u {
        atomicAdd(&stats[0], atomicLoad(&w_segments));
        add64(1u, atomicLoad(&w_steps));
        atomicAdd(&stats[3], atomicLoad(&w_lost));
        atomicAdd(&stats[4], atomicLoad(&w_recovered));
        add64(5u, atomicLoad(&w_nudges));
        atomicMax(&stats[7], atomicLoad(&w_max));
    }
}

// The lists ending's first pass: per pixel, the fragments `composite` keeps (those that
// contribute, over every cluster), into list_offsets[p] for the scan.
@compute @workgroup_size(64)
fn list_count(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let p = linear_workgroup(wg, nwg) * 64u + li;
    if p >= cp.pixel_count {
        return;
    }
    let nc = min(cp.n_clusters, MAX_CLUSTERS);
    var n = 0u;
    for (var c = 0u; c < nc; c++) {
        let s = c * cp.pixel_count + p;
        let a = min(offsets[s], cp.capacity);
        let b = max(min(offsets[s + 1u], cp.capacity), a);
        for (var i = a; i < b; i++) {
            n += u32(contributes(fragments[i].rgba));
        }
    }
    list_offsets[p] = n;
}
