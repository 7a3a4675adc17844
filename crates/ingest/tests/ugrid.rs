//! AFLR3 UGRID: the shared meshio-written files against expected.json and against the same mesh
//! as VTU; convention detection on files whose pyramid or prism map was swapped by byte surgery
//! (not by our writer); write-then-read for every variant; corrupted headers.

use proptest::prelude::*;
use serde_json::Value;
use shellmarch_ingest::ugrid::{UgridCounts, CORNER_JACOBIAN_MIN};
use shellmarch_ingest::{
    count_pieces, read, read_ugrid, read_ugrid_with, write_ugrid, IngestError, ReadOptions,
    UgridConvention, UgridReadOptions, UgridVariant, UgridWriteOptions,
};
use shellmarch_mesh::{Cluster, ElemType, Mesh};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

fn data_dir() -> PathBuf {
    // The reader fixtures live in the repository (tests/data, provenance in its README).
    let here = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/data");
    assert!(
        here.join("expected.json").exists(),
        "test fixtures not found: {} has no expected.json",
        here.display()
    );
    here
}

fn expected(name: &str) -> Value {
    let t = std::fs::read_to_string(data_dir().join("expected.json")).unwrap();
    let v: Value = serde_json::from_str(&t).unwrap();
    v[name].clone()
}

const NAMES: [&str; 2] = ["hybrid.lb8.ugrid", "hybrid.b8.ugrid"];

#[test]
fn shared_files_match_expected_json_with_refine_detected() {
    for name in NAMES {
        let path = data_dir().join(name);
        let exp = expected(name);
        let (r, rep) = read_ugrid(&path, None, &ReadOptions::default()).unwrap();
        let m = &r.mesh;
        let ctx = format!("{name} [{}]", r.format);
        assert_eq!(m.clusters.len(), 1);
        assert_eq!(m.points() as u64, exp["points"].as_u64().unwrap(), "{ctx}");
        for t in ElemType::ALL {
            let want = exp["cells"][t.name()].as_u64().unwrap_or(0);
            assert_eq!(m.count(t) as u64, want, "{ctx}: {}", t.name());
        }
        let b = m.bounds().unwrap();
        for (k, e) in exp["bounds"].as_array().unwrap().iter().enumerate() {
            assert!(
                (b[k] - e.as_f64().unwrap()).abs() < 1e-12,
                "{ctx}: bound {k}"
            );
        }
        let v = m.validate();
        for t in ElemType::ALL {
            let want = exp["inverted"][t.name()].as_u64().unwrap();
            assert_eq!(
                v.inverted.get(t) as u64,
                want,
                "{ctx}: inverted {}",
                t.name()
            );
        }
        assert_eq!(v.degenerate_total(), 0, "{ctx}");
        assert_eq!(
            r.skipped_cells as u64,
            exp["skipped_cells"].as_u64().unwrap()
        );
        // the conventions, detected and named
        assert!(rep.variant_from_name);
        assert_eq!(rep.pyramids.chosen, UgridConvention::Refine, "{ctx}");
        assert_eq!(rep.prisms.chosen, UgridConvention::Refine, "{ctx}");
        assert!(!rep.pyramids.forced && !rep.prisms.forced);
        assert!(
            r.format.contains("pyramids: refine") && r.format.contains("prisms: refine"),
            "{ctx}"
        );
        assert_eq!(rep.trailing_bytes, 0);
        assert_eq!(rep.unused_nodes, 0);
        // the scores: refine valid everywhere; umesh's pyramid map keeps every volume positive
        // (VTK's measure is fooled) but fails the corner test on every pyramid
        let score = |c: &shellmarch_ingest::ugrid::ConventionCheck, k: UgridConvention| {
            *c.candidates.iter().find(|s| s.convention == k).unwrap()
        };
        let pr = score(&rep.pyramids, UgridConvention::Refine);
        let pu = score(&rep.pyramids, UgridConvention::Umesh);
        assert_eq!((pr.valid_corners, pr.positive_volume), (25, 25), "{ctx}");
        assert_eq!(
            pu.positive_volume, 25,
            "{ctx}: identity pyramids look positive"
        );
        assert_eq!(pu.valid_corners, 0, "{ctx}: but have a flat corner");
        let wr = score(&rep.prisms, UgridConvention::Refine);
        let wi = score(&rep.prisms, UgridConvention::Identity);
        let wu = score(&rep.prisms, UgridConvention::Umesh);
        assert_eq!((wr.valid_corners, wr.positive_volume), (261, 261));
        assert_eq!(
            (wi.valid_corners, wi.positive_volume),
            (0, 0),
            "identity inverts prisms"
        );
        assert_eq!(
            wu.valid_corners, 261,
            "umesh's prism map is refine's, relabelled"
        );
        // `read` dispatches here too, and count_pieces agrees
        let r2 = read(&path, &ReadOptions::default()).unwrap();
        assert_eq!(r2.mesh, r.mesh);
        assert_eq!(count_pieces(&path).unwrap(), 1);
    }
}

