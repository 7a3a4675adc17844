//! The host-memory estimate checked before loading: per structure the render keeps, from the
//! piece headers' counts (points, cells, connectivity length; [`shellmarch_ingest::piece_counts`]),
//! plus the transient peaks of decoding and of topology, followed through the pipeline's phases:
//!
//! 1. **load**: pieces are decoded up to `threads` at a time; each holds its file's bytes and the
//!    decoded arrays ([`DECODE_PER_ID`] …) beside the clusters loaded so far;
//! 2. **prepare**: clusters are prepared `threads` at a time; preparing the group from cluster
//!    `k` holds the prepared clusters before it, the loaded ones from it on, and the group's
//!    topology buffers; a prepared cluster has dropped its element arrays for the compacted
//!    records;
//! 3. **bvh**: every prepared cluster plus the shell BVH builds, `threads` clusters at once;
//! 4. **render**: every prepared cluster plus the frame's buffers.
//!
//! The peak is the largest phase, plus the process's own base. Element-type mixes are not in
//! the headers; the average vertices per cell (connectivity length / cells) bounds the
//! per-type structures from above (the upper concave envelope over tet 4, pyramid 5, wedge 6,
//! hex 8 vertices). Shell size assumes spatially compact clusters (a graph or SFC partition):
//! [`SHELL_K`] × cells^(2/3) triangles per cluster, at most two per element face.
//! Formats whose headers give no counts (legacy `.vtk`, Fun3D dumps, large inline `.vtu`) are
//! estimated from their file size.

use shellmarch_ingest::PieceCounts;

/// Shell triangles per cluster ≈ `SHELL_K · cells^(2/3)`: on the generated lander (graph
/// partition) the mean over clusters is 8.4 at 124 k elements per cluster and 8.9 at 625 k
/// (single clusters reach 16); 12 is taken, as the estimate sums over clusters.
pub const SHELL_K: f64 = 12.0;
/// Bytes per shell triangle: the 17-byte shell record and the shell BVH (25 bytes per triangle
/// by `ShellBvh::bytes` on the 100 M lander, 8.25 M triangles, after the builder's maps are
/// dropped; 33 taken).
pub const SHELL_BYTES_PER_TRI: f64 = 50.0;
/// Transient bytes of decoding one compressed piece beyond its file's bytes, per connectivity
/// entry, per cell and per point: the inflated 64-bit connectivity and offsets and the `f64`
/// point coordinates beside the narrowed arrays (a raw appended piece holds only its file's
/// bytes). Measured on the dev box (`mesh info` of the 10 M lander's 16 pieces, peak RSS on 16
/// threads less that on 1, per piece): raw appended 32 MB for 34–37 MB files, zlib 36.5 MB for
/// 9.3 MB files (model: 39 MB). Inline base64 pieces over 1 MiB have no counts here (4× their
/// bytes, [`PER_FILE_BYTE_UNKNOWN`]; measured 70 MB per 45 MB piece).
pub const DECODE_PER_ID: f64 = 8.0;
pub const DECODE_PER_CELL: f64 = 8.0;
pub const DECODE_PER_POINT: f64 = 24.0;
/// Transient bytes of one cluster's topology build per element face (sort keys and their
/// scatter buffer, bucketed, so not all faces' at once): on the 10 M lander (16 clusters of
/// 625 k elements, 16 threads) preparing all 16 at once stayed below the load phase's peak,
/// i.e. at most ≈ 60 bytes per element; this gives ≈ 76 with the compacted records.
pub const TOPOLOGY_PER_FACE: f64 = 12.0;
/// Transient bytes per shell triangle of one cluster's BVH build (its boxes, Morton keys, the
/// builder's node arrays before collapse): the clusters' BVHs are built `threads` at a time
/// after every cluster's topology.
pub const BVH_BUILD_PER_TRI: f64 = 192.0;
/// The process itself (code, allocator, thread stacks) on the CPU path (8 MB measured for
/// `mesh info` of a 20 k-element mesh).
pub const BASE_CPU: u64 = 16 << 20;
/// The Vulkan path's driver, device-memory mappings and upload staging, in the render phase
/// only (the device is opened after preparation): derived from the H200 host's runs of the
/// lander (peak RSS 5.0 GB at 100 M elements and 16.5 GB at 400 M, i.e. ≈ 41 bytes per element
/// plus ≈ 0.9 GB).
pub const BASE_GPU: u64 = 1 << 30;
/// Bytes per pixel of the frame (image, depth, fragment lists at a few fragments per pixel).
pub const FRAME_PER_PIXEL: u64 = 256;
/// The CPU frame's screen bins (`crate::screen`): 24 bytes per shell triangle and band of rows
/// it meets (triangles whose pixel rectangle holds no candidate are not listed); bands crossed
/// by a triangle beyond its first grow with the pixels. Measured on the 1.2 M-element
/// boundary-layer fixture (169 k shell triangles): 1.17 MB at 128², 4.32 MB at 512²; this
/// estimate gives 4.2 and 6.2 MB.
pub const SCREEN_BINS_PER_TRI: f64 = 24.0;
/// Per pixel, in the screen bins' estimate ([`SCREEN_BINS_PER_TRI`]).
pub const SCREEN_BINS_PER_PIXEL: u64 = 8;
/// Peak bytes per file byte where only the file size is known: a binary uncompressed file
/// spends at least ≈ 21 bytes per tet (Int32 ids, offsets, UInt8 type) and 12 per point,
/// against ≈ 60 resident bytes per element at the peak: 4× covers it.
pub const PER_FILE_BYTE_UNKNOWN: u64 = 4;

