//! Exhaustive reconstruction: every type × entry face × rotation × direction, over random and
//! adversarial ids (all 32 bits, 0, u32::MAX, neighbours differing in one bit).

use proptest::prelude::*;
use shellmarch_compact::{
    compact, compact_pyramid, compact_tet, compact_wedge, reconstruct, Compacted, Hex, Pyramid,
    Record, Tet, Wedge,
};
use shellmarch_mesh::{ElemType, Elements};

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// An id from a mix of distributions: full 32-bit, small, near u32::MAX, one-bit neighbours.
    fn id(&mut self, prev: &[u32]) -> u32 {
        let r = self.next();
        match r % 6 {
            0 | 1 => (r >> 32) as u32,
            2 => ((r >> 32) % 64) as u32,
            3 => u32::MAX - ((r >> 32) % 64) as u32,
            4 if !prev.is_empty() => prev[(r >> 8) as usize % prev.len()] ^ (1 << ((r >> 16) % 32)),
            _ => 0x8000_0000 | ((r >> 40) as u32),
        }
    }
    fn distinct(&mut self, n: usize) -> Vec<u32> {
        let mut v = Vec::with_capacity(n);
        while v.len() < n {
            let x = self.id(&v);
            if !v.contains(&x) {
                v.push(x);
            }
        }
        v
    }
}

fn one(t: ElemType, v: &[u32]) -> Compacted {
    let mut e = Elements::default();
    e.push(t, v);
    compact(&e)
}

/// All rotations of `f`, forwards and backwards.
fn orders(f: &[u32]) -> Vec<Vec<u32>> {
    let n = f.len();
    let mut out = Vec::new();
    for r in 0..n {
        let rot: Vec<u32> = (0..n).map(|k| f[(k + r) % n]).collect();
        let mut rev = rot.clone();
        rev.reverse();
        out.push(rot);
        out.push(rev);
    }
    out
}

fn face(t: ElemType, v: &[u32], f: usize) -> Vec<u32> {
    t.faces()[f].iter().map(|&k| v[k as usize]).collect()
}

fn sorted(mut v: Vec<u32>) -> Vec<u32> {
    v.sort_unstable();
    v
}

/// Every face, rotation and direction reconstructs `v` exactly.
fn check_element(t: ElemType, v: &[u32]) {
    let c = one(t, v);
    let rec = c.record(t, 0);
    let mut want = [0u32; 8];
    want[..v.len()].copy_from_slice(v);
    for f in 0..t.num_faces() {
        for e in orders(&face(t, v, f)) {
            assert_eq!(
                reconstruct(t, &rec, &e),
                Some(want),
                "{t:?} {v:?} face {f} entered as {e:?}"
            );
        }
    }
}

#[test]
fn exhaustive_faces_rotations_directions() {
    let mut rng = Rng(1);
    let mut checked = 0;
    for t in ElemType::ALL {
        for _ in 0..3000 {
            let v = rng.distinct(t.num_vertices());
            check_element(t, &v);
            checked += 1;
        }
        // Every VTK slot permutation of a fixed id set, so each tag value and each comparison
        // outcome occurs.
        let base = rng.distinct(t.num_vertices());
        let mut perm: Vec<usize> = (0..base.len()).collect();
        loop {
            let v: Vec<u32> = perm.iter().map(|&k| base[k]).collect();
            check_element(t, &v);
            checked += 1;
            if !next_permutation(&mut perm) {
                break;
            }
        }
    }
    assert!(checked > 12_000 + 24 + 120 + 720 + 40_320 - 1);
}

fn next_permutation(p: &mut [usize]) -> bool {
    let Some(i) = (1..p.len()).rev().find(|&i| p[i - 1] < p[i]) else {
        return false;
    };
    let j = (i..p.len()).rev().find(|&j| p[j] > p[i - 1]).unwrap();
    p.swap(i - 1, j);
    p[i..].reverse();
    true
}

