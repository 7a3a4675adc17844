//! [`build`]: connectivity, shell and report of one cluster, with the face-sort options and the
//! state the matching paths share.

use crate::connectivity::{face_ref, locate, Connectivity};
use crate::error::TopologyError;
use crate::nonconforming::nonconforming;
use crate::report::{NonConformingFace, NonManifoldFace, PhaseSeconds, TopologyReport};
use crate::shell::{build_shell, Shell};
use rayon::prelude::*;
use shellmarch_mesh::{pack, Cluster, ElemType, Elements, FACE_NONE};
use std::time::Instant;

/// Everything [`build`] produces.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Topology {
    pub conn: Connectivity,
    pub shell: Shell,
    pub report: TopologyReport,
}

/// How faces are sorted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum FaceSort {
    /// Faces bucketed by their smallest vertex id with a counting sort that moves only the
    /// 4-byte face slot; each bucket's keys are then rebuilt from the elements, sorted in cache
    /// and matched on the spot (default; fastest measured). Falls back to [`FaceSort::Radix`]
    /// when a cluster has 2³² or more faces or more than 2²⁴ vertices.
    #[default]
    Bucket,
    /// One MSD counting pass on the top key bits (≈ the face's smallest vertex) of packed
    /// 16/24-byte face items, then a comparison sort inside each small bucket.
    Radix,
    /// Parallel LSD radix sort over the key bits only, 8 bits per pass, constant passes skipped.
    RadixLsd,
    /// rayon's `par_sort_unstable` on the packed items.
    Comparison,
}

/// Options of [`build_with`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BuildParams {
    pub sort: FaceSort,
    /// [`FaceSort::Bucket`]: at most 2^this buckets (0 = the default, 22); faces are bucketed
    /// by `smallest vertex >> (vertex bits − this)`. Small values exercise shared buckets.
    pub bucket_bits: u32,
}

impl BuildParams {
    pub const fn bucket() -> Self {
        BuildParams {
            sort: FaceSort::Bucket,
            bucket_bits: 0,
        }
    }
    pub const fn radix() -> Self {
        BuildParams {
            sort: FaceSort::Radix,
            bucket_bits: 0,
        }
    }
    pub const fn radix_lsd() -> Self {
        BuildParams {
            sort: FaceSort::RadixLsd,
            bucket_bits: 0,
        }
    }
    pub const fn comparison() -> Self {
        BuildParams {
            sort: FaceSort::Comparison,
            bucket_bits: 0,
        }
    }
}

/// Connectivity, shell and report of one cluster, with default parameters.
pub fn build(cluster: &Cluster) -> Result<Topology, TopologyError> {
    build_with(cluster, &BuildParams::default())
}

/// Connectivity, shell and report of one cluster.
pub fn build_with(cluster: &Cluster, params: &BuildParams) -> Result<Topology, TopologyError> {
    let t0 = Instant::now();
    check(cluster)?;
    let els = &cluster.elements;
    let mut base = [0usize; 4];
    let mut total = 0;
    for t in ElemType::ALL {
        base[t as usize] = total;
        total += els.count(t) * t.num_faces();
    }
    // The bucketed keys hold 4 vertex ids of ≤ 24 bits and a 32-bit rank in 128 bits.
    let bucketed = params.sort == FaceSort::Bucket
        && total < u32::MAX as usize
        && cluster.positions.len() <= 1 << 24;
    // The bucketed path writes every slot exactly once (FACE_NONE where unmatched); the others
    // write matched pairs only.
    let mut neighbors: Vec<u32> = if bucketed {
        Vec::with_capacity(total)
    } else {
        vec![FACE_NONE; total]
    };
    let nverts = cluster.positions.len();
    let vbits = bits_for(nverts.saturating_sub(1) as u64);
    let fbits = bits_for(total.saturating_sub(1) as u64);
    let mut phases = PhaseSeconds::default();
    let mut found = Found::default();

    let ctx = Ctx {
        els,
        base: &base,
        sort: params.sort,
        bucket_bits: params.bucket_bits,
    };
    let out = SharedMut(neighbors.as_mut_ptr());
    // Triangles, then quads (the quads' non-conforming check looks up unmatched triangles).
    let (tris, quads) = if bucketed {
        let tris = ctx.run_bucketed(3, nverts, out, &mut found, &mut phases);
        let quads = ctx.run_bucketed(4, nverts, out, &mut found, &mut phases);
        // SAFETY: `run_bucketed` wrote every slot in 0..total (each face has 3 or 4 vertices,
        // and every face of that size went through exactly one bucket).
        unsafe { neighbors.set_len(total) };
        (tris, quads)
    } else {
        ctx.run_sorted(vbits, fbits, out, &mut found, &mut phases)
    };
    let tm = Instant::now();
    found.nonconforming = nonconforming(els, &base, &tris, &quads);
    phases.matching += tm.elapsed().as_secs_f64();

    let ts = Instant::now();
    let shell = build_shell(cluster, &base, &neighbors);
    phases.shell = ts.elapsed().as_secs_f64();

    // Every face not in a pair keeps FACE_NONE.
    let shell_faces = total - 2 * found.pairs;
    debug_assert_eq!(
        shell_faces,
        neighbors.iter().filter(|&&r| r == FACE_NONE).count()
    );
    found.degenerate.sort_unstable();
    let degenerate_faces = found
        .degenerate
        .iter()
        .map(|&s| face_ref(&base, s as usize))
        .collect();
    found
        .nonmanifold
        .sort_unstable_by(|a, b| a.faces.cmp(&b.faces));
    let report = TopologyReport {
        faces: total,
        interior_pairs: found.pairs,
        shell_faces,
        shell_tris: shell.tris.len(),
        nonmanifold: found.nonmanifold,
        nonconforming: found.nonconforming,
        degenerate_faces,
        seconds: t0.elapsed().as_secs_f64(),
        phases,
    };
    Ok(Topology {
        conn: Connectivity { neighbors, base },
        shell,
        report,
    })
}

