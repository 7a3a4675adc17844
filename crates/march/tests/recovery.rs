//! Lost-ray recovery and the mailbox: a march started in an element the ray
//! does not cross goes on in the neighbour it does cross (counted in `recovered`) with the
//! right chord; an element with inconsistent winding never hangs a march (cycles are caught by
//! the mailbox, then recovered or counted lost).

use shellmarch_generate::hard_case;
use shellmarch_march::compact::{compact, Compacted};
use shellmarch_march::{
    crossing, Crossing, MarchCluster, MarchParams, Mode, RayFrame, ShellFaces, TransferFunction,
};
use shellmarch_mesh::{Association, Cluster, FACE_NONE};
use shellmarch_topology::{unpack, Topology};
use std::collections::HashSet;

struct Case {
    c: Cluster,
    topo: Topology,
    compact: Compacted,
    scalar: Vec<f64>,
}

impl Case {
    fn new(c: Cluster) -> Case {
        let topo = shellmarch_topology::build(&c).expect("topology");
        let compact = compact(&c.elements);
        let scalar = vec![0.5; c.positions.len()];
        Case {
            c,
            topo,
            compact,
            scalar,
        }
    }
    fn marcher(&self) -> MarchCluster<'_> {
        MarchCluster::new(
            &self.c.positions,
            &self.c.global_ids,
            &self.compact,
            &self.topo.conn,
            &self.topo.shell,
            &self.scalar,
            Association::Point,
        )
    }
    fn tri(&self, j: usize) -> ([[f64; 3]; 3], [u64; 3]) {
        let v = self.topo.shell.tris[j].v;
        (
            v.map(|v| self.c.positions[v as usize]),
            v.map(|v| self.c.global_ids[v as usize]),
        )
    }
}

fn params() -> MarchParams {
    MarchParams {
        mode: Mode::PathLength,
        tf: TransferFunction {
            range: [0.0, 1.0],
            points: vec![[0.0, 1.0, 1.0, 1.0, 0.5], [1.0, 1.0, 1.0, 1.0, 0.5]],
            unit_distance: 1.0,
        },
        early_termination: 2.0,
        max_steps: 100_000,
    }
}

/// Chord of the ray through the unit cube (slabs).
fn cube_chord(o: [f64; 3], d: [f64; 3]) -> (f64, f64) {
    let (mut t0, mut t1) = (f64::MIN, f64::MAX);
    for k in 0..3 {
        let (a, b) = ((0.0 - o[k]) / d[k], (1.0 - o[k]) / d[k]);
        t0 = t0.max(a.min(b));
        t1 = t1.min(a.max(b));
    }
    (t0, t1)
}

/// Rays from outside the unit cube (48 tets) into every shell triangle; each segment's entry is
/// moved to a shell face of an element the ray does not cross (a neighbour of the true entry
/// element or a neighbour's neighbour). The march must recover and give the cube's chord.
#[test]
fn lost_rays_are_recovered_among_neighbours() {
    let case = Case::new(hard_case("unit_cube_tets").unwrap().clusters.remove(0));
    let mc = case.marcher();
    let sf = ShellFaces::new(&case.topo.shell);
    let prm = params();
    let (mut moved, mut tried, mut worst) = (0, 0, 0.0f64);
    for j in 0..case.topo.shell.tris.len() {
        let (p, g) = case.tri(j);
        let q = [0, 1, 2].map(|k| (p[0][k] + p[1][k] + p[2][k]) / 3.0);
        // Eye outside, off-axis so the rays are in general position.
        let eye = [
            -0.7 + 0.03 * (j % 5) as f64,
            1.9,
            2.3 - 0.05 * (j % 3) as f64,
        ];
        let d = [q[0] - eye[0], q[1] - eye[1], q[2] - eye[2]];
        let ray = RayFrame::new(eye, d);
        let Some((t_in, Crossing::Entry)) = crossing(&ray, p, g) else {
            continue;
        };
        tried += 1;
        let (st, face) = mc.shell_entry(j).unwrap();
        let mut visited = HashSet::new();
        let good = mc.march_visit(&ray, st, face, t_in, &prm, |e| {
            visited.insert(e.rec);
        });
        assert!(!good.lost && good.recovered == 0 && good.nudges == 0);
        // A wrong entry: a neighbour (or a neighbour's neighbour) not crossed, with a shell face.
        let (t, i) = unpack(case.topo.shell.tris[j].rec);
        let mut cand = Vec::new();
        for f in 0..t.num_faces() {
            let nb = case.topo.conn.neighbor(t, i as usize, f);
            if nb == FACE_NONE {
                continue;
            }
            cand.push(nb);
            let (nt, ni) = unpack(nb);
            for f2 in 0..nt.num_faces() {
                let nb2 = case.topo.conn.neighbor(nt, ni as usize, f2);
                if nb2 != FACE_NONE {
                    cand.push(nb2);
                }
            }
        }
        let Some(row) = cand
            .into_iter()
            .filter(|w| !visited.contains(w))
            .find_map(|w| sf.rows.iter().find(|r| r[0] == w))
        else {
            continue;
        };
        let (v, n) = sf.get(row[0], row[1] as usize).unwrap();
        let r = mc.march(&ray, row[0], row[1] as usize, &v[..n], t_in, &prm);
        moved += 1;
        let (c0, c1) = cube_chord(eye, ray.d);
        let want = c1 - c0;
        assert!(!r.lost, "triangle {j}: moved entry lost ({r:?})");
        assert!(r.recovered >= 1, "triangle {j}: not counted as recovered");
        let err = (r.rgba[0] - want).abs();
        worst = worst.max(err);
        assert!(
            err <= 1e-9,
            "triangle {j}: chord {} vs {want} (unmoved {})",
            r.rgba[0],
            good.rgba[0]
        );
        assert!((r.t_out - c1).abs() <= 1e-9, "left at {} not {c1}", r.t_out);
    }
    eprintln!("{moved} of {tried} entries moved and recovered, worst chord error {worst:.1e}");
    assert!(
        moved * 2 > tried,
        "only {moved} of {tried} entries could be moved"
    );
}

