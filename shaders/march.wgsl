enable wgpu_binding_array;

// (Over 800 lines: the call graph of one entry point — element loads, exit tests, recovery,
// integration — in one file, as the build joins only the prelude to it.)
//
// GPU element marcher: one invocation per ray segment, the twin of crates/march/src/lib.rs
// (`MarchCluster::march`). From the segment's entry element and face it walks element to element
// through the neighbour table, finds each element's exit face with 2-D orientation tests in the
// ray-centric frame (Duff et al.'s basis), and integrates the chord into a fragment.
//
// Tie rules are the CPU's, made exact in f32:
// - `edge_pos` compares the two products of the edge function instead of subtracting them, so
//   E(a, b) = −E(b, a) holds bit for bit even if the compiler contracts to FMA or flushes
//   denormals; exact zeros fall back to the symbolic perturbation (dy, dx) and then to the
//   vertices' gid ranks (order-preserving ranks of the global ids, see march.rs).
// - quads split along the diagonal through the vertex with the smallest gid rank (first one on
//   ties), as `shellmarch_topology::split_quad`;
// - the exit face is the nearest candidate with t >= t_in − tol, first in VTK face order on ties,
//   the entry face excluded if it is a triangle (a warped entry quad can fold: its other half may
//   be the exit); the neighbour's entry face is the one with the same vertex set;
// - samples lie on the global grid t_k = k·dt; those with t0 <= k·dt < t1 belong to the element
//   (k·dt is computed one way everywhere, so adjacent elements never share or drop a sample).
//
// Elements: the shader never reads full element vertex arrays (none are uploaded). It holds the
// XOR-compacted records of shellmarch-compact (tet 1 word, pyramid 4, wedge 4, hex 8) and one
// order-tag byte per tet/pyramid/wedge, and reconstructs each element from its record and the
// vertex ids of the face it is entered through (`reconstruct`, the twin of
// `shellmarch_compact::reconstruct`): a shell entry's face ids come from the shell-face table
// (sorted by (rec, face), binary search), a neighbour step's from the current element's ids,
// and a segment from the eye (face = NONE) carries the eye element's ids in `origins`
// (found on the host by `MarchCluster::locate_origin`).
//
// Robustness (see crates/gpu/src/march.rs): subnormal projected coordinates are flushed; exit t
// from clamped barycentrics, the earliest z of a face that nearly contains the ray; an exit by
// the exact test behind t_in is taken as rounding; an element with no exit at all is left
// through `recover` (two rings of face neighbours, the one the ray crosses at t), counted.
//
// Positions are f32 relative to the cluster's GpuFrame origin; the ray origin (eye − origin) is
// computed in f64 on the host. Every loop is bounded: elements by `max_steps`, samples by
// `max_samples`, Newton by 16 iterations, the transfer-function search by its point count.

@group(0) @binding(0) var<storage, read> segments: array<Segment>;
// The frame's pixel rule (shared.wgsl's pixel_dir, as in the traversal: both see the same ray).
@group(0) @binding(1) var<storage, read> camera: RayCamera;
// Vertex positions relative to the cluster origin, 3 floats per vertex.
@group(0) @binding(2) var<storage, read> positions: binding_array<F32s, MAX_MARCH_CLUSTERS>;
// Rank of each vertex's global id among the cluster's vertices (order-preserving).
@group(0) @binding(3) var<storage, read> gid_rank: binding_array<U32s, MAX_MARCH_CLUSTERS>;
// Compacted element records, all types in one array: type t starts at word rec_base[t] and has
// 1 / 4 / 4 / 8 words per element (tet vx; pyramid dx, diag[2], top; wedge dx[2], diag[2];
// hex v[8]).
@group(0) @binding(4) var<storage, read> records: binding_array<U32s, MAX_MARCH_CLUSTERS>;
// Flat neighbour table: neighbors[cl].data[nb_base[t] + i * num_faces(t) + f] (packed record or NONE).
@group(0) @binding(5) var<storage, read> neighbors: binding_array<U32s, MAX_MARCH_CLUSTERS>;
// The scalar per vertex (Point) or per element in element order (Cell).
@group(0) @binding(6) var<storage, read> scalars: binding_array<F32s, MAX_MARCH_CLUSTERS>;
// Transfer-function control points, 5 floats each: normalised s, r, g, b, a.
@group(0) @binding(7) var<storage, read> tf_points: array<f32>;
@group(0) @binding(8) var<storage, read_write> out_fragments: array<Fragment>;
@group(0) @binding(9) var<storage, read_write> out_results: array<MarchResult>;
// Order tags, one byte per tet, pyramid and wedge in element order (byte cell_base[t] + i),
// four to a word, little-endian.
@group(0) @binding(10) var<storage, read> tags: binding_array<U32s, MAX_MARCH_CLUSTERS>;
// Shell faces: 6 words each, [rec, face, v0, v1, v2, v3 (NONE for a triangle)], sorted by
// (rec, face); cp.shell_count rows.
@group(0) @binding(11) var<storage, read> shell_faces: binding_array<U32s, MAX_MARCH_CLUSTERS>;
// Eye-element ids of segments with face = NONE: 8 words each, indexed by the segment's pad0.
@group(0) @binding(12) var<storage, read> origins: array<u32>;
// This dispatch's segments: with a fixed slot, segments[seg_range[0] ..][.. seg_range[1]];
// otherwise per cluster c at words 4c: first segment, count, first workgroup (frame_args.wgsl).
@group(0) @binding(13) var<storage, read> seg_range: array<u32>;
// Per-cluster parameters, indexed like the binding arrays above.
@group(0) @binding(14) var<storage, read> cluster_params: array<ClusterParams>;

// The per-cluster buffers are descriptor arrays, so that one dispatch marches the segments of
// every cluster: a workgroup's cluster picks the slot (`cl`; a workgroup never spans two
// clusters, so the index is uniform), or every segment uses slot `prm.fixed_slot` (a dispatch
// for one cluster, whose buffers fill every slot).
const MAX_MARCH_CLUSTERS: u32 = 64u;

struct F32s {
    data: array<f32>,
}

struct U32s {
    data: array<u32>,
}

// One cluster's part of the march parameters (Rust twin: `ClusterParams` in
// crates/gpu/src/march.rs), 96 bytes.
struct ClusterParams {
    // Ray origin (eye) relative to the cluster origin.
    eye: vec3<f32>,
    // Rows of `shell_faces`.
    shell_count: u32,
    // Word offset of each type's records.
    rec_base: vec4<u32>,
    nb_base: vec4<u32>,
    // Element-order offset of each type (cell scalars, order tags).
    cell_base: vec4<u32>,
    // elem_count.w: hexes.
    elem_count: vec4<u32>,
    // Low end of the transfer-function range, relative to the cluster's scalar reference.
    tf_lo: f32,
    // 0 point, 1 cell.
    association: u32,
    // Vertices of the cluster (entries of `gid_rank`).
    vertex_count: u32,
    pad0: u32,
}

// Push constants, 48 bytes (Rust twin: `MarchPush` in crates/gpu/src/march.rs).
struct MarchPush {
    segment_count: u32,
    // 0 volume, 1 path length, 2 element count, 3 exact.
    mode: u32,
    max_steps: u32,
    // Volume: the sample spacing; exact: unit_distance.
    dt: f32,
    // Volume: dt / unit_distance; exact: 1 / unit_distance.
    alpha_exp: f32,
    early_termination: f32,
    // hi − lo of the transfer-function range (<= 0: every scalar normalises to 0.5).
    tf_w: f32,
    tf_count: u32,
    pixel_count: u32,
    // Upper bound on samples per segment (Volume).
    max_samples: u32,
    // NONE: the segments of `cluster_count` clusters, cluster c in slot c of the binding arrays
    // and `cluster_params` (seg_range holds the clusters' ranges and first workgroups);
    // otherwise the one slot every segment of this dispatch uses.
    fixed_slot: u32,
    cluster_count: u32,
}

// MarchResult (per-segment diagnostics) is in shared.wgsl: the compositor reads it too.

var<immediate> prm: MarchPush;
// This thread's cluster slot and its parameters.
var<private> cl: u32;
var<private> cp: ClusterParams;

// NONE, LOST_*, MODE_*, FACES and TET_PERMS come from the generated prelude
// (crates/gpu/src/consts.rs). In MODE_EXACT, dt holds unit_distance, alpha_exp 1 / unit_distance.

// The CPU clamps opacity to 1 − 1e-9; in f32 that is kept as a floor on 1 − a.
const MIN_TRANSMIT: f32 = 1e-9;

// Relative tolerance of the nudged exit (≈ 64 f32 ulps).
const NUDGE_REL: f32 = 4e-6;

// FACES (prelude): faces in VTK order, counter-clockwise seen from outside; a triangle has 255
// in its 4th slot. Tets at 0, pyramids at 4, wedges at 9, hexes at 14.

