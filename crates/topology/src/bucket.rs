//! Face matching by buckets ([`FaceSort::Bucket`](crate::FaceSort::Bucket), the default): the
//! faces' slots counting-sorted by their smallest vertex id, each bucket's faces keyed from the
//! elements, sorted in cache and matched on the spot.

use crate::build::{bits_for, canonical, ChunkOut, Ctx, Found, SharedMut, Unmatched};
use crate::connectivity::{count_with, face_ref, faces_with, locate_fast};
use crate::report::{NonManifoldFace, PhaseSeconds};
use rayon::prelude::*;
use shellmarch_mesh::{ElemType, Elements, FACE_NONE};
use std::time::Instant;

/// Calls `f(slot, smallest vertex)` for every face listed in `types` of the elements in
/// `piece` (type, element range), in slot order.
#[inline]
pub(crate) fn each_face(
    els: &Elements,
    base: &[usize; 4],
    types: &[(ElemType, Vec<usize>)],
    piece: &[(ElemType, usize, usize)],
    mut f: impl FnMut(u32, u32),
) {
    for &(t, a, b) in piece {
        let fl = &types.iter().find(|x| x.0 == t).unwrap().1;
        let nf = t.num_faces();
        let faces = t.faces();
        let bt = base[t as usize];
        match t {
            // The hot case, with the element's vertices in a fixed-size array.
            ElemType::Tet if fl.len() == 4 => {
                for (i, v) in els.tets[a..b].iter().enumerate() {
                    let s = (bt + (a + i) * 4) as u32;
                    let [v0, v1, v2, v3] = *v;
                    // TET_FACES: (0,1,3) (1,2,3) (2,0,3) (0,2,1).
                    let m01 = v0.min(v1);
                    let m23 = v2.min(v3);
                    f(s, m01.min(v3));
                    f(s + 1, v1.min(m23));
                    f(s + 2, m23.min(v0));
                    f(s + 3, m01.min(v2));
                }
            }
            ElemType::Hex if fl.len() == 6 => {
                for (i, v) in els.hexes[a..b].iter().enumerate() {
                    let s = (bt + (a + i) * 6) as u32;
                    // HEX_FACES: (0 4 7 3) (1 2 6 5) (0 1 5 4) (3 7 6 2) (0 3 2 1) (4 5 6 7).
                    let m03 = v[0].min(v[3]);
                    let m47 = v[4].min(v[7]);
                    let m12 = v[1].min(v[2]);
                    let m56 = v[5].min(v[6]);
                    let m01 = v[0].min(v[1]);
                    let m45 = v[4].min(v[5]);
                    let m23 = v[2].min(v[3]);
                    let m67 = v[6].min(v[7]);
                    f(s, m03.min(m47));
                    f(s + 1, m12.min(m56));
                    f(s + 2, m01.min(m45));
                    f(s + 3, m23.min(m67));
                    f(s + 4, m03.min(m12));
                    f(s + 5, m47.min(m56));
                }
            }
            _ => {
                for i in a..b {
                    let v = els.vertices(t, i);
                    for &k in fl {
                        let mut mn = u32::MAX;
                        for &q in faces[k] {
                            mn = mn.min(v[q as usize]);
                        }
                        f((bt + i * nf + k) as u32, mn);
                    }
                }
            }
        }
    }
}

/// How many faces ahead the bucket phase prefetches elements.
pub(crate) const PREFETCH: usize = 16;

