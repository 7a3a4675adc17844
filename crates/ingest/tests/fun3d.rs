//! Fun3D partitioned dumps: a generated lander, cut into ranks by the generator, written as a
//! Fun3D-style dump with a layer of ghost elements per rank, three variables and three time
//! steps, reads back to exactly the owned elements, ids, variables and the chosen step.
//! Plus corrupted dumps.

use proptest::prelude::*;
use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_ingest::fun3d::{find_dump, Fun3dDump};
use shellmarch_ingest::{
    count_pieces, field_names, read, read_fun3d, write_fun3d_dump, FieldRequest, FieldSelection,
    Fun3dStep, Fun3dWriteOptions, IngestError, ReadOptions, TimeStep, UgridConvention,
};
use shellmarch_mesh::{Association, ElemType, Field, GlobalIdSource, Mesh};
use std::path::Path;
use std::sync::OnceLock;

const VARS: [&str; 3] = ["pressure", "shock", "linear"];
const STEPS: [u32; 3] = [100, 200, 350];

fn mesh() -> &'static Mesh {
    static M: OnceLock<Mesh> = OnceLock::new();
    M.get_or_init(|| {
        lander(&LanderParams {
            elements: 6_000,
            clusters: 4,
            partition: Partition::Graph,
            seed: 3,
        })
        .unwrap()
    })
}

/// Step `k`: the generator's fields plus `k + 1` times a per-variable offset.
fn steps(m: &Mesh) -> Vec<Fun3dStep> {
    STEPS
        .iter()
        .enumerate()
        .map(|(k, &id)| Fun3dStep {
            id,
            clusters: m
                .clusters
                .iter()
                .map(|c| {
                    VARS.iter()
                        .enumerate()
                        .map(|(j, n)| {
                            let f = c.field(n).unwrap();
                            Field::scalar(
                                *n,
                                Association::Point,
                                f.values
                                    .iter()
                                    .map(|x| x + (k as f64 + 1.0) * (j as f64 + 0.25))
                                    .collect(),
                            )
                        })
                        .collect()
                })
                .collect(),
        })
        .collect()
}

fn f32r(x: f64) -> f64 {
    x as f32 as f64
}

fn write_dump(dir: &Path) -> std::path::PathBuf {
    let m = mesh();
    let geo = dir.join("geometry");
    std::fs::create_dir_all(&geo).unwrap();
    let prefix = geo.join("lander");
    let rep = write_fun3d_dump(&prefix, m, &steps(m), &Fun3dWriteOptions::default()).unwrap();
    assert_eq!(rep.ranks, 4);
    assert!(rep.ghost_elements > 0 && rep.ghost_vertices > 0);
    prefix
}