fn face_start(t: u32) -> u32 {
    return select(select(select(14u, 9u, t == 2u), 4u, t == 1u), 0u, t == 0u);
}
fn num_faces(t: u32) -> u32 {
    return select(select(5u, 6u, t == 3u), 4u, t == 0u);
}
fn num_vertices(t: u32) -> u32 {
    return select(select(select(8u, 6u, t == 2u), 5u, t == 1u), 4u, t == 0u);
}
fn face_slots(t: u32, f: u32) -> vec4<u32> {
    var table = FACES;
    return table[min(face_start(t) + f, 19u)];
}

// The ray: origin relative to the cluster origin, unit direction, ray-centric basis.
var<private> ray_o: vec3<f32>;
var<private> ray_d: vec3<f32>;
var<private> ray_u: vec3<f32>;
var<private> ray_v: vec3<f32>;

// The current element: type, index, vertex ids, gid ranks, ray-centric coordinates, and
// positions relative to its vertex 0 (for the inverse isoparametric map).
var<private> e_type: u32;
var<private> e_index: u32;
var<private> e_ids: array<u32, 8>;
var<private> e_rank: array<u32, 8>;
var<private> e_p: array<vec3<f32>, 8>;
var<private> e_w: array<vec3<f32>, 8>;
var<private> e_origin: vec3<f32>;
// How far (world units, across the ray) a face may be missed and still be taken as the exit
// when no face passes (see `exit_face`): a few hundred f32 ulps of the vertices' distances.
var<private> e_nudge_tol: f32;
// Exits taken that way in this segment.
var<private> nudges: u32;
// Lost-ray recoveries among the neighbours in this segment.
var<private> recoveries: u32;
// Mailbox (the CPU's `MAILBOX`): the last 4 elements visited and the t each was entered at. A
// revisit with no progress along the ray is a cycle (inconsistent winding, nudges that
// ping-pong between two elements): treated as no exit, so the march recovers or stops within
// a few steps instead of running to the step limit.
var<private> mbox: array<u32, 4>;
var<private> mbox_t: array<f32, 4>;
var<private> mbox_pos: u32;
// While probing candidates in `recover`: only exits by the exact test, no fallbacks.
var<private> strict_exit: bool;

// Accumulator: premultiplied colour, transmittance, additive value, samples left.
var<private> acc_rgb: vec3<f32>;
var<private> acc_trans: f32;
var<private> acc_value: f32;
var<private> samples_left: u32;

fn is_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn position(v: u32) -> vec3<f32> {
    return vec3<f32>(positions[cl].data[3u * v], positions[cl].data[3u * v + 1u], positions[cl].data[3u * v + 2u]);
}

// Duff et al.'s branchless orthonormal basis (RayFrame::new).
fn set_ray(o: vec3<f32>, d: vec3<f32>) {
    ray_o = o;
    ray_d = d;
    let sign = select(-1.0, 1.0, d.z >= 0.0);
    let a = -1.0 / (sign + d.z);
    let b = d.x * d.y * a;
    ray_u = vec3<f32>(1.0 + sign * d.x * d.x * a, sign * b, -sign * d.x);
    ray_v = vec3<f32>(b, sign + d.y * d.y * a, -d.y);
}

fn project(p: vec3<f32>) -> vec3<f32> {
    let q = p - ray_o;
    return vec3<f32>(
        q.x * ray_u.x + q.y * ray_u.y + q.z * ray_u.z,
        q.x * ray_v.x + q.y * ray_v.y + q.z * ray_v.z,
        q.x * ray_d.x + q.y * ray_d.y + q.z * ray_d.z,
    );
}

// Subnormal coordinates to zero. `edge_pos` (shared.wgsl) decides exactly on normal numbers
// and zeros, but `mant_exp` reads a subnormal as 0 while `l != r` and the perturbation's
// `b.y != a.y` see its value: with subnormal coordinates one edge test could decide from the
// value and another from the perturbation, no longer one consistent (perturbed) position of the
// ray, and an element entered by the ray could then have no exit. Devices that flush
// subnormals do this anyway, devices that keep them (lavapipe) do not: flushing here makes both
// the same. (A ray direction with a component of ~1e-45 makes such coordinates; see
// tests/march.rs, perturbed_f32_rays_through_edge_planes_are_not_lost.)
fn flush_subnormal(v: vec3<f32>) -> vec3<f32> {
    let tiny = vec3<f32>(1.17549435e-38);
    return select(v, vec3<f32>(0.0), abs(v) < tiny);
}

// Loads the current element (t, i) whose ids are already in e_ids (reconstructed).
fn load(t: u32, i: u32) {
    e_type = t;
    e_index = i;
    let n = num_vertices(t);
    e_origin = position(e_ids[0]);
    var far = 0.0;
    for (var k = 0u; k < 8u; k++) {
        if k >= n {
            break;
        }
        let v = e_ids[k];
        let p = position(v);
        e_rank[k] = gid_rank[cl].data[v];
        e_p[k] = flush_subnormal(project(p));
        far = max(far, length(e_p[k]));
        // Exact: both are f32 on the same snapped grid, close to each other.
        e_w[k] = p - e_origin;
    }
    e_nudge_tol = NUDGE_REL * far;
}

// ---- reconstruction from the compact record (crates/compact/src/lib.rs) ----

// TET_PERMS (prelude): the 24 permutations of 0..4 in lexicographic order
// (shellmarch_compact::TET_PERMS), two bits per slot: tag p means
// v[k] = sorted[(TET_PERMS[p] >> 2k) & 3].

var<private> r_ids: array<u32, 8>;

fn has4(s: vec4<u32>, n: u32, x: u32) -> bool {
    return s.x == x || s.y == x || s.z == x || (n == 4u && s.w == x);
}

fn distinct_n(n: u32) -> bool {
    for (var a = 1u; a < 8u; a++) {
        if a >= n {
            break;
        }
        for (var b = 0u; b < a; b++) {
            if r_ids[a] == r_ids[b] {
                return false;
            }
        }
    }
    return true;
}

fn tag_of(t: u32, i: u32) -> u32 {
    let byte = cp.cell_base[t] + i;
    return (tags[cl].data[byte >> 2u] >> (8u * (byte & 3u))) & 0xffu;
}

// (smaller, larger) when bit is 0, else (larger, smaller).
fn by_bit(a: u32, b: u32, bit: u32) -> vec2<u32> {
    let lo = min(a, b);
    let hi = max(a, b);
    return select(vec2<u32>(lo, hi), vec2<u32>(hi, lo), (bit & 1u) != 0u);
}

// The three ids of a quad entry other than `skip` (which is in it), in order.
fn others3(s: vec4<u32>, skip: u32) -> vec3<u32> {
    var o = vec3<u32>(NONE);
    var k = 0u;
    for (var j = 0u; j < 4u; j++) {
        if s[j] != skip {
            if k < 3u {
                o[k] = s[j];
            }
            k += 1u;
        }
    }
    return o;
}

