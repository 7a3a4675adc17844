//! Per-pixel fragment storage: the CPU twin of the device fragment lists.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::fragment::{list_order, over, Fragment};

/// What a [`FragmentPolicy::Fixed`] list does with a fragment that arrives when it is full.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Overflow {
    /// Insert the new fragment in depth order, then fold the lowest-opacity fragment into the one
    /// in front of it with [`over`] (the merged fragment keeps the front one's depth and cluster;
    /// when the lowest-opacity fragment is the nearest, it is folded with the one behind it and
    /// keeps its own depth). Opacity ties pick the nearest. Because `over` is associative, the
    /// pixel's composite is unchanged as long as no later fragment lands between the two merged
    /// ones.
    Merge,
    /// Insert the new fragment in depth order and drop the farthest: the list keeps the nearest
    /// `max` fragments.
    Drop,
}

/// How many fragments a pixel's list may hold on one rank.
///
/// In a scene file: `fragments = "all"` or `fragments = { max = 8, overflow = "merge" }`
/// (`overflow` is `"merge"` or `"drop"`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "PolicyRepr", into = "PolicyRepr")]
pub enum FragmentPolicy {
    /// Unbounded lists (the paper's two-pass interface).
    All,
    /// At most `max` (≥ 1) fragments per pixel (the paper's single-pass interface).
    Fixed {
        /// Capacity of every list.
        max: usize,
        /// What happens to the fragment that does not fit.
        overflow: Overflow,
    },
}

#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum PolicyRepr {
    Name(String),
    Fixed { max: usize, overflow: Overflow },
}

impl TryFrom<PolicyRepr> for FragmentPolicy {
    type Error = String;
    fn try_from(r: PolicyRepr) -> Result<Self, String> {
        match r {
            PolicyRepr::Name(s) if s == "all" => Ok(FragmentPolicy::All),
            PolicyRepr::Name(s) => Err(format!(
                "fragments = {s:?}: expected \"all\" or {{ max = N, overflow = \"merge\"|\"drop\" }}"
            )),
            PolicyRepr::Fixed { max: 0, .. } => {
                Err("fragments.max must be at least 1".to_string())
            }
            PolicyRepr::Fixed { max, overflow } => Ok(FragmentPolicy::Fixed { max, overflow }),
        }
    }
}

impl From<FragmentPolicy> for PolicyRepr {
    fn from(p: FragmentPolicy) -> Self {
        match p {
            FragmentPolicy::All => PolicyRepr::Name("all".into()),
            FragmentPolicy::Fixed { max, overflow } => PolicyRepr::Fixed { max, overflow },
        }
    }
}

impl FragmentPolicy {
    fn check(self) {
        if let FragmentPolicy::Fixed { max, .. } = self {
            assert!(max >= 1, "FragmentPolicy::Fixed needs max >= 1");
        }
    }

    /// Adds `f` to the list `list` (kept sorted for `Fixed`, in arrival order for `All`).
    /// Returns whether an overflow event happened.
    #[inline]
    fn push(self, list: &mut Vec<Fragment>, f: Fragment) -> bool {
        // A fragment contributes under premultiplied `over` if its opacity or any colour channel
        // is positive (A = 0 with colour > 0 is pure emission: the additive `path_length` and
        // `element_count` modes use it). Also rejects NaN.
        let gt0 = |x: f32| x.partial_cmp(&0.0) == Some(std::cmp::Ordering::Greater);
        if !(gt0(f.rgba[3]) || gt0(f.rgba[0]) || gt0(f.rgba[1]) || gt0(f.rgba[2]))
            || f.rgba.iter().any(|x| x.is_nan())
        {
            return false;
        }
        match self {
            FragmentPolicy::All => {
                list.push(f);
                false
            }
            FragmentPolicy::Fixed { max, overflow } => {
                // Insertion sort, after any equal keys (stable: ties keep arrival order).
                let at = list.partition_point(|g| list_order(g, &f).is_le());
                list.insert(at, f);
                if list.len() <= max {
                    return false;
                }
                match overflow {
                    Overflow::Drop => {
                        list.pop();
                    }
                    Overflow::Merge => {
                        let mut lo = 0;
                        for (i, g) in list.iter().enumerate() {
                            if g.rgba[3] < list[lo].rgba[3] {
                                lo = i;
                            }
                        }
                        let front = lo.saturating_sub(1);
                        let back = front + 1;
                        list[front].rgba = over(list[front].rgba, list[back].rgba);
                        list.remove(back);
                    }
                }
                true
            }
        }
    }

    /// Puts an `All` list into depth order (stable). `Fixed` lists are always sorted.
    fn finish_list(self, list: &mut [Fragment]) {
        if self == FragmentPolicy::All {
            list.sort_by(list_order);
        }
    }
}