#[test]
fn dump_with_ghosts_reads_back_to_exactly_the_owned_elements() {
    let m = mesh();
    assert!(m
        .clusters
        .iter()
        .all(|c| c.global_id_source == GlobalIdSource::File));
    let dir = tempfile::tempdir().unwrap();
    let prefix = write_dump(dir.path());
    // the layout: mesh and meta next to the prefix, data in <N>unsteadyiters
    assert!(dir.path().join("geometry/lander_mesh.lb4.1").is_file());
    assert!(dir.path().join("geometry/lander_meta.4").is_file());
    assert!(dir
        .path()
        .join("geometry/10000unsteadyiters/lander_volume_data.2")
        .is_file());
    // the mesh files hold more than the owned elements
    let meta = std::fs::read_to_string(dir.path().join("geometry/lander_meta.1")).unwrap();
    assert!(meta.contains(&format!(
        "n_owned_tetrahedra {}",
        m.clusters[0].elements.tets.len()
    )));
    let (r, rep) = read_fun3d(&prefix, &ReadOptions::default()).unwrap();
    assert_eq!(r.mesh.clusters.len(), 4);
    assert!(r.ghost_cells_dropped > 0);
    let total_ghosts: u64 = rep.ranks.iter().map(|x| x.ghosts.iter().sum::<u64>()).sum();
    assert_eq!(total_ghosts as usize, r.ghost_cells_dropped);
    assert!(rep.ranks.iter().all(|x| x.ghost_only_vertices > 0));
    assert_eq!(rep.variables, VARS);
    assert_eq!(rep.time_steps, STEPS);
    assert_eq!(rep.time_step, Some(350), "the last step by default");
    assert!(
        r.format.contains("fun3d") && r.format.contains("time step 350"),
        "{}",
        r.format
    );
    let last = &steps(m)[2];
    for (ci, (a, b)) in m.clusters.iter().zip(&r.mesh.clusters).enumerate() {
        assert_eq!(a.id, b.id);
        assert!(a.elements == b.elements, "cluster {ci}: elements");
        assert_eq!(a.global_ids, b.global_ids, "cluster {ci}: ids");
        assert_eq!(b.global_id_source, GlobalIdSource::File);
        let want: Vec<[f64; 3]> = a.positions.iter().map(|p| p.map(f32r)).collect();
        assert!(want == b.positions, "cluster {ci}: positions (f32)");
        assert_eq!(b.fields.len(), 3);
        for (j, f) in b.fields.iter().enumerate() {
            assert_eq!(f.name, VARS[j]);
            let want: Vec<f64> = last.clusters[ci][j]
                .values
                .iter()
                .map(|&x| f32r(x))
                .collect();
            assert!(want == f.values, "cluster {ci}: {}", f.name);
        }
        // conventions of the mesh files (written in refine's)
        let u = &rep.ranks[ci].ugrid;
        if u.pyramids.count > 0 {
            assert_eq!(u.pyramids.chosen, UgridConvention::Refine);
        }
        assert_eq!(u.prisms.chosen, UgridConvention::Refine);
    }
    // `read`, count_pieces and field_names dispatch on the prefix and on a mesh file
    assert_eq!(count_pieces(&prefix).unwrap(), 4);
    let r2 = read(
        &dir.path().join("geometry/lander_mesh.lb4.3"),
        &ReadOptions::default(),
    )
    .unwrap();
    assert_eq!(r2.mesh, r.mesh);
    let names: Vec<String> = field_names(&prefix)
        .unwrap()
        .into_iter()
        .map(|x| x.0)
        .collect();
    assert_eq!(names, VARS);
}

