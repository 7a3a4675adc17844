//! Face matching by sorting packed face items (the paths kept for comparison:
//! [`FaceSort::Radix`](crate::FaceSort::Radix), [`FaceSort::RadixLsd`](crate::FaceSort::RadixLsd),
//! [`FaceSort::Comparison`](crate::FaceSort::Comparison)): each face's sorted vertex ids and slot
//! packed into one item, the items sorted, equal keys matched.

use crate::build::{canonical, ChunkOut, Ctx, Found, SharedMut, Unmatched};
use crate::connectivity::{count_with, face_ref, faces_with};
use crate::radix;
use crate::report::{NonManifoldFace, PhaseSeconds};
use crate::FaceSort;
use rayon::prelude::*;
use shellmarch_mesh::ElemType;
use std::time::Instant;

/// How a face (sorted vertex ids + slot) becomes a sortable item.
pub(crate) trait Encoding: Sync {
    type Item: Copy + Send + Sync + bytemuck::Zeroable + Ord;
    fn make(&self, sorted: &[u32], slot: u64) -> Self::Item;
    /// Key (lexicographic in the sorted vertex ids) in bits `key_range()` of this value.
    fn raw(&self, it: &Self::Item) -> u128;
    fn key_range(&self) -> (u32, u32);
    fn slot(&self, it: &Self::Item) -> u64;
    fn key(&self, it: &Self::Item) -> u128 {
        let (lo, bits) = self.key_range();
        let v = self.raw(it) >> lo;
        if bits >= 128 {
            v
        } else {
            v & ((1u128 << bits) - 1)
        }
    }
    fn vertices(&self, it: &Self::Item) -> [u32; 4];
    /// Bits per vertex id in the key.
    fn vertex_bits(&self) -> u32;
}

/// Key and slot packed into one u128: `key << fbits | slot`.
pub(crate) struct Narrow {
    pub(crate) vbits: u32,
    pub(crate) fbits: u32,
    pub(crate) m: u32,
}

impl Encoding for Narrow {
    type Item = u128;
    fn vertex_bits(&self) -> u32 {
        self.vbits
    }
    #[inline]
    fn make(&self, s: &[u32], slot: u64) -> u128 {
        let mut k = 0u128;
        for &v in s {
            k = (k << self.vbits) | v as u128;
        }
        (k << self.fbits) | slot as u128
    }
    fn raw(&self, it: &u128) -> u128 {
        *it
    }
    fn key_range(&self) -> (u32, u32) {
        (self.fbits, self.m * self.vbits)
    }
    fn slot(&self, it: &u128) -> u64 {
        (*it & ((1u128 << self.fbits) - 1)) as u64
    }
    #[allow(clippy::needless_range_loop)]
    fn vertices(&self, it: &u128) -> [u32; 4] {
        let k = self.key(it);
        let mut v = [0u32; 4];
        let mask = (1u128 << self.vbits) - 1;
        for j in 0..self.m as usize {
            v[j] = ((k >> (self.vbits * (self.m - 1 - j as u32))) & mask) as u32;
        }
        v
    }
}