// Element (t, i) entered through the face with ids `s` (`n` of them, any rotation or
// direction), into r_ids; false when the face does not fit the record.
fn reconstruct(t: u32, i: u32, s: vec4<u32>, n: u32) -> bool {
    // The entry set must be distinct.
    if s.x == s.y || s.x == s.z || s.y == s.z
        || (n == 4u && (s.w == s.x || s.w == s.y || s.w == s.z)) {
        return false;
    }
    for (var k = 0u; k < 8u; k++) {
        r_ids[k] = 0u;
    }
    let b = cp.rec_base[t];
    switch t {
        case 0u {
            if n != 3u {
                return false;
            }
            let tag = tag_of(t, i);
            if tag >= 24u {
                return false;
            }
            let d = records[cl].data[b + i] ^ s.x ^ s.y ^ s.z;
            let q = sort4(vec4<u32>(s.x, s.y, s.z, d));
            if q.x == q.y || q.y == q.z || q.z == q.w {
                return false;
            }
            var perms = TET_PERMS;
            let p = perms[tag];
            for (var k = 0u; k < 4u; k++) {
                r_ids[k] = q[(p >> (2u * k)) & 3u];
            }
            return true;
        }
        case 1u {
            let w = b + 4u * i;
            let dx = records[cl].data[w];
            let v1 = records[cl].data[w + 1u];
            let v3 = records[cl].data[w + 2u];
            let top = records[cl].data[w + 3u];
            let tag = tag_of(t, i);
            var pq: vec2<u32>;
            if n == 4u {
                if has4(s, n, top) || !has4(s, n, v1) || !has4(s, n, v3) {
                    return false;
                }
                var rest = vec2<u32>(NONE);
                var k = 0u;
                for (var j = 0u; j < 4u; j++) {
                    if s[j] != v1 && s[j] != v3 {
                        if k < 2u {
                            rest[k] = s[j];
                        }
                        k += 1u;
                    }
                }
                if k != 2u || (rest.x ^ rest.y) != dx {
                    return false;
                }
                pq = by_bit(rest.x, rest.y, tag);
            } else {
                if !has4(s, n, top) || has4(s, n, v1) == has4(s, n, v3) {
                    return false;
                }
                var x = NONE;
                for (var j = 0u; j < 3u; j++) {
                    if s[j] != v1 && s[j] != v3 && s[j] != top {
                        x = s[j];
                    }
                }
                if x == NONE {
                    return false;
                }
                pq = by_bit(x, x ^ dx, tag);
            }
            r_ids[0] = pq.x;
            r_ids[1] = v1;
            r_ids[2] = pq.y;
            r_ids[3] = v3;
            r_ids[4] = top;
            return distinct_n(5u);
        }
        case 2u {
            let w = b + 4u * i;
            let d0 = records[cl].data[w];
            let d1 = records[cl].data[w + 1u];
            let v0 = records[cl].data[w + 2u];
            let v4 = records[cl].data[w + 3u];
            let tag = tag_of(t, i);
            let h0 = has4(s, n, v0);
            let h4 = has4(s, n, v4);
            r_ids[0] = v0;
            r_ids[4] = v4;
            if n == 3u && h0 && !h4 {
                let o = others3(vec4<u32>(s.xyz, v0), v0);
                let p = by_bit(o.x, o.y, tag);
                r_ids[1] = p.x;
                r_ids[2] = p.y;
                r_ids[3] = d0 ^ p.y;
                r_ids[5] = d1 ^ p.x;
            } else if n == 3u && !h0 && h4 {
                let o = others3(vec4<u32>(s.xyz, v4), v4);
                let p = by_bit(o.x, o.y, tag >> 1u);
                r_ids[3] = p.x;
                r_ids[5] = p.y;
                r_ids[1] = d1 ^ p.y;
                r_ids[2] = d0 ^ p.x;
            } else if n == 4u && h0 && h4 {
                var o = vec2<u32>(NONE);
                var k = 0u;
                for (var j = 0u; j < 4u; j++) {
                    if s[j] != v0 && s[j] != v4 && k < 2u {
                        o[k] = s[j];
                        k += 1u;
                    }
                }
                let p = by_bit(o.x, o.y, tag >> 2u);
                r_ids[1] = p.x;
                r_ids[3] = p.y;
                r_ids[2] = d0 ^ p.y;
                r_ids[5] = d1 ^ p.x;
            } else if n == 4u && !h0 && h4 {
                let o = others3(s, v4);
                // The pair XOR-ing to d1 is {v1, v5}; the remaining id is v2.
                var a = o.x;
                var c = o.y;
                var rem = o.z;
                if (o.x ^ o.y) == d1 {
                } else if (o.x ^ o.z) == d1 {
                    c = o.z;
                    rem = o.y;
                } else if (o.y ^ o.z) == d1 {
                    a = o.y;
                    c = o.z;
                    rem = o.x;
                } else {
                    return false;
                }
                let p = by_bit(a, c, tag >> 3u);
                r_ids[1] = p.x;
                r_ids[5] = p.y;
                r_ids[2] = rem;
                r_ids[3] = d0 ^ rem;
            } else if n == 4u && h0 && !h4 {
                let o = others3(s, v0);
                // The pair XOR-ing to d0 is {v2, v3}; the remaining id is v5.
                var a = o.x;
                var c = o.y;
                var rem = o.z;
                if (o.x ^ o.y) == d0 {
                } else if (o.x ^ o.z) == d0 {
                    c = o.z;
                    rem = o.y;
                } else if (o.y ^ o.z) == d0 {
                    a = o.y;
                    c = o.z;
                    rem = o.x;
                } else {
                    return false;
                }
                let p = by_bit(a, c, tag >> 4u);
                r_ids[2] = p.x;
                r_ids[3] = p.y;
                r_ids[5] = rem;
                r_ids[1] = d1 ^ rem;
            } else {
                return false;
            }
            return distinct_n(6u);
        }
        default {
            if n != 4u {
                return false;
            }
            let w = b + 8u * i;
            for (var k = 0u; k < 8u; k++) {
                r_ids[k] = records[cl].data[w + k];
            }
            let want = sort4(s);
            for (var f = 0u; f < 6u; f++) {
                let q = face_slots(3u, f);
                let h = vec4<u32>(r_ids[q.x], r_ids[q.y], r_ids[q.z], r_ids[q.w]);
                if all(sort4(h) == want) {
                    return true;
                }
            }
            return false;
        }
    }
}

// The face of the reconstruction in r_ids (type t) with the vertex set `want` (sorted), or NONE.
fn matching_face(want: vec4<u32>, is_quad: bool, t: u32) -> u32 {
    let nf = num_faces(t);
    for (var g = 0u; g < 6u; g++) {
        if g >= nf {
            break;
        }
        let s = face_slots(t, g);
        if (s.w != 255u) != is_quad {
            continue;
        }
        var h = vec4<u32>(r_ids[s.x], r_ids[s.y], r_ids[s.z], NONE);
        if is_quad {
            h.w = r_ids[s.w];
        }
        if all(sort4(h) == want) {
            return g;
        }
    }
    return NONE;
}

fn accept() {
    for (var k = 0u; k < 8u; k++) {
        e_ids[k] = r_ids[k];
    }
}

// Row of the shell-face table for (rec, face), or NONE (binary search).
fn shell_row(rec: u32, face: u32) -> u32 {
    var lo = 0u;
    var hi = cp.shell_count;
    for (var it = 0u; it < 40u; it++) {
        if lo >= hi {
            break;
        }
        let mid = (lo + hi) / 2u;
        let r = shell_faces[cl].data[6u * mid];
        let f = shell_faces[cl].data[6u * mid + 1u];
        if r < rec || (r == rec && f < face) {
            lo = mid + 1u;
        } else {
            hi = mid;
        }
    }
    if lo < cp.shell_count && shell_faces[cl].data[6u * lo] == rec && shell_faces[cl].data[6u * lo + 1u] == face {
        return lo;
    }
    return NONE;
}

// `mant_exp`, `mag_prod`, `cmp_prod` and the exact `edge_pos` live in shared.wgsl: the
// traversal shaders use the same test, so traversal and marching agree on every tie.


fn pos(a: u32, b: u32) -> bool {
    return edge_pos(e_p[a], e_p[b], e_rank[a], e_rank[b]);
}

fn ed(x: vec3<f32>, y: vec3<f32>) -> f32 {
    return x.x * y.y - x.y * y.x;
}

// Distance of the ray from the line through projected a, b when it is on the wrong side.
fn miss_by(pa: vec3<f32>, pb: vec3<f32>, ok: bool) -> f32 {
    if ok {
        return 0.0;
    }
    let l = length(pb.xy - pa.xy);
    return select(0.0, abs(ed(pa, pb)) / l, l > 0.0);
}

// Through triangle (a, b, c) (slots, CCW from outside): `ok` when the ray leaves through it;
// `miss` how far across the ray it misses it otherwise (0 when ok); t where the ray meets its
// plane.
struct TriHit {
    ok: bool,
    t: f32,
    miss: f32,
}

fn exit_tri(a: u32, b: u32, c: u32) -> TriHit {
    let pa = e_p[a];
    let pb = e_p[b];
    let pc = e_p[c];
    let ab = pos(a, b);
    let bc = pos(b, c);
    let ca = pos(c, a);
    let ok = ab && bc && ca;
    let miss = max(max(miss_by(pa, pb, ab), miss_by(pb, pc, bc)), miss_by(pc, pa, ca));
    if !ok && !(miss <= e_nudge_tol) {
        return TriHit(false, 0.0, miss);
    }
    // Barycentric weights, clamped at 0: for a face the exact test says the ray crosses, a
    // negative weight is rounding (the products are not exact, and may be contracted into FMAs
    // differently by each compiler); for a near miss, it is the missed side. Clamped, t is a
    // convex combination of the vertices' z: never outside the face's z range, however
    // ill-conditioned (a face nearly containing the ray: s ~ 0) the weights are.
    let wa = max(ed(pb, pc), 0.0);
    let wb = max(ed(pc, pa), 0.0);
    let wc = max(ed(pa, pb), 0.0);
    let s = wa + wb + wc;
    let zmin = min(min(pa.z, pb.z), pc.z);
    let zmax = max(max(pa.z, pb.z), pc.z);
    // The weights' rounding is ~1e-7 of the squared edge lengths: when s is below 1e-4 of
    // that, the face nearly contains the ray and t (rounding over rounding) could land anywhere
    // in [zmin, zmax], also past where the ray really leaves the next elements. There the
    // earliest point of the face is taken: never past the true crossing, so the march cannot
    // overshoot; the chord's total is kept (the next element starts there).
    let l2 = max(max(dot(pa - pb, pa - pb), dot(pb - pc, pb - pc)), dot(pc - pa, pc - pa));
    var t: f32;
    if s > 1e-4 * l2 {
        t = clamp((wa * pa.z + wb * pb.z + wc * pc.z) / s, zmin, zmax);
    } else {
        t = zmin;
    }
    return TriHit(ok, t, miss);
}