#[test]
fn extreme_ids() {
    let ids = [
        0u32,
        1,
        u32::MAX,
        u32::MAX - 1,
        0x8000_0000,
        0x7FFF_FFFF,
        2,
        3,
    ];
    for t in ElemType::ALL {
        check_element(t, &ids[..t.num_vertices()]);
        let rev: Vec<u32> = ids[..t.num_vertices()].iter().rev().copied().collect();
        check_element(t, &rev);
    }
}

/// A wrong entry face never gives the original element. Hex: always None. Pyramid and wedge:
/// None for foreign ids; a face with one id replaced gives None or a different element.
/// Tet: a different element (or None when the XOR repeats an id).
#[test]
fn wrong_entry_faces() {
    let mut rng = Rng(2);
    let mut none = [0usize; 4];
    let mut wrong = [0usize; 4];
    for t in ElemType::ALL {
        for _ in 0..3000 {
            let all = rng.distinct(t.num_vertices() + 4);
            let (v, foreign) = all.split_at(t.num_vertices());
            let c = one(t, v);
            let rec = c.record(t, 0);
            let mut want = [0u32; 8];
            want[..v.len()].copy_from_slice(v);
            for f in 0..t.num_faces() {
                let fv = face(t, v, f);
                // Entirely foreign ids.
                let alien = &foreign[..fv.len()];
                let r = reconstruct(t, &rec, alien);
                match t {
                    ElemType::Tet => assert_ne!(r, Some(want)),
                    _ => assert_eq!(r, None, "{t:?} foreign entry"),
                }
                // One id replaced.
                for k in 0..fv.len() {
                    let mut e = fv.clone();
                    e[k] = foreign[0];
                    let r = reconstruct(t, &rec, &e);
                    assert_ne!(r, Some(want), "{t:?} {v:?} face {f} slot {k} replaced");
                    if t == ElemType::Hex {
                        assert_eq!(r, None);
                    }
                    match r {
                        None => none[t as usize] += 1,
                        Some(_) => wrong[t as usize] += 1,
                    }
                }
                // Wrong arity.
                assert_eq!(reconstruct(t, &rec, &fv[..2]), None);
            }
        }
    }
    // Pyramids and wedges catch most replacements through their explicit fields / XOR checks.
    assert!(
        none[1] > wrong[1] && none[2] > wrong[2],
        "none {none:?} wrong {wrong:?}"
    );
}

/// The order tag is necessary: with another tag value the same record and the same entry set
/// give a different element that is *also* consistent with the record and has that face.
#[test]
fn the_order_tag_is_needed() {
    let mut rng = Rng(3);
    for _ in 0..500 {
        let v = rng.distinct(4);
        let (tet, tag) = compact_tet(v.clone().try_into().unwrap());
        for other in (0..24u8).filter(|&o| o != tag) {
            let rec = Record {
                words: [tet.vx, 0, 0, 0, 0, 0, 0, 0],
                order: other,
            };
            let alt = reconstruct(ElemType::Tet, &rec, &v[..3]).unwrap();
            assert_ne!(&alt[..4], &v[..]);
            assert_eq!(compact_tet(alt[..4].try_into().unwrap()).0, tet);
        }
        let v = rng.distinct(5);
        let (pyr, tag) = compact_pyramid(v.clone().try_into().unwrap());
        let c = one(ElemType::Pyramid, &v);
        for f in 0..5 {
            let mut rec = c.record(ElemType::Pyramid, 0);
            rec.order = tag ^ 1;
            let e = face(ElemType::Pyramid, &v, f);
            let alt = reconstruct(ElemType::Pyramid, &rec, &e).unwrap();
            assert_ne!(&alt[..5], &v[..]);
            assert_eq!(compact_pyramid(alt[..5].try_into().unwrap()).0, pyr);
            let alt_faces: Vec<Vec<u32>> = (0..5)
                .map(|g| sorted(face(ElemType::Pyramid, &alt, g)))
                .collect();
            assert!(alt_faces.contains(&sorted(e)));
        }
        let v = rng.distinct(6);
        let (wed, tag) = compact_wedge(v.clone().try_into().unwrap());
        let c = one(ElemType::Wedge, &v);
        for f in 0..5 {
            // Face f is resolved by tag bit f.
            let mut rec = c.record(ElemType::Wedge, 0);
            rec.order = tag ^ (1 << f);
            let e = face(ElemType::Wedge, &v, f);
            let Some(alt) = reconstruct(ElemType::Wedge, &rec, &e) else {
                continue; // the XOR garbage happened to repeat an id
            };
            assert_ne!(&alt[..6], &v[..]);
            assert_eq!(compact_wedge(alt[..6].try_into().unwrap()).0, wed);
            assert_eq!(sorted(face(ElemType::Wedge, &alt, f)), sorted(e));
        }
    }
}

