// The device frame's hand-off from traversal to marching, with no readback: from the
// traversal's scanned per-(cluster, pixel) counts (cluster-major, so each cluster's segments
// are contiguous and ordered by pixel), each cluster's range of the segment list and the
// workgroup counts of its indirect march dispatch.
//
// Host twin: FrameArgsPush in crates/gpu/src/frame.rs.

struct FrameArgsPush {
    pixel_count: u32,
    n_clusters: u32,
    // Segments the segment buffer holds; ranges are clamped to it (the host regrows and redoes
    // the frame when the total is larger).
    capacity: u32,
    // Largest workgroup count per dimension (2-D grids above it, rebuilt by linear_workgroup).
    max_groups_x: u32,
    // Words between two clusters' ranges (a binding offset must be a multiple of the device's
    // minStorageBufferOffsetAlignment).
    range_stride: u32,
    // Invocations per march workgroup.
    march_workgroup: u32,
    pad0: u32,
    pad1: u32,
}

// Exclusive scan of the counts: offsets[c * pixel_count + p], plus the total at the end.
@group(0) @binding(0) var<storage, read> offsets: array<u32>;
// Per cluster c at word c * range_stride: first segment, number of segments.
@group(0) @binding(1) var<storage, read_write> ranges: array<u32>;
// Per cluster c at word 4 * c: the x, y, z workgroup counts of its march dispatch.
@group(0) @binding(2) var<storage, read_write> args: array<u32>;

var<immediate> fa: FrameArgsPush;

@compute @workgroup_size(64)
fn march_args(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let c = linear_workgroup(wg, nwg) * 64u + li;
    if c >= fa.n_clusters {
        return;
    }
    let a = min(offsets[c * fa.pixel_count], fa.capacity);
    let b = max(min(offsets[(c + 1u) * fa.pixel_count], fa.capacity), a);
    ranges[c * fa.range_stride] = a;
    ranges[c * fa.range_stride + 1u] = b - a;
    let groups = (b - a + fa.march_workgroup - 1u) / fa.march_workgroup;
    var gx = groups;
    var gy = 1u;
    if groups > fa.max_groups_x {
        gx = fa.max_groups_x;
        gy = (groups + fa.max_groups_x - 1u) / fa.max_groups_x;
    }
    args[4u * c] = gx;
    args[4u * c + 1u] = gy;
    args[4u * c + 2u] = 1u;
}