struct Exit {
    face: u32,
    t: f32,
}

// The exit test on face `s` (slots; s.w = 255 for a triangle) of the loaded element: one
// triangle, or a quad's two halves split by the diagonal through the vertex with the smallest
// gid (first on ties: `split_quad`). `entry`: the triangles reversed, so the test finds where the
// ray enters through the face instead. An unused second hit is a miss at "infinity".
fn face_hits(s: vec4<u32>, entry: bool) -> array<TriHit, 2> {
    var hits: array<TriHit, 2>;
    hits[1] = TriHit(false, 0.0, 3.0e38);
    if s.w == 255u {
        if entry {
            hits[0] = exit_tri(s.x, s.z, s.y);
        } else {
            hits[0] = exit_tri(s.x, s.y, s.z);
        }
        return hits;
    }
    var q = array<u32, 4>(s.x, s.y, s.z, s.w);
    var k = 0u;
    for (var j = 1u; j < 4u; j++) {
        if e_rank[q[j]] < e_rank[q[k]] {
            k = j;
        }
    }
    let qa = q[k];
    let qb = q[(k + 1u) & 3u];
    let qc = q[(k + 2u) & 3u];
    let qd = q[(k + 3u) & 3u];
    if entry {
        hits[0] = exit_tri(qa, qc, qb);
        hits[1] = exit_tri(qa, qd, qc);
    } else {
        hits[0] = exit_tri(qa, qb, qc);
        hits[1] = exit_tri(qa, qc, qd);
    }
    return hits;
}

// The exit face and t, ignoring `entry`: the nearest candidate with t >= t_in − tol; failing
// that, the exit by the exact test with the largest t behind t_in (its t is rounding: a face
// nearly containing the ray), counted in `nudges`.
//
// When no face passes (the f32 ray misses the element by a rounding error: a segment whose entry
// face was found with other arithmetic — the f64 CPU traversal, another ray-triangle test — for
// a ray through a shell edge or vertex), the non-entry face missed by the least, if that is
// within `e_nudge_tol`, is taken instead and counted in `nudges`; the walk then goes on around
// the edge to the element the f32 ray really crosses. Otherwise the segment is lost.
fn exit_face(entry: u32, t_in: f32) -> Exit {
    var best = Exit(NONE, 0.0);
    var near = Exit(NONE, 0.0);
    var near_miss = 0.0;
    // A face the ray leaves through by the exact test whose (rounded) t is behind t_in − tol.
    var back = Exit(NONE, 0.0);
    // The CPU's 1e-12 relative tolerance, at f32 resolution.
    let tol = 1e-6 * (abs(t_in) + 1.0);
    let nf = num_faces(e_type);
    for (var f = 0u; f < 6u; f++) {
        if f >= nf {
            break;
        }
        let s = face_slots(e_type, f);
        // The entry triangle never passes the exit test (it is seen clockwise): skipping it is
        // a shortcut, taken only for triangles; a warped quad split in two can fold so that the
        // ray leaves through the other half of the face it came in by.
        if f == entry && s.w == 255u {
            continue;
        }
        let hits = face_hits(s, false);
        for (var h = 0u; h < 2u; h++) {
            let hit = hits[h];
            if hit.ok && hit.t < t_in - tol && (back.face == NONE || hit.t > back.t) {
                back = Exit(f, hit.t);
            }
            if hit.t >= t_in - tol {
                if hit.ok && (best.face == NONE || hit.t < best.t) {
                    best = Exit(f, hit.t);
                } else if !hit.ok && f != entry && hit.miss <= e_nudge_tol
                    && (near.face == NONE || hit.miss < near_miss) {
                    near = Exit(f, hit.t);
                    near_miss = hit.miss;
                }
            }
        }
    }
    if strict_exit {
        return best;
    }
    if best.face == NONE && back.face != NONE {
        // Only exits behind t_in: t is rounding there (the march clamps it to t_in).
        nudges += 1u;
        return back;
    }
    if best.face == NONE && near.face != NONE {
        nudges += 1u;
        return near;
    }
    return best;
}

fn sort4(x: vec4<u32>) -> vec4<u32> {
    var a = x;
    // Sorting network (5 compare-exchanges).
    var lo = min(a.x, a.y); var hi = max(a.x, a.y); a.x = lo; a.y = hi;
    lo = min(a.z, a.w); hi = max(a.z, a.w); a.z = lo; a.w = hi;
    lo = min(a.x, a.z); hi = max(a.x, a.z); a.x = lo; a.z = hi;
    lo = min(a.y, a.w); hi = max(a.y, a.w); a.y = lo; a.w = hi;
    lo = min(a.y, a.z); hi = max(a.y, a.z); a.y = lo; a.z = hi;
    return a;
}

// ---- isoparametric interpolation (crates/march/src/shape.rs) ----

var<private> sh_w: array<f32, 8>;
var<private> sh_d: array<vec3<f32>, 8>;

fn shape(t: u32, r: vec3<f32>) {
    let u = r.x;
    let v = r.y;
    let w = r.z;
    let a = 1.0 - u;
    let b = 1.0 - v;
    let c = 1.0 - w;
    switch t {
        case 0u {
            sh_w[0] = 1.0 - u - v - w;
            sh_w[1] = u;
            sh_w[2] = v;
            sh_w[3] = w;
            sh_d[0] = vec3<f32>(-1.0, -1.0, -1.0);
            sh_d[1] = vec3<f32>(1.0, 0.0, 0.0);
            sh_d[2] = vec3<f32>(0.0, 1.0, 0.0);
            sh_d[3] = vec3<f32>(0.0, 0.0, 1.0);
        }
        case 1u {
            sh_w[0] = a * b * c;
            sh_w[1] = u * b * c;
            sh_w[2] = u * v * c;
            sh_w[3] = a * v * c;
            sh_w[4] = w;
            sh_d[0] = vec3<f32>(-b * c, -a * c, -a * b);
            sh_d[1] = vec3<f32>(b * c, -u * c, -u * b);
            sh_d[2] = vec3<f32>(v * c, u * c, -u * v);
            sh_d[3] = vec3<f32>(-v * c, a * c, -a * v);
            sh_d[4] = vec3<f32>(0.0, 0.0, 1.0);
        }
        case 2u {
            let s = 1.0 - u - v;
            sh_w[0] = s * c;
            sh_w[1] = u * c;
            sh_w[2] = v * c;
            sh_w[3] = s * w;
            sh_w[4] = u * w;
            sh_w[5] = v * w;
            sh_d[0] = vec3<f32>(-c, -c, -s);
            sh_d[1] = vec3<f32>(c, 0.0, -u);
            sh_d[2] = vec3<f32>(0.0, c, -v);
            sh_d[3] = vec3<f32>(-w, -w, s);
            sh_d[4] = vec3<f32>(w, 0.0, u);
            sh_d[5] = vec3<f32>(0.0, w, v);
        }
        default {
            sh_w[0] = a * b * c;
            sh_w[1] = u * b * c;
            sh_w[2] = u * v * c;
            sh_w[3] = a * v * c;
            sh_w[4] = a * b * w;
            sh_w[5] = u * b * w;
            sh_w[6] = u * v * w;
            sh_w[7] = a * v * w;
            sh_d[0] = vec3<f32>(-b * c, -a * c, -a * b);
            sh_d[1] = vec3<f32>(b * c, -u * c, -u * b);
            sh_d[2] = vec3<f32>(v * c, u * c, -u * v);
            sh_d[3] = vec3<f32>(-v * c, a * c, -a * v);
            sh_d[4] = vec3<f32>(-b * w, -a * w, a * b);
            sh_d[5] = vec3<f32>(b * w, -u * w, u * b);
            sh_d[6] = vec3<f32>(v * w, u * w, u * v);
            sh_d[7] = vec3<f32>(-v * w, a * w, a * v);
        }
    }
}

fn centre(t: u32) -> vec3<f32> {
    switch t {
        case 0u {
            return vec3<f32>(0.25, 0.25, 0.25);
        }
        case 1u {
            return vec3<f32>(0.5, 0.5, 0.2);
        }
        case 2u {
            return vec3<f32>(1.0 / 3.0, 1.0 / 3.0, 0.5);
        }
        default {
            return vec3<f32>(0.5, 0.5, 0.5);
        }
    }
}

fn clamp_reference(t: u32, r: vec3<f32>) -> vec3<f32> {
    let c = clamp(r, vec3<f32>(0.0), vec3<f32>(1.0));
    if t == 0u {
        let s = c.x + c.y + c.z;
        if s > 1.0 {
            return c / s;
        }
    } else if t == 2u {
        let s = c.x + c.y;
        if s > 1.0 {
            return vec3<f32>(c.x / s, c.y / s, c.z);
        }
    }
    return c;
}

