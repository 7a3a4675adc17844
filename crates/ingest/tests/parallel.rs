//! Parallel reading gives exactly what one thread gives: PVTU pieces read concurrently, arrays
//! of a piece decoded concurrently, large arrays converted in parallel chunks and zlib blocks
//! inflated in parallel, compared bit for bit against a one-thread pool. Also the header
//! counts (`piece_counts`) against what is read.

use base64::Engine;
use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_ingest::{
    piece_counts, read, write_pvtu, write_vtu, ReadOptions, ReadResult, WriteOptions,
};
use std::path::Path;

fn in_pool(threads: usize, path: &Path, opts: &ReadOptions) -> ReadResult {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(|| read(path, opts).unwrap())
}

#[test]
fn one_thread_and_several_read_the_same_bits() {
    // 120 k elements: one cluster's Int64 connectivity is ~4 MB, above the parallel conversion
    // threshold (2 MiB), and its zlib arrays span many 32 KiB blocks
    let m = lander(&LanderParams {
        elements: 120_000,
        clusters: 3,
        partition: Partition::Graph,
        seed: 2,
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut files = Vec::new();
    for zlib in [false, true] {
        let p = dir.path().join(format!("m-{zlib}.pvtu"));
        write_pvtu(&p, &m, &WriteOptions { zlib }).unwrap();
        files.push(p);
        let v = dir.path().join(format!("one-{zlib}.vtu"));
        let one = shellmarch_ingest::merge_clusters(&v, m.clusters.clone()).unwrap();
        write_vtu(&v, &one, &WriteOptions { zlib }).unwrap();
        files.push(v);
    }
    for p in &files {
        let opts = ReadOptions::default();
        let a = in_pool(1, p, &opts);
        let b = in_pool(4, p, &opts);
        assert_eq!(a, b, "{}", p.display());
        assert!(a.mesh.elements() >= 100_000, "{}", p.display());
        // the counts from the headers alone
        let c = piece_counts(p, &opts).unwrap();
        let clusters = &a.mesh.clusters;
        assert_eq!(c.len(), clusters.len(), "{}", p.display());
        for (k, cl) in c.iter().zip(clusters) {
            assert!(k.from_header);
            assert_eq!(k.points, cl.positions.len() as u64);
            assert_eq!(k.cells, cl.elements.total() as u64);
            let ids: usize = shellmarch_mesh::ElemType::ALL
                .iter()
                .map(|&t| cl.elements.count(t) * t.num_vertices())
                .sum();
            assert_eq!(k.connectivity, Some(ids as u64), "{}", p.display());
        }
    }
    // a selection of pieces, and clusters_by over several pieces, in parallel too
    let sel = ReadOptions {
        pieces: Some(vec![2, 0]),
        ..Default::default()
    };
    let a = in_pool(1, &files[0], &sel);
    assert_eq!(a, in_pool(3, &files[0], &sel));
    assert_eq!(
        a.mesh.clusters.iter().map(|c| c.id).collect::<Vec<_>>(),
        vec![0, 2]
    );
    assert_eq!(piece_counts(&files[0], &sel).unwrap().len(), 2);
    // a .pvd's counts are those of its time step's files
    let pvd = dir.path().join("m.pvd");
    std::fs::write(
        &pvd,
        "<VTKFile type=\"Collection\"><Collection><DataSet timestep=\"0\" file=\"m-false.pvtu\"/></Collection></VTKFile>\n",
    )
    .unwrap();
    assert_eq!(
        piece_counts(&pvd, &ReadOptions::default()).unwrap(),
        piece_counts(&files[0], &ReadOptions::default()).unwrap()
    );
}

/// (The benchmark's converter, `benches/load.rs`.) Rewrites an appended-raw VTU written by
/// this crate as inline base64 (`format="binary"`,
/// header and data one base64 stream).
fn to_inline_base64(src: &Path, dst: &Path, wrap: Option<usize>) {
    let data = std::fs::read(src).unwrap();
    let mark = data
        .windows(13)
        .position(|w| w == b"<AppendedData")
        .unwrap();
    let us = mark + data[mark..].iter().position(|&b| b == b'_').unwrap() + 1;
    let end = data
        .windows(15)
        .rposition(|w| w == b"</AppendedData>")
        .unwrap();
    let app = &data[us..end];
    let head = std::str::from_utf8(&data[..mark]).unwrap();
    // offsets in order of appearance, to know where each array ends
    let mut offs: Vec<usize> = head
        .split("offset=\"")
        .skip(1)
        .map(|s| s.split('"').next().unwrap().parse().unwrap())
        .collect();
    offs.sort_unstable();
    let mut out = String::with_capacity(app.len() * 4 / 3 + head.len());
    let mut rest = head;
    while let Some(i) = rest.find("format=\"appended\" offset=\"") {
        out.push_str(&rest[..i]);
        let after = &rest[i + 26..];
        let q = after.find('"').unwrap();
        let off: usize = after[..q].parse().unwrap();
        let next = offs
            .iter()
            .copied()
            .find(|&o| o > off)
            .unwrap_or(app.len())
            .min(app.len());
        // the writer's arrays: a u64 byte count, then the bytes
        let n = u64::from_le_bytes(app[off..off + 8].try_into().unwrap()) as usize;
        assert!(off + 8 + n <= next);
        let mut b64 = base64::engine::general_purpose::STANDARD.encode(&app[off..off + 8 + n]);
        if let Some(w) = wrap {
            // line breaks inside the data, as some writers emit
            let lines: Vec<String> = b64
                .as_bytes()
                .chunks(w)
                .map(|c| String::from_utf8(c.to_vec()).unwrap())
                .collect();
            b64 = lines.join("\n");
        }
        let close = after[q..].find("/>").unwrap();
        out.push_str("format=\"binary\"");
        out.push_str(&after[q + 1..q + close]);
        out.push('>');
        out.push_str(&b64);
        out.push_str("</DataArray>");
        rest = &after[q + close + 2..];
    }
    out.push_str(rest);
    out.push_str("</VTKFile>\n");
    std::fs::write(dst, out).unwrap();
}

#[test]
fn inline_base64_reads_the_same_mesh_in_parallel_and_wrapped() {
    // one 60 k-element cluster: connectivity ~2 MB, above the parallel base64 threshold
    let m = lander(&LanderParams {
        elements: 60_000,
        clusters: 1,
        partition: Partition::Graph,
        seed: 4,
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("raw.vtu");
    write_vtu(&raw, &m.clusters[0], &WriteOptions::default()).unwrap();
    let want = read(&raw, &ReadOptions::default()).unwrap().mesh;
    for wrap in [None, Some(76)] {
        let p = dir.path().join(format!("b64-{wrap:?}.vtu"));
        to_inline_base64(&raw, &p, wrap);
        let opts = ReadOptions::default();
        let a = in_pool(1, &p, &opts);
        assert!(a.format.contains("binary base64"), "{}", a.format);
        assert_eq!(a.mesh, want, "{wrap:?}");
        assert_eq!(in_pool(4, &p, &opts).mesh, want, "{wrap:?}");
    }
}

#[test]
fn fun3d_rank_files_read_in_parallel_give_the_one_thread_result() {
    let m = lander(&LanderParams {
        elements: 20_000,
        clusters: 4,
        partition: Partition::Graph,
        seed: 6,
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let prefix = dir.path().join("dump");
    shellmarch_ingest::write_fun3d_dump(&prefix, &m, &[], &Default::default()).unwrap();
    let opts = ReadOptions::default();
    let go = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| shellmarch_ingest::read_fun3d(&prefix, &opts).unwrap())
    };
    let (a, ra) = go(1);
    let (b, rb) = go(4);
    assert_eq!(a, b);
    assert_eq!(ra, rb);
    assert_eq!(a.mesh.clusters.len(), 4);
    assert_eq!(a.mesh.elements(), m.elements());
    // no counts in a dump's headers here: one entry per rank file, its size only
    let c = piece_counts(&prefix, &opts).unwrap();
    assert_eq!(c.len(), 4);
    assert!(c.iter().all(|p| !p.from_header && p.file_bytes > 0));
}
