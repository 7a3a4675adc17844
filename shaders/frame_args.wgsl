// The device frame's hand-off from traversal to marching, with no readback: from the
// traversal's scanned per-(cluster, pixel) counts (cluster-major, so the segment list is ordered
// by cluster, then pixel), each cluster's range of the list (clamped to the buffer's capacity)
// and first workgroup, and the workgroup counts of the one indirect march dispatch over every
// cluster's segments.
//
// Host twin: FrameArgsPush in crates/gpu/src/frame.rs.

struct FrameArgsPush {
    pixel_count: u32,
    n_clusters: u32,
    // Segments the segment buffer holds; the range is clamped to it (the host regrows and redoes
    // the frame when the total is larger).
    capacity: u32,
    // Largest workgroup count per dimension (2-D grids above it, rebuilt by linear_workgroup).
    max_groups_x: u32,
    // Invocations per march workgroup.
    march_workgroup: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

// Exclusive scan of the counts: offsets[c * pixel_count + p], plus the total at the end.
@group(0) @binding(0) var<storage, read> offsets: array<u32>;
// Per cluster c at words 4c ..: its first segment, its number of segments, its first march
// workgroup; at word 4 · n_clusters + 2: the workgroups of all clusters.
@group(0) @binding(1) var<storage, read_write> ranges: array<u32>;
// The x, y, z workgroup counts of the march dispatch.
@group(0) @binding(2) var<storage, read_write> args: array<u32>;

var<immediate> fa: FrameArgsPush;

// Each march workgroup takes segments of one cluster only (a cluster's last workgroup is partly
// idle), so the cluster slot that indexes the march's descriptor arrays is uniform across every
// workgroup and subgroup.
@compute @workgroup_size(1)
fn march_args() {
    var g = 0u;
    let nc = min(fa.n_clusters, 64u);
    for (var c = 0u; c < nc; c++) {
        let a = min(offsets[c * fa.pixel_count], fa.capacity);
        let b = max(min(offsets[(c + 1u) * fa.pixel_count], fa.capacity), a);
        ranges[4u * c] = a;
        ranges[4u * c + 1u] = b - a;
        ranges[4u * c + 2u] = g;
        ranges[4u * c + 3u] = 0u;
        g += (b - a + fa.march_workgroup - 1u) / fa.march_workgroup;
    }
    ranges[4u * nc] = 0u;
    ranges[4u * nc + 1u] = 0u;
    ranges[4u * nc + 2u] = g;
    ranges[4u * nc + 3u] = 0u;
    var gx = g;
    var gy = 1u;
    if g > fa.max_groups_x {
        gx = fa.max_groups_x;
        gy = (g + fa.max_groups_x - 1u) / fa.max_groups_x;
    }
    args[0] = gx;
    args[1] = gy;
    args[2] = 1u;
}