fn det3(c0: vec3<f32>, c1: vec3<f32>, c2: vec3<f32>) -> f32 {
    return dot(c0, cross(c1, c2));
}

// Damped Newton from the centre (shape::locate); leaves the weights in sh_w.
// `q` is relative to the element's vertex 0, like e_w.
fn locate(t: u32, q: vec3<f32>) {
    // Tets: the map is linear, x = Σ r_k (v_k − v_0): one Cramer solve is exact (the CPU's
    // closed-form tet inverse); Newton only if the tet is degenerate.
    if t == 0u {
        let d = det3(e_w[1], e_w[2], e_w[3]);
        if abs(d) > 0.0 && is_finite(d) {
            let r = vec3<f32>(det3(q, e_w[2], e_w[3]), det3(e_w[1], q, e_w[3]), det3(e_w[1], e_w[2], q)) / d;
            if is_finite(r.x) && is_finite(r.y) && is_finite(r.z) {
                shape(0u, clamp_reference(0u, r));
                return;
            }
        }
    }
    let n = num_vertices(t);
    var r = centre(t);
    for (var it = 0u; it < 16u; it++) {
        shape(t, r);
        var x = vec3<f32>(0.0);
        // Jacobian columns: ∂x/∂u, ∂x/∂v, ∂x/∂w.
        var ju = vec3<f32>(0.0);
        var jv = vec3<f32>(0.0);
        var jw = vec3<f32>(0.0);
        for (var i = 0u; i < 8u; i++) {
            if i >= n {
                break;
            }
            let p = e_w[i];
            x += sh_w[i] * p;
            ju += p * sh_d[i].x;
            jv += p * sh_d[i].y;
            jw += p * sh_d[i].z;
        }
        let f = x - q;
        let d = det3(ju, jv, jw);
        if !(abs(d) > 0.0) || !is_finite(d) {
            break;
        }
        // Cramer's rule.
        let dr = vec3<f32>(det3(f, jv, jw), det3(ju, f, jw), det3(ju, jv, f)) / d;
        let mx = max(max(abs(dr.x), abs(dr.y)), abs(dr.z));
        if !is_finite(mx) {
            break;
        }
        var step = 1.0;
        if mx > 0.5 {
            step = 0.5 / mx;
        }
        r -= step * dr;
        // The CPU stops at 1e-12 in f64; this is f32's converged level.
        if mx * step < 1e-6 {
            break;
        }
    }
    shape(t, clamp_reference(t, r));
}

fn scalar_at(ts: f32) -> f32 {
    if cp.association == 1u {
        return scalars[cl].data[cp.cell_base[e_type] + e_index];
    }
    let q = (ray_o - e_origin) + ts * ray_d;
    locate(e_type, q);
    let n = num_vertices(e_type);
    var s = 0.0;
    for (var k = 0u; k < 8u; k++) {
        if k >= n {
            break;
        }
        s += sh_w[k] * scalars[cl].data[e_ids[k]];
    }
    return s;
}

// ---- transfer function (crates/march/src/optics.rs) ----

fn tf_x(k: u32) -> f32 {
    return tf_points[5u * k];
}
fn tf_rgba(k: u32) -> vec4<f32> {
    let b = 5u * k;
    return vec4<f32>(tf_points[b + 1u], tf_points[b + 2u], tf_points[b + 3u], tf_points[b + 4u]);
}

// Colour and opacity at scalar s (opacity clamped to [0, 1]; 1 − a is floored separately).
fn tf_eval(s: f32) -> vec4<f32> {
    let n = prm.tf_count;
    if n == 0u {
        return vec4<f32>(0.0);
    }
    var x = 0.5;
    if prm.tf_w > 0.0 {
        x = (s - cp.tf_lo) / prm.tf_w;
    }
    var out: vec4<f32>;
    if x <= tf_x(0u) || !is_finite(x) {
        out = tf_rgba(0u);
    } else if x >= tf_x(n - 1u) {
        out = tf_rgba(n - 1u);
    } else {
        var k = 0u;
        for (var it = 0u; it < n; it++) {
            if k + 1u < n && tf_x(k + 1u) < x {
                k += 1u;
            } else {
                break;
            }
        }
        let a0 = tf_rgba(k);
        let a1 = tf_rgba(k + 1u);
        let w = tf_x(k + 1u) - tf_x(k);
        var f = 1.0;
        if w > 0.0 {
            f = (x - tf_x(k)) / w;
        }
        out = a0 + f * (a1 - a0);
    }
    out.w = clamp(out.w, 0.0, 1.0);
    return out;
}

fn opacity() -> f32 {
    return 1.0 - acc_trans;
}

// Integrates [t0, t1) of the current element. Returns false when the sample budget ran out.
fn integrate(t0: f32, t1: f32) -> bool {
    if prm.mode == MODE_ELEMENT_COUNT {
        acc_value += 1.0;
        return true;
    }
    if prm.mode == MODE_PATH_LENGTH {
        acc_value += t1 - t0;
        return true;
    }
    if prm.mode == MODE_EXACT {
        integrate_exact(t0, t1);
        return true;
    }
    let dt = prm.dt;
    // The first k >= 1 with k·dt >= t0 (no sample at the eye), computed with the same f32
    // product as the loop test, so adjacent elements never share or drop a sample.
    var k = i32(ceil(t0 / dt));
    if f32(k) * dt < t0 {
        k += 1;
    } else if f32(k - 1) * dt >= t0 {
        k -= 1;
    }
    k = max(k, 1);
    // In a tet a point field is linear along the chord: two inverse maps per element (at the
    // chord's ends, made only when a sample falls in it), as the CPU does.
    let linear = e_type == 0u && cp.association == 0u;
    var have_ends = false;
    var sa = 0.0;
    var sb = 0.0;
    loop {
        let ts = f32(k) * dt;
        if !(ts < t1) {
            break;
        }
        if samples_left == 0u {
            return false;
        }
        samples_left -= 1u;
        var sv: f32;
        if linear {
            if !have_ends {
                sa = scalar_at(t0);
                sb = scalar_at(t1);
                have_ends = true;
            }
            sv = sa;
            if t1 > t0 {
                sv = sa + (sb - sa) * ((ts - t0) / (t1 - t0));
            }
        } else {
            sv = scalar_at(ts);
        }
        let c = tf_eval(sv);
        if c.w > 0.0 {
            let alpha = 1.0 - pow(max(1.0 - c.w, MIN_TRANSMIT), prm.alpha_exp);
            acc_rgb += (acc_trans * alpha) * c.xyz;
            acc_trans *= 1.0 - alpha;
            if opacity() >= prm.early_termination {
                return true;
            }
        }
        k += 1;
    }
    return true;
}

// ---- lost-ray recovery among the neighbours ----

fn mbox_reset() {
    for (var k = 0u; k < 4u; k++) {
        mbox[k] = NONE;
        mbox_t[k] = 0.0;
    }
    mbox_pos = 0u;
}

// Whether element `rec`, entered at t0, was visited within the last 4 steps with no progress
// since (a cycle); records the visit either way.
fn mbox_cycle(rec: u32, t0: f32) -> bool {
    var cycle = false;
    for (var k = 0u; k < 4u; k++) {
        cycle = cycle || (mbox[k] == rec && t0 <= mbox_t[k]);
    }
    mbox[mbox_pos] = rec;
    mbox_t[mbox_pos] = t0;
    mbox_pos = (mbox_pos + 1u) & 3u;
    return cycle;
}

fn in_mbox(rec: u32) -> bool {
    return mbox[0] == rec || mbox[1] == rec || mbox[2] == rec || mbox[3] == rec;
}

// The face (of the loaded element) through which the ray enters it, by the exact test on the
// reversed triangles, with the largest t <= t_max; NONE if none.
fn entry_face_upto(t_max: f32) -> Exit {
    var best = Exit(NONE, 0.0);
    let nf = num_faces(e_type);
    for (var f = 0u; f < 6u; f++) {
        if f >= nf {
            break;
        }
        let s = face_slots(e_type, f);
        let hits = face_hits(s, true);
        for (var h = 0u; h < 2u; h++) {
            let hit = hits[h];
            if hit.ok && hit.t <= t_max && (best.face == NONE || hit.t > best.t) {
                best = Exit(f, hit.t);
            }
        }
    }
    return best;
}

// Is the loaded element one the ray really crosses at t0 (an entry by the exact test at or
// before t0 + slack, an exit by the exact test at or after t0 − tol)? Returns its entry face.
fn crosses_at(t0: f32) -> u32 {
    let tol = 1e-6 * (abs(t0) + 1.0);
    let en = entry_face_upto(t0 + 64.0 * tol);
    if en.face == NONE {
        return NONE;
    }
    strict_exit = true;
    let ex = exit_face(en.face, t0);
    strict_exit = false;
    if ex.face == NONE || ex.t < t0 - tol {
        return NONE;
    }
    return en.face;
}