/// Per-pixel fragment lists being filled, the CPU twin of the device fragment storage.
///
/// Fill it serially with [`push`](Self::push), or in parallel one row per task with
/// [`par_rows_mut`](Self::par_rows_mut) (rayon); then [`finish`](Self::finish) it into
/// [`PixelLists`]. The result depends only on the order of fragments *within* each pixel, never on
/// how rows were scheduled. [`PixelLists::from_per_pixel`] builds lists from vectors made
/// elsewhere.
pub struct FragmentStore {
    width: u32,
    height: u32,
    policy: FragmentPolicy,
    lists: Vec<Vec<Fragment>>,
    row_overflow: Vec<u64>,
}

/// One row of a [`FragmentStore`], handed out by [`FragmentStore::par_rows_mut`].
pub struct RowMut<'a> {
    /// The row's y.
    pub y: u32,
    policy: FragmentPolicy,
    lists: &'a mut [Vec<Fragment>],
    overflowed: &'a mut u64,
}

impl RowMut<'_> {
    /// Adds fragment `f` to pixel `x` of this row (same rules as [`FragmentStore::push`]).
    #[inline]
    pub fn push(&mut self, x: u32, f: Fragment) {
        if self.policy.push(&mut self.lists[x as usize], f) {
            *self.overflowed += 1;
        }
    }
}

impl FragmentStore {
    /// An empty store for a `width × height` frame.
    ///
    /// # Panics
    /// If `policy` is `Fixed { max: 0, .. }`.
    pub fn new(width: u32, height: u32, policy: FragmentPolicy) -> Self {
        policy.check();
        let pixels = width as usize * height as usize;
        let cap = match policy {
            FragmentPolicy::All => 0,
            FragmentPolicy::Fixed { max, .. } => (max + 1).min(64),
        };
        Self {
            width,
            height,
            policy,
            lists: (0..pixels).map(|_| Vec::with_capacity(cap)).collect(),
            row_overflow: vec![0; height as usize],
        }
    }

    /// Adds `f` to pixel `pixel` (`y · width + x`). Fragments with opacity ≤ 0 (or NaN) are never
    /// stored. Under `Fixed`, lists stay depth-sorted by insertion and a full list applies the
    /// [`Overflow`] policy, counting one overflow event.
    ///
    /// # Panics
    /// If `pixel` is out of the frame.
    #[inline]
    pub fn push(&mut self, pixel: usize, f: Fragment) {
        if self.policy.push(&mut self.lists[pixel], f) {
            self.row_overflow[pixel / self.width as usize] += 1;
        }
    }

    /// The rows as a parallel iterator, for a renderer driving rayon:
    ///
    /// ```
    /// use rayon::prelude::*;
    /// use shellmarch_composite::{Fragment, FragmentPolicy, FragmentStore};
    /// let mut store = FragmentStore::new(4, 3, FragmentPolicy::All);
    /// store.par_rows_mut().for_each(|mut row| {
    ///     for x in 0..4 {
    ///         row.push(x, Fragment::new(row.y as f32, [0.1, 0.1, 0.1, 0.2], 0));
    ///     }
    /// });
    /// assert_eq!(store.finish().frags.len(), 12);
    /// ```
    pub fn par_rows_mut(&mut self) -> impl IndexedParallelIterator<Item = RowMut<'_>> {
        let policy = self.policy;
        let w = (self.width as usize).max(1);
        self.lists
            .par_chunks_mut(w)
            .zip(self.row_overflow.par_iter_mut())
            .enumerate()
            .map(move |(y, (lists, overflowed))| RowMut {
                y: y as u32,
                policy,
                lists,
                overflowed,
            })
    }

    /// Sorts every list by (depth, cluster id), ties in arrival order, and packs the lists.
    ///
    /// # Panics
    /// If the frame holds more than `u32::MAX` fragments.
    pub fn finish(mut self) -> PixelLists {
        let policy = self.policy;
        self.lists
            .par_iter_mut()
            .for_each(|l| policy.finish_list(l));
        PixelLists::pack(
            self.width,
            self.height,
            &self.lists,
            self.row_overflow.iter().sum(),
        )
    }
}

/// Depth-sorted per-pixel fragment lists of one rank, packed: pixel `p`'s fragments are
/// `frags[offsets[p] as usize..offsets[p + 1] as usize]`, sorted by depth
/// ([`f32::total_cmp`]), then cluster id (ties of both in arrival order).
#[derive(Clone, Debug, PartialEq)]
pub struct PixelLists {
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// `width · height + 1` prefix sums of the list lengths; `offsets[0] == 0`.
    pub offsets: Vec<u32>,
    /// All lists, back to back, in pixel order.
    pub frags: Vec<Fragment>,
    /// Overflow events while filling (see [`Overflow`]).
    pub overflowed: u64,
}