/// Vertex positions of every element of a cluster, per type.
fn elems_by_pos(c: &Cluster) -> [Vec<Vec<[u64; 3]>>; 4] {
    let mut out: [Vec<Vec<[u64; 3]>>; 4] = Default::default();
    for (t, _, vs) in c.elements.iter() {
        out[t as usize].push(
            vs.iter()
                .map(|&v| c.positions[v as usize].map(f64::to_bits))
                .collect(),
        );
    }
    out
}

fn sorted_key(e: &[[u64; 3]]) -> Vec<[u64; 3]> {
    let mut k = e.to_vec();
    k.sort();
    k
}

#[test]
fn same_elements_as_the_vtu_up_to_rotation() {
    let vtu = read(&data_dir().join("hybrid_raw.vtu"), &ReadOptions::default()).unwrap();
    let vb = elems_by_pos(&vtu.mesh.clusters[0]);
    for name in NAMES {
        let (r, _) = read_ugrid(&data_dir().join(name), None, &ReadOptions::default()).unwrap();
        let ub = elems_by_pos(&r.mesh.clusters[0]);
        for t in ElemType::ALL {
            let ti = t as usize;
            assert_eq!(ub[ti].len(), vb[ti].len(), "{name} {}", t.name());
            let mut index: HashMap<Vec<[u64; 3]>, &Vec<[u64; 3]>> = HashMap::new();
            for e in &vb[ti] {
                assert!(
                    index.insert(sorted_key(e), e).is_none(),
                    "duplicate element"
                );
            }
            let mut rotated = 0;
            for e in &ub[ti] {
                let v = index
                    .get(&sorted_key(e))
                    .unwrap_or_else(|| panic!("{name}: {} not in the VTU", t.name()));
                let same = e == *v;
                let ok = match t {
                    // triangles rotated by the same shift at the bottom and the top
                    ElemType::Wedge => (0..3).any(|s| {
                        (0..3).all(|k| e[k] == v[(k + s) % 3] && e[3 + k] == v[3 + (k + s) % 3])
                    }),
                    _ => same,
                };
                assert!(ok, "{name}: {} differs beyond rotation", t.name());
                rotated += usize::from(!same);
            }
            if t == ElemType::Wedge {
                assert!(rotated > 0, "prisms come rotated (README)");
            }
        }
    }
}

/// Byte offset of the pyramid block and the prism block in an lb8/b8 file.
fn block_offsets(c: &UgridCounts) -> (usize, usize) {
    let xyz = 28 + c.nodes as usize * 24;
    let faces = (c.triangles as usize * 4 + c.quads as usize * 5) * 4;
    let pyr = xyz + faces + c.tets as usize * 16;
    (pyr, pyr + c.pyramids as usize * 20)
}