// The march found no exit in element (t, i) (ids in e_ids) at t0, not even within rounding:
// the f32 ray does not cross it (it was handed an entry found with other arithmetic, or a
// rounding decision sent it here). Looks among the element's face neighbours and theirs (two
// rings, at most 6 + 36 elements), skipping `avoid` (the element it came from) and the mailbox's
// elements (as the CPU's `recover` does), for one the ray
// crosses at t0; on success that element is loaded (e_*), and its packed record and entry face
// are returned; else (NONE, NONE).
fn recover(t: u32, i: u32, t0: f32, avoid: u32) -> vec2<u32> {
    var ids0: array<u32, 8>;
    for (var k = 0u; k < 8u; k++) {
        ids0[k] = e_ids[k];
    }
    let here = (i << 2u) | t;
    let nf0 = num_faces(t);
    for (var ring = 0u; ring < 2u; ring++) {
        for (var f0 = 0u; f0 < 6u; f0++) {
            if f0 >= nf0 {
                break;
            }
            let nb = neighbors[cl].data[cp.nb_base[t] + i * nf0 + f0];
            if nb == NONE || nb == avoid || in_mbox(nb) {
                continue;
            }
            let nt = nb & 3u;
            let ni = nb >> 2u;
            if ni >= cp.elem_count[nt] {
                continue;
            }
            let s0 = face_slots(t, f0);
            let quad0 = s0.w != 255u;
            var fv0 = vec4<u32>(ids0[s0.x], ids0[s0.y], ids0[s0.z], NONE);
            if quad0 {
                fv0.w = ids0[s0.w];
            }
            if !reconstruct(nt, ni, fv0, select(3u, 4u, quad0)) {
                continue;
            }
            var ids1: array<u32, 8>;
            for (var k = 0u; k < 8u; k++) {
                ids1[k] = r_ids[k];
            }
            if ring == 0u {
                accept();
                load(nt, ni);
                let en = crosses_at(t0);
                if en != NONE {
                    return vec2<u32>(nb, en);
                }
                continue;
            }
            // Ring 2: the neighbours of nb.
            let nf1 = num_faces(nt);
            for (var f1 = 0u; f1 < 6u; f1++) {
                if f1 >= nf1 {
                    break;
                }
                let nb2 = neighbors[cl].data[cp.nb_base[nt] + ni * nf1 + f1];
                if nb2 == NONE || nb2 == avoid || nb2 == here || in_mbox(nb2) {
                    continue;
                }
                let mt = nb2 & 3u;
                let mi = nb2 >> 2u;
                if mi >= cp.elem_count[mt] {
                    continue;
                }
                let s1 = face_slots(nt, f1);
                let quad1 = s1.w != 255u;
                var fv1 = vec4<u32>(ids1[s1.x], ids1[s1.y], ids1[s1.z], NONE);
                if quad1 {
                    fv1.w = ids1[s1.w];
                }
                if !reconstruct(mt, mi, fv1, select(3u, 4u, quad1)) {
                    continue;
                }
                accept();
                load(mt, mi);
                let en = crosses_at(t0);
                if en != NONE {
                    return vec2<u32>(nb2, en);
                }
            }
        }
    }
    return vec2<u32>(NONE, NONE);
}

// ---- exact mode (crates/march/src/lib.rs, `integrate` and `exact_linear`) ----
//
// The chord [t0, t1) of the element is integrated without dt: in a tet (point field) or any
// element with a cell field, s is linear along the chord: one piece between the scalars at its
// ends; in pyramids, wedges and hexes the chord is cut into 4 pieces with s linear on each
// between isoparametric values at their ends (the CPU's documented approximation). Each piece is
// cut at the transfer function's break points; on each sub-piece a and c are linear, so the
// optical depth is closed form and the emission ∫ c σ e^{−τ} is 5-point Gauss–Legendre, as on
// the CPU. f32 care: −ln(1 − a) by an atanh series for a < 1/4 (GPU `log` has only ~2^-21
// absolute accuracy near 1, which would be a relative error of 1e-2 at a = 1e-4); the mean of
// −ln(1 − a) over a linear piece as −ln(1 − a_lo) + D(y) with y = (a_hi − a_lo)/(1 − a_lo) and
// D a series of positive terms for y < 1/4 (the closed form (P(w_b) − P(w_a))/Δa divides a
// cancellation by Δa → 0); no division by a small Δa anywhere.

// −ln(1 − a) for a in [0, 1], with 1 − a floored at MIN_TRANSMIT (the CPU clamps a to 1 − 1e-9).
fn neg_log1m(a: f32) -> f32 {
    if a < 0.25 {
        // −ln(1 − a) = 2 atanh(z), z = a / (2 − a) <= 1/7: 6 odd terms, truncation < 1e-11.
        let z = a / (2.0 - a);
        let z2 = z * z;
        let p = 1.0 + z2 * (1.0 / 3.0 + z2 * (0.2 + z2 * (1.0 / 7.0 + z2 * (1.0 / 9.0 + z2 * (1.0 / 11.0)))));
        return 2.0 * z * p;
    }
    return -log(max(1.0 - a, MIN_TRANSMIT));
}

// Mean of −ln(1 − a) over a linear in [p, q] (either order): with lo <= hi and
// w = 1 − a, it is −ln(w_lo) + D(y), y = 1 − w_hi / w_lo in [0, 1),
// D(y) = 1 + (1 − y) ln(1 − y) / y = Σ_{j>=1} y^j / (j (j + 1)) (every term positive: no
// cancellation against −ln(w_lo)); D(0) = 0 is the limit for a constant piece.
fn mean_neg_log1m(p: f32, q: f32) -> f32 {
    let lo = min(p, q);
    let hi = max(p, q);
    let w_lo = max(1.0 - lo, MIN_TRANSMIT);
    let y = (hi - lo) / w_lo;
    var d: f32;
    if y < 0.25 {
        // 10 terms: truncation < y^11 / 132 < 2e-9 at y = 1/4.
        d = y * (1.0 / 2.0 + y * (1.0 / 6.0 + y * (1.0 / 12.0 + y * (1.0 / 20.0 + y * (1.0 / 30.0
            + y * (1.0 / 42.0 + y * (1.0 / 56.0 + y * (1.0 / 72.0 + y * (1.0 / 90.0 + y * (1.0 / 110.0))))))))));
    } else {
        let w_hi = max(1.0 - hi, MIN_TRANSMIT);
        let r = min(w_hi / w_lo, 0.75);
        d = 1.0 + r * log(r) / (1.0 - r);
    }
    return neg_log1m(lo) + d;
}

// Normalised scalar (CPU: TransferFunction::normalise).
fn tf_norm(s: f32) -> f32 {
    if prm.tf_w > 0.0 {
        return (s - cp.tf_lo) / prm.tf_w;
    }
    return 0.5;
}

// The transfer-function region containing normalised x: k in [0, n − 2] for [x_k, x_{k+1}],
// n − 1 right of the last point, NONE left of the first (n >= 1).
fn tf_region(x: f32) -> u32 {
    let n = prm.tf_count;
    if !(x > tf_x(0u)) {
        return NONE;
    }
    var k = 0u;
    for (var it = 0u; it < n; it++) {
        if k + 1u < n && tf_x(k + 1u) < x {
            k += 1u;
        } else {
            break;
        }
    }
    return k;
}

// Colour and opacity at normalised x by region r's linear formula (x may lie on its ends).
fn tf_in_region(r: u32, x: f32) -> vec4<f32> {
    let n = prm.tf_count;
    var out: vec4<f32>;
    if r == NONE {
        out = tf_rgba(0u);
    } else if r + 1u >= n {
        out = tf_rgba(n - 1u);
    } else {
        let a0 = tf_rgba(r);
        let a1 = tf_rgba(r + 1u);
        let w = tf_x(r + 1u) - tf_x(r);
        var f = 1.0;
        if w > 0.0 {
            f = clamp((x - tf_x(r)) / w, 0.0, 1.0);
        }
        out = a0 + f * (a1 - a0);
    }
    out.w = clamp(out.w, 0.0, 1.0);
    return out;
}

// Opacity at normalised x.
fn tf_alpha_at(x: f32) -> f32 {
    return tf_in_region(tf_region(x), x).w;
}