#[test]
fn record_layout_is_field_order() {
    assert_eq!(bytemuck::cast::<Tet, u32>(Tet { vx: 9 }), 9);
    assert_eq!(
        bytemuck::cast::<Pyramid, [u32; 4]>(Pyramid {
            dx: 1,
            diag: [2, 3],
            top: 4
        }),
        [1, 2, 3, 4]
    );
    assert_eq!(
        bytemuck::cast::<Wedge, [u32; 4]>(Wedge {
            dx: [1, 2],
            diag: [3, 4]
        }),
        [1, 2, 3, 4]
    );
    let h = Hex {
        v: [1, 2, 3, 4, 5, 6, 7, 8],
    };
    assert_eq!(bytemuck::cast::<Hex, [u32; 8]>(h), h.v);
    // Paper Fig. 3 definitions.
    let (p, _) = compact_pyramid([10, 11, 12, 13, 14]);
    assert_eq!(
        p,
        Pyramid {
            dx: 10 ^ 12,
            diag: [11, 13],
            top: 14
        }
    );
    let (w, _) = compact_wedge([10, 11, 12, 13, 14, 15]);
    assert_eq!(
        w,
        Wedge {
            dx: [12 ^ 13, 11 ^ 15],
            diag: [10, 14]
        }
    );
}

#[test]
fn compact_many_and_bytes() {
    let mut rng = Rng(4);
    let mut e = Elements::default();
    for t in ElemType::ALL {
        for _ in 0..1000 {
            e.push(t, &rng.distinct(t.num_vertices()));
        }
    }
    let c = compact(&e);
    assert_eq!(c.bytes(), 1000 * (4 + 16 + 16 + 32) + 3000);
    for (t, i, v) in e.iter() {
        let rec = c.record(t, i);
        let f = face(t, v, (i * 7) % t.num_faces());
        let r = reconstruct(t, &rec, &f).unwrap();
        assert_eq!(&r[..v.len()], v);
    }
    // Repeated ids: compacted, never reconstructed.
    let mut d = Elements::default();
    d.tets.push([1, 2, 2, 3]);
    assert_eq!(
        reconstruct(
            ElemType::Tet,
            &compact(&d).record(ElemType::Tet, 0),
            &[1, 2, 3]
        ),
        None
    );
}

fn arb_elem() -> impl Strategy<Value = (ElemType, Vec<u32>)> {
    (0usize..4)
        .prop_flat_map(|t| {
            let t = ElemType::ALL[t];
            (
                Just(t),
                proptest::collection::hash_set(any::<u32>(), t.num_vertices()),
            )
        })
        .prop_map(|(t, s)| (t, s.into_iter().collect()))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 4000, ..ProptestConfig::default() })]
    #[test]
    fn random_ids((t, v) in arb_elem(), f in 0usize..6, rot in 0usize..4, rev in any::<bool>()) {
        let f = f % t.num_faces();
        let mut e = face(t, &v, f);
        let n = e.len();
        e.rotate_left(rot % n);
        if rev { e.reverse(); }
        let c = one(t, &v);
        let r = reconstruct(t, &c.record(t, 0), &e);
        let mut want = [0u32; 8];
        want[..v.len()].copy_from_slice(&v);
        prop_assert_eq!(r, Some(want));
    }
}