/// Rewrites a block of `nv`-integer elements in place: `new[k] = old[map[k]]`.
fn permute_block(bytes: &mut [u8], at: usize, n: usize, nv: usize, map: &[usize]) {
    for e in 0..n {
        let s = at + e * nv * 4;
        let old: Vec<[u8; 4]> = (0..nv)
            .map(|k| bytes[s + 4 * k..s + 4 * k + 4].try_into().unwrap())
            .collect();
        for k in 0..nv {
            bytes[s + 4 * k..s + 4 * k + 4].copy_from_slice(&old[map[k]]);
        }
    }
}

#[test]
fn swapped_maps_are_detected_as_the_other_convention() {
    let dir = tempfile::tempdir().unwrap();
    for name in NAMES {
        let src = data_dir().join(name);
        let (orig, rep) = read_ugrid(&src, None, &ReadOptions::default()).unwrap();
        let (pyr_at, pri_at) = block_offsets(&rep.counts);
        let bytes = std::fs::read(&src).unwrap();
        // pyramids stored as umesh does (VTK order): new[k] = old[refine[k]]
        let mut b = bytes.clone();
        permute_block(
            &mut b,
            pyr_at,
            25,
            5,
            &UgridConvention::Refine.pyramid_map(),
        );
        let p = dir.path().join(format!("pyr_{name}"));
        std::fs::write(&p, &b).unwrap();
        let (r, rp) = read_ugrid(&p, None, &ReadOptions::default()).unwrap();
        assert_eq!(
            rp.pyramids.chosen,
            UgridConvention::Umesh,
            "{name}: {}",
            r.format
        );
        assert_eq!(rp.prisms.chosen, UgridConvention::Refine);
        assert_eq!(r.mesh, orig.mesh, "{name}: same mesh once detected");
        // forcing refine's map on it gives wrong pyramids, which the volume does not show
        let (f, fr) = read_ugrid_with(
            &p,
            &UgridReadOptions {
                pyramid: Some(UgridConvention::Refine),
                ..Default::default()
            },
            &ReadOptions::default(),
        )
        .unwrap();
        assert!(fr.pyramids.forced && f.format.contains("forced"));
        assert_ne!(f.mesh, orig.mesh);
        // prisms stored in VTK order (identity): new[k] = old[refine[k]]
        let mut b = bytes.clone();
        permute_block(&mut b, pri_at, 261, 6, &UgridConvention::Refine.prism_map());
        let p = dir.path().join(format!("pri_{name}"));
        std::fs::write(&p, &b).unwrap();
        let (r, rp) = read_ugrid(&p, None, &ReadOptions::default()).unwrap();
        assert_eq!(rp.prisms.chosen, UgridConvention::Identity, "{}", r.format);
        assert_eq!(rp.pyramids.chosen, UgridConvention::Refine);
        assert_eq!(r.mesh, orig.mesh);
        assert_eq!(r.mesh.validate().inverted_total(), 0);
        // both swapped at once
        permute_block(
            &mut b,
            pyr_at,
            25,
            5,
            &UgridConvention::Refine.pyramid_map(),
        );
        std::fs::write(&p, &b).unwrap();
        let (r, rp) = read_ugrid(&p, None, &ReadOptions::default()).unwrap();
        assert_eq!(
            (rp.pyramids.chosen, rp.prisms.chosen),
            (UgridConvention::Umesh, UgridConvention::Identity)
        );
        assert_eq!(r.mesh, orig.mesh);
    }
}

#[test]
fn detection_is_not_fooled_by_a_positive_volume() {
    // one pyramid with a planar base, read with the wrong map: positive volume, flat corner
    let (r, rep) = read_ugrid(
        &data_dir().join("hybrid.lb8.ugrid"),
        None,
        &ReadOptions::default(),
    )
    .unwrap();
    let (f, _) = read_ugrid_with(
        &data_dir().join("hybrid.lb8.ugrid"),
        &UgridReadOptions {
            pyramid: Some(UgridConvention::Umesh),
            ..Default::default()
        },
        &ReadOptions::default(),
    )
    .unwrap();
    let v = f.mesh.validate();
    assert_eq!(v.inverted.pyramid, 0, "the volume measure calls them fine");
    assert_ne!(
        f.mesh.clusters[0].elements.pyramids,
        r.mesh.clusters[0].elements.pyramids
    );
    assert!(rep.pyramids.summary().starts_with("refine (25/25 valid"));
    const { assert!(CORNER_JACOBIAN_MIN > 0.0) };
}

