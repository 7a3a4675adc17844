enable wgpu_binding_array;

// Reads u32 elements of a BigBuffer (one logical array split into chunks, bound as a descriptor
// array) at given global indices: out[i] = big[indices[i]]. Exercises the chunk arithmetic the
// renderer's big mesh buffers use.

// BIG_MAX_CHUNKS comes from the generated prelude.

struct U32Chunk {
    data: array<u32>,
}

@group(0) @binding(0) var<storage, read> chunks: binding_array<U32Chunk, 4>;
@group(0) @binding(1) var<storage, read> indices: array<u32>;
@group(0) @binding(2) var<storage, read_write> out: array<u32>;

var<immediate> params: BigParams;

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
    let g = indices[i];
    let c = g / params.chunk_elems;
    let j = g % params.chunk_elems;
    var v = 0xffffffffu;
    if c < min(params.chunk_count, BIG_MAX_CHUNKS) {
        v = chunks[c].data[j];
    }
    out[i] = v;
}