// True when the opacity is zero over the whole range [min, max] of the loaded element's scalar
// values (CPU: `TransferFunction::is_empty_over`) — not merely at the vertex values: a bump of
// the transfer function can sit between them. Every interpolated value lies in that range (the
// shape functions are a partition of unity, non-negative inside the element, and the inverse
// map is clamped to the element), so nothing the element could add is skipped.
fn transparent_element() -> bool {
    if prm.tf_count == 0u {
        return true;
    }
    var lo: f32;
    var hi: f32;
    if cp.association == 1u {
        lo = scalars[cl].data[cp.cell_base[e_type] + e_index];
        hi = lo;
    } else {
        lo = scalars[cl].data[e_ids[0]];
        hi = lo;
        let n = num_vertices(e_type);
        for (var k = 1u; k < 8u; k++) {
            if k >= n {
                break;
            }
            let v = scalars[cl].data[e_ids[k]];
            lo = min(lo, v);
            hi = max(hi, v);
        }
    }
    let x0 = tf_norm(lo);
    let x1 = tf_norm(hi);
    if !is_finite(x0) || !is_finite(x1) {
        return false;
    }
    if tf_alpha_at(x0) > 0.0 || tf_alpha_at(x1) > 0.0 {
        return false;
    }
    for (var k = 0u; k < prm.tf_count; k++) {
        let x = tf_x(k);
        if x > x0 && x < x1 && tf_rgba(k).w > 0.0 {
            return false;
        }
    }
    return true;
}

// Gauss–Legendre nodes on [0, 1] and half-weights (the CPU's 5-point rule).
fn gl_node(k: u32) -> vec2<f32> {
    var x = array<f32, 5>(-0.906179845938664, -0.538469310105683, 0.0, 0.538469310105683, 0.906179845938664);
    var w = array<f32, 5>(0.236926885056189, 0.478628670499366, 0.568888888888889, 0.478628670499366, 0.236926885056189);
    return vec2<f32>(0.5 * (x[k] + 1.0), 0.5 * w[k]);
}

// One piece of length l over which x goes linearly from xa to xb inside one TF region. The
// emission is 5-point Gauss–Legendre on adaptive sub-pieces (CPU: `exact.rs`, `piece`): each
// grows τ by at most EXACT_SUB_TAU and changes 1 − a by at most a factor EXACT_W_RATIO (σ is
// logarithmically singular at a = 1), until τ passes EXACT_TAU_CUTOFF; the transmittance of the
// whole piece is the closed form.
const EXACT_SUB_TAU: f32 = 0.5;
const EXACT_W_RATIO: f32 = 1.5;
const EXACT_TAU_CUTOFF: f32 = 40.0;
const EXACT_MAX_SUB: u32 = 128u;

fn exact_piece(xa: f32, xb: f32, l: f32) {
    let r = tf_region(0.5 * (xa + xb));
    let ca = tf_in_region(r, xa);
    let cb = tf_in_region(r, xb);
    let lu = l * prm.alpha_exp;
    let total = lu * mean_neg_log1m(ca.w, cb.w);
    if !(total > 0.0) {
        return;
    }
    var rgb = vec3<f32>(0.0);
    var g0 = 0.0;
    var tau0 = 0.0;
    for (var it = 0u; it < EXACT_MAX_SUB; it++) {
        var dg = 1.0 - g0;
        if it + 1u < EXACT_MAX_SUB {
            for (var h = 0u; h < 40u; h++) {
                let a0 = clamp(ca.w + (cb.w - ca.w) * g0, 0.0, 1.0);
                let a1 = clamp(ca.w + (cb.w - ca.w) * (g0 + dg), 0.0, 1.0);
                let w0 = max(1.0 - a0, MIN_TRANSMIT);
                let w1 = max(1.0 - a1, MIN_TRANSMIT);
                let grow = lu * max(neg_log1m(a0), neg_log1m(a1)) * dg;
                if grow <= EXACT_SUB_TAU && max(w0, w1) <= EXACT_W_RATIO * min(w0, w1) {
                    break;
                }
                dg *= 0.5;
            }
        }
        var g1 = g0 + dg;
        if dg >= 1.0 - g0 {
            g1 = 1.0;
        }
        let c0 = ca + (cb - ca) * g0;
        for (var k = 0u; k < 5u; k++) {
            let gw = gl_node(k);
            let g = g0 + (g1 - g0) * gw.x;
            let c = ca + (cb - ca) * g;
            let a = clamp(c.w, 0.0, 1.0);
            // σ(g) l and τ(g) = τ(g0) + l/u · (g − g0) · mean(−ln(1 − a)) over [g0, g].
            let sigma_l = neg_log1m(a) * lu;
            let tau = tau0 + lu * (g - g0) * mean_neg_log1m(c0.w, a);
            rgb += (gw.y * (g1 - g0) * sigma_l * exp(-tau)) * c.xyz;
        }
        let c1 = ca + (cb - ca) * g1;
        tau0 += lu * (g1 - g0) * mean_neg_log1m(c0.w, c1.w);
        g0 = g1;
        if g0 >= 1.0 || tau0 > EXACT_TAU_CUTOFF {
            break;
        }
    }
    acc_rgb += acc_trans * rgb;
    acc_trans *= exp(-total);
}

// Exact emission–absorption along a chord of length `len` over which s goes linearly from s0 to
// s1 (CPU: `exact_linear`): cut at the break points, crossed in the direction of travel.
fn exact_linear(s0: f32, s1: f32, len: f32) {
    let n = prm.tf_count;
    if !(len > 0.0) || n == 0u {
        return;
    }
    var x0 = tf_norm(s0);
    var x1 = tf_norm(s1);
    if !is_finite(x0) || !is_finite(x1) {
        // The CPU evaluates a non-finite scalar as the first point's value.
        x0 = tf_x(0u) - 1.0;
        x1 = x0;
    }
    let dx = x1 - x0;
    let up = dx > 0.0;
    var fa = 0.0;
    var j = 0u;
    for (var piece = 0u; piece <= n; piece++) {
        // The next break point strictly inside (fa, 1) in the direction of travel.
        var fb = 1.0;
        for (var it = 0u; it < n; it++) {
            if j >= n || dx == 0.0 {
                break;
            }
            let k = select(n - 1u - j, j, up);
            j += 1u;
            let f = (tf_x(k) - x0) / dx;
            if f > fa && f < 1.0 {
                fb = f;
                break;
            }
        }
        let l = (fb - fa) * len;
        if l > 0.0 {
            exact_piece(x0 + dx * fa, x0 + dx * fb, l);
        }
        if fb >= 1.0 {
            break;
        }
        fa = fb;
    }
}

// The current element's chord [t0, t1) in exact mode.
fn integrate_exact(t0: f32, t1: f32) {
    let len = t1 - t0;
    if !(len > 0.0) {
        return;
    }
    var pieces = 4u;
    if e_type == 0u || cp.association == 1u {
        pieces = 1u;
    }
    var ta = t0;
    var sa = scalar_at(t0);
    for (var k = 1u; k <= 4u; k++) {
        if k > pieces {
            break;
        }
        var tb = t1;
        if k < pieces {
            tb = t0 + len * f32(k) / f32(pieces);
        }
        let sb = scalar_at(tb);
        exact_linear(sa, sb, tb - ta);
        ta = tb;
        sa = sb;
    }
}

const CROSS_OK: u32 = 0u;
// The face is on the cluster's shell: no neighbour.
const CROSS_BOUNDARY: u32 = 1u;
// The neighbour's record or face does not match (a corrupt table): the segment is lost.
const CROSS_NO_MATCH: u32 = 2u;

// Steps from the loaded element (t, i) through its face `f` into the face neighbour: on
// CROSS_OK its ids are in e_ids (accepted) and (CROSS_OK, type, index, entry face) is returned.
fn cross_face(t: u32, i: u32, f: u32) -> vec4<u32> {
    let nb = neighbors[cl].data[cp.nb_base[t] + i * num_faces(t) + f];
    if nb == NONE {
        return vec4<u32>(CROSS_BOUNDARY, 0u, 0u, 0u);
    }
    let nt = nb & 3u;
    let ni = nb >> 2u;
    if ni >= cp.elem_count[nt] {
        return vec4<u32>(CROSS_NO_MATCH, 0u, 0u, 0u);
    }
    // The shared face's ids, from the current element; the neighbour from its record.
    let s = face_slots(t, f);
    let quad = s.w != 255u;
    var fv = vec4<u32>(e_ids[s.x], e_ids[s.y], e_ids[s.z], NONE);
    if quad {
        fv.w = e_ids[s.w];
    }
    if !reconstruct(nt, ni, fv, select(3u, 4u, quad)) {
        return vec4<u32>(CROSS_NO_MATCH, 0u, 0u, 0u);
    }
    let nf = matching_face(sort4(fv), quad, nt);
    if nf == NONE {
        return vec4<u32>(CROSS_NO_MATCH, 0u, 0u, 0u);
    }
    accept();
    return vec4<u32>(CROSS_OK, nt, ni, nf);
}

fn finish(idx: u32, sg: Segment, steps: u32, lost: u32, t_out: f32) {
    var rgba: vec4<f32>;
    if prm.mode == MODE_VOLUME || prm.mode == MODE_EXACT {
        rgba = vec4<f32>(acc_rgb, 1.0 - acc_trans);
    } else {
        rgba = vec4<f32>(acc_value, acc_value, acc_value, 0.0);
    }
    out_fragments[idx] = Fragment(rgba, sg.t_in, sg.cluster, 0u, 0u);
    out_results[idx] = MarchResult(steps, lost, t_out, nudges, recoveries, 0u, 0u, 0u);
}

