//! Compositor tests against independent answers: hand-computed values, a sort-everything
//! reference, and exact properties of the overflow policies.
//!
//! (Over 800 lines: one test file per crate keeps the compositor's reference and its helpers in
//! one place.)

use proptest::prelude::*;
use shellmarch_composite::synth::SynthScene;
use shellmarch_composite::*;

fn frag(depth: f32, rgba: [f32; 4], cluster: u32) -> Fragment {
    Fragment::new(depth, rgba, cluster)
}

/// Back-to-front reference, written independently of `over`: start behind everything with
/// nothing, and put each fragment in front of what has been accumulated:
/// `C = c_i + (1 − α_i) · C`.
fn back_to_front(list: &[[f32; 4]]) -> [f32; 4] {
    let mut c = [0f64; 4];
    for f in list.iter().rev() {
        let t = 1.0 - f[3] as f64;
        for k in 0..4 {
            c[k] = f[k] as f64 + t * c[k];
        }
    }
    c.map(|v| v as f32)
}

/// Reference deep composite of one pixel: all ranks' fragments concatenated in rank order,
/// stably sorted by (depth, cluster), folded front to back with
/// `acc += (1 − acc.a) · f` (the same f32 arithmetic the paper's over uses).
fn reference_pixel(mut all: Vec<Fragment>) -> ([f32; 4], f32, u32) {
    all.sort_by(|a, b| {
        a.depth
            .partial_cmp(&b.depth)
            .unwrap()
            .then(a.cluster.cmp(&b.cluster))
    });
    let mut acc = [0f32; 4];
    for f in &all {
        let t = 1.0 - acc[3];
        for (a, c) in acc.iter_mut().zip(f.rgba) {
            *a += t * c;
        }
    }
    let depth = all.first().map_or(f32::INFINITY, |f| f.depth);
    (acc, depth, all.len() as u32)
}

fn reference_image(ranks: &[PixelLists]) -> Vec<([f32; 4], f32, u32)> {
    (0..ranks[0].pixels())
        .map(|p| reference_pixel(ranks.iter().flat_map(|l| l.list(p).to_vec()).collect()))
        .collect()
}

fn assert_bitwise(img: &Image, reference: &[([f32; 4], f32, u32)], what: &str) {
    for (p, r) in reference.iter().enumerate() {
        assert_eq!(
            img.rgba[p].map(f32::to_bits),
            r.0.map(f32::to_bits),
            "{what}: pixel {p} rgba"
        );
        assert_eq!(
            img.depth[p].to_bits(),
            r.1.to_bits(),
            "{what}: pixel {p} depth"
        );
        assert_eq!(img.fragments[p], r.2, "{what}: pixel {p} count");
    }
}

fn max_abs_diff(a: &Image, b: &Image) -> f32 {
    a.rgba
        .iter()
        .zip(&b.rgba)
        .flat_map(|(x, y)| (0..4).map(move |k| (x[k] - y[k]).abs()))
        .fold(0.0, f32::max)
}

fn premul() -> impl Strategy<Value = [f32; 4]> {
    (0.0f32..=1.0, 0.0f32..=1.0, 0.0f32..=1.0, 0.0f32..=1.0)
        .prop_map(|(a, r, g, b)| [a * r, a * g, a * b, a])
}

// ---------------------------------------------------------------- over

#[test]
fn over_hand_computed() {
    // front (0.25, 0.125, 0, 0.5) over back (0.5, 0.5, 0.25, 0.75):
    // front + (1 − 0.5) · back = (0.5, 0.375, 0.125, 0.875), exact in binary.
    assert_eq!(
        over([0.25, 0.125, 0.0, 0.5], [0.5, 0.5, 0.25, 0.75]),
        [0.5, 0.375, 0.125, 0.875]
    );
    // Opaque front hides the back; transparent front shows it.
    assert_eq!(
        over([0.3, 0.2, 0.1, 1.0], [0.9, 0.9, 0.9, 0.9]),
        [0.3, 0.2, 0.1, 1.0]
    );
    assert_eq!(over([0.0; 4], [0.9, 0.8, 0.7, 0.9]), [0.9, 0.8, 0.7, 0.9]);
}