/// A mesh with f32-representable positions (so every variant is exact).
fn f32_mesh() -> Mesh {
    let (mut r, _) = read_ugrid(
        &data_dir().join("hybrid.lb8.ugrid"),
        None,
        &ReadOptions::default(),
    )
    .unwrap();
    for c in &mut r.mesh.clusters {
        for p in &mut c.positions {
            for x in p.iter_mut() {
                *x = ((*x * 3.0 - 1.25) as f32) as f64;
            }
        }
    }
    r.mesh
}

fn bits(c: &Cluster) -> Vec<[u64; 3]> {
    c.positions.iter().map(|p| p.map(f64::to_bits)).collect()
}

#[test]
fn write_then_read_is_exact_for_every_variant() {
    let dir = tempfile::tempdir().unwrap();
    let (orig, _) = read_ugrid(
        &data_dir().join("hybrid.lb8.ugrid"),
        None,
        &ReadOptions::default(),
    )
    .unwrap();
    let f32m = f32_mesh();
    for v in UgridVariant::ALL {
        for (m, need_double) in [(&orig.mesh, true), (&f32m, false)] {
            if need_double && !v.double {
                continue;
            }
            let p = dir.path().join(format!("m.{}.ugrid", v.suffix()));
            assert_eq!(UgridVariant::from_path(&p), Some(v));
            let w = write_ugrid(&p, m, &UgridWriteOptions::default()).unwrap();
            assert_eq!(w.nodes, 661);
            let (r, rep) = read_ugrid(&p, None, &ReadOptions::default()).unwrap();
            assert_eq!(rep.variant, v);
            assert_eq!(
                (rep.pyramids.chosen, rep.prisms.chosen),
                (UgridConvention::Refine, UgridConvention::Refine)
            );
            let (a, b) = (&m.clusters[0], &r.mesh.clusters[0]);
            assert!(bits(a) == bits(b), "{v}: positions bit for bit");
            assert!(a.elements == b.elements, "{v}: elements");
            assert_eq!(a.global_ids, b.global_ids, "{v}");
            // the same through the .ugrid64 spelling
            if v.int64 && !v.fortran && v.double {
                let mut plain = v;
                plain.int64 = false;
                let q = dir.path().join(format!("m.{}.ugrid64", plain.suffix()));
                write_ugrid(&q, m, &UgridWriteOptions::default()).unwrap();
                assert_eq!(std::fs::read(&q).unwrap(), std::fs::read(&p).unwrap());
            }
        }
    }
    // lb8 and b8 written from what we read are the files meshio wrote, byte for byte
    for name in NAMES {
        let p = dir.path().join(name);
        write_ugrid(&p, &orig.mesh, &UgridWriteOptions::default()).unwrap();
        assert_eq!(
            std::fs::read(&p).unwrap(),
            std::fs::read(data_dir().join(name)).unwrap(),
            "{name}"
        );
    }
}