#[inline(always)]
pub(crate) fn prefetch<T>(p: *const T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch is only a hint; it never faults, whatever the address.
    #[allow(unused_unsafe)]
    unsafe {
        std::arch::x86_64::_mm_prefetch(p as *const i8, std::arch::x86_64::_MM_HINT_T0);
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// Sorts `q[0..3]` (branch-free network).
#[inline]
pub(crate) fn sort3(q: &mut [u32; 4]) {
    let cs = |q: &mut [u32; 4], a: usize, b: usize| {
        let (x, y) = (q[a].min(q[b]), q[a].max(q[b]));
        q[a] = x;
        q[b] = y;
    };
    cs(q, 0, 1);
    cs(q, 1, 2);
    cs(q, 0, 1);
}

/// Sorts `q[0..4]` (branch-free network).
#[inline]
pub(crate) fn sort4(q: &mut [u32; 4]) {
    let cs = |q: &mut [u32; 4], a: usize, b: usize| {
        let (x, y) = (q[a].min(q[b]), q[a].max(q[b]));
        q[a] = x;
        q[b] = y;
    };
    cs(q, 0, 1);
    cs(q, 2, 3);
    cs(q, 0, 2);
    cs(q, 1, 3);
    cs(q, 1, 2);
}

impl Ctx<'_> {
    /// [`FaceSort::Bucket`]: all faces with `m` vertices, bucketed by their smallest vertex id
    /// (`>> shift`, at most 2²² buckets) with a two-sweep counting sort of their `u32` slots;
    /// then per bucket the faces' sorted vertex ids are read back from the elements, sorted in
    /// cache by (vertex ids, slot) and matched. Writes every slot of these faces through `out`
    /// (the record across, or FACE_NONE). Unmatched faces come out sorted by canonical key.
    pub(crate) fn run_bucketed(
        &self,
        m: usize,
        nverts: usize,
        out: SharedMut<u32>,
        found: &mut Found,
        phases: &mut PhaseSeconds,
    ) -> Unmatched {
        let tg = Instant::now();
        // The element ranges (per type) that have faces with m vertices, cut into chunks of
        // about equal face counts; one histogram per chunk.
        let types: Vec<(ElemType, Vec<usize>)> = ElemType::ALL
            .into_iter()
            .filter(|&t| self.els.count(t) > 0 && count_with(t, m) > 0)
            .map(|t| (t, faces_with(t, m).collect()))
            .collect();
        let nfaces: usize = types
            .iter()
            .map(|(t, fl)| self.els.count(*t) * fl.len())
            .sum();
        if nfaces == 0 {
            return Vec::new();
        }
        let cap = if self.bucket_bits == 0 {
            22
        } else {
            self.bucket_bits
        };
        let shift = bits_for(nverts.saturating_sub(1) as u64).saturating_sub(cap);
        let nb = (nverts.saturating_sub(1) >> shift) + 1;
        let vb = bits_for(nverts.saturating_sub(1) as u64);
        let threads = rayon::current_num_threads().max(1);
        let chunks = threads.min(nfaces.div_ceil(1 << 16)).max(1);
        // Chunk c: (type, element range) pieces covering faces [c·F/C, (c+1)·F/C) roughly.
        let mut pieces: Vec<Vec<(ElemType, usize, usize)>> = vec![Vec::new(); chunks];
        {
            let per_chunk = nfaces.div_ceil(chunks);
            let (mut c, mut room) = (0usize, per_chunk);
            for (t, fl) in &types {
                let n = self.els.count(*t);
                let mut i = 0;
                while i < n {
                    let take = (room.div_ceil(fl.len())).min(n - i).max(1);
                    pieces[c].push((*t, i, i + take));
                    i += take;
                    room = room.saturating_sub(take * fl.len());
                    if room == 0 && c + 1 < chunks {
                        c += 1;
                        room = per_chunk;
                    }
                }
            }
        }
        let base = self.base;
        let els = self.els;
        let mut hist: Vec<Vec<u32>> = pieces
            .par_iter()
            .map(|piece| {
                let mut h = vec![0u32; nb];
                each_face(els, base, &types, piece, |_, mn| {
                    h[(mn >> shift) as usize] += 1
                });
                h
            })
            .collect();
        let mut starts = vec![0usize; nb + 1];
        let mut run = 0usize;
        for b in 0..nb {
            starts[b] = run;
            for h in hist.iter_mut() {
                let c = h[b] as usize;
                h[b] = run as u32;
                run += c;
            }
        }
        starts[nb] = run;
        debug_assert_eq!(run, nfaces);
        let mut slots: Vec<u32> = Vec::with_capacity(nfaces);
        let dst = SharedMut(slots.as_mut_ptr());
        hist.par_iter_mut()
            .zip(pieces.par_iter())
            .for_each(|(off, piece)| {
                #[allow(clippy::redundant_locals)] // capture the Sync wrapper, not its raw pointer
                let dst = dst;
                each_face(els, base, &types, piece, |slot, mn| {
                    let b = (mn >> shift) as usize;
                    // SAFETY: the (bucket, chunk) ranges partition 0..nfaces; each index is
                    // written once.
                    unsafe { dst.0.add(off[b] as usize).write(slot) };
                    off[b] += 1;
                });
            });
        // SAFETY: all nfaces entries written above.
        unsafe { slots.set_len(nfaces) };
        drop(hist);
        phases.sort += tg.elapsed().as_secs_f64();

        let tm = Instant::now();
        // Groups of buckets with about equal face counts.
        let groups = threads * 16;
        let mut ranges: Vec<(usize, usize)> = Vec::with_capacity(groups + 1);
        let mut b0 = 0usize;
        while b0 < nb {
            let target = starts[b0] + nfaces.div_ceil(groups);
            let mut b1 = b0 + 1;
            while b1 < nb && starts[b1] < target {
                b1 += 1;
            }
            ranges.push((b0, b1));
            b0 = b1;
        }
        let (slots, starts) = (&slots, &starts);
        let chunks: Vec<ChunkOut> = ranges
            .into_par_iter()
            .map(|(b0, b1)| {
                #[allow(clippy::redundant_locals)] // capture the Sync wrapper, not its raw pointer
                let out = out;
                let mut co = ChunkOut::default();
                let mut faces: Vec<[u32; 4]> = Vec::with_capacity(64);
                let mut k64: Vec<u64> = Vec::with_capacity(64);
                let mut k128: Vec<u128> = Vec::with_capacity(64);
                let mut order: Vec<u32> = Vec::with_capacity(64);
                for b in b0..b1 {
                    let (lo, hi) = (starts[b], starts[b + 1]);
                    if lo == hi {
                        continue;
                    }
                    let bs = &slots[lo..hi];
                    faces.clear();
                    let end = starts[b1];
                    for (p, &slot) in (lo..).zip(bs) {
                        // The elements behind a bucket's slots are scattered: fetch ahead. Only
                        // for quads (hexes, wedges, pyramids: 20–32 B elements, e.g. a hex block's
                        // vertex-per-element ratio of 1); the dev box showed no gain for tets.
                        if m == 4 && p + PREFETCH < end {
                            let (t, i, _) = locate_fast(base, slots[p + PREFETCH] as usize);
                            prefetch(els.vertices(t, i).as_ptr());
                        }
                        let (t, i, f) = locate_fast(base, slot as usize);
                        let v = els.vertices(t, i);
                        let mut q = [0u32; 4];
                        for (d, &k) in q.iter_mut().zip(t.faces()[f].iter()) {
                            *d = v[k as usize];
                        }
                        if m == 3 {
                            sort3(&mut q);
                        } else {
                            sort4(&mut q);
                        }
                        faces.push(q);
                    }
                    // Order the bucket's faces by (vertex ids, slot) with the narrowest sortable
                    // integer: the slots of a bucket ascend, so the local index stands in for
                    // the slot. `order` receives local indices in sorted order.
                    let n = bs.len();
                    let ib = bits_for(n as u64);
                    order.clear();
                    // v0 is the same for the whole bucket when buckets are single vertices.
                    let skip = (shift == 0) as usize;
                    let kbits = (m - skip) as u32 * vb;
                    let pack =
                        |q: &[u32; 4]| q[skip..m].iter().fold(0u128, |k, &v| (k << vb) | v as u128);
                    if kbits + ib <= 64 {
                        k64.clear();
                        k64.extend(
                            faces
                                .iter()
                                .enumerate()
                                .map(|(j, q)| ((pack(q) as u64) << ib) | j as u64),
                        );
                        k64.sort_unstable();
                        let mask = (1u64 << ib) - 1;
                        order.extend(k64.iter().map(|&x| (x & mask) as u32));
                    } else {
                        // kbits + ib ≤ 4·24 + 32: `build_with` sends clusters of more than 2²⁴
                        // vertices to the packed-item sort.
                        debug_assert!(kbits + ib <= 128);
                        k128.clear();
                        k128.extend(
                            faces
                                .iter()
                                .enumerate()
                                .map(|(j, q)| (pack(q) << ib) | j as u128),
                        );
                        k128.sort_unstable();
                        let mask = (1u128 << ib) - 1;
                        order.extend(k128.iter().map(|&x| (x & mask) as u32));
                    }
                    let mut i = 0;
                    while i < n {
                        let q = faces[order[i] as usize];
                        let mut j = i + 1;
                        while j < n && faces[order[j] as usize] == q {
                            j += 1;
                        }
                        let sv = &q[..m];
                        let run = &order[i..j];
                        let slot = |x: u32| bs[x as usize] as usize;
                        let none = |x: &u32| {
                            // SAFETY: each slot is in exactly one bucket entry; written once.
                            unsafe { out.0.add(slot(*x)).write(FACE_NONE) };
                        };
                        if sv.windows(2).any(|w| w[0] == w[1]) {
                            run.iter().for_each(none);
                            co.degenerate.extend(run.iter().map(|&x| slot(x) as u64));
                        } else if j - i == 2 {
                            let (s0, s1) = (slot(run[0]), slot(run[1]));
                            let (r0, r1) = (self.record_of(s0), self.record_of(s1));
                            // SAFETY: as above.
                            unsafe {
                                out.0.add(s0).write(r1);
                                out.0.add(s1).write(r0);
                            }
                            co.pairs += 1;
                        } else if j - i == 1 {
                            none(&run[0]);
                            co.unmatched.push((canonical(sv), slot(run[0]) as u64));
                        } else {
                            run.iter().for_each(none);
                            co.nonmanifold.push(NonManifoldFace {
                                vertices: sv.to_vec(),
                                faces: run.iter().map(|&x| face_ref(base, slot(x))).collect(),
                            });
                        }
                        i = j;
                    }
                }
                co
            })
            .collect();
        let mut unmatched = Vec::new();
        for co in chunks {
            found.pairs += co.pairs;
            found.nonmanifold.extend(co.nonmanifold);
            found.degenerate.extend(co.degenerate);
            unmatched.extend(co.unmatched);
        }
        phases.matching += tm.elapsed().as_secs_f64();
        unmatched
    }
}