proptest! {
    #[test]
    fn over_is_associative(a in premul(), b in premul(), c in premul()) {
        let l = over(over(a, b), c);
        let r = over(a, over(b, c));
        for k in 0..4 {
            prop_assert!((l[k] - r[k]).abs() <= 2e-6, "{l:?} vs {r:?}");
        }
    }

    #[test]
    fn front_to_back_equals_back_to_front(list in prop::collection::vec(premul(), 0..20)) {
        let f2b = list.iter().fold([0.0; 4], |acc, f| over(acc, *f));
        let b2f = back_to_front(&list);
        for k in 0..4 {
            prop_assert!((f2b[k] - b2f[k]).abs() <= 1e-5, "{f2b:?} vs {b2f:?}");
        }
    }
}

// ---------------------------------------------------------------- fragment store

fn arrivals() -> impl Strategy<Value = Vec<Fragment>> {
    prop::collection::vec(
        (0u32..12, premul(), 0u32..4).prop_map(|(d, c, cl)| {
            // Coarse depths make ties; force a visible opacity.
            let a = c[3].max(0.01);
            frag(d as f32 * 0.5, [c[0], c[1], c[2], a], cl)
        }),
        0..30,
    )
}

fn stable_sorted(mut v: Vec<Fragment>) -> Vec<Fragment> {
    v.sort_by(|a, b| {
        a.depth
            .partial_cmp(&b.depth)
            .unwrap()
            .then(a.cluster.cmp(&b.cluster))
    });
    v
}

proptest! {
    #[test]
    fn all_keeps_everything_sorted(input in arrivals()) {
        let mut s = FragmentStore::new(2, 1, FragmentPolicy::All);
        for f in &input {
            s.push(1, *f);
        }
        let l = s.finish();
        prop_assert_eq!(l.list(0), &[][..]);
        prop_assert_eq!(l.list(1), &stable_sorted(input)[..]);
        prop_assert_eq!(l.overflowed, 0);
    }

    #[test]
    fn drop_keeps_the_nearest_max(input in arrivals(), max in 1usize..10) {
        let mut s = FragmentStore::new(1, 1, FragmentPolicy::Fixed { max, overflow: Overflow::Drop });
        for f in &input {
            s.push(0, *f);
        }
        let l = s.finish();
        let mut want = stable_sorted(input.clone());
        want.truncate(max);
        prop_assert_eq!(l.list(0), &want[..]);
        prop_assert_eq!(l.overflowed, input.len().saturating_sub(max) as u64);
    }

    /// Property: when fragments arrive front to back, every merge folds two fragments that are
    /// adjacent in depth order and nothing can later land between them, so by associativity of
    /// `over` the pixel's composite equals the composite of all fragments (to rounding), with
    /// exactly `max` fragments kept.
    #[test]
    fn merge_conserves_the_composite_for_front_to_back_arrival(
        input in arrivals(), max in 1usize..10
    ) {
        let sorted = stable_sorted(input);
        let mut s = FragmentStore::new(1, 1, FragmentPolicy::Fixed { max, overflow: Overflow::Merge });
        for f in &sorted {
            s.push(0, *f);
        }
        let l = s.finish();
        prop_assert_eq!(l.list(0).len(), sorted.len().min(max));
        prop_assert_eq!(l.overflowed, sorted.len().saturating_sub(max) as u64);
        let got = l.list(0).iter().fold([0.0; 4], |a, f| over(a, f.rgba));
        let want = back_to_front(&sorted.iter().map(|f| f.rgba).collect::<Vec<_>>());
        for k in 0..4 {
            prop_assert!((got[k] - want[k]).abs() <= 1e-5, "{got:?} vs {want:?}");
        }
        // The nearest fragment's depth survives every merge.
        prop_assert_eq!(l.list(0).first().map(|f| f.depth), sorted.first().map(|f| f.depth));
    }
}

