//! The tet fast path of `lane_step` (volume mode, point field) takes the general path's decisions
//! (the same elements in the same order, the same counters) and its values to within rounding
//! (the exit t and field value are the same weighted sums in another order), and lanes advanced
//! in any interleaving give the bits of a lone march: on landers (all four types) and on every
//! hard case, many rays per shell face.

mod common;

use common::{cases, lanes, params};
use shellmarch_march::{MarchCluster, MarchLane, MarchParams, SampleTable, SegmentResult};
use shellmarch_mesh::Association;

/// A lane's result, fast-path step count and the elements it visited, in order.
fn run(mc: &MarchCluster, prm: &MarchParams, mut l: MarchLane) -> (SegmentResult, u32, Vec<u32>) {
    let mut seq = Vec::new();
    while mc.lane_step(&mut l, prm, &mut |st| seq.push(st.rec)) {}
    (mc.lane_result(&l, prm), l.fast_steps(), seq)
}

fn bits(r: &SegmentResult) -> ([u64; 4], u64, u32, bool, u32, u32) {
    (
        r.rgba.map(f64::to_bits),
        r.t_out.to_bits(),
        r.steps,
        r.lost,
        r.nudges,
        r.recovered,
    )
}

/// The counters, which must agree exactly.
fn counters(r: &SegmentResult) -> (u32, bool, u32, u32) {
    (r.steps, r.lost, r.nudges, r.recovered)
}

#[test]
fn fast_path_takes_the_general_paths_decisions() {
    let (mut fast, mut total, mut segs) = (0u64, 0u64, 0usize);
    let (mut worst_rgba, mut worst_t, mut same_bits) = (0.0f64, 0.0f64, 0usize);
    for c in cases() {
        let ext =
            c.c.bounds()
                .map_or(1.0, |b| (b[3] - b[0]).max(b[4] - b[1]).max(b[5] - b[2]));
        for (dt, tabled) in [(ext / 7.0, false), (ext / 300.0, false), (ext / 40.0, true)] {
            let prm = params(dt);
            let table = SampleTable::new(&prm.tf, dt / prm.tf.unit_distance);
            let mut mc = MarchCluster::new(
                &c.c.positions,
                &c.c.global_ids,
                &c.compact,
                &c.topo.conn,
                &c.topo.shell,
                &c.scalar,
                Association::Point,
            );
            if tabled {
                mc.sample_table = Some(&table);
            }
            let mc = &mc;
            for l in lanes(&c, mc, &prm) {
                let (a, nf, sa) = run(mc, &prm, l.clone());
                let (b, ng, sb) = run(mc, &prm, l.clone().general_only());
                // The renderer's call (no visitor) gives the visited march's bits.
                let mut lv = l.clone();
                while mc.lane_advance_one(&mut lv, &prm) {}
                assert_eq!(
                    bits(&mc.lane_result(&lv, &prm)),
                    bits(&a),
                    "{}: no visitor",
                    c.name
                );
                assert_eq!(sa, sb, "{}: fast vs general path: elements visited", c.name);
                assert_eq!(counters(&a), counters(&b), "{}: counters", c.name);
                // Values: a few ulps of each exit t and field value, carried along the march;
                // RGBA is in [0, 1] and t_out is a ray parameter of order the extent.
                for k in 0..4 {
                    let d = (a.rgba[k] - b.rgba[k]).abs();
                    worst_rgba = worst_rgba.max(d);
                    assert!(d <= 1e-12, "{}: rgba[{k}] differs by {d:e}", c.name);
                }
                let dt_out = (a.t_out - b.t_out).abs() / (1.0 + b.t_out.abs());
                worst_t = worst_t.max(dt_out);
                assert!(dt_out <= 1e-13, "{}: t_out differs by {dt_out:e}", c.name);
                same_bits += (bits(&a) == bits(&b)) as usize;
                assert_eq!(ng, 0);
                fast += nf as u64;
                total += a.steps as u64;
                segs += 1;
            }
        }
    }
    eprintln!(
        "{segs} segments, {total} element steps, {fast} on the fast path; {same_bits} bitwise \
         equal, worst |Δrgba| {worst_rgba:e}, worst relative |Δt_out| {worst_t:e}"
    );
    assert!(segs > 1000, "too few segments ({segs})");
    // The fast path must actually carry the tet marches, or this test proves nothing.
    assert!(
        fast * 2 > total,
        "fast path took only {fast} of {total} steps"
    );
}

#[test]
fn interleaved_lanes_give_a_lone_marchs_bits() {
    for c in cases().into_iter().take(3) {
        let mc = MarchCluster::new(
            &c.c.positions,
            &c.c.global_ids,
            &c.compact,
            &c.topo.conn,
            &c.topo.shell,
            &c.scalar,
            Association::Point,
        );
        let prm = params(0.05);
        let all = lanes(&c, &mc, &prm);
        let alone: Vec<_> = all
            .iter()
            .map(|l| bits(&run(&mc, &prm, l.clone()).0))
            .collect();
        for width in [2usize, 3, 8] {
            let mut live: Vec<(usize, MarchLane)> = Vec::new();
            let mut next = 0;
            let mut got = vec![None; all.len()];
            // Round-robin over `width` slots, refilled as lanes finish.
            loop {
                while live.len() < width && next < all.len() {
                    live.push((next, all[next].clone()));
                    next += 1;
                }
                if live.is_empty() {
                    break;
                }
                let mut k = 0;
                while k < live.len() {
                    if mc.lane_step(&mut live[k].1, &prm, &mut |_| {}) {
                        k += 1;
                    } else {
                        let (i, l) = live.swap_remove(k);
                        got[i] = Some(bits(&mc.lane_result(&l, &prm)));
                    }
                }
            }
            for (i, g) in got.iter().enumerate() {
                assert_eq!(g.as_ref(), Some(&alone[i]), "{}: width {width}", c.name);
            }
        }
    }
}