@compute @workgroup_size(64)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let w = linear_workgroup(wg, nwg);
    var idx = 0u;
    if prm.fixed_slot == NONE {
        // Every cluster's segments: the workgroup's cluster is the last one whose first
        // workgroup is at or before it (seg_range: per cluster first segment, count, first
        // workgroup; the total of workgroups after the last cluster).
        let nc = min(prm.cluster_count, MAX_MARCH_CLUSTERS);
        if w >= seg_range[4u * nc + 2u] {
            return;
        }
        var lo = 0u;
        var hi = nc;
        for (var it = 0u; it < 8u; it++) {
            if lo + 1u >= hi {
                break;
            }
            let mid = (lo + hi) / 2u;
            if seg_range[4u * mid + 2u] <= w {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        cl = lo;
        let local = (w - seg_range[4u * cl + 2u]) * 64u + li;
        if local >= seg_range[4u * cl + 1u] {
            return;
        }
        idx = seg_range[4u * cl] + local;
        if idx >= prm.segment_count {
            return;
        }
    } else {
        let local = w * 64u + li;
        if local >= min(prm.segment_count, seg_range[1]) {
            return;
        }
        idx = seg_range[0] + local;
        cl = prm.fixed_slot;
    }
    let sg = segments[idx];
    if cl >= min(MAX_MARCH_CLUSTERS, arrayLength(&cluster_params))
        || (prm.fixed_slot == NONE && sg.cluster != cl) {
        out_fragments[idx] = Fragment(vec4<f32>(0.0), sg.t_in, sg.cluster, 0u, 0u);
        out_results[idx] = MarchResult(0u, LOST_BAD_INPUT, sg.t_in, 0u, 0u, 0u, 0u, 0u);
        return;
    }
    cp = cluster_params[cl];
    acc_rgb = vec3<f32>(0.0);
    acc_trans = 1.0;
    acc_value = 0.0;
    samples_left = prm.max_samples;
    nudges = 0u;
    recoveries = 0u;

    var t = sg.rec & 3u;
    var i = sg.rec >> 2u;
    var entry = sg.face;
    var t0 = sg.t_in;
    // face = NONE: the segment starts at the eye inside element `rec` (no entry face), whose
    // ids are origins[8 · pad0 ..].
    if sg.rec == NONE || i >= cp.elem_count[t]
        || ((entry & ~EYE_INSIDE) >= num_faces(t) && entry != NONE)
        || sg.pixel >= prm.pixel_count
        || !is_finite(t0) {
        finish(idx, sg, 0u, LOST_BAD_INPUT, t0);
        return;
    }
    let nv = cp.vertex_count;
    let d = pixel_dir(camera, sg.pixel);
    // EYE_INSIDE | face: the eye is inside the cluster; the segment names the shell face through
    // which the ray leaves it (t_exit), and the eye's element is found by walking back from
    // there (the walk's locating phase, below).
    let eye_inside = entry != NONE && (entry & EYE_INSIDE) != 0u;
    if eye_inside {
        entry = entry & ~EYE_INSIDE;
        if entry >= num_faces(t) || !is_finite(sg.t_exit) {
            finish(idx, sg, 0u, LOST_BAD_INPUT, t0);
            return;
        }
    }
    if entry == NONE {
        let o = 8u * sg.pad0;
        if o + 8u > arrayLength(&origins) {
            finish(idx, sg, 0u, LOST_BAD_INPUT, t0);
            return;
        }
        for (var k = 0u; k < 8u; k++) {
            r_ids[k] = origins[o + k];
        }
    } else {
        // A shell face (the entry, or the exit of an eye-inside segment): the whole face's ids
        // from the shell-face table.
        let row = shell_row(sg.rec, entry);
        if row == NONE {
            finish(idx, sg, 0u, LOST_BAD_INPUT, t0);
            return;
        }
        let b = 6u * row;
        let fv = vec4<u32>(shell_faces[cl].data[b + 2u], shell_faces[cl].data[b + 3u], shell_faces[cl].data[b + 4u], shell_faces[cl].data[b + 5u]);
        let n = select(4u, 3u, fv.w == NONE);
        if !reconstruct(t, i, fv, n) || matching_face(sort4(fv), n == 4u, t) != entry {
            finish(idx, sg, 0u, LOST_BAD_INPUT, t0);
            return;
        }
    }
    for (var k = 0u; k < 8u; k++) {
        if k < num_vertices(t) && r_ids[k] >= nv {
            finish(idx, sg, 0u, LOST_BAD_INPUT, t0);
            return;
        }
    }
    accept();

    // One walk for both phases, so that the stepping code (load, exit test, recovery, crossing)
    // has one call site each (GPU compilers inline every call; two copies doubled the kernel's
    // code and halved its speed):
    // - locating (eye inside): the element holding the eye, found by walking the REVERSED ray
    //   back from the shell: element (t, i) is entered on the reversed ray through face `entry`
    //   (the forward ray's exit from the cluster) at s = −t_exit; the walk ends in the element the
    //   reversed ray leaves at s >= 0 (the eye lies in it), with the march's mailbox and recovery
    //   (CPU twin: `MarchCluster::locate_origin_from`), at most prm.max_steps elements, steps not
    //   counted; then the march starts there at t = 0 with no entry face;
    // - marching: element by element along the ray from t0, integrating each element's piece.
    var locating = eye_inside;
    if locating {
        set_ray(cp.eye, -d);
        t0 = -sg.t_exit;
    } else {
        set_ray(cp.eye, d);
    }
    var steps = 0u;
    var located_steps = 0u;
    var lost = 0u;
    // The element the walk came from (never a recovery's target).
    var prev = NONE;
    // The march recovered into (t, i), which `recover` left loaded: only its exit test remains.
    var recovered = false;
    strict_exit = false;
    mbox_reset();
    loop {
        var ex = Exit(NONE, 0.0);
        if recovered {
            recovered = false;
            ex = exit_face(entry, t0);
            if ex.face == NONE {
                lost = LOST_NO_EXIT;
                break;
            }
        } else {
            if locating {
                if located_steps >= prm.max_steps {
                    lost = LOST_NO_EXIT;
                    break;
                }
                located_steps += 1u;
            } else {
                if steps >= prm.max_steps {
                    lost = LOST_STEP_LIMIT;
                    break;
                }
                steps += 1u;
            }
            load(t, i);
            if !mbox_cycle((i << 2u) | t, t0) {
                ex = exit_face(entry, t0);
            }
        }
        if ex.face == NONE {
            // Not crossed by the f32 ray: go on in a neighbour it does cross, if any.
            let r = recover(t, i, t0, prev);
            if r.x == NONE {
                lost = LOST_NO_EXIT;
                break;
            }
            t = r.x & 3u;
            i = r.x >> 2u;
            entry = r.y;
            // Marching: `recover` left that element loaded; locating: it is walked as entered.
            if !locating {
                recoveries += 1u;
                recovered = true;
            }
            continue;
        }
        // Locating: the reversed ray leaves this element at s >= 0, so the eye lies in it.
        var found = locating && ex.t >= 0.0;
        if !found {
            if locating {
                t0 = max(ex.t, t0);
            } else {
                let t1 = max(ex.t, t0);
                if (prm.mode == MODE_VOLUME || prm.mode == MODE_EXACT) && transparent_element() {
                    // Crossed without sampling (adds nothing); the march goes on.
                } else if !integrate(t0, t1) {
                    lost = LOST_SAMPLE_LIMIT;
                    break;
                }
                t0 = t1;
                if opacity() >= prm.early_termination {
                    break;
                }
            }
            let c = cross_face(t, i, ex.face);
            if c.x == CROSS_BOUNDARY {
                // Locating: the reversed ray left the cluster at the eye (within rounding).
                found = locating && ex.t >= -1e-6 * (abs(ex.t) + 1.0) - e_nudge_tol;
                if !found {
                    if locating {
                        lost = LOST_NO_EXIT;
                    }
                    break;
                }
            } else if c.x != CROSS_OK {
                lost = select(LOST_NO_MATCH, LOST_NO_EXIT, locating);
                break;
            } else {
                prev = (i << 2u) | t;
                t = c.y;
                i = c.z;
                entry = c.w;
                continue;
            }
        }
        // Found the eye's element (t, i): the march starts there, t from 0, no entry face.
        locating = false;
        entry = NONE;
        t0 = 0.0;
        set_ray(cp.eye, d);
        prev = NONE;
        strict_exit = false;
        mbox_reset();
    }
    if locating {
        finish(idx, sg, 0u, lost, sg.t_in);
        return;
    }
    finish(idx, sg, steps, lost, t0);
}
