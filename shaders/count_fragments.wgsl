// Count pass of the two-pass fragment-list scheme: counts[p] = number of fragments whose pixel
// is p. Followed by an exclusive scan (scan.wgsl) of counts, which gives CSR offsets.

@group(0) @binding(0) var<storage, read> pixel_of_fragment: array<u32>;
@group(0) @binding(1) var<storage, read_write> counts: array<atomic<u32>>;

// count = fragments, pixels = pixels (out-of-range pixel ids are ignored).
var<immediate> params: ScanParams;

@compute @workgroup_size(64)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let i = linear_workgroup(wg, nwg) * 64u + li;
    if i >= params.count {
        return;
    }
    let p = pixel_of_fragment[i];
    if p < params.pixels {
        atomicAdd(&counts[p], 1u);
    }
}