/// The sample table against the exact colour and `1 − (1 − a)^q`, densely over the scalar range
/// and beyond it (where it must be exact), at the benchmark's transfer function and q from the
/// 4 × default dt down to a fine one: the error it adds is far below any PSNR reported.
#[test]
fn sample_table_error_is_below_1e_7() {
    let tf = params(1.0).tf;
    for q in [0.98, 0.245, 0.03, 2.5] {
        let t = SampleTable::new(&tf, q);
        let (mut worst_a, mut worst_c) = (0.0f64, 0.0f64);
        let n = 200_000;
        for k in 0..=n {
            let s = -0.1 + 1.2 * k as f64 / n as f64;
            let (c, a) = tf.eval(s);
            let want = if a > 0.0 {
                1.0 - (1.0 - a).powf(q)
            } else {
                0.0
            };
            let (tc, ta) = t.sample(&tf, q, s);
            worst_a = worst_a.max((ta - want).abs());
            for m in 0..3 {
                worst_c = worst_c.max((tc[m] - c[m]).abs());
            }
            if !(0.0..1.0).contains(&s) {
                assert_eq!((tc, ta), (c, want), "outside the range: exact");
            }
        }
        eprintln!("q {q}: max |Δα| {worst_a:.2e}, max |Δc| {worst_c:.2e}");
        assert!(worst_a < 1e-7, "q {q}: α error {worst_a:e}");
        assert!(worst_c < 1e-12, "q {q}: colour error {worst_c:e}");
        assert!(worst_a > 0.0, "the table path must have been taken");
    }
}

/// Far outside the scalar range (a far field past the transfer function's end) the table gives
/// bitwise what the exact path gives, also where that value is not constant (points outside
/// [0, 1]) and for infinite and NaN scalars.
#[test]
fn sample_table_outside_the_range_is_the_exact_path_bitwise() {
    let base = params(1.0).tf;
    let mut outside = base.clone();
    // Points below 0 and above 1: the value outside the range is not constant there.
    outside.points.insert(0, [-0.5, 0.3, 0.3, 0.3, 0.4]);
    outside.points.push([1.7, 0.2, 0.7, 0.1, 0.9]);
    let mut zero_end = base.clone();
    zero_end.points.last_mut().unwrap()[4] = 0.0;
    for tf in [base, outside, zero_end] {
        for q in [0.245, 2.5] {
            let t = SampleTable::new(&tf, q);
            let mut ss = vec![
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::NAN,
                1.0,
                1e300,
                -1e300,
            ];
            for k in 0..2000 {
                ss.push(1.0 + k as f64 * 0.01);
                ss.push(-k as f64 * 0.01 - 1e-9);
            }
            for s in ss {
                let (c, a) = tf.eval(s);
                let want = if a > 0.0 {
                    1.0 - (1.0 - a).powf(q)
                } else {
                    0.0
                };
                let (tc, ta) = t.sample(&tf, q, s);
                let bits = |c: [f64; 3], a: f64| [c[0], c[1], c[2], a].map(f64::to_bits);
                assert_eq!(bits(tc, ta), bits(c, want), "s = {s:e}, q = {q}");
            }
        }
    }
}

/// A run whose chord ends both lie beyond one end of the range is constant: `constant_between`
/// gives the exact path's colour and α there (the colour and `1 − (1 − a)^q` of `eval`, and
/// ln(1 − α)), and nothing for chords reaching into the range, across it, or with NaN.
#[test]
fn constant_runs_are_the_exact_path_beyond_the_range() {
    let tf = params(1.0).tf;
    let (lo, hi) = (tf.range[0], tf.range[1]);
    let w = hi - lo;
    for q in [0.245, 2.5] {
        let t = SampleTable::new(&tf, q);
        for (s0, s1) in [(hi + 0.1 * w, hi + 3.0 * w), (lo - 2.0 * w, lo - 0.01 * w)] {
            let (c, a, ln_keep) = t.constant_between(&tf, s0, s1).expect("constant beyond");
            for k in 0..=10 {
                let s = s0 + (s1 - s0) * k as f64 / 10.0;
                let (ec, ea) = tf.eval(s);
                let want = if ea > 0.0 {
                    1.0 - (1.0 - ea).powf(q)
                } else {
                    0.0
                };
                assert_eq!((c, a), (ec, want), "s {s}");
            }
            assert_eq!(ln_keep, (1.0 - a).ln());
        }
        for (s0, s1) in [
            (hi - 0.01 * w, hi + w),
            (lo - w, hi + w),
            (lo + 0.2 * w, lo + 0.3 * w),
            (f64::NAN, hi + w),
            (hi + w, f64::NAN),
            (hi + w, f64::INFINITY),
            (f64::NEG_INFINITY, lo - w),
        ] {
            assert!(t.constant_between(&tf, s0, s1).is_none(), "{s0} {s1}");
        }
    }
}