#[test]
fn writing_other_conventions_is_detected() {
    let dir = tempfile::tempdir().unwrap();
    let (orig, _) = read_ugrid(
        &data_dir().join("hybrid.b8.ugrid"),
        None,
        &ReadOptions::default(),
    )
    .unwrap();
    for (pc, wc) in [
        (UgridConvention::Umesh, UgridConvention::Identity),
        (UgridConvention::Umesh, UgridConvention::Umesh),
        (UgridConvention::Refine, UgridConvention::Identity),
    ] {
        let p = dir.path().join("c.lr8.ugrid");
        let o = UgridWriteOptions {
            pyramid: pc,
            prism: wc,
            ..Default::default()
        };
        write_ugrid(&p, &orig.mesh, &o).unwrap();
        let (r, rep) = read_ugrid(&p, None, &ReadOptions::default()).unwrap();
        assert_eq!(rep.pyramids.chosen, pc);
        // refine and umesh prisms are the same prism: refine is named for both
        let want = if wc == UgridConvention::Identity {
            wc
        } else {
            UgridConvention::Refine
        };
        assert_eq!(rep.prisms.chosen, want);
        assert_eq!(r.mesh.validate().inverted_total(), 0);
        let key = |c: &Cluster| {
            let mut v: Vec<_> = elems_by_pos(c)[2].iter().map(|e| sorted_key(e)).collect();
            v.sort();
            v
        };
        assert_eq!(key(&r.mesh.clusters[0]), key(&orig.mesh.clusters[0]));
        assert_eq!(
            r.mesh.clusters[0].elements.pyramids,
            orig.mesh.clusters[0].elements.pyramids
        );
    }
}

#[test]
fn pvtu_pieces_merge_by_global_id_into_one_ugrid() {
    let dir = tempfile::tempdir().unwrap();
    let pv = read(
        &data_dir().join("hybrid_pvtu/hybrid.pvtu"),
        &ReadOptions::default(),
    )
    .unwrap();
    assert_eq!(pv.mesh.points(), 846);
    let p = dir.path().join("merged.lb8.ugrid");
    let w = write_ugrid(&p, &pv.mesh, &UgridWriteOptions::default()).unwrap();
    assert_eq!(w.nodes, 661, "seam vertices merged");
    let (r, _) = read_ugrid(&p, None, &ReadOptions::default()).unwrap();
    let vtu = read(&data_dir().join("hybrid_raw.vtu"), &ReadOptions::default()).unwrap();
    for t in ElemType::ALL {
        let mut a: Vec<_> = elems_by_pos(&r.mesh.clusters[0])[t as usize]
            .iter()
            .map(|e| sorted_key(e))
            .collect();
        let mut b: Vec<_> = elems_by_pos(&vtu.mesh.clusters[0])[t as usize]
            .iter()
            .map(|e| sorted_key(e))
            .collect();
        a.sort();
        b.sort();
        assert_eq!(a, b, "{}", t.name());
    }
    // without merging every piece keeps its own vertices
    let q = dir.path().join("split.lb8.ugrid");
    let o = UgridWriteOptions {
        merge_by_global_id: false,
        ..Default::default()
    };
    assert_eq!(write_ugrid(&q, &pv.mesh, &o).unwrap().nodes, 846);
}

