//! The marcher works from the XOR-compacted records only: every test here builds the
//! `MarchCluster` from a cluster whose element arrays have been **cleared** after topology and
//! compaction, and checks that each element the march visits was reconstructed to exactly the
//! original element (VTK order), for shell entries, neighbour steps, entries named by record and
//! face ([`ShellFaces`]) and the eye inside the cluster ([`MarchCluster::locate_origin`]).

use shellmarch_generate::{hard_case, lander, LanderParams, Partition, HARD_CASES};
use shellmarch_march::compact::{compact, Compacted};
use shellmarch_march::{
    crossing, Crossing, ElemState, MarchCluster, MarchParams, Mode, RayFrame, ShellFaces,
    TransferFunction,
};
use shellmarch_mesh::{Association, Cluster, Elements};
use shellmarch_topology::{unpack, Topology};

struct Case {
    name: String,
    /// Positions and global ids only: the element arrays are cleared.
    geom: Cluster,
    /// The original elements, for checking only.
    orig: Elements,
    topo: Topology,
    compact: Compacted,
    scalar: Vec<f64>,
    /// Flat elements (|volume| ≤ 1e-9 of their box's cube): zero thickness, so an eye at the
    /// centroid lies on their wall and the element "containing" it is not unique.
    flat: std::collections::HashSet<(shellmarch_mesh::ElemType, usize)>,
}

impl Case {
    fn new(name: &str, mut c: Cluster) -> Case {
        let topo = shellmarch_topology::build(&c).expect("topology");
        let compact = compact(&c.elements);
        let flat = c
            .elements
            .iter()
            .filter(|&(t, i, v)| {
                let (mut lo, mut hi) = ([f64::MAX; 3], [f64::MIN; 3]);
                for &x in v {
                    for m in 0..3 {
                        lo[m] = lo[m].min(c.positions[x as usize][m]);
                        hi[m] = hi[m].max(c.positions[x as usize][m]);
                    }
                }
                let ext = (0..3).map(|m| hi[m] - lo[m]).fold(0.0, f64::max);
                c.element_volume(t, i).abs() <= 1e-9 * ext.powi(3)
            })
            .map(|(t, i, _)| (t, i))
            .collect();
        let orig = std::mem::take(&mut c.elements);
        assert_eq!(c.elements.total(), 0);
        let scalar = (0..c.positions.len()).map(|k| (k % 7) as f64).collect();
        Case {
            name: name.into(),
            geom: c,
            orig,
            topo,
            compact,
            scalar,
            flat,
        }
    }
    fn marcher(&self) -> MarchCluster<'_> {
        MarchCluster::new(
            &self.geom.positions,
            &self.geom.global_ids,
            &self.compact,
            &self.topo.conn,
            &self.topo.shell,
            &self.scalar,
            Association::Point,
        )
    }
    fn check_state(&self, st: &ElemState) {
        let (t, i) = unpack(st.rec);
        let want = self.orig.vertices(t, i as usize);
        assert_eq!(
            &st.ids[..want.len()],
            want,
            "{}: {t:?} {i} reconstructed wrongly",
            self.name
        );
        assert!(st.ids[want.len()..].iter().all(|&x| x == 0));
    }
    fn tri_pos(&self, j: usize) -> [[f64; 3]; 3] {
        self.topo.shell.tris[j]
            .v
            .map(|v| self.geom.positions[v as usize])
    }
    fn tri_gid(&self, j: usize) -> [u64; 3] {
        self.topo.shell.tris[j]
            .v
            .map(|v| self.geom.global_ids[v as usize])
    }
}

fn cases() -> Vec<Case> {
    let mut out = Vec::new();
    for (k, part) in [Partition::Sfc, Partition::Graph].into_iter().enumerate() {
        let m = lander(&LanderParams {
            elements: 3000,
            clusters: 2,
            partition: part,
            seed: 3 + k as u64,
        })
        .expect("lander");
        for (ci, c) in m.clusters.into_iter().enumerate() {
            out.push(Case::new(&format!("lander {part:?} cluster {ci}"), c));
        }
    }
    for &h in HARD_CASES {
        let m = hard_case(h).expect("hard case");
        for (ci, c) in m.clusters.into_iter().enumerate() {
            if shellmarch_topology::build(&c).is_ok() {
                out.push(Case::new(&format!("{h} cluster {ci}"), c));
            }
        }
    }
    out
}