/// One named part of the estimate, bytes.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Part {
    pub name: String,
    pub bytes: u64,
}

/// The estimate: its peak, the phase where the peak falls and that phase's parts.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Estimate {
    pub bytes: u64,
    pub phase: &'static str,
    pub parts: Vec<Part>,
}

impl Estimate {
    /// `name 1.2 GiB, name 0.3 GiB, …` (largest first).
    pub fn describe(&self) -> String {
        let mut p = self.parts.clone();
        p.sort_by_key(|x| std::cmp::Reverse(x.bytes));
        p.iter()
            .filter(|x| x.bytes > 0)
            .map(|x| format!("{} {}", x.name, gib(x.bytes)))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// `b` in GiB (MiB below 1 GiB).
pub fn gib(b: u64) -> String {
    if b < 1 << 30 {
        format!("{:.1} MiB", b as f64 / 2f64.powi(20))
    } else {
        format!("{:.2} GiB", b as f64 / 2f64.powi(30))
    }
}

/// Per-cluster structure sizes.
#[derive(Clone, Copy, Debug, Default)]
struct Sizes {
    positions: f64,
    global_ids: f64,
    field: f64,
    elements: f64,
    compact: f64,
    connectivity: f64,
    shell: f64,
    /// The renumbering kept with a prepared cluster (`mesh.reorder`, 4 bytes per vertex and
    /// per element; 0 without one).
    reordering: f64,
    /// Shell triangles.
    tris: f64,
    decode: f64,
    topology: f64,
    bvh_build: f64,
}

impl Sizes {
    fn loaded(&self) -> f64 {
        self.positions + self.global_ids + self.field + self.elements
    }
    fn prepared(&self) -> f64 {
        self.positions
            + self.global_ids
            + self.field
            + self.compact
            + self.connectivity
            + self.shell
            + self.reordering
    }
}

/// Faces per element, bounded from above by the average vertices per cell `v` (tet 4 faces at
/// 4 vertices, pyramid 5 at 5, wedge 5 at 6, hex 6 at 8: the envelope through 4, 5 and 8).
fn faces_per_cell(v: f64) -> f64 {
    if v <= 5.0 {
        4.0 + (v - 4.0)
    } else {
        5.0 + (v - 5.0) / 3.0
    }
}

/// Compacted-record bytes per element, bounded from above the same way (tet 5, pyramid 17,
/// wedge 17, hex 33).
fn compact_per_cell(v: f64) -> f64 {
    if v <= 5.0 {
        5.0 + 12.0 * (v - 4.0)
    } else {
        17.0 + 16.0 / 3.0 * (v - 5.0)
    }
}

/// `reorder`: the clusters are renumbered before topology (`mesh.reorder`). The renumbering's
/// transients (sort keys, the permuted copies of positions, ids, fields and element arrays:
/// about 32 bytes per vertex, or 24 per element plus a copy of its vertex ids and 8 per
/// vertex) end before topology starts and stay below its transient (≥ 69 bytes per tet, 129
/// per hex), so only the kept permutation is added.
fn sizes(p: &PieceCounts, reorder: bool) -> Sizes {
    let (np, nc) = (p.points as f64, p.cells as f64);
    // without a connectivity length, every cell counts as a hex
    let k = p.connectivity.map_or(8.0 * nc, |k| k as f64);
    let v = if nc > 0.0 {
        (k / nc).clamp(4.0, 8.0)
    } else {
        4.0
    };
    let faces = faces_per_cell(v) * nc;
    let tris = (SHELL_K * nc.powf(2.0 / 3.0)).min(2.0 * faces);
    Sizes {
        positions: 24.0 * np,
        global_ids: 8.0 * np,
        // the rendered scalar, a point or a cell array: the larger of the two
        field: 8.0 * np.max(nc),
        elements: 4.0 * k,
        compact: compact_per_cell(v) * nc,
        connectivity: 4.0 * faces,
        shell: SHELL_BYTES_PER_TRI * tris,
        reordering: if reorder { 4.0 * (np + nc) } else { 0.0 },
        tris,
        // raw appended arrays are converted straight from the file's bytes; compressed ones
        // are inflated first
        decode: p.file_bytes as f64
            + if p.compressed {
                DECODE_PER_ID * k + DECODE_PER_CELL * nc + DECODE_PER_POINT * np
            } else {
                0.0
            },
        // the cluster being prepared: its sort buffers beside its new connectivity, compacted
        // records and shell (its element arrays are still counted as loaded)
        topology: (TOPOLOGY_PER_FACE + 4.0) * faces
            + compact_per_cell(v) * nc
            + SHELL_BYTES_PER_TRI * tris,
        bvh_build: BVH_BUILD_PER_TRI * tris,
    }
}

/// The estimate for these pieces (in the order they are prepared), `threads` decoding at once,
/// `pixels` per frame, the Vulkan path or not, and the clusters renumbered (`mesh.reorder`) or
/// not.
pub fn estimate(
    pieces: &[PieceCounts],
    threads: usize,
    pixels: u64,
    gpu: bool,
    reorder: bool,
) -> Estimate {
    // The device is opened after preparation: its driver and staging only in the render phase.
    let render_base = if gpu { BASE_GPU } else { BASE_CPU };
    let frame = pixels * FRAME_PER_PIXEL;
    let unknown: u64 = pieces
        .iter()
        .filter(|p| !p.from_header)
        .map(|p| p.file_bytes * PER_FILE_BYTE_UNKNOWN)
        .sum();
    let s: Vec<Sizes> = pieces
        .iter()
        .filter(|p| p.from_header)
        .map(|p| sizes(p, reorder))
        .collect();
    let sum =
        |f: &dyn Fn(&Sizes) -> f64, r: std::ops::Range<usize>| -> f64 { s[r].iter().map(f).sum() };
    let n = s.len();
    let part = |name: &str, b: f64| Part {
        name: name.into(),
        bytes: b.max(0.0) as u64,
    };
    let common = |parts: &mut Vec<Part>, base: u64| {
        parts.push(part("process base", base as f64));
        if unknown > 0 {
            parts.push(part(
                "inputs without counts (4x file bytes)",
                unknown as f64,
            ));
        }
    };
    // load: all clusters loaded, the largest `threads` decode transients at once
    let mut dec: Vec<f64> = s.iter().map(|x| x.decode).collect();
    dec.sort_by(|a, b| b.total_cmp(a));
    let in_flight: f64 = dec.iter().take(threads.max(1)).sum();
    let mut load = vec![
        part("positions", sum(&|x| x.positions, 0..n)),
        part("global_ids", sum(&|x| x.global_ids, 0..n)),
        part("field", sum(&|x| x.field, 0..n)),
        part("elements", sum(&|x| x.elements, 0..n)),
        part(
            &format!("decoding ({} pieces at once)", threads.max(1).min(n)),
            in_flight,
        ),
    ];
    common(&mut load, BASE_CPU);
    // prepare: clusters `threads` at a time; the group starting at k at which before + after +
    // the group's transients is largest
    let t = threads.max(1);
    let mut best = (0.0, 0usize);
    for k in (0..n).step_by(t) {
        let v = sum(&|x| x.prepared(), 0..k)
            + sum(&|x| x.loaded(), k..n)
            + sum(&|x| x.topology, k..(k + t).min(n));
        if v > best.0 {
            best = (v, k);
        }
    }
    let k = best.1;
    // What the clusters before `k` keep once prepared, beside every cluster's positions, ids
    // and field.
    let kept = |k: usize| {
        vec![
            part("positions", sum(&|x| x.positions, 0..n)),
            part("global_ids", sum(&|x| x.global_ids, 0..n)),
            part("field", sum(&|x| x.field, 0..n)),
            part("elements_compacted", sum(&|x| x.compact, 0..k)),
            part("connectivity", sum(&|x| x.connectivity, 0..k)),
            part("shell and shell BVH", sum(&|x| x.shell, 0..k)),
            part("renumbering (mesh.reorder)", sum(&|x| x.reordering, 0..k)),
        ]
    };
    let mut prepare = kept(k);
    prepare.push(part(
        "elements (not yet compacted)",
        sum(&|x| x.elements, k.min(n)..n),
    ));
    prepare.push(part(
        &match t.min(n.saturating_sub(k)).max(1) {
            1 => "preparing one cluster (topology, compaction)".to_string(),
            g => format!("preparing {g} clusters at once (topology, compaction)"),
        },
        sum(&|x| x.topology, k.min(n)..(k + t).min(n)),
    ));
    common(&mut prepare, BASE_CPU);
    // the shell BVHs: every cluster prepared, the largest `threads` builds at once
    let mut builds: Vec<f64> = s.iter().map(|x| x.bvh_build).collect();
    builds.sort_by(|a, b| b.total_cmp(a));
    let mut bvh = kept(n);
    bvh.push(part(
        &match threads.max(1).min(n) {
            1 => "building one shell BVH at a time".to_string(),
            g => format!("building shell BVHs ({g} clusters at once)"),
        },
        builds.iter().take(threads.max(1)).sum(),
    ));
    common(&mut bvh, BASE_CPU);
    let mut render = kept(n);
    render.push(part("frame", frame as f64));
    if !gpu {
        let tris: f64 = s.iter().map(|x| x.tris).sum();
        render.push(part(
            "screen bins",
            SCREEN_BINS_PER_TRI * tris + (SCREEN_BINS_PER_PIXEL * pixels) as f64,
        ));
    }
    common(&mut render, render_base);
    let total = |p: &[Part]| p.iter().map(|x| x.bytes).sum::<u64>();
    let mut phases = [
        ("load", load),
        ("prepare", prepare),
        ("bvh", bvh),
        ("render", render),
    ];
    phases.sort_by_key(|(_, p)| std::cmp::Reverse(total(p)));
    let [(phase, parts), ..] = phases;
    Estimate {
        bytes: total(&parts),
        phase,
        parts,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn piece(points: u64, cells: u64, k: Option<u64>, file: u64) -> PieceCounts {
        PieceCounts {
            file: "p.vtu".into(),
            file_bytes: file,
            points,
            cells,
            connectivity: k,
            from_header: true,
            compressed: false,
        }
    }

    #[test]
    fn envelopes_are_exact_at_pure_meshes_and_above_mixes() {
        // pure types: (vertices, faces, compact bytes)
        for (v, f, c) in [(4.0, 4.0, 5.0), (5.0, 5.0, 17.0), (8.0, 6.0, 33.0)] {
            assert_eq!(faces_per_cell(v), f);
            assert_eq!(compact_per_cell(v), c);
        }
        // wedges (6 vertices, 5 faces, 17 bytes) lie below the envelope
        assert!(faces_per_cell(6.0) >= 5.0 && compact_per_cell(6.0) >= 17.0);
        // a 50/50 tet/hex mix: 6 vertices on average, 5 faces and 19 bytes per cell
        assert!(faces_per_cell(6.0) >= 5.0 && compact_per_cell(6.0) >= 19.0);
    }

    #[test]
    fn more_threads_and_more_pieces_never_lower_the_estimate() {
        let p: Vec<PieceCounts> = (0..8)
            .map(|_| piece(250_000, 1_000_000, Some(4_300_000), 60_000_000))
            .collect();
        let one = estimate(&p, 1, 1 << 20, false, true);
        let four = estimate(&p, 4, 1 << 20, false, true);
        assert!(four.bytes >= one.bytes);
        let half = estimate(&p[..4], 1, 1 << 20, false, true);
        assert!(half.bytes < one.bytes);
        // the kept renumbering: 4 bytes per vertex and element of every prepared cluster
        let plain = estimate(&p, 1, 1 << 20, false, false);
        assert_eq!(
            one.bytes - plain.bytes,
            8 * 4 * (250_000 + 1_000_000),
            "{}",
            one.describe()
        );
        assert!(!one.describe().is_empty());
        // unknown counts: 4x the file
        let u = PieceCounts {
            from_header: false,
            compressed: false,
            ..piece(0, 0, None, 1 << 30)
        };
        let e = estimate(&[u], 1, 0, false, true);
        assert_eq!(e.bytes, BASE_CPU + 4 * (1 << 30));
    }
}