impl PixelLists {
    /// A frame with no fragments.
    pub fn empty(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            offsets: vec![0; width as usize * height as usize + 1],
            frags: Vec::new(),
            overflowed: 0,
        }
    }

    /// Builds lists from one vector of fragments per pixel (arrival order), applying `policy`
    /// pixel by pixel in parallel (rayon), exactly as if each pixel's fragments had been
    /// [`FragmentStore::push`]ed in that order.
    ///
    /// # Panics
    /// If `lists.len() != width · height`, or `policy` is `Fixed { max: 0, .. }`.
    pub fn from_per_pixel(
        width: u32,
        height: u32,
        policy: FragmentPolicy,
        lists: Vec<Vec<Fragment>>,
    ) -> PixelLists {
        policy.check();
        assert_eq!(
            lists.len(),
            width as usize * height as usize,
            "one list per pixel"
        );
        let done: Vec<(Vec<Fragment>, u64)> = lists
            .into_par_iter()
            .map(|input| {
                let mut l = Vec::with_capacity(input.len());
                let mut over = 0u64;
                for f in input {
                    over += policy.push(&mut l, f) as u64;
                }
                policy.finish_list(&mut l);
                (l, over)
            })
            .collect();
        let overflowed = done.iter().map(|d| d.1).sum();
        let lists: Vec<Vec<Fragment>> = done.into_iter().map(|d| d.0).collect();
        Self::pack(width, height, &lists, overflowed)
    }

    fn pack(width: u32, height: u32, lists: &[Vec<Fragment>], overflowed: u64) -> PixelLists {
        let total: usize = lists.iter().map(Vec::len).sum();
        assert!(
            total <= u32::MAX as usize,
            "{total} fragments in one frame: more than u32 offsets can address"
        );
        let mut offsets = Vec::with_capacity(lists.len() + 1);
        let mut frags = Vec::with_capacity(total);
        offsets.push(0);
        for l in lists {
            frags.extend_from_slice(l);
            offsets.push(frags.len() as u32);
        }
        PixelLists {
            width,
            height,
            offsets,
            frags,
            overflowed,
        }
    }

    /// Number of pixels.
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Pixel `p`'s list.
    #[inline]
    pub fn list(&self, p: usize) -> &[Fragment] {
        &self.frags[self.offsets[p] as usize..self.offsets[p + 1] as usize]
    }

    /// Longest list.
    pub fn max_list(&self) -> u32 {
        self.offsets
            .windows(2)
            .map(|w| w[1].wrapping_sub(w[0]))
            .max()
            .unwrap_or(0)
    }

    /// Checks the invariants the compositor relies on: offsets length, monotone, ending at
    /// `frags.len()`, and every list in (depth, cluster) order. Returns what is wrong.
    pub fn validate(&self) -> Result<(), ListsError> {
        let pixels = self.pixels();
        if self.offsets.len() != pixels + 1 {
            return Err(ListsError::OffsetCount {
                offsets: self.offsets.len(),
                width: self.width,
                height: self.height,
                expected: pixels + 1,
            });
        }
        if self.offsets[0] != 0 {
            return Err(ListsError::FirstOffset(self.offsets[0]));
        }
        if *self.offsets.last().unwrap() as usize != self.frags.len() {
            return Err(ListsError::OffsetsEnd {
                end: *self.offsets.last().unwrap(),
                fragments: self.frags.len(),
            });
        }
        if let Some(p) = self.offsets.windows(2).position(|w| w[1] < w[0]) {
            return Err(ListsError::OffsetsDecrease { pixel: p });
        }
        for (p, w) in self.offsets.windows(2).enumerate() {
            let l = &self.frags[w[0] as usize..w[1] as usize];
            if let Some(i) = l.windows(2).position(|f| list_order(&f[0], &f[1]).is_gt()) {
                return Err(ListsError::OutOfOrder {
                    pixel: p,
                    index: i,
                    depth: l[i].depth,
                    cluster: l[i].cluster,
                    next_depth: l[i + 1].depth,
                    next_cluster: l[i + 1].cluster,
                });
            }
        }
        Ok(())
    }
}

/// An invariant of [`PixelLists`] that a frame's lists break ([`PixelLists::validate`]).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ListsError {
    /// Not `width · height + 1` offsets.
    #[error("{offsets} offsets for {width}x{height} pixels (expected {expected})")]
    OffsetCount {
        offsets: usize,
        width: u32,
        height: u32,
        expected: usize,
    },
    /// The first offset is not 0.
    #[error("offsets[0] = {0} (expected 0)")]
    FirstOffset(u32),
    /// The last offset is not the number of fragments.
    #[error("offsets end at {end} but there are {fragments} fragments")]
    OffsetsEnd { end: u32, fragments: usize },
    /// An offset smaller than the one before it.
    #[error("offsets decrease at pixel {pixel}")]
    OffsetsDecrease { pixel: usize },
    /// A fragment behind the next one of its list in (depth, cluster) order.
    #[error(
        "pixel {pixel}: fragment {index} (depth {depth}, cluster {cluster}) is behind the next one (depth {next_depth}, cluster {next_cluster})"
    )]
    OutOfOrder {
        pixel: usize,
        index: usize,
        depth: f32,
        cluster: u32,
        next_depth: f32,
        next_cluster: u32,
    },
}