#[test]
fn variant_override_and_names() {
    assert_eq!(
        UgridVariant::from_path(Path::new("a/x.0.lb8.ugrid")),
        Some(UgridVariant::LB8)
    );
    assert_eq!(
        UgridVariant::from_path(Path::new("X.B8L.UGRID")),
        Some(UgridVariant::B8L)
    );
    assert_eq!(
        UgridVariant::from_path(Path::new("x.lb8.ugrid64")),
        Some(UgridVariant::LB8L)
    );
    assert_eq!(
        UgridVariant::from_path(Path::new("x.lr8.ugrid")),
        Some(UgridVariant::LR8)
    );
    assert_eq!(UgridVariant::from_path(Path::new("x.ugrid")), None);
    assert_eq!(UgridVariant::from_path(Path::new("x.q8.ugrid")), None);
    for v in UgridVariant::ALL {
        assert_eq!(UgridVariant::from_suffix(&v.suffix()), Some(v));
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("renamed.bin");
    std::fs::copy(data_dir().join("hybrid.b8.ugrid"), &p).unwrap();
    // no variant in the name: an error unless given
    assert!(matches!(
        read_ugrid(&p, None, &ReadOptions::default()),
        Err(IngestError::UnsupportedFormat { .. })
    ));
    let (r, rep) = read_ugrid(&p, Some(UgridVariant::B8), &ReadOptions::default()).unwrap();
    assert!(!rep.variant_from_name);
    assert_eq!(r.mesh.elements(), 984 + 25 + 261 + 125);
    // the wrong byte order fails on the header, names the file and suggests the right one
    let e = read_ugrid(&p, Some(UgridVariant::LB8), &ReadOptions::default()).unwrap_err();
    let s = e.to_string();
    assert!(s.contains("renamed.bin") && s.contains(".b8.ugrid"), "{s}");
    // other options: a field is missing, pieces without 0 give nothing
    let o = ReadOptions {
        pieces: Some(vec![1]),
        ..Default::default()
    };
    let (r, _) = read_ugrid(&p, Some(UgridVariant::B8), &o).unwrap();
    assert!(r.mesh.clusters.is_empty());
}

// ------------------------------------------------------------------ corruption

fn header_err(bytes: &[u8], name: &str) -> String {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join(name);
    std::fs::write(&p, bytes).unwrap();
    let e = match read_ugrid(&p, None, &ReadOptions::default()) {
        Ok(_) => panic!("{name}: read a corrupted file without error"),
        Err(e) => e,
    };
    let s = e.to_string();
    assert!(s.contains(name), "error does not name the file: {s}");
    assert_eq!(e.path(), p);
    s
}

#[test]
fn corrupted_headers_give_errors_naming_the_file() {
    let src = std::fs::read(data_dir().join("hybrid.lb8.ugrid")).unwrap();
    for k in 0..7 {
        for val in [-1i32, i32::MIN, i32::MAX, 1_000_000] {
            let mut b = src.clone();
            b[4 * k..4 * k + 4].copy_from_slice(&val.to_le_bytes());
            let t = Instant::now();
            let s = header_err(&b, &format!("bad{k}_{val}.lb8.ugrid"));
            assert!(t.elapsed() < Duration::from_secs(1));
            if val < 0 {
                assert!(s.contains("negative"), "{s}");
            } else {
                assert!(s.contains("need") && s.contains("bytes"), "{s}");
            }
        }
    }
    // truncated anywhere
    for cut in [0, 3, 27, 28, 1000, 15_892, 30_000, src.len() - 1] {
        header_err(&src[..cut], "cut.lb8.ugrid");
    }
    // an element index out of range, with the offset of the bad integer
    let mut b = src.clone();
    let at = 28 + 661 * 24 + 4 * 7;
    b[at..at + 4].copy_from_slice(&662i32.to_le_bytes());
    let s = header_err(&b, "idx.lb8.ugrid");
    assert!(
        s.contains(&format!("at byte {at}")) && s.contains("662"),
        "{s}"
    );
    let mut b = src.clone();
    b[at..at + 4].copy_from_slice(&0i32.to_le_bytes());
    header_err(&b, "zero.lb8.ugrid");
    // a Fortran file with a bad marker
    let dir = tempfile::tempdir().unwrap();
    let (orig, _) = read_ugrid(
        &data_dir().join("hybrid.lb8.ugrid"),
        None,
        &ReadOptions::default(),
    )
    .unwrap();
    let p = dir.path().join("f.lr8.ugrid");
    write_ugrid(&p, &orig.mesh, &UgridWriteOptions::default()).unwrap();
    let good = std::fs::read(&p).unwrap();
    for at in [0usize, 32, 36, good.len() - 4] {
        let mut b = good.clone();
        b[at..at + 4].copy_from_slice(&0x7fff_fff0i32.to_le_bytes());
        let s = header_err(&b, "fm.lr8.ugrid");
        assert!(s.contains("marker") || s.contains("need"), "{s}");
    }
}

fn peak_rss() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
        })
        .unwrap_or(0)
        * 1024
}

