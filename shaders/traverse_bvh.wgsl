// Shell traversal as a compute-shader BVH walk (paper §III-B): per pixel ray and per cluster,
// the segments of `trace_pixel` (traverse_common.wgsl) with `search` the exact walk alone. One
// dispatch per cluster; two passes, one walk:
//   count: counts[slot] = segments of that ray in that cluster (and their sum into total[0]);
//          the segments themselves kept in `hits` (up to KEEP per ray);
//   (exclusive scan of counts, which gives offsets in slot order)
//   write: the kept segments copied to offsets[slot] (a ray with more walks again), in
//          increasing t.
// Slots are (pixel, cluster) or (cluster, pixel) (tp.slot_layout), so the list comes out
// sorted by (pixel, cluster, t_in) or (cluster, pixel, t_in) with no sort. Both passes run
// through one entry point, traverse_segments.
//
// The crossing test is shellmarch_march::crossing in f32: ray-centric projection (Duff et al.'s
// basis), edge functions with the symbolic-perturbation tie rule (edge_pos) broken by global-id
// ranks. Edge signs are decided by COMPARING the two products instead of subtracting them, so a
// compiler's fused multiply-add cannot break the exact antisymmetry E(a,b) = −E(b,a) that makes
// neighbouring shell triangles agree on rays through their shared edge.
//
// Host twins: BvhNode, BvhTri in crates/shell-bvh/src/gpu.rs; TravParams in crates/gpu/src/shell.rs.

@group(0) @binding(0) var<storage, read> nodes: array<BvhNode>;
@group(0) @binding(1) var<storage, read> tris: array<BvhTri>;
// The frame's pixel rule (shared.wgsl's pixel_dir): every ray is generated here.
@group(0) @binding(2) var<storage, read> camera: RayCamera;
// Count pass: counts. Write pass: exclusive offsets (slots + 1 entries).
@group(0) @binding(3) var<storage, read_write> counts: array<u32>;
@group(0) @binding(4) var<storage, read_write> segments: array<Segment>;
// total[0] segments (count pass), total[1] pass mismatches, total[2] the hit-list cursor.
@group(0) @binding(5) var<storage, read_write> total: array<atomic<u32>>;
// The count pass's kept segments, and per slot the index of its first one (NONE: walk again).
@group(0) @binding(6) var<storage, read_write> hits: array<Segment>;
@group(0) @binding(7) var<storage, read_write> hit_at: array<u32>;

var<immediate> tp: TravParams;

const STACK: u32 = 64u;
const HW_HINTS: bool = false;
const TOTAL_MISMATCH: u32 = 1u;
const TOTAL_HITS: u32 = 2u;

// EXIT mode: the nearest exit crossing with t > t_lo. ENTRY mode: the farthest entry crossing with
// t_lo <= t < t_hi. traverse_common.wgsl's exact walk (which always covers the whole window:
// `whole` changes nothing).
fn search(r: Ray, mode: u32, t_lo: f32, t_hi: f32, whole: bool) -> Best {
    return exact_walk(r, mode, t_lo, t_hi);
}

// The exact walk finds every entry: an entry-less first exit that is not a touch is the eye
// inside.
fn eye_inside(r: Ray) -> bool {
    return true;
}

fn diag(event: u32) {}
fn count_begin(pixel: u32) {}
fn count_end(slot: u32) {}

// Both passes through ONE entry point (the write pass has tp.capacity > 0): the same machine code
// computes the count and the segments. With two entry points a compiler may round them
// differently (fused multiply-adds contracted in one and not the other), and a ray decided
// differently in the two passes gets its segments shifted or dropped; count_segments and
// write_segments remain for A/B runs (TraversalOptions::split_passes).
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

// Test probe (crates/gpu/tests/walk_emu.rs): the f32 direction of every pixel, as bits, three
// words per pixel into `counts`.
@compute @workgroup_size(64)
fn ray_dirs(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let pixel = linear_workgroup(wg, nwg) * 64u + li;
    if pixel >= tp.pixel_count {
        return;
    }
    let d = pixel_dir(camera, pixel);
    counts[3u * pixel] = bitcast<u32>(d.x);
    counts[3u * pixel + 1u] = bitcast<u32>(d.y);
    counts[3u * pixel + 2u] = bitcast<u32>(d.z);
}