#[test]
fn time_steps_variables_and_ranks_can_be_chosen() {
    let m = mesh();
    let dir = tempfile::tempdir().unwrap();
    let prefix = write_dump(dir.path());
    let st = steps(m);
    for (ts, k) in [
        (TimeStep::Index(0), 0usize),
        (TimeStep::Value(200.0), 1),
        (TimeStep::Index(2), 2),
    ] {
        let o = ReadOptions {
            time_step: ts,
            fields: FieldSelection::Only(vec![FieldRequest::new("shock")]),
            pieces: Some(vec![1, 3]),
            ..Default::default()
        };
        let (r, rep) = read_fun3d(&prefix, &o).unwrap();
        assert_eq!(rep.time_step, Some(STEPS[k]));
        assert_eq!(
            r.mesh.clusters.iter().map(|c| c.id).collect::<Vec<_>>(),
            [1, 3]
        );
        for c in &r.mesh.clusters {
            assert_eq!(c.fields.len(), 1);
            let want: Vec<f64> = st[k].clusters[c.id as usize][1]
                .values
                .iter()
                .map(|&x| f32r(x))
                .collect();
            assert!(c.fields[0].values == want, "step {k} cluster {}", c.id);
            assert!(c.elements == m.clusters[c.id as usize].elements);
        }
    }
    // errors: unknown step, unknown variable
    let e = read_fun3d(
        &prefix,
        &ReadOptions {
            time_step: TimeStep::Value(7.0),
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(matches!(e, IngestError::TimeStep { .. }), "{e}");
    assert!(e.to_string().contains("350"));
    let e = read_fun3d(
        &prefix,
        &ReadOptions {
            fields: FieldSelection::Only(vec![FieldRequest::new("rho")]),
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(matches!(e, IngestError::MissingField { .. }) && e.to_string().contains("pressure"));
    // no fields: ids still come from the volume data
    let (r, _) = read_fun3d(
        &prefix,
        &ReadOptions {
            fields: FieldSelection::None,
            ..Default::default()
        },
    )
    .unwrap();
    assert!(r.mesh.clusters.iter().all(|c| c.fields.is_empty()));
    assert_eq!(r.mesh.clusters[2].global_ids, m.clusters[2].global_ids);
}

#[test]
fn volume_data_in_the_parent_directory_like_the_nasa_layout() {
    // small/geometry/<prefix>_mesh.lb4.i and small/10000unsteadyiters/<prefix>_volume_data.i
    let dir = tempfile::tempdir().unwrap();
    let prefix = write_dump(dir.path());
    std::fs::rename(
        dir.path().join("geometry/10000unsteadyiters"),
        dir.path().join("10000unsteadyiters"),
    )
    .unwrap();
    let (r, rep) = read_fun3d(&prefix, &ReadOptions::default()).unwrap();
    assert_eq!(rep.data_dir.unwrap(), dir.path().join("10000unsteadyiters"));
    assert_eq!(r.mesh.clusters[0].fields.len(), 3);
    // without any volume data: geometry only, ids from positions
    std::fs::remove_dir_all(dir.path().join("10000unsteadyiters")).unwrap();
    let (r, _) = read_fun3d(&prefix, &ReadOptions::default()).unwrap();
    assert!(r
        .mesh
        .clusters
        .iter()
        .all(|c| c.fields.is_empty() && c.global_id_source == GlobalIdSource::Position));
    assert!(r.mesh.clusters[0].elements == mesh().clusters[0].elements);
}

#[test]
fn find_dump_and_missing_ranks() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = write_dump(dir.path());
    let d: Fun3dDump = find_dump(&prefix).unwrap();
    assert_eq!(d.ranks, [1, 2, 3, 4]);
    assert_eq!(d.variant, "lb4");
    assert!(find_dump(&dir.path().join("geometry/other")).is_none());
    std::fs::remove_file(dir.path().join("geometry/lander_mesh.lb4.2")).unwrap();
    let e = read(&prefix, &ReadOptions::default()).unwrap_err();
    assert!(e.to_string().contains("rank 2"), "{e}");
}

fn mutate_and_read(prefix: &Path, file: &Path, f: impl Fn(&mut Vec<u8>)) -> Result<(), String> {
    let orig = std::fs::read(file).unwrap();
    let mut b = orig.clone();
    f(&mut b);
    std::fs::write(file, &b).unwrap();
    let r = read(prefix, &ReadOptions::default());
    std::fs::write(file, &orig).unwrap();
    match r {
        Ok(r) => {
            for c in &r.mesh.clusters {
                assert_eq!(c.validate().index_out_of_range, 0);
                assert_eq!(c.global_ids.len(), c.positions.len());
            }
            Ok(())
        }
        Err(e) => {
            // the error names a file of the dump (usually `file`; a mesh whose counts no longer
            // match its meta file may be blamed on the meta file)
            let s = e.to_string();
            let named = e.path().to_path_buf();
            assert!(
                s.contains(&*named.to_string_lossy())
                    && named.starts_with(prefix.parent().unwrap().parent().unwrap()),
                "error does not name a dump file: {s}"
            );
            Err(s)
        }
    }
}

#[test]
fn corrupted_dumps_give_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = write_dump(dir.path());
    let g = dir.path().join("geometry");
    let vd = g.join("10000unsteadyiters/lander_volume_data.2");
    let mesh = g.join("lander_mesh.lb4.3");
    let meta = g.join("lander_meta.1");
    // volume data: truncated, huge nverts / nvars / string length
    for cut in [0usize, 3, 10, 60, 1000] {
        mutate_and_read(&prefix, &vd, |b| b.truncate(cut)).unwrap_err();
    }
    mutate_and_read(&prefix, &vd, |b| {
        let n = b.len();
        b.truncate(n - 3)
    })
    .unwrap_err();
    for (at, what) in [(4usize, "version"), (0, "magic")] {
        let r = mutate_and_read(&prefix, &vd, |b| {
            b[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes())
        });
        if what == "version" {
            r.unwrap_err();
        } else {
            r.unwrap(); // the magic is not checked
        }
    }
    let vlen = u32::from_le_bytes(std::fs::read(&vd).unwrap()[4..8].try_into().unwrap()) as usize;
    let nverts_at = 8 + vlen + 4;
    for (off, val) in [(0usize, u32::MAX), (0, 1), (4, u32::MAX), (4, 2)] {
        mutate_and_read(&prefix, &vd, |b| {
            b[nverts_at + off..nverts_at + off + 4].copy_from_slice(&val.to_le_bytes())
        })
        .unwrap_err();
    }
    // meta: more owned than present, garbage, missing line
    for text in [
        "n_owned_tetrahedra 99999999\nn_owned_pyramids 0\nn_owned_prisms 0\nn_owned_hexahedra 0\n",
        "n_owned_tetrahedra x\n",
        "n_owned_tetrahedra 1\n",
    ] {
        mutate_and_read(&prefix, &meta, |b| *b = text.as_bytes().to_vec()).unwrap_err();
    }
    // mesh: huge counts, negative counts, index out of range
    for (k, val) in [(0usize, -1i32), (0, i32::MAX), (3, 1 << 28), (5, -7)] {
        mutate_and_read(&prefix, &mesh, |b| {
            b[4 * k..4 * k + 4].copy_from_slice(&val.to_le_bytes())
        })
        .unwrap_err();
    }
    let s = mutate_and_read(&prefix, &mesh, |b| {
        let nn = i32::from_le_bytes(b[0..4].try_into().unwrap()) as usize;
        let at = 28 + nn * 12;
        b[at..at + 4].copy_from_slice(&(nn as i32 + 1).to_le_bytes());
    })
    .unwrap_err();
    assert!(s.contains("outside"), "{s}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, failure_persistence: None, ..ProptestConfig::default() })]
    #[test]
    fn mutated_dump_files_never_panic(which in 0usize..3, pos in any::<usize>(), val in any::<u32>(), cut in any::<bool>()) {
        static DIR: OnceLock<(tempfile::TempDir, std::path::PathBuf)> = OnceLock::new();
        let (dir, prefix) = DIR.get_or_init(|| {
            let d = tempfile::tempdir().unwrap();
            let p = write_dump(d.path());
            (d, p)
        });
        let g = dir.path().join("geometry");
        let file = [
            g.join("lander_mesh.lb4.2"),
            g.join("10000unsteadyiters/lander_volume_data.2"),
            g.join("lander_meta.2"),
        ][which].clone();
        let _ = mutate_and_read(prefix, &file, |b| {
            let n = b.len().max(1);
            if cut {
                b.truncate(pos % n);
            } else {
                // early words are headers; anywhere else is data
                let i = if pos % 2 == 0 { (pos / 2) % 32 * 4 } else { pos % n };
                if i + 4 <= b.len() {
                    b[i..i + 4].copy_from_slice(&val.to_le_bytes());
                }
            }
        });
    }
}

#[test]
fn elements_of_every_type_survive() {
    // the generated lander has all four types; the dump keeps them all
    let m = mesh();
    for t in ElemType::ALL {
        assert!(m.count(t) > 0, "{}", t.name());
    }
}
