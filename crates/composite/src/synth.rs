//! Deterministic synthetic fragments for tests, examples and benchmarks.
//!
//! A [`SynthScene`] gives every pixel `frags_per_pixel` fragments, each from a pseudo-random
//! cluster with a pseudo-random depth drawn from `depth_levels` values (few levels make depth
//! ties, across and within clusters). Cluster `c` lives on rank `c % nranks`, so the set of
//! fragments — and with [`FragmentPolicy::All`] the composite — does not depend on the number of
//! ranks. About one fragment in 16 has zero opacity (and is never stored).

use rayon::prelude::*;

use crate::fragment::Fragment;
use crate::store::{FragmentPolicy, PixelLists};

/// Parameters of a synthetic frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SynthScene {
    /// Frame width.
    pub width: u32,
    /// Frame height.
    pub height: u32,
    /// Number of clusters, dealt round-robin to ranks.
    pub clusters: u32,
    /// Fragments generated per pixel, all ranks together.
    pub frags_per_pixel: u32,
    /// Distinct depth levels (≥ 1), 0.25 apart. Few levels make many depth ties.
    pub depth_levels: u32,
    /// Offset fragment `i`'s depth by `i / 1024` so that no two fragments of a pixel tie
    /// (exact while `i < 256` and `depth_levels ≤ 4096`).
    pub unique_depths: bool,
    /// Seed.
    pub seed: u64,
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn unit(h: u64) -> f32 {
    (h >> 40) as f32 / (1u64 << 24) as f32
}

impl SynthScene {
    /// Fragment `i` of pixel `p`, in arrival order.
    pub fn fragment(&self, p: usize, i: u32) -> Fragment {
        let h0 = splitmix(self.seed ^ splitmix(p as u64 ^ ((i as u64) << 40)));
        let h1 = splitmix(h0);
        let h2 = splitmix(h1);
        let cluster = (h0 % self.clusters.max(1) as u64) as u32;
        let level = (h1 % self.depth_levels.max(1) as u64) as f32;
        let depth = if self.unique_depths {
            1.0 + (level * 256.0 + i as f32) / 1024.0
        } else {
            1.0 + level * 0.25
        };
        let a = if h2 & 15 == 0 {
            0.0
        } else {
            0.05 + 0.6 * unit(h2)
        };
        let (r, g, b) = (
            unit(splitmix(h2)),
            unit(splitmix(h2 ^ 1)),
            unit(splitmix(h2 ^ 2)),
        );
        Fragment::new(depth, [a * r, a * g, a * b, a], cluster)
    }

    /// Rank `rank`'s lists (clusters `c % nranks == rank`) under `policy`.
    pub fn rank_lists(&self, rank: u32, nranks: u32, policy: FragmentPolicy) -> PixelLists {
        let pixels = self.width as usize * self.height as usize;
        let per: Vec<Vec<Fragment>> = (0..pixels)
            .into_par_iter()
            .map(|p| {
                (0..self.frags_per_pixel)
                    .map(|i| self.fragment(p, i))
                    .filter(|f| f.cluster % nranks == rank)
                    .collect()
            })
            .collect();
        PixelLists::from_per_pixel(self.width, self.height, policy, per)
    }

    /// All ranks' lists, rank by rank (one pass over the fragments for [`FragmentPolicy::All`]).
    pub fn all_ranks(&self, nranks: u32, policy: FragmentPolicy) -> Vec<PixelLists> {
        if policy != FragmentPolicy::All {
            return (0..nranks)
                .map(|r| self.rank_lists(r, nranks, policy))
                .collect();
        }
        let pixels = self.width as usize * self.height as usize;
        let mut out: Vec<PixelLists> = (0..nranks)
            .map(|_| PixelLists {
                width: self.width,
                height: self.height,
                offsets: Vec::with_capacity(pixels + 1),
                frags: Vec::new(),
                overflowed: 0,
            })
            .collect();
        out.iter_mut().for_each(|l| l.offsets.push(0));
        let rows: Vec<Vec<Fragment>> = (0..pixels)
            .into_par_iter()
            .map(|p| {
                (0..self.frags_per_pixel)
                    .map(|i| self.fragment(p, i))
                    .filter(|f| f.rgba[3] > 0.0)
                    .collect()
            })
            .collect();
        for row in rows {
            for f in row {
                out[(f.cluster % nranks) as usize].frags.push(f);
            }
            for l in &mut out {
                let start = *l.offsets.last().unwrap() as usize;
                l.frags[start..].sort_by(crate::fragment::list_order);
                l.offsets.push(l.frags.len() as u32);
            }
        }
        out
    }
}