/// Rays from the −x side through a 20×20 grid of the +x face of the cluster's box: every march
/// ends well before the step limit. Returns (rays, lost, recovered, nudged, exact chords).
fn march_grid(c: Cluster) -> [usize; 5] {
    let case = Case::new(c);
    let mc = case.marcher();
    let prm = params();
    let (mut lo, mut hi) = ([f64::MAX; 3], [f64::MIN; 3]);
    for p in &case.c.positions {
        for m in 0..3 {
            lo[m] = lo[m].min(p[m]);
            hi[m] = hi[m].max(p[m]);
        }
    }
    let ext = [0, 1, 2].map(|m| hi[m] - lo[m]);
    let eye = [
        lo[0] - 1.3 * ext[0],
        lo[1] + 0.37 * ext[1],
        lo[2] + 0.61 * ext[2],
    ];
    let (mut n, mut lost, mut recovered, mut nudged, mut exact) = (0, 0, 0, 0, 0);
    for a in 0..20 {
        for b in 0..20 {
            let target = [
                hi[0],
                lo[1] + ext[1] * (0.025 + 0.05 * a as f64),
                lo[2] + ext[2] * (0.025 + 0.05 * b as f64),
            ];
            let d = [0, 1, 2].map(|k| target[k] - eye[k]);
            let ray = RayFrame::new(eye, d);
            // The entry shell triangle, brute force.
            let mut best: Option<(usize, f64)> = None;
            for j in 0..case.topo.shell.tris.len() {
                let (p, g) = case.tri(j);
                if let Some((t, Crossing::Entry)) = crossing(&ray, p, g) {
                    if best.is_none_or(|x| t < x.1) {
                        best = Some((j, t));
                    }
                }
            }
            let Some((j, t_in)) = best else { continue };
            n += 1;
            let r = mc.march_shell(&ray, j, t_in, &prm);
            assert!(
                r.steps < 200,
                "ray {a},{b}: {} steps (a cycle not caught)",
                r.steps
            );
            lost += r.lost as usize;
            recovered += (r.recovered > 0) as usize;
            nudged += (r.nudges > 0) as usize;
            // The box's chord, through the slabs.
            let (mut t0, mut t1) = (f64::MIN, f64::MAX);
            for k in 0..3 {
                let (u, v) = ((lo[k] - eye[k]) / ray.d[k], (hi[k] - eye[k]) / ray.d[k]);
                t0 = t0.max(u.min(v));
                t1 = t1.min(u.max(v));
            }
            if !r.lost && r.recovered == 0 && r.nudges == 0 {
                exact += ((r.rgba[0] - (t1 - t0)).abs() <= 1e-9 * ext[0]) as usize;
            }
        }
    }
    [n, lost, recovered, nudged, exact]
}

/// Inconsistent winding: two vertices of some tets swapped (their faces' orientation disagrees
/// with every neighbour's), and the `inverted` hard case (a hex, wedges, a pyramid and tets
/// reoriented: a quad entry face of an inverted element passes its exit test at the entry t, so
/// without the mailbox the march ping-pongs across it until the step limit). Rays through them
/// never hang (checked: with the mailbox disabled the `inverted` rays run to the step limit,
/// 100 000 steps), the bad elements are met (recovered, nudged or lost: counted), and rays that
/// miss them are exact.
#[test]
fn inconsistent_winding_never_hangs() {
    let mut c = hard_case("unit_cube_tets").unwrap().clusters.remove(0);
    for k in [5usize, 17, 30] {
        c.elements.tets[k].swap(1, 2);
    }
    let inv = hard_case("inverted").unwrap().clusters.remove(0);
    // Rays that meet no bad element must be exact: at least this share of the rays.
    for (name, c, share) in [("swapped tets", c, 0.45), ("inverted", inv, 0.15)] {
        let [n, lost, recovered, nudged, exact] = march_grid(c);
        eprintln!(
            "{name}: {n} rays: {lost} lost, {recovered} recovered, {nudged} nudged, {exact} \
             exact chords"
        );
        assert!(n >= 300, "{name}: {n} rays");
        assert!(
            lost + recovered + nudged > 0,
            "{name}: no ray met a bad element"
        );
        assert!(
            exact as f64 >= share * n as f64,
            "{name}: only {exact} of {n} chords exact"
        );
    }
}
