// Exclusive prefix sum (u32, wrapping) over any number of elements, scan-then-propagate:
//
// 1. `scan_blocks`: each workgroup scans one block of SCAN_BLOCK elements in place (exclusive)
//    and writes the block's total to block_sums[block].
// 2. The host scans block_sums the same way (recursively, until one block is left).
// 3. `add_block_offsets`: adds the scanned block total to every element of its block.
//
// Every loop has a constant trip count.

// SCAN_THREADS, SCAN_ITEMS and SCAN_BLOCK (= SCAN_THREADS * SCAN_ITEMS) come from the
// generated prelude (crates/gpu/src/consts.rs).

@group(0) @binding(0) var<storage, read_write> data: array<u32>;
@group(0) @binding(1) var<storage, read_write> block_sums: array<u32>;

var<immediate> scan: ScanParams;

var<workgroup> partial: array<u32, 256>;

@compute @workgroup_size(256)
fn scan_blocks(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let block = linear_workgroup(wg, nwg);
    let base = block * SCAN_BLOCK + li * SCAN_ITEMS;

    // Each thread scans its SCAN_ITEMS consecutive elements serially.
    var items: array<u32, 4>;
    var sum = 0u;
    for (var k = 0u; k < SCAN_ITEMS; k++) {
        let i = base + k;
        var v = 0u;
        if i < scan.count {
            v = data[i];
        }
        items[k] = sum;
        sum = sum + v;
    }

    // Hillis-Steele inclusive scan of the per-thread totals.
    partial[li] = sum;
    workgroupBarrier();
    for (var off = 1u; off < SCAN_THREADS; off = off * 2u) {
        var v = partial[li];
        if li >= off {
            v = v + partial[li - off];
        }
        workgroupBarrier();
        partial[li] = v;
        workgroupBarrier();
    }
    let thread_prefix = partial[li] - sum;

    for (var k = 0u; k < SCAN_ITEMS; k++) {
        let i = base + k;
        if i < scan.count {
            data[i] = thread_prefix + items[k];
        }
    }
    let blocks = (scan.count + SCAN_BLOCK - 1u) / SCAN_BLOCK;
    if li == SCAN_THREADS - 1u && block < blocks {
        block_sums[block] = partial[li];
    }
}

@compute @workgroup_size(256)
fn add_block_offsets(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let block = linear_workgroup(wg, nwg);
    let blocks = (scan.count + SCAN_BLOCK - 1u) / SCAN_BLOCK;
    if block >= blocks {
        return;
    }
    let add = block_sums[block];
    for (var k = 0u; k < SCAN_ITEMS; k++) {
        // Strided so neighbouring threads touch neighbouring words.
        let i = block * SCAN_BLOCK + k * SCAN_THREADS + li;
        if i < scan.count {
            data[i] = data[i] + add;
        }
    }
}
