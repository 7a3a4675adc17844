//! Per-type detection of the pyramid and prism vertex conventions by corner Jacobians (see the
//! module docs of `ugrid`).

use shellmarch_mesh::ElemType;
use std::fmt;

/// Smallest scaled corner Jacobian for a corner to count as positive in convention detection.
pub const CORNER_JACOBIAN_MIN: f64 = 1e-6;

/// A vertex-order convention for UGRID pyramids and prisms (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum UgridConvention {
    /// NASA refine's maps (also AFLR3's documentation, meshio and Fun3D).
    Refine,
    /// Ingo Wald's umesh: pyramids copied, prism triangles swapped.
    Umesh,
    /// UGRID order taken as VTK order.
    Identity,
}

impl UgridConvention {
    pub const fn name(self) -> &'static str {
        match self {
            UgridConvention::Refine => "refine",
            UgridConvention::Umesh => "umesh",
            UgridConvention::Identity => "identity",
        }
    }
    /// `vtk[k] = ugrid[map[k]]` for pyramids.
    pub const fn pyramid_map(self) -> [usize; 5] {
        match self {
            UgridConvention::Refine => [1, 0, 3, 4, 2],
            UgridConvention::Umesh | UgridConvention::Identity => [0, 1, 2, 3, 4],
        }
    }
    /// `vtk[k] = ugrid[map[k]]` for prisms.
    pub const fn prism_map(self) -> [usize; 6] {
        match self {
            UgridConvention::Refine => [1, 0, 2, 4, 3, 5],
            UgridConvention::Umesh => [3, 4, 5, 0, 1, 2],
            UgridConvention::Identity => [0, 1, 2, 3, 4, 5],
        }
    }
}

impl fmt::Display for UgridConvention {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// How one candidate convention scored on the elements of one type.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CandidateScore {
    pub convention: UgridConvention,
    /// Elements whose scaled corner Jacobians are all above [`CORNER_JACOBIAN_MIN`].
    pub valid_corners: usize,
    /// Elements with positive signed volume (what VTK's measure checks; not enough on its own).
    pub positive_volume: usize,
    /// Sum over elements of the smallest scaled corner Jacobian (tie-breaker).
    pub min_jacobian_sum: f64,
}

/// The convention used for one element type, and why.
#[derive(Clone, Debug, PartialEq)]
pub struct ConventionCheck {
    pub elem: ElemType,
    /// Elements of this type in the file.
    pub count: usize,
    /// The convention the elements were read with.
    pub chosen: UgridConvention,
    /// Whether it was forced by [`UgridReadOptions`] rather than detected.
    pub forced: bool,
    /// Scores of every candidate (empty when forced or when there are no such elements).
    pub candidates: Vec<CandidateScore>,
}

impl ConventionCheck {
    pub(crate) fn score_of(&self, c: UgridConvention) -> Option<&CandidateScore> {
        self.candidates.iter().find(|s| s.convention == c)
    }
    /// Short text: `refine (25/25 valid; identity 0/25)`.
    pub fn summary(&self) -> String {
        if self.count == 0 {
            return format!("none (default {})", self.chosen);
        }
        if self.forced {
            return format!("{} (forced)", self.chosen);
        }
        let mut s = match self.score_of(self.chosen) {
            Some(c) => format!("{} ({}/{} valid", self.chosen, c.valid_corners, self.count),
            None => format!("{} (", self.chosen),
        };
        for c in &self.candidates {
            if c.convention != self.chosen {
                s.push_str(&format!(
                    "; {} {}/{}",
                    c.convention, c.valid_corners, self.count
                ));
            }
        }
        s.push(')');
        s
    }
}

pub(crate) fn apply_map<const N: usize>(els: &mut [[u32; N]], map: [usize; N]) {
    for e in els.iter_mut() {
        let u = *e;
        for k in 0..N {
            e[k] = u[map[k]];
        }
    }
}

pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub(crate) fn scaled_det(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> f64 {
    let d = a[0] * (b[1] * c[2] - b[2] * c[1])
        + a[1] * (b[2] * c[0] - b[0] * c[2])
        + a[2] * (b[0] * c[1] - b[1] * c[0]);
    let n = |x: [f64; 3]| (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
    let l = n(a) * n(b) * n(c);
    if l > 0.0 && d.is_finite() {
        (d / l).clamp(-1.0, 1.0)
    } else {
        -1.0
    }
}

/// Smallest scaled Jacobian over the four base corners of a VTK-ordered pyramid.
pub(crate) fn pyramid_corners(p: &[[f64; 3]]) -> f64 {
    let mut m = f64::INFINITY;
    for i in 0..4 {
        let o = p[i];
        let j = scaled_det(sub(p[(i + 1) % 4], o), sub(p[(i + 3) % 4], o), sub(p[4], o));
        m = m.min(j);
    }
    m
}

/// Smallest scaled Jacobian over the six corners of a VTK-ordered wedge.
pub(crate) fn prism_corners(p: &[[f64; 3]]) -> f64 {
    const C: [[usize; 4]; 6] = [
        [0, 1, 2, 3],
        [1, 2, 0, 4],
        [2, 0, 1, 5],
        [3, 5, 4, 0],
        [4, 3, 5, 1],
        [5, 4, 3, 2],
    ];
    let mut m = f64::INFINITY;
    for c in C {
        let o = p[c[0]];
        m = m.min(scaled_det(
            sub(p[c[1]], o),
            sub(p[c[2]], o),
            sub(p[c[3]], o),
        ));
    }
    m
}

/// Elements per run of [`choose`]'s parallel scoring.
const CHOOSE_RUN: usize = 1 << 16;

pub(crate) fn choose<const N: usize>(
    elem: ElemType,
    pos: &[[f64; 3]],
    els: &[[u32; N]],
    forced: Option<UgridConvention>,
    candidates: &[UgridConvention],
    map_of: impl Fn(UgridConvention) -> [usize; N],
    corners: fn(&[[f64; 3]]) -> f64,
) -> ConventionCheck {
    if let Some(c) = forced {
        return ConventionCheck {
            elem,
            count: els.len(),
            chosen: c,
            forced: true,
            candidates: Vec::new(),
        };
    }
    if els.is_empty() {
        return ConventionCheck {
            elem,
            count: 0,
            chosen: UgridConvention::Refine,
            forced: false,
            candidates: Vec::new(),
        };
    }
    use rayon::prelude::*;
    let mut scores = Vec::new();
    for &c in candidates {
        let map = map_of(c);
        let mut s = CandidateScore {
            convention: c,
            valid_corners: 0,
            positive_volume: 0,
            min_jacobian_sum: 0.0,
        };
        // Fixed runs scored in parallel, their sums added in run order: the same score (bits
        // included) whatever the thread count.
        let runs: Vec<(usize, usize, f64)> = els
            .par_chunks(CHOOSE_RUN)
            .map(|run| {
                let mut p = [[0.0f64; 3]; N];
                let (mut valid, mut positive, mut sum) = (0usize, 0usize, 0.0f64);
                for e in run {
                    for k in 0..N {
                        p[k] = pos[e[map[k]] as usize];
                    }
                    let j = corners(&p);
                    if j > CORNER_JACOBIAN_MIN {
                        valid += 1;
                    }
                    sum += if j.is_finite() { j } else { -1.0 };
                    if elem.signed_volume(&p) > 0.0 {
                        positive += 1;
                    }
                }
                (valid, positive, sum)
            })
            .collect();
        for (valid, positive, sum) in runs {
            s.valid_corners += valid;
            s.positive_volume += positive;
            s.min_jacobian_sum += sum;
        }
        scores.push(s);
    }
    // candidates are listed in order of preference; strictly better scores replace
    let mut best = 0;
    for (i, s) in scores.iter().enumerate() {
        let b = &scores[best];
        let better = s.valid_corners > b.valid_corners
            || (s.valid_corners == b.valid_corners
                && s.min_jacobian_sum > b.min_jacobian_sum + 1e-9 * els.len() as f64);
        if better {
            best = i;
        }
    }
    ConventionCheck {
        elem,
        count: els.len(),
        chosen: scores[best].convention,
        forced: false,
        candidates: scores,
    }
}