/// Fallback when key and slot do not fit 128 bits: 32 bits per vertex, slot beside.
pub(crate) struct Wide {
    pub(crate) m: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct WideItem {
    // Field order makes the derived Ord (hi, lo, slot) = (key, slot).
    pub(crate) hi: u64,
    pub(crate) lo: u64,
    pub(crate) slot: u64,
}

impl Encoding for Wide {
    type Item = WideItem;
    fn vertex_bits(&self) -> u32 {
        32
    }
    fn make(&self, s: &[u32], slot: u64) -> WideItem {
        let mut k = 0u128;
        for &v in s {
            k = (k << 32) | v as u128;
        }
        WideItem {
            hi: (k >> 64) as u64,
            lo: k as u64,
            slot,
        }
    }
    fn raw(&self, it: &WideItem) -> u128 {
        ((it.hi as u128) << 64) | it.lo as u128
    }
    fn key_range(&self) -> (u32, u32) {
        (0, 32 * self.m)
    }
    fn slot(&self, it: &WideItem) -> u64 {
        it.slot
    }
    #[allow(clippy::needless_range_loop)]
    fn vertices(&self, it: &WideItem) -> [u32; 4] {
        let k = self.raw(it);
        let mut v = [0u32; 4];
        for j in 0..self.m as usize {
            v[j] = (k >> (32 * (self.m as usize - 1 - j))) as u32;
        }
        v
    }
}

impl Ctx<'_> {
    /// Gathers, sorts and matches all faces with `m` vertices; writes matched pairs through `out`.
    pub(crate) fn run<E: Encoding>(
        &self,
        enc: &E,
        m: usize,
        out: SharedMut<u32>,
        found: &mut Found,
        phases: &mut PhaseSeconds,
    ) -> Unmatched {
        let tg = Instant::now();
        let mut items = self.gather(enc, m);
        phases.gather += tg.elapsed().as_secs_f64();

        let ts = Instant::now();
        match self.sort {
            // Bucket only gets here for clusters with 2^32 or more faces or 2^24+ vertices.
            FaceSort::Radix | FaceSort::Bucket => {
                let (lo, bits) = enc.key_range();
                // About one bucket per vertex: the top key bits are the smallest vertex id.
                let top = enc.vertex_bits().min(bits);
                radix::bucket_sort_by_key(&mut items, lo, bits, top, |x| enc.raw(x));
            }
            FaceSort::RadixLsd => {
                let (lo, bits) = enc.key_range();
                radix::radix_sort_by_key(&mut items, lo, bits, |x| enc.raw(x));
            }
            FaceSort::Comparison => items.par_sort_unstable(),
        }
        phases.sort += ts.elapsed().as_secs_f64();

        let tm = Instant::now();
        let n = items.len();
        let parts = (rayon::current_num_threads() * 8)
            .min(n.div_ceil(1 << 12))
            .max(1);
        let mut cuts: Vec<usize> = (0..=parts).map(|p| p * n / parts).collect();
        for c in cuts.iter_mut().take(parts).skip(1) {
            // Move each cut forward to the start of a run.
            while *c < n && *c > 0 && enc.key(&items[*c]) == enc.key(&items[*c - 1]) {
                *c += 1;
            }
        }
        let ranges: Vec<(usize, usize)> = cuts.windows(2).map(|w| (w[0], w[1].max(w[0]))).collect();
        let items = &items;
        let chunks: Vec<ChunkOut> = ranges
            .into_par_iter()
            .map(|(a, b)| {
                #[allow(clippy::redundant_locals)] // capture the Sync wrapper, not its raw pointer
                let out = out;
                let mut co = ChunkOut::default();
                let mut i = a;
                while i < b {
                    let k = enc.key(&items[i]);
                    let mut j = i + 1;
                    while j < b && enc.key(&items[j]) == k {
                        j += 1;
                    }
                    let verts = enc.vertices(&items[i]);
                    let s = &verts[..m];
                    if s.windows(2).any(|w| w[0] == w[1]) {
                        co.degenerate
                            .extend(items[i..j].iter().map(|x| enc.slot(x)));
                    } else if j - i == 2 {
                        let s0 = enc.slot(&items[i]) as usize;
                        let s1 = enc.slot(&items[i + 1]) as usize;
                        let (r0, r1) = (self.record_of(s0), self.record_of(s1));
                        // SAFETY: every slot occurs in exactly one item, so each index of
                        // `neighbors` (length = number of slots) is written at most once.
                        unsafe {
                            out.0.add(s0).write(r1);
                            out.0.add(s1).write(r0);
                        }
                        co.pairs += 1;
                    } else if j - i == 1 {
                        co.unmatched.push((canonical(s), enc.slot(&items[i])));
                    } else {
                        co.nonmanifold.push(NonManifoldFace {
                            vertices: s.to_vec(),
                            faces: items[i..j]
                                .iter()
                                .map(|x| face_ref(self.base, enc.slot(x) as usize))
                                .collect(),
                        });
                    }
                    i = j;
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

    pub(crate) fn gather<E: Encoding>(&self, enc: &E, m: usize) -> Vec<E::Item> {
        let counts: Vec<usize> = ElemType::ALL
            .iter()
            .map(|&t| self.els.count(t) * count_with(t, m))
            .collect();
        let mut items: Vec<E::Item> = bytemuck::zeroed_vec(counts.iter().sum());
        let mut rest = &mut items[..];
        for t in ElemType::ALL {
            let per = count_with(t, m);
            let (mine, r) = rest.split_at_mut(counts[t as usize]);
            rest = r;
            if per == 0 {
                continue;
            }
            let fl: Vec<usize> = faces_with(t, m).collect();
            let nf = t.num_faces();
            let base = self.base[t as usize];
            mine.par_chunks_mut(per * 1024)
                .enumerate()
                .for_each(|(c, block)| {
                    for (e, out) in block.chunks_mut(per).enumerate() {
                        let i = c * 1024 + e;
                        let v = self.els.vertices(t, i);
                        for (o, &f) in out.iter_mut().zip(&fl) {
                            let mut s = [0u32; 4];
                            for (d, &k) in s.iter_mut().zip(t.faces()[f].iter()) {
                                *d = v[k as usize];
                            }
                            let s = &mut s[..m];
                            s.sort_unstable();
                            *o = enc.make(s, (base + i * nf + f) as u64);
                        }
                    }
                });
        }
        items
    }
}

impl Ctx<'_> {
    /// The packed-item paths ([`FaceSort::Radix`], [`FaceSort::RadixLsd`],
    /// [`FaceSort::Comparison`]): unmatched triangles and quads.
    pub(crate) fn run_sorted(
        &self,
        vbits: u32,
        fbits: u32,
        out: SharedMut<u32>,
        found: &mut Found,
        phases: &mut PhaseSeconds,
    ) -> (Unmatched, Unmatched) {
        let ctx = self;
        let (found, phases) = (found, phases);
        let tris = if 3 * vbits + fbits <= 128 {
            ctx.run(&Narrow { vbits, fbits, m: 3 }, 3, out, found, phases)
        } else {
            ctx.run(&Wide { m: 3 }, 3, out, found, phases)
        };
        let quads = if 4 * vbits + fbits <= 128 {
            ctx.run(&Narrow { vbits, fbits, m: 4 }, 4, out, found, phases)
        } else {
            ctx.run(&Wide { m: 4 }, 4, out, found, phases)
        };
        (tris, quads)
    }
}