pub(crate) fn check(c: &Cluster) -> Result<(), TopologyError> {
    let n = c.positions.len();
    for t in ElemType::ALL {
        let count = c.elements.count(t);
        if count > ElemType::MAX_PER_TYPE {
            return Err(TopologyError::TooManyElements {
                cluster: c.id,
                elem_type: t,
                count,
                max: ElemType::MAX_PER_TYPE,
            });
        }
    }
    if c.global_ids.len() != n {
        return Err(TopologyError::GlobalIds {
            cluster: c.id,
            global_ids: c.global_ids.len(),
            vertices: n,
        });
    }
    for t in ElemType::ALL {
        let bad = (0..c.elements.count(t))
            .into_par_iter()
            .find_first(|&i| c.elements.vertices(t, i).iter().any(|&v| v as usize >= n));
        if let Some(index) = bad {
            let vertex = *c
                .elements
                .vertices(t, index)
                .iter()
                .find(|&&v| v as usize >= n)
                .unwrap();
            return Err(TopologyError::IndexOutOfRange {
                cluster: c.id,
                elem_type: t,
                index,
                vertex,
                vertices: n,
            });
        }
    }
    Ok(())
}

/// Bits needed to write `x` (at least 1).
pub(crate) fn bits_for(x: u64) -> u32 {
    (64 - x.leading_zeros()).max(1)
}

#[derive(Clone, Copy)]
pub(crate) struct SharedMut<T>(pub(crate) *mut T);
unsafe impl<T: Send> Send for SharedMut<T> {}
unsafe impl<T: Send> Sync for SharedMut<T> {}

#[derive(Default)]
pub(crate) struct Found {
    pub(crate) pairs: usize,
    pub(crate) nonmanifold: Vec<NonManifoldFace>,
    pub(crate) nonconforming: Vec<NonConformingFace>,
    pub(crate) degenerate: Vec<u64>,
}

/// Unmatched, non-degenerate faces of one kind: `(canonical key, slot)` sorted by key, the
/// canonical key being the sorted vertex ids at 32 bits each.
pub(crate) type Unmatched = Vec<(u128, u64)>;

pub(crate) fn canonical(s: &[u32]) -> u128 {
    s.iter().fold(0u128, |k, &v| (k << 32) | v as u128)
}

pub(crate) struct Ctx<'a> {
    pub(crate) els: &'a Elements,
    pub(crate) base: &'a [usize; 4],
    pub(crate) sort: FaceSort,
    pub(crate) bucket_bits: u32,
}

#[derive(Default)]
pub(crate) struct ChunkOut {
    pub(crate) pairs: usize,
    pub(crate) nonmanifold: Vec<NonManifoldFace>,
    pub(crate) degenerate: Vec<u64>,
    pub(crate) unmatched: Unmatched,
}

impl Ctx<'_> {
    pub(crate) fn record_of(&self, slot: usize) -> u32 {
        let (t, i, _) = locate(self.base, slot);
        pack(t, i as u32)
    }
}
