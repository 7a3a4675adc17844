//! The AVX-512 tet walk ([`WalkBlock`]) gives the bits of the scalar walk: every lane's
//! segment result, counters and fast-path step count, on landers and on every hard case, with
//! samples in many elements, early termination and the step limit.

use shellmarch_generate::{hard_case, lander, LanderParams, Partition, HARD_CASES};
use shellmarch_march::compact::{compact, Compacted};
use shellmarch_march::{
    crossing, Crossing, MarchCluster, MarchLane, MarchParams, Mode, RayFrame, SampleTable,
    SegmentResult, TransferFunction, WalkBlock, WALK_LANES,
};
use shellmarch_mesh::{Association, Cluster};
use shellmarch_topology::Topology;

struct Case {
    name: String,
    c: Cluster,
    topo: Topology,
    compact: Compacted,
    scalar: Vec<f64>,
}

fn cases() -> Vec<Case> {
    let mut clusters = Vec::new();
    let m = lander(&LanderParams {
        elements: 6000,
        clusters: 2,
        partition: Partition::Graph,
        seed: 5,
    })
    .expect("lander");
    for (ci, c) in m.clusters.into_iter().enumerate() {
        clusters.push((format!("lander cluster {ci}"), c));
    }
    for &h in HARD_CASES {
        for (ci, c) in hard_case(h)
            .expect("hard case")
            .clusters
            .into_iter()
            .enumerate()
        {
            clusters.push((format!("{h} cluster {ci}"), c));
        }
    }
    clusters
        .into_iter()
        .filter_map(|(name, c)| {
            let topo = shellmarch_topology::build(&c).ok()?;
            let compact = compact(&c.elements);
            // A smooth field with some structure (so samples and exits differ everywhere).
            let scalar = c
                .positions
                .iter()
                .map(|p| (0.7 * p[0] + 0.3 * p[1] - 0.2 * p[2]).sin() * 0.5 + 0.5)
                .collect();
            Some(Case {
                name,
                c,
                topo,
                compact,
                scalar,
            })
        })
        .collect()
}

fn params(dt: f64) -> MarchParams {
    MarchParams {
        mode: Mode::Volume { dt },
        tf: TransferFunction {
            range: [0.0, 1.0],
            points: vec![
                [0.0, 0.1, 0.2, 0.9, 0.0],
                [0.3, 0.1, 0.3, 0.9, 0.2],
                [0.6, 0.9, 0.9, 0.9, 0.05],
                [1.0, 0.8, 0.05, 0.02, 0.6],
            ],
            unit_distance: 0.5,
        },
        early_termination: 0.99,
        max_steps: 100_000,
    }
}

/// Lanes for rays into the shell triangles (several directions each), with their entries.
fn lanes(c: &Case, mc: &MarchCluster, prm: &MarchParams) -> Vec<MarchLane> {
    let n = c.topo.shell.tris.len();
    let stride = n.div_ceil(400).max(1);
    let mut out = Vec::new();
    for j in (0..n).step_by(stride) {
        let p = c.topo.shell.tris[j].v.map(|v| c.c.positions[v as usize]);
        let g = c.topo.shell.tris[j].v.map(|v| c.c.global_ids[v as usize]);
        let q = [0, 1, 2].map(|m| (p[0][m] + p[1][m] + p[2][m]) / 3.0);
        let e1 = [0, 1, 2].map(|m| p[1][m] - p[0][m]);
        let e2 = [0, 1, 2].map(|m| p[2][m] - p[0][m]);
        let nn = [
            e1[1] * e2[2] - e1[2] * e2[1],
            e1[2] * e2[0] - e1[0] * e2[2],
            e1[0] * e2[1] - e1[1] * e2[0],
        ];
        let l = (nn[0] * nn[0] + nn[1] * nn[1] + nn[2] * nn[2]).sqrt();
        if l.is_nan() || l <= 0.0 {
            continue;
        }
        for tilt in [[0.013, 0.007, -0.011], [-0.2, 0.3, 0.1], [0.35, -0.1, 0.25]] {
            let d = [0, 1, 2].map(|m| -nn[m] / l + tilt[m]);
            let o = [0, 1, 2].map(|m| q[m] - 3.0 * d[m]);
            let ray = RayFrame::new(o, d);
            if let Some((t_in, Crossing::Entry)) = crossing(&ray, p, g) {
                if let Some(l) = mc.lane_shell(&ray, j, t_in, prm) {
                    out.push(l);
                }
            }
        }
    }
    out
}

