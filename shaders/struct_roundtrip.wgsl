// Writes every field of every shared struct with a distinct value so the host can check the
// layout (offsets, strides, padding) matches crates/gpu/src/shared.rs. Element `i` of each array
// gets values 1000 * (i + 1) + field number.

@group(0) @binding(0) var<storage, read_write> fragments: array<Fragment>;
@group(0) @binding(1) var<storage, read_write> scans: array<ScanParams>;
@group(0) @binding(2) var<storage, read_write> bigs: array<BigParams>;

// `count` = how many elements of each array to write (the host leaves one more as a canary).
var<immediate> params: ScanParams;

@compute @workgroup_size(1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if i >= params.count {
        return;
    }
    let b = 1000u * (i + 1u);
    fragments[i] = Fragment(
        vec4<f32>(f32(b + 1u), f32(b + 2u), f32(b + 3u), f32(b + 4u)),
        f32(b + 5u),
        b + 6u,
        b + 7u,
        b + 8u,
    );
    scans[i] = ScanParams(b + 1u, b + 2u, b + 3u, b + 4u);
    bigs[i] = BigParams(b + 1u, b + 2u, b + 3u, b + 4u);
}
