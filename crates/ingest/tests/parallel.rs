//! Parallel reading gives exactly what one thread gives: PVTU pieces read concurrently, arrays
//! of a piece decoded concurrently, large arrays converted in parallel chunks and zlib blocks
//! inflated in parallel, compared bit for bit against a one-thread pool. Also the header
//! counts (`piece_counts`) against what is read.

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
}