#[test]
fn merge_folds_lowest_opacity_into_the_one_in_front() {
    let a = frag(1.0, [0.25, 0.0, 0.0, 0.5], 0);
    let b = frag(2.0, [0.0, 0.125, 0.0, 0.125], 0); // lowest opacity
    let c = frag(3.0, [0.0, 0.0, 0.5, 0.5], 0);
    let d = frag(4.0, [0.25, 0.25, 0.0, 0.25], 0);
    let policy = FragmentPolicy::Fixed {
        max: 3,
        overflow: Overflow::Merge,
    };
    let mut s = FragmentStore::new(1, 1, policy);
    for f in [c, a, d, b] {
        s.push(0, f);
    }
    let l = s.finish();
    // a over b = (0.25, 0 + 0.5·0.125, 0, 0.5 + 0.5·0.125), at a's depth.
    let ab = frag(1.0, [0.25, 0.0625, 0.0, 0.5625], 0);
    assert_eq!(l.list(0), &[ab, c, d]);
    assert_eq!(l.overflowed, 1);

    // Lowest opacity at the front: folded with the one behind, keeping its own depth.
    let mut s = FragmentStore::new(1, 1, policy);
    for f in [Fragment { depth: 0.5, ..b }, a, c, d] {
        s.push(0, f);
    }
    let l = s.finish();
    let ba = frag(0.5, over(b.rgba, a.rgba), 0);
    assert_eq!(l.list(0), &[ba, c, d]);
}

#[test]
fn zero_opacity_is_never_stored() {
    for policy in [
        FragmentPolicy::All,
        FragmentPolicy::Fixed {
            max: 1,
            overflow: Overflow::Merge,
        },
        FragmentPolicy::Fixed {
            max: 1,
            overflow: Overflow::Drop,
        },
    ] {
        let mut s = FragmentStore::new(1, 1, policy);
        s.push(0, frag(1.0, [0.0; 4], 0));
        s.push(0, frag(2.0, [0.0, 0.0, 0.0, -0.0], 0));
        s.push(0, frag(3.0, [0.1, 0.1, 0.1, f32::NAN], 0));
        s.push(0, frag(4.0, [0.1, 0.1, 0.1, 0.5], 7));
        s.push(0, frag(5.0, [0.0; 4], 0));
        let l = s.finish();
        assert_eq!(
            l.frags,
            vec![frag(4.0, [0.1, 0.1, 0.1, 0.5], 7)],
            "{policy:?}"
        );
        assert_eq!(l.overflowed, 0, "{policy:?}");
    }
}

#[test]
fn parallel_fills_equal_serial_push() {
    let scene = SynthScene {
        width: 37,
        height: 23,
        clusters: 5,
        frags_per_pixel: 12,
        depth_levels: 4,
        unique_depths: false,
        seed: 9,
    };
    for policy in [
        FragmentPolicy::All,
        FragmentPolicy::Fixed {
            max: 4,
            overflow: Overflow::Merge,
        },
        FragmentPolicy::Fixed {
            max: 3,
            overflow: Overflow::Drop,
        },
    ] {
        let (w, h) = (scene.width, scene.height);
        let mut serial = FragmentStore::new(w, h, policy);
        for p in 0..(w * h) as usize {
            for i in 0..scene.frags_per_pixel {
                serial.push(p, scene.fragment(p, i));
            }
        }
        let serial = serial.finish();
        use rayon::prelude::*;
        let mut rows = FragmentStore::new(w, h, policy);
        rows.par_rows_mut().for_each(|mut row| {
            for x in 0..w {
                for i in 0..scene.frags_per_pixel {
                    row.push(x, scene.fragment((row.y * w + x) as usize, i));
                }
            }
        });
        let rows = rows.finish();
        let per = scene.rank_lists(0, 1, policy);
        assert_eq!(rows, serial, "{policy:?}");
        assert_eq!(per, serial, "{policy:?}");
        assert!(serial.validate().is_ok());
        if policy != FragmentPolicy::All {
            assert!(serial.overflowed > 0);
        }
    }
}

