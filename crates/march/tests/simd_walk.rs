//! The AVX-512 tet walk ([`WalkBlock`]) gives the bits of the scalar walk: every lane's
//! segment result, counters and fast-path step count, on landers and on every hard case, with
//! samples in many elements, early termination and the step limit.

mod common;

use common::{cases, lanes, params};
use shellmarch_march::{
    MarchCluster, MarchLane, MarchParams, SampleTable, SegmentResult, WalkBlock, WALK_LANES,
};
use shellmarch_mesh::Association;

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
        let msg = "SKIP walk_block_gives_the_scalar_walks_bits: no AVX-512 (F and VL) on this \
                   CPU or in this build (rustc < 1.89): the SIMD walk is not used here";
        assert!(
            std::env::var("SHELLMARCH_REQUIRE_AVX512").as_deref() != Ok("1"),
            "{msg}, and SHELLMARCH_REQUIRE_AVX512=1"
        );
        // Past libtest's capture, so that the skip shows in CI logs.
        let _ = std::io::Write::write_fmt(&mut std::io::stderr(), format_args!("{msg}\n"));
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