type Bits = ([u64; 4], u64, u32, bool, u32, u32, u32);

fn bits(r: &SegmentResult, fast: u32) -> Bits {
    (
        r.rgba.map(f64::to_bits),
        r.t_out.to_bits(),
        r.steps,
        r.lost,
        r.nudges,
        r.recovered,
        fast,
    )
}

/// Every lane alone on the scalar walk.
fn scalar(mc: &MarchCluster, prm: &MarchParams, all: &[MarchLane]) -> Vec<Bits> {
    all.iter()
        .map(|l| {
            let mut l = l.clone();
            while mc.lane_advance_one(&mut l, prm) {}
            bits(&mc.lane_result(&l, prm), l.fast_steps())
        })
        .collect()
}

/// The lanes through a [`WalkBlock`], refilled as they finish (the CPU frame's loop), and the
/// steps the block took.
fn block<'a>(
    blk: &mut WalkBlock<'a>,
    mc: &MarchCluster<'a>,
    prm: &MarchParams,
    all: &[MarchLane],
) -> (Vec<Bits>, u64) {
    let mut slots: [Option<(usize, MarchLane)>; WALK_LANES] = Default::default();
    let mut got = vec![None; all.len()];
    let mut next = 0;
    let mut simd = 0u64;
    loop {
        let held = blk.held();
        let ev = blk.step(prm);
        simd += (held & !ev.evict).count_ones() as u64;
        let mut active = false;
        for (k, slot) in slots.iter_mut().enumerate() {
            if let Some((idx, lane)) = slot {
                if blk.holds(k) {
                    if ev.evict >> k & 1 != 0 {
                        blk.export(k, lane);
                    } else if ev.settle >> k & 1 == 0 || blk.settle(k, mc, lane, prm) {
                        active = true;
                        continue;
                    }
                }
                if mc.lane_advance_one(lane, prm) {
                    mc.walk_import(blk, k, lane, prm);
                    active = true;
                    continue;
                }
                got[*idx] = Some(bits(&mc.lane_result(lane, prm), lane.fast_steps()));
                *slot = None;
            }
            if next < all.len() {
                *slot = Some((next, all[next].clone()));
                next += 1;
                active = true;
            }
        }
        if !active {
            break;
        }
    }
    assert_eq!(blk.held(), 0);
    (
        got.into_iter()
            .map(|g| g.expect("every lane finishes"))
            .collect(),
        simd,
    )
}

#[test]
fn walk_block_gives_the_scalar_walks_bits() {
    if WalkBlock::new().is_none() {
        eprintln!("no AVX-512 on this CPU: the SIMD walk is not used here");
        return;
    }
    let cs = cases();
    let (mut total, mut simd_total) = (0u64, 0u64);
    for c in &cs {
        for (dt, et, max_steps, table) in [
            (0.05, 0.99, 100_000, false),
            (0.05, 0.99, 100_000, true),
            (0.4, 0.99, 100_000, true),
            (0.02, 0.3, 100_000, true),
            (0.3, 0.99, 7, false),
        ] {
            let mut prm = params(dt);
            prm.early_termination = et;
            prm.max_steps = max_steps;
            let t = SampleTable::new(&prm.tf, dt / prm.tf.unit_distance);
            let mut mc = MarchCluster::new(
                &c.c.positions,
                &c.c.global_ids,
                &c.compact,
                &c.topo.conn,
                &c.topo.shell,
                &c.scalar,
                Association::Point,
            );
            mc.sample_table = table.then_some(&t);
            let all = lanes(c, &mc, &prm);
            let want = scalar(&mc, &prm, &all);
            let mut blk = WalkBlock::new().expect("AVX-512");
            let (got, simd) = block(&mut blk, &mc, &prm, &all);
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                assert_eq!(
                    g, w,
                    "{}: lane {i}, dt {dt}, et {et}, max {max_steps}",
                    c.name
                );
            }
            total += want.iter().map(|w| w.2 as u64).sum::<u64>();
            simd_total += simd;
        }
    }
    eprintln!("{total} element steps, {simd_total} in the SIMD walk");
    assert!(
        simd_total * 2 > total,
        "the block took only {simd_total} of {total} steps"
    );
}