/// (file name, bytes): the two shared files and our own Fortran / 64-bit / f32 variants.
fn originals() -> &'static Vec<(String, Vec<u8>)> {
    static O: std::sync::OnceLock<Vec<(String, Vec<u8>)>> = std::sync::OnceLock::new();
    O.get_or_init(|| {
        let mut v: Vec<(String, Vec<u8>)> = NAMES
            .iter()
            .map(|n| (n.to_string(), std::fs::read(data_dir().join(n)).unwrap()))
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let m = f32_mesh();
        for var in [UgridVariant::R8, UgridVariant::LB8L, UgridVariant::LB4] {
            let name = format!("o.{}.ugrid", var.suffix());
            let p = dir.path().join(&name);
            write_ugrid(&p, &m, &UgridWriteOptions::default()).unwrap();
            v.push((name, std::fs::read(&p).unwrap()));
        }
        v
    })
}

#[derive(Clone, Debug)]
enum Mutation {
    Truncate(usize),
    Flip(usize, u8),
    /// One aligned 4-byte word set to a nasty value.
    Word(usize, i32),
    Splice(usize, usize),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        any::<usize>().prop_map(Mutation::Truncate),
        (any::<usize>(), any::<u8>()).prop_map(|(p, x)| Mutation::Flip(p, x)),
        (
            0usize..64,
            prop::sample::select(vec![-1, 0, 1, i32::MAX, i32::MIN, 1 << 24, 661, 662])
        )
            .prop_map(|(p, x)| Mutation::Word(p, x)),
        (any::<usize>(), 1usize..2000).prop_map(|(p, n)| Mutation::Splice(p, n)),
    ]
}

fn apply(src: &[u8], m: &Mutation) -> Vec<u8> {
    let mut v = src.to_vec();
    let n = v.len().max(1);
    match m {
        Mutation::Truncate(p) => v.truncate(p % n),
        Mutation::Flip(p, x) => {
            let i = p % n;
            if i < v.len() {
                v[i] ^= x | 1;
            }
        }
        Mutation::Word(p, x) => {
            // the first 64 words hold the headers (and Fortran markers)
            let i = 4 * p;
            if i + 4 <= v.len() {
                v[i..i + 4].copy_from_slice(&x.to_le_bytes());
            }
        }
        Mutation::Splice(p, len) => {
            let i = p % n;
            let j = (i + len).min(v.len());
            v.drain(i..j);
        }
    }
    v
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]
    #[test]
    fn mutated_ugrids_never_panic(file in any::<usize>(), muts in prop::collection::vec(mutation(), 1..3)) {
        let o = originals();
        let (name, src) = &o[file % o.len()];
        let mut bytes = src.clone();
        for m in &muts {
            bytes = apply(&bytes, m);
        }
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join(name);
        std::fs::write(&p, &bytes).unwrap();
        let t = Instant::now();
        match read(&p, &ReadOptions::default()) {
            Ok(r) => {
                for c in &r.mesh.clusters {
                    prop_assert_eq!(c.validate().index_out_of_range, 0);
                    prop_assert_eq!(c.global_ids.len(), c.positions.len());
                }
            }
            Err(e) => prop_assert!(e.to_string().contains(name.as_str()), "{}", e),
        }
        let _ = count_pieces(&p);
        // the in-memory entry point for fuzzers agrees with the file reader
        let v = UgridVariant::from_path(&p).unwrap();
        let mem = shellmarch_ingest::fuzzing::read_ugrid_bytes(&bytes, v, &ReadOptions::default());
        let file = read(&p, &ReadOptions::default());
        // (compared as text: NaN coordinates are equal there)
        let same = format!("{:?}", mem.as_ref().map(|r| &r.0.mesh).ok())
            == format!("{:?}", file.as_ref().map(|r| &r.mesh).ok());
        prop_assert!(same, "in-memory and file readers disagree");
        prop_assert!(t.elapsed() < Duration::from_secs(5));
        prop_assert!(peak_rss() < 1 << 30, "peak RSS {} MiB", peak_rss() >> 20);
    }
}
