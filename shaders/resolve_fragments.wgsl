// GPU stage of the deep compositor: per pixel, composite its depth-sorted fragment list
// front to back with the premultiplied `over` operator.
//
// Input is CSR: the fragments of pixel p are fragments[offsets[p] .. offsets[p + 1]], nearest
// first. Output per pixel: the composited premultiplied RGBA, the depth of the first fragment
// (+inf when the list is empty) and the number of fragments composited (the list length, less
// when `max_steps` or `opaque_alpha` stopped the loop).

@group(0) @binding(0) var<storage, read> offsets: array<u32>;
@group(0) @binding(1) var<storage, read> fragments: array<Fragment>;
@group(0) @binding(2) var<storage, read_write> out_rgba: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> out_depth: array<f32>;
@group(0) @binding(4) var<storage, read_write> out_count: array<u32>;

var<immediate> params: FrameParams;

const RESOLVE_WORKGROUP: u32 = 64u;

@compute @workgroup_size(64)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let p = linear_workgroup(wg, nwg) * RESOLVE_WORKGROUP + li;
    if p >= params.pixel_count {
        return;
    }
    let begin = offsets[p];
    let end = min(offsets[p + 1u], params.fragment_count);

    var acc = vec4<f32>(0.0);
    var first_depth = bitcast<f32>(0x7f800000u);
    var n = 0u;
    // Bounded by max_steps whatever the offsets say.
    for (var step = 0u; step < params.max_steps; step++) {
        let i = begin + step;
        if i >= end || acc.a >= params.opaque_alpha {
            break;
        }
        let f = fragments[i];
        if step == 0u {
            first_depth = f.depth;
        }
        // Front-to-back over: C += (1 - A) * c_i, A += (1 - A) * a_i, all four at once.
        let t = 1.0 - acc.a;
        acc = acc + t * f.rgba;
        n = step + 1u;
    }
    out_rgba[p] = acc;
    out_depth[p] = first_depth;
    out_count[p] = n;
}