#[test]
fn synth_all_ranks_equals_rank_by_rank() {
    let s = scene(12);
    let fast = s.all_ranks(5, FragmentPolicy::All);
    for (r, l) in fast.iter().enumerate() {
        assert_eq!(
            l,
            &s.rank_lists(r as u32, 5, FragmentPolicy::All),
            "rank {r}"
        );
    }
}

#[test]
fn policy_reads_from_scene_toml() {
    #[derive(serde::Deserialize)]
    struct Scene {
        fragments: FragmentPolicy,
    }
    let all: Scene = toml::from_str(r#"fragments = "all""#).unwrap();
    assert_eq!(all.fragments, FragmentPolicy::All);
    let m: Scene = toml::from_str(r#"fragments = { max = 8, overflow = "merge" }"#).unwrap();
    assert_eq!(
        m.fragments,
        FragmentPolicy::Fixed {
            max: 8,
            overflow: Overflow::Merge
        }
    );
    let d: Scene = toml::from_str(r#"fragments = { max = 2, overflow = "drop" }"#).unwrap();
    assert_eq!(
        d.fragments,
        FragmentPolicy::Fixed {
            max: 2,
            overflow: Overflow::Drop
        }
    );
    assert!(toml::from_str::<Scene>(r#"fragments = { max = 0, overflow = "drop" }"#).is_err());
    assert!(toml::from_str::<Scene>(r#"fragments = "some""#).is_err());
    assert!(toml::from_str::<Scene>(r#"fragments = { max = 2, overflow = "keep" }"#).is_err());
}

// ---------------------------------------------------------------- compositing

fn scene(seed: u64) -> SynthScene {
    SynthScene {
        width: 29,
        height: 17,
        clusters: 40,
        frags_per_pixel: 24,
        depth_levels: 6,
        unique_depths: false,
        seed,
    }
}

#[test]
fn virtual_ranks_equal_sorted_reference_bitwise() {
    for nr in [1u32, 2, 3, 5, 8, 17, 20, 40] {
        let s = scene(nr as u64);
        let ranks = s.all_ranks(nr, FragmentPolicy::All);
        let reference = reference_image(&ranks);
        for merge in [Merge::Auto, Merge::Scan, Merge::Heap] {
            let params = CompositeParams {
                merge,
                ..CompositeParams::deep()
            };
            let Composited {
                image: img,
                stats: st,
            } = composite_virtual_with(&ranks, &params, &[]).unwrap();
            assert_bitwise(&img, &reference, &format!("R={nr} {merge:?}"));
            assert_eq!(
                st.fragments_composited,
                ranks.iter().map(|l| l.frags.len() as u64).sum::<u64>()
            );
        }
        // One real (local) rank holding every cluster gives the same bits.
        let union = s.rank_lists(0, 1, FragmentPolicy::All);
        let Composited {
            image: one,
            stats: st,
        } = composite(&LocalComm, &union, Mode::Deep, 0.0).unwrap();
        assert_bitwise(&one.unwrap(), &reference, &format!("1 rank vs R={nr}"));
        assert_eq!(st.bytes_sent, 0);
    }
}

#[test]
fn compact8_equals_reference_on_quantized_fragments() {
    for nr in [1u32, 3, 8, 20] {
        let ranks = scene(100 + nr as u64).all_ranks(nr, FragmentPolicy::All);
        // Independent reference: round-trip every fragment (cluster dropped), then order by
        // depth with ties in rank order, then position.
        let reference: Vec<_> = (0..ranks[0].pixels())
            .map(|p| {
                reference_pixel(
                    ranks
                        .iter()
                        .flat_map(|l| l.list(p).iter().map(|f| Encoding::Compact8.round_trip(*f)))
                        .collect(),
                )
            })
            .collect();
        for merge in [Merge::Scan, Merge::Heap] {
            let params = CompositeParams {
                encoding: Encoding::Compact8,
                merge,
                ..CompositeParams::deep()
            };
            let Composited {
                image: img,
                stats: st,
            } = composite_virtual_with(&ranks, &params, &[]).unwrap();
            assert_bitwise(&img, &reference, &format!("Compact8 R={nr}"));
            if nr > 1 {
                assert!(st.host_copies > 0);
            }
        }
    }
}

#[test]
fn compact8_error_is_small_without_ties() {
    let s = SynthScene {
        depth_levels: 64,
        unique_depths: true,
        ..scene(11)
    };
    let ranks = s.all_ranks(6, FragmentPolicy::All);
    let full = composite_virtual(&ranks, Mode::Deep, &[]);
    let p = CompositeParams {
        encoding: Encoding::Compact8,
        ..CompositeParams::deep()
    };
    let c8 = composite_virtual_with(&ranks, &p, &[]).unwrap().image;
    let err = max_abs_diff(&c8, &full);
    // C = Σ c_i Π_{j<i} (1 − a_j) is 1-Lipschitz in each c_i and each a_j (in the max norm,
    // summed), and rounding moves each by ≤ 1/510, so |ΔC| ≤ 2·F/510 for F fragments.
    let f = full.fragments.iter().copied().max().unwrap() as f32;
    assert!(
        err > 0.0 && err <= 2.0 * f / 510.0,
        "Compact8 error {err} for {f} fragments"
    );
}

#[test]
fn equal_depth_ties_follow_cluster_id_not_rank() {
    let red = [0.5, 0.0, 0.0, 0.5];
    let blue = [0.0, 0.0, 0.5, 0.5];
    let one = |f: Fragment| {
        let mut s = FragmentStore::new(1, 1, FragmentPolicy::All);
        s.push(0, f);
        s.finish()
    };
    // Cluster 2 (blue) is in front of cluster 5 (red) at the same depth, wherever they live.
    let want = [0.25, 0.0, 0.5, 0.75];
    let r5 = one(frag(1.0, red, 5));
    let r2 = one(frag(1.0, blue, 2));
    for ranks in [vec![r5.clone(), r2.clone()], vec![r2.clone(), r5.clone()]] {
        for merge in [Merge::Scan, Merge::Heap] {
            let p = CompositeParams {
                merge,
                ..CompositeParams::deep()
            };
            let img = composite_virtual_with(&ranks, &p, &[]).unwrap().image;
            assert_eq!(img.rgba[0], want);
        }
    }
    // Same in one list, whatever the arrival order.
    for order in [[5u32, 2], [2, 5]] {
        let mut s = FragmentStore::new(1, 1, FragmentPolicy::All);
        for c in order {
            s.push(0, frag(1.0, if c == 5 { red } else { blue }, c));
        }
        let img = composite(&LocalComm, &s.finish(), Mode::Deep, 0.0)
            .unwrap()
            .image
            .unwrap();
        assert_eq!(img.rgba[0], want);
    }
}

#[test]
fn icet_is_wrong_on_interleaved_clusters_and_right_otherwise() {
    // Fig. 8: A.0, B.0, A.1, B.1 along the ray; A on rank 0, B on rank 1.
    let a = |d| frag(d, [0.5, 0.0, 0.0, 0.5], 0);
    let b = |d| frag(d, [0.0, 0.5, 0.0, 0.5], 1);
    let lists = |fs: &[Fragment]| {
        let mut s = FragmentStore::new(1, 1, FragmentPolicy::All);
        fs.iter().for_each(|f| s.push(0, *f));
        s.finish()
    };
    let inter = [lists(&[a(1.0), a(3.0)]), lists(&[b(2.0), b(4.0)])];
    let deep = composite_virtual(&inter, Mode::Deep, &[]);
    let icet = composite_virtual(&inter, Mode::Icet, &[1.0, 2.0]);
    // Deep: A.0 + ½B.0 + ¼A.1 + ⅛B.1.
    assert_eq!(deep.rgba[0], [0.625, 0.3125, 0.0, 0.9375]);
    // IceT: (A.0 over A.1) over (B.0 over B.1) = 0.75 red over 0.75 green.
    assert_eq!(icet.rgba[0], [0.75, 0.1875, 0.0, 0.9375]);
    assert_eq!(icet.fragments[0], 2);

    // Not interleaved: A.0, A.1, B.0, B.1 — IceT agrees (to rounding).
    let apart = [lists(&[a(1.0), a(2.0)]), lists(&[b(3.0), b(4.0)])];
    let deep = composite_virtual(&apart, Mode::Deep, &[]);
    let icet = composite_virtual(&apart, Mode::Icet, &[1.0, 3.0]);
    assert_eq!(deep.rgba[0], [0.75, 0.1875, 0.0, 0.9375]);
    assert_eq!(icet.rgba[0], deep.rgba[0]);
    // With the keys the wrong way round, IceT blends B in front.
    let wrong = composite_virtual(&apart, Mode::Icet, &[3.0, 1.0]);
    assert_eq!(wrong.rgba[0], [0.1875, 0.75, 0.0, 0.9375]);
}

#[test]
fn icet_matches_deep_only_without_interleaving_on_synthetic_frames() {
    let (w, h) = (31, 19);
    let nr = 6u32;
    // Rank r's clusters occupy the depth slab [10r, 10r + 5): no interleaving across ranks.
    let slab = |interleave: bool| -> Vec<PixelLists> {
        let s = scene(7);
        (0..nr)
            .map(|r| {
                let per = (0..(w * h) as usize)
                    .map(|p| {
                        (0..s.frags_per_pixel)
                            .map(|i| s.fragment(p, i))
                            .filter(|f| f.cluster % nr == r)
                            .map(|f| {
                                let d = if interleave {
                                    f.depth
                                } else {
                                    f.depth + 10.0 * r as f32
                                };
                                Fragment { depth: d, ..f }
                            })
                            .collect()
                    })
                    .collect();
                PixelLists::from_per_pixel(w, h, FragmentPolicy::All, per)
            })
            .collect()
    };
    let keys: Vec<f64> = (0..nr).map(|r| 10.0 * r as f64).collect();
    let apart = slab(false);
    let d = composite_virtual(&apart, Mode::Deep, &[]);
    let i = composite_virtual(&apart, Mode::Icet, &keys);
    let e = max_abs_diff(&d, &i);
    assert!(e <= 1e-5, "non-interleaved: IceT differs by {e}");
    assert_eq!(d.depth, i.depth);
    let inter = slab(true);
    let d = composite_virtual(&inter, Mode::Deep, &[]);
    let i = composite_virtual(&inter, Mode::Icet, &keys);
    let e = max_abs_diff(&d, &i);
    assert!(
        e > 0.05,
        "interleaved: IceT should be visibly wrong, differs by {e}"
    );
}

#[test]
fn counter_width_follows_longest_list_end_to_end() {
    for (n, bits) in [
        (0u32, 2u32),
        (3, 2),
        (4, 4),
        (15, 4),
        (16, 8),
        (255, 8),
        (256, 32),
    ] {
        // Pixel 1 of rank 1 holds n fragments; everything else one or none.
        let mut r0 = FragmentStore::new(3, 1, FragmentPolicy::All);
        r0.push(2, frag(0.5, [0.1, 0.0, 0.0, 0.1], 0));
        let mut r1 = FragmentStore::new(3, 1, FragmentPolicy::All);
        for i in 0..n {
            r1.push(1, frag(i as f32, [0.0, 0.01, 0.0, 0.01], 1));
        }
        let ranks = [r0.finish(), r1.finish()];
        let Composited {
            image: img,
            stats: st,
        } = composite_virtual_with(&ranks, &CompositeParams::deep(), &[]).unwrap();
        assert_eq!((st.max_list, st.counter_bits), (n.max(1), bits));
        assert_eq!(img.fragments, vec![0, n, 1]);
        assert_bitwise(&img, &reference_image(&ranks), &format!("n={n}"));
    }
}

#[test]
fn fixed_policy_ranks_match_reference_too() {
    let policy = FragmentPolicy::Fixed {
        max: 3,
        overflow: Overflow::Merge,
    };
    let ranks = scene(3).all_ranks(4, policy);
    assert!(ranks.iter().any(|l| l.overflowed > 0));
    let img = composite_virtual(&ranks, Mode::Deep, &[]);
    assert_bitwise(&img, &reference_image(&ranks), "Fixed/Merge");
}

#[test]
fn bad_input_gives_errors() {
    let good = scene(1).rank_lists(0, 1, FragmentPolicy::All);
    let mut unsorted = good.clone();
    let p = (0..unsorted.pixels())
        .find(|&p| unsorted.list(p).len() >= 2)
        .unwrap();
    let at = unsorted.offsets[p] as usize;
    unsorted.frags[at].depth = 1e9;
    match composite(&LocalComm, &unsorted, Mode::Deep, 0.0) {
        Err(CompositeError::InvalidLists { rank: 0, reason }) => {
            assert!(reason.contains(&format!("pixel {p}")), "{reason}")
        }
        other => panic!("{other:?}"),
    }
    let mut short = good.clone();
    short.offsets.pop();
    assert!(matches!(
        composite(&LocalComm, &short, Mode::Deep, 0.0),
        Err(CompositeError::InvalidLists { .. })
    ));
    let other = PixelLists::empty(3, 3);
    assert!(matches!(
        composite_virtual_with(&[good.clone(), other], &CompositeParams::deep(), &[]),
        Err(CompositeError::FrameMismatch { .. })
    ));
    assert!(matches!(
        composite_virtual_with(&[good.clone(), good], &CompositeParams::icet(), &[1.0]),
        Err(CompositeError::KeyCount { keys: 1, ranks: 2 })
    ));
}

#[test]
fn empty_frame_and_empty_pixels() {
    let e = PixelLists::empty(4, 2);
    let Composited {
        image: img,
        stats: st,
    } = composite(&LocalComm, &e, Mode::Deep, 0.0).unwrap();
    let img = img.unwrap();
    assert_eq!(img.rgba, vec![[0.0; 4]; 8]);
    assert!(img.depth.iter().all(|d| *d == f32::INFINITY));
    assert_eq!(st.counter_bits, 2);
    let z = PixelLists::empty(0, 0);
    let img = composite_virtual(&[z.clone(), z.clone(), z], Mode::Deep, &[]);
    assert!(img.rgba.is_empty());
}

// ---------------------------------------------------------------- dump and replay

#[test]
fn dump_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let lists = scene(5).rank_lists(
        1,
        3,
        FragmentPolicy::Fixed {
            max: 4,
            overflow: Overflow::Drop,
        },
    );
    let path = dir.path().join("r1.smfrags");
    let info = DumpInfo {
        rank: 1,
        nranks: 3,
        encoding: Encoding::Full,
    };
    save_with(&path, &lists, &info).unwrap();
    let len = std::fs::metadata(&path).unwrap().len();
    assert_eq!(
        len,
        (DUMP_HEADER_BYTES + 4 * (lists.pixels() + 1) + 24 * lists.frags.len()) as u64
    );
    let back = load_with_info(&path).unwrap();
    assert_eq!(back.lists, lists);
    assert_eq!(back.info, info);

    let cpath = dir.path().join("c.smfrags");
    save_with(
        &cpath,
        &lists,
        &DumpInfo {
            encoding: Encoding::Compact8,
            ..info
        },
    )
    .unwrap();
    let c = load(&cpath).unwrap();
    assert_eq!(c.offsets, lists.offsets);
    assert_eq!(
        c.frags,
        lists
            .frags
            .iter()
            .map(|f| Encoding::Compact8.round_trip(*f))
            .collect::<Vec<_>>()
    );
    // Replaying dumps of all ranks gives the same image as the lists themselves.
    let ranks = scene(5).all_ranks(3, FragmentPolicy::All);
    let paths: Vec<_> = (0..3)
        .map(|r| {
            let p = dir.path().join(format!("rank{r}"));
            save_with(
                &p,
                &ranks[r],
                &DumpInfo {
                    rank: r as u32,
                    nranks: 3,
                    encoding: Encoding::Full,
                },
            )
            .unwrap();
            p
        })
        .collect();
    let replay: Vec<_> = paths.iter().map(|p| load(p).unwrap()).collect();
    assert_eq!(
        composite_virtual(&replay, Mode::Deep, &[]),
        composite_virtual(&ranks, Mode::Deep, &[])
    );
}

fn write_bytes(dir: &std::path::Path, name: &str, b: &[u8]) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, b).unwrap();
    p
}

#[test]
fn corrupted_dumps_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let lists = scene(6).rank_lists(0, 2, FragmentPolicy::All);
    let path = dir.path().join("ok");
    save(&path, &lists).unwrap();
    let good = std::fs::read(&path).unwrap();

    // Every truncation (sampled) and one trailing byte.
    for cut in (0..good.len()).step_by(97).chain([good.len() - 1]) {
        let p = write_bytes(dir.path(), "cut", &good[..cut]);
        assert!(
            matches!(load(&p), Err(DumpError::Format { .. })),
            "cut at {cut}"
        );
    }
    let mut longer = good.clone();
    longer.push(0);
    let p = write_bytes(dir.path(), "long", &longer);
    let e = load(&p).unwrap_err().to_string();
    assert!(e.contains("trailing"), "{e}");

    let patch = |at: usize, v: &[u8]| {
        let mut b = good.clone();
        b[at..at + v.len()].copy_from_slice(v);
        b
    };
    let lying = [
        ("magic", patch(0, b"XX")),
        ("version", patch(8, &7u32.to_le_bytes())),
        ("width", patch(12, &u32::MAX.to_le_bytes())),
        ("height", patch(16, &0x4000_0000u32.to_le_bytes())),
        ("rank", patch(20, &9u32.to_le_bytes())),
        ("nranks", patch(24, &0u32.to_le_bytes())),
        ("encoding", patch(28, &5u32.to_le_bytes())),
        ("count huge", patch(40, &u64::MAX.to_le_bytes())),
        ("count u32 max", patch(40, &(u32::MAX as u64).to_le_bytes())),
        (
            "count off by one",
            patch(40, &(lists.frags.len() as u64 + 1).to_le_bytes()),
        ),
        ("encoding compact", patch(28, &1u32.to_le_bytes())),
    ];
    for (what, bytes) in lying {
        let p = write_bytes(dir.path(), what, &bytes);
        match load(&p) {
            Err(DumpError::Format { .. }) => {}
            other => panic!("{what}: {other:?}"),
        }
    }
    // Well-sized but inconsistent offsets or order.
    let last = DUMP_HEADER_BYTES + 4 * lists.pixels();
    let bad_end = patch(last, &(lists.frags.len() as u32 - 1).to_le_bytes());
    let p = write_bytes(dir.path(), "end", &bad_end);
    assert!(matches!(load(&p), Err(DumpError::Invalid { .. })));
    let bad_mono = patch(DUMP_HEADER_BYTES + 4, &u32::MAX.to_le_bytes());
    let p = write_bytes(dir.path(), "mono", &bad_mono);
    assert!(matches!(load(&p), Err(DumpError::Invalid { .. })));
    assert!(matches!(
        load(dir.path().join("missing")),
        Err(DumpError::Io { .. })
    ));
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]
    /// Random byte flips never panic: either the dump still loads (and is valid) or it is an error.
    #[test]
    fn flipped_dumps_never_panic(flips in prop::collection::vec((0usize..10_000, any::<u8>()), 1..6)) {
        let dir = tempfile::tempdir().unwrap();
        let lists = SynthScene { width: 7, height: 5, clusters: 3, frags_per_pixel: 4, depth_levels: 3, unique_depths: false, seed: 1 }
            .rank_lists(0, 1, FragmentPolicy::All);
        let p = dir.path().join("d");
        save(&p, &lists).unwrap();
        let mut b = std::fs::read(&p).unwrap();
        for (at, v) in flips {
            let n = b.len();
            b[at % n] ^= v | 1;
        }
        std::fs::write(&p, &b).unwrap();
        if let Ok(l) = load(&p) {
            prop_assert!(l.validate().is_ok());
        }
    }
}