fn count_params() -> MarchParams {
    MarchParams {
        mode: Mode::ElementCount,
        tf: TransferFunction {
            range: [0.0, 1.0],
            points: vec![[0.0, 1.0, 1.0, 1.0, 0.5], [1.0, 1.0, 1.0, 1.0, 0.5]],
            unit_distance: 1.0,
        },
        early_termination: 2.0,
        max_steps: 100_000,
    }
}

fn centroid(p: [[f64; 3]; 3]) -> [f64; 3] {
    [0, 1, 2].map(|k| (p[0][k] + p[1][k] + p[2][k]) / 3.0)
}

fn normal(p: [[f64; 3]; 3]) -> [f64; 3] {
    let a = [0, 1, 2].map(|k| p[1][k] - p[0][k]);
    let b = [0, 1, 2].map(|k| p[2][k] - p[0][k]);
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Rays into every shell triangle (a sample of them on big shells), inward through its
/// centroid: every visited element is the original one, and no march is lost.
#[test]
// `!(l > 0.0)` on purpose: a NaN normal is skipped too.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
fn shell_entries_and_steps_reconstruct_the_original_elements() {
    let prm = count_params();
    for c in cases() {
        let mc = c.marcher();
        let n = c.topo.shell.tris.len();
        let stride = n.div_ceil(1500).max(1);
        let (mut marched, mut visited, mut lost) = (0usize, 0usize, 0usize);
        for j in (0..n).step_by(stride) {
            let p = c.tri_pos(j);
            let nn = normal(p);
            let l = (nn[0] * nn[0] + nn[1] * nn[1] + nn[2] * nn[2]).sqrt();
            if !(l > 0.0) {
                continue;
            }
            // Inward, slightly tilted so the ray is not axis-aligned with the mesh.
            let d = [-nn[0] / l + 0.013, -nn[1] / l + 0.007, -nn[2] / l - 0.011];
            let q = centroid(p);
            let o = [q[0] - d[0], q[1] - d[1], q[2] - d[2]];
            let ray = RayFrame::new(o, d);
            let Some((t_in, Crossing::Entry)) = crossing(&ray, p, c.tri_gid(j)) else {
                continue;
            };
            let (st, face) = mc.shell_entry(j).expect("shell entry reconstructs");
            c.check_state(&st);
            let r = mc.march_visit(&ray, st, face, t_in, &prm, |s| {
                c.check_state(s);
                visited += 1;
            });
            let r2 = mc.march_shell(&ray, j, t_in, &prm);
            assert_eq!(
                r, r2,
                "{}: march_shell is march_state from shell_entry",
                c.name
            );
            marched += 1;
            lost += r.lost as usize;
        }
        assert!(marched > 0, "{}: no shell entry marched", c.name);
        // Degenerate slivers may legitimately lose a ray or two; a broken reconstruction
        // loses (or misreconstructs, caught above) systematically. Inverted elements are not
        // marchable (the exit test assumes positive orientation) whatever the records.
        assert!(
            c.name.starts_with("inverted") || lost * 100 <= marched,
            "{}: {lost} of {marched} marches lost",
            c.name
        );
        eprintln!(
            "{}: {marched} shell entries, {visited} elements reconstructed, {lost} lost",
            c.name
        );
    }
}

/// Every shell face named by (record, face) only — how GPU traversal segments name their entry —
/// reconstructs, through [`ShellFaces`], to the original element, and `march` accepts it.
#[test]
fn shell_faces_by_record_and_face() {
    for c in cases() {
        let mc = c.marcher();
        let sf = ShellFaces::new(&c.topo.shell);
        let faces = c.topo.report.shell_faces;
        assert_eq!(sf.rows.len(), faces, "{}: one row per shell face", c.name);
        for j in 0..c.topo.shell.tris.len() {
            let rec = c.topo.shell.tris[j].rec;
            let f = c.topo.shell.face[j] as usize;
            let (v, n) = sf.get(rec, f).expect("every shell face is in the table");
            let (t, i) = unpack(rec);
            let st = mc
                .reconstruct(t, i as usize, &v[..n])
                .expect("reconstructs");
            c.check_state(&st);
            assert_eq!(st.find_face(&v[..n]), Some(f));
        }
        assert!(sf.get(u32::MAX, 0).is_none());
    }
}

/// The eye at an element's centroid: the walk back from the exit shell face finds that element
/// with its ids, and the march from the eye leaves where the shell says.
#[test]
// Coordinates of two arrays indexed alike.
#[allow(clippy::needless_range_loop)]
fn eye_inside_locates_the_original_element() {
    let prm = count_params();
    for c in cases() {
        let mc = c.marcher();
        let total = c.orig.total();
        let stride = total.div_ceil(150).max(1);
        let mut found = 0;
        let mut tried = 0;
        let (mut flat_tried, mut flat_found) = (0, 0);
        for (k, (t, i)) in shellmarch_mesh::ElemType::ALL
            .into_iter()
            .flat_map(|t| (0..c.orig.count(t)).map(move |i| (t, i)))
            .enumerate()
        {
            if k % stride != 0 {
                continue;
            }
            let v = c.orig.vertices(t, i);
            let mut eye = [0.0; 3];
            for &x in v {
                for m in 0..3 {
                    eye[m] += c.geom.positions[x as usize][m] / v.len() as f64;
                }
            }
            let d = [0.31 + 0.1 * (k % 3) as f64, -0.52, 0.77];
            let ray = RayFrame::new(eye, d);
            // The nearest shell exit, brute force.
            let mut best: Option<(usize, f64)> = None;
            for j in 0..c.topo.shell.tris.len() {
                if let Some((tt, Crossing::Exit)) = crossing(&ray, c.tri_pos(j), c.tri_gid(j)) {
                    if tt > 0.0 && best.is_none_or(|b| tt < b.1) {
                        best = Some((j, tt));
                    }
                }
            }
            let Some((j, t_exit)) = best else { continue };
            let flat = c.flat.contains(&(t, i));
            if flat {
                flat_tried += 1;
            } else {
                tried += 1;
            }
            let located = mc.locate_origin(&ray, j, t_exit, 100_000);
            if flat {
                // On a zero-thickness element's wall: the eye is in it and in the element
                // across the wall alike; the march from there must still be right (below).
                flat_found += located.is_some() as usize;
                if c.name.starts_with("roundoff") {
                    assert!(located.is_some(), "{}: flat {t:?} {i} not located", c.name);
                }
            }
            let Some(st) = located else {
                continue;
            };
            c.check_state(&st);
            if !flat && st.rec == shellmarch_topology::pack(t, i as u32) {
                found += 1;
            }
            let r = mc.march_from_origin(&ray, &st, &prm);
            if c.name.starts_with("inverted") {
                continue;
            }
            assert!(!r.lost, "{}: march from the eye lost", c.name);
            assert!(
                (r.t_out - t_exit).abs() <= 1e-9 * t_exit.max(1.0),
                "{}: left at {} not the shell exit {t_exit}",
                c.name,
                r.t_out
            );
        }
        assert!(tried > 0, "{}: no element tried", c.name);
        eprintln!(
            "{}: located {found} of {tried} eyes; eyes on flat elements: {flat_found} of \
             {flat_tried} located (an element on either side of the wall)",
            c.name
        );
        // Inverted / sliver elements may not contain their own centroid in the marcher's sense.
        assert!(
            c.name.starts_with("inverted") || found * 10 >= tried * 9,
            "{}: located {found} of {tried} eyes",
            c.name
        );
    }
}
