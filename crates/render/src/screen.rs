//! Screen bins: the CPU frame's shell traversal without a BVH walk per ray and cluster.
//!
//! Per frame and cluster, every shell triangle in front of the eye is projected with the
//! frame's pinhole ([`RayGen::project`]) and listed in each band of rows its *pixel rectangle*
//! meets: the pixel centres within the bounding box of its three projected corners, widened by
//! [`MARGIN`] pixels. Where the rectangle is small (up to 32 pixels), a mask keeps only the
//! pixel centres within [`MARGIN`] of the projected triangle itself (its three edges as lines
//! in pixel coordinates); a triangle whose mask is empty is not listed. A band expands its
//! triangles into per-pixel candidate lists (cluster by cluster, each in shell order,
//! [`BandCandidates`]), and each ray tests its pixel's candidates with the exact crossing test
//! ([`Crossings::enter_from`]) instead of walking the cluster's BVH. Every triangle a pixel's
//! ray crosses is among its candidates: the ray crosses a triangle in front of the eye only
//! where its direction lies in the triangle's projection, and the projection and the exact test
//! round by ~1e-12 of a pixel at most, far below the margin. So the crossing lists, and the
//! segments, are the BVH walk's (test `traversal_list`).
//!
//! A triangle across the eye's plane (not wholly in front of the eye, nor wholly and clearly
//! behind it) has no bounded projection; it is clipped at a depth below which no pixel's ray can
//! cross it, set by the distance of its plane from the eye ([`clipped_extent`]), and the clipped
//! polygon is projected. A cluster with a triangle whose plane passes within 2e-6 of the
//! cluster's distance from the eye (the eye on or next to its shell) has no such depth: its rays
//! walk its BVH as before. Triangles wholly behind the eye by more than 1e-6 of the cluster's
//! distance are dropped: no ray crosses them at a t the traversal uses (it looks 1e-10·max(t, 1)
//! behind the eye at most).
//!
//! Memory: 24 bytes per (triangle, band) per frame, and per band in work, 8 bytes per candidate
//! of its pixels.

use crate::camera::{cross, sub, RayGen};
use crate::prepare::PreparedCluster;
use rayon::prelude::*;

/// Pixels a triangle's rectangle is widened by (each side).
pub const MARGIN: f64 = 0.01;

/// Relative depth a triangle's corners must have to count as in front of the eye (their
/// distance from it times this): below it the projection is not used.
const FRONT: f64 = 1e-6;

/// One shell triangle listed in a band: its index in the shell, its pixel rectangle
/// (inclusive bounds) and, for a rectangle of at most [`MASK_PIXELS`] pixels, which of them are
/// candidates (bit `(y − y0)·width + (x − x0)`; all of a larger one are).
#[derive(Clone, Copy, Debug, Default)]
struct Binned {
    tri: u32,
    x0: u32,
    x1: u32,
    y0: u32,
    y1: u32,
    mask: u32,
}

/// Pixels of a rectangle small enough for a candidate mask ([`Binned::mask`]).
const MASK_PIXELS: u32 = 32;

impl Binned {
    /// The rectangle's width, and whether it has a mask ([`Binned::takes`]).
    #[inline]
    fn shape(&self) -> (u32, bool) {
        let w = self.x1 - self.x0 + 1;
        (w, w * (self.y1 - self.y0 + 1) <= MASK_PIXELS)
    }

    /// Whether pixel (x, y) of the rectangle is a candidate, given its [`Binned::shape`].
    #[inline]
    fn takes(&self, (w, masked): (u32, bool), x: u32, y: u32) -> bool {
        !masked || self.mask >> ((y - self.y0) * w + (x - self.x0)) & 1 != 0
    }
}

/// A triangle's projected edges as lines `a·x + b·y + c` in pixel coordinates, each the
/// signed distance from the edge, positive inside: a pixel centre farther than [`MARGIN`]
/// outside one of them is no candidate. (0, 0, 1) thrice accepts every pixel of the rectangle
/// (a clipped or degenerate triangle).
#[derive(Clone, Copy, Debug)]
struct Edges([[f64; 3]; 3]);

impl Edges {
    const ALL: Edges = Edges([[0.0, 0.0, 1.0]; 3]);

    /// The edges of the triangle with projected corners `p` (pixel coordinates).
    fn new(p: [[f64; 2]; 3]) -> Edges {
        let cr = |u: [f64; 2], v: [f64; 2], w: [f64; 2]| {
            (v[0] - u[0]) * (w[1] - u[1]) - (v[1] - u[1]) * (w[0] - u[0])
        };
        let s = cr(p[0], p[1], p[2]);
        if !(s.abs() > 0.0 && s.is_finite()) {
            return Edges::ALL;
        }
        let sg = s.signum();
        let mut out = Edges::ALL;
        for k in 0..3 {
            let (u, v) = (p[k], p[(k + 1) % 3]);
            let (dx, dy) = (v[0] - u[0], v[1] - u[1]);
            let l = (dx * dx + dy * dy).sqrt();
            if !(l > 0.0 && l.is_finite()) {
                return Edges::ALL;
            }
            let (a, b) = (-sg * dy / l, sg * dx / l);
            out.0[k] = [a, b, -(a * u[0] + b * u[1])];
        }
        out
    }

    /// Pixel centre (x, y) within [`MARGIN`] of the triangle.
    #[inline]
    fn near(&self, x: u32, y: u32) -> bool {
        let (x, y) = (x as f64, y as f64);
        let d = |l: [f64; 3]| l[0] * x + l[1] * y + l[2];
        (d(self.0[0]) >= -MARGIN) & (d(self.0[1]) >= -MARGIN) & (d(self.0[2]) >= -MARGIN)
    }
}

/// One cluster's shell triangles binned to bands of rows.
struct ClusterBins {
    /// Per band, the range of `tris` listed in it.
    band_off: Vec<u32>,
    tris: Vec<Binned>,
}

/// Every cluster's shell triangles binned to the bands of one frame.
pub(crate) struct ScreenBins {
    width: u32,
    height: u32,
    band_rows: u32,
    /// Per cluster; `None`: its rays walk the BVH.
    clusters: Vec<Option<ClusterBins>>,
}

impl ScreenBins {
    /// Bins every cluster's shell for the frame of `gen` in bands of `band_rows` rows
    /// (clusters in parallel on the current rayon pool).
    pub(crate) fn new(clusters: &[PreparedCluster], gen: &RayGen, band_rows: usize) -> ScreenBins {
        let (width, height) = gen.size();
        let band_rows = band_rows.max(1) as u32;
        ScreenBins {
            width,
            height,
            band_rows,
            clusters: clusters
                .par_iter()
                .map(|pc| bin_cluster(pc, gen, band_rows))
                .collect(),
        }
    }

    /// Whether cluster `ci`'s rays take their candidates from the bins (else the BVH walk).
    #[inline]
    pub(crate) fn uses(&self, ci: usize) -> bool {
        self.clusters.get(ci).is_some_and(|c| c.is_some())
    }

    /// Clusters whose rays walk the BVH (a shell triangle's plane next to the eye).
    pub(crate) fn bvh_clusters(&self) -> usize {
        self.clusters.iter().filter(|c| c.is_none()).count()
    }

    /// Heap bytes held (the binned triangles and their band offsets).
    pub(crate) fn bytes(&self) -> usize {
        self.clusters
            .iter()
            .flatten()
            .map(|c| c.band_off.capacity() * 4 + c.tris.capacity() * std::mem::size_of::<Binned>())
            .sum()
    }

    /// The per-pixel candidates of the band whose first row is `y0` (rows `y0 .. y0 +
    /// band_rows`), into `out` (its storage reused).
    pub(crate) fn band(&self, y0: u32, out: &mut BandCandidates) {
        let w = self.width as usize;
        let b = (y0 / self.band_rows) as usize;
        let y1 = (y0 + self.band_rows).min(self.height);
        let np = (y1.saturating_sub(y0)) as usize * w;
        out.y0 = y0;
        out.width = self.width;
        out.off.clear();
        out.off.resize(np + 1, 0);
        let rows = |r: &Binned| r.y0.max(y0)..=r.y1.min(y1.saturating_sub(1));
        fn listed(c: &ClusterBins, b: usize) -> &[Binned] {
            &c.tris[c.band_off[b] as usize..c.band_off[b + 1] as usize]
        }
        // Counts per pixel (at index pixel + 1), then their prefix sums: the lists' starts.
        for c in self.clusters.iter().flatten() {
            for r in listed(c, b) {
                let shape = r.shape();
                for y in rows(r) {
                    let row = (y - y0) as usize * w + 1;
                    for x in r.x0..=r.x1 {
                        out.off[row + x as usize] += r.takes(shape, x, y) as u32;
                    }
                }
            }
        }
        for k in 1..out.off.len() {
            out.off[k] += out.off[k - 1];
        }
        out.items.clear();
        out.items.resize(out.off[np] as usize, (0, 0));
        out.pos.clear();
        out.pos.extend_from_slice(&out.off[..np]);
        for (ci, c) in self.clusters.iter().enumerate() {
            let Some(c) = c else { continue };
            for r in listed(c, b) {
                let shape = r.shape();
                for y in rows(r) {
                    let row = (y - y0) as usize * w;
                    for x in r.x0..=r.x1 {
                        if !r.takes(shape, x, y) {
                            continue;
                        }
                        let p = &mut out.pos[row + x as usize];
                        out.items[*p as usize] = (ci as u32, r.tri);
                        *p += 1;
                    }
                }
            }
        }
    }
}

/// One band's per-pixel candidates: `(cluster, shell triangle)` pairs, cluster by cluster.
#[derive(Default)]
pub(crate) struct BandCandidates {
    y0: u32,
    width: u32,
    off: Vec<u32>,
    pos: Vec<u32>,
    items: Vec<(u32, u32)>,
}

impl BandCandidates {
    /// The range of [`BandCandidates::items`] of pixel `(x, y)` (a row of this band).
    #[inline]
    pub(crate) fn range(&self, x: u32, y: u32) -> (usize, usize) {
        let p = (y - self.y0) as usize * self.width as usize + x as usize;
        (self.off[p] as usize, self.off[p + 1] as usize)
    }

    #[inline]
    pub(crate) fn items(&self) -> &[(u32, u32)] {
        &self.items
    }
}

/// Bins one cluster's shell; `None` where a triangle's plane passes next to the eye.
fn bin_cluster(pc: &PreparedCluster, gen: &RayGen, band_rows: u32) -> Option<ClusterBins> {
    let (w, h) = gen.size();
    let (wf, hf) = (w as f64, h as f64);
    let tris = &pc.topo.shell.tris;
    let pos = &pc.cluster.positions;
    let b = &pc.bounds;
    // The cluster's farthest box corner from the eye: the scale of "clearly behind".
    let mut far: f64 = 1.0;
    for k in 0..8 {
        let p = [
            b[if k & 1 == 0 { 0 } else { 3 }],
            b[if k & 2 == 0 { 1 } else { 4 }],
            b[if k & 4 == 0 { 2 } else { 5 }],
        ];
        far = far.max(gen.project(p).2);
    }
    if !far.is_finite() {
        return None;
    }
    let behind = -FRONT * far;
    let bands = h.div_ceil(band_rows) as usize;
    let mut counts = vec![0u32; bands + 1];
    let mut rects: Vec<Binned> = Vec::with_capacity(tris.len() / 4);
    let cos_min = gen.min_cos();
    for (k, t) in tris.iter().enumerate() {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        let (mut front, mut back) = (true, true);
        let mut corners = [[0.0; 2]; 3];
        for (c, &v) in corners.iter_mut().zip(&t.v) {
            let (ij, z, d) = gen.project(pos[v as usize]);
            front &= z > FRONT * d;
            back &= z < behind;
            *c = ij;
            for a in 0..2 {
                lo[a] = lo[a].min(ij[a]);
                hi[a] = hi[a].max(ij[a]);
            }
        }
        if !front {
            if back {
                continue;
            }
            let rel = t.v.map(|v| sub(pos[v as usize], gen.eye));
            match clipped_extent(gen, rel, far, cos_min)? {
                Some((l, h)) => (lo, hi) = (l, h),
                None => continue,
            }
        }
        let x0 = (lo[0] - MARGIN).ceil().max(0.0);
        let x1 = (hi[0] + MARGIN).floor().min(wf - 1.0);
        let y0 = (lo[1] - MARGIN).ceil().max(0.0);
        let y1 = (hi[1] + MARGIN).floor().min(hf - 1.0);
        if !(x0 <= x1 && y0 <= y1) {
            continue;
        }
        let mut r = Binned {
            tri: k as u32,
            x0: x0 as u32,
            x1: x1 as u32,
            y0: y0 as u32,
            y1: y1 as u32,
            mask: 0,
        };
        let (rw, masked) = r.shape();
        if masked {
            // Wholly in front, the ray crosses the triangle only where its direction lies in
            // the projection of the three corners (a triangle); clipped, the rectangle alone.
            let e = if front {
                Edges::new(corners)
            } else {
                Edges::ALL
            };
            for y in r.y0..=r.y1 {
                for x in r.x0..=r.x1 {
                    r.mask |= (e.near(x, y) as u32) << ((y - r.y0) * rw + (x - r.x0));
                }
            }
            if r.mask == 0 {
                continue;
            }
        }
        for band in r.y0 / band_rows..=r.y1 / band_rows {
            counts[band as usize + 1] += 1;
        }
        rects.push(r);
    }
    for k in 1..counts.len() {
        counts[k] += counts[k - 1];
    }
    let mut out = vec![Binned::default(); counts[bands] as usize];
    let mut at = counts.clone();
    for r in &rects {
        for band in r.y0 / band_rows..=r.y1 / band_rows {
            out[at[band as usize] as usize] = *r;
            at[band as usize] += 1;
        }
    }
    Some(ClusterBins {
        band_off: counts,
        tris: out,
    })
}

/// The projected bounding box of the part of a triangle near or across the eye's plane
/// (corners `v` relative to the eye) that a pixel's ray can cross at a t the traversal uses.
///
/// A pixel's ray with unit direction d crosses the triangle's plane at a point P with
/// |P| = |t| ≥ δ, the plane's distance from the eye, and depth z = t·(d·f) ≥ δ·`cos_min`
/// for t ≥ 0. So with ζ = δ·`cos_min`/2 every crossing at t ≥ 0 lies in the part of the
/// triangle at depth ≥ ζ, whose projection is bounded: the triangle is clipped there and its
/// polygon's corners projected. A crossing at t < 0 lies |t| ≥ δ behind, and
/// δ > 2·[`FRONT`]·`far` (required here) is far beyond the 1e-10·max(t, 1) the traversal looks
/// behind the eye (every t it uses is within the cluster's box, `far` its farthest corner's
/// distance).
/// ζ ≥ FRONT·`far` bounds the projection's magnification as for triangles wholly in front.
///
/// `Some(None)`: no part at depth ≥ ζ (no ray crosses it at a used t); `None`: the plane
/// passes too near the eye (or the triangle is degenerate) — the cluster walks its BVH.
fn clipped_extent(
    gen: &RayGen,
    v: [[f64; 3]; 3],
    far: f64,
    cos_min: f64,
) -> Option<Option<([f64; 2], [f64; 2])>> {
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let n = cross(sub(v[1], v[0]), sub(v[2], v[0]));
    let nn = dot(n, n).sqrt();
    let delta = dot(n, v[0]).abs() / nn;
    let zeta = 0.5 * delta * cos_min;
    if !(nn > 0.0 && delta.is_finite() && zeta > FRONT * far && delta > 2.0 * FRONT * far) {
        return None;
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    let mut any = false;
    let mut add = |p: [f64; 3]| {
        let (ij, z, _) = gen.project_rel(p);
        if z > 0.0 {
            any = true;
            for a in 0..2 {
                lo[a] = lo[a].min(ij[a]);
                hi[a] = hi[a].max(ij[a]);
            }
        }
    };
    let z = v.map(|p| gen.project_rel(p).1);
    for k in 0..3 {
        let (a, b) = (k, (k + 1) % 3);
        if z[a] >= zeta {
            add(v[a]);
        }
        if (z[a] < zeta) != (z[b] < zeta) {
            let s = (zeta - z[a]) / (z[b] - z[a]);
            add([
                v[a][0] + (v[b][0] - v[a][0]) * s,
                v[a][1] + (v[b][1] - v[a][1]) * s,
                v[a][2] + (v[b][2] - v[a][2]) * s,
            ]);
        }
    }
    if !(lo[0].is_finite() && lo[1].is_finite() && hi[0].is_finite() && hi[1].is_finite()) {
        return if any { None } else { Some(None) };
    }
    Some(Some((lo, hi)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;
    use shellmarch_generate::{lander, LanderParams, Partition};
    use shellmarch_shell_bvh::traverse::TraversalRay;

    /// Every shell triangle a pixel's ray crosses at t ≥ −1e-9 (by the exact test, over all
    /// the cluster's triangles) is among that pixel's candidates — with the eye inside the mesh
    /// (clusters cut by its plane, whose triangles across it are clipped), outside it (no cut),
    /// and on a shell triangle of a cluster (its plane through the eye: that cluster alone
    /// walks its BVH). The traversal looks 1e-10·max(t, 1) behind the eye at most.
    #[test]
    fn candidates_hold_every_crossed_triangle() {
        let m = lander(&LanderParams {
            elements: 8_000,
            clusters: 4,
            partition: Partition::Graph,
            seed: 3,
        })
        .unwrap();
        let clusters: Vec<PreparedCluster> = m
            .clusters
            .iter()
            .map(|c| PreparedCluster::new(c.clone(), "pressure").unwrap())
            .collect();
        let (w, h) = (24u32, 18u32);
        // A point on a shell triangle of cluster 1 (its centroid) for the third camera.
        let on_shell = {
            let pc = &clusters[1];
            let t = pc.topo.shell.tris[pc.topo.shell.tris.len() / 2];
            let p = t.v.map(|v| pc.cluster.positions[v as usize]);
            [0, 1, 2].map(|a| (p[0][a] + p[1][a] + p[2][a]) / 3.0)
        };
        let cams = [
            ([-3.0, 1.5, 0.5], [6.0, 0.0, 0.0], 70.0, "inside"),
            ([-3.0, 1.5, 0.5], [-3.0, 9.0, 0.0], 130.0, "inside, wide"),
            ([18.0, -22.0, 9.0], [2.0, 0.0, 0.0], 40.0, "outside"),
            (on_shell, [6.0, 0.0, 0.0], 70.0, "on shell"),
        ];
        for (eye, target, fovy_deg, case) in cams {
            let cam = Camera {
                eye,
                target,
                up: [0.0, 0.0, 1.0],
                fovy_deg,
                width: w,
                height: h,
            };
            let gen = cam.basis();
            let sb = ScreenBins::new(&clusters, &gen, 8);
            let mut bc = BandCandidates::default();
            let (mut tested, mut crossed, mut cut) = (0usize, 0usize, 0usize);
            // Candidates of the binned clusters' pixels, against their crossings.
            let mut candidates = 0usize;
            // Crossings of triangles not wholly in front of the eye (binned by clipping).
            let mut crossed_cut = 0usize;
            for (ci, pc) in clusters.iter().enumerate() {
                let pos = &pc.cluster.positions;
                let any_not_in_front = pc.topo.shell.tris.iter().any(|t| {
                    t.v.iter().any(|&v| {
                        let (_, z, d) = gen.project(pos[v as usize]);
                        !(z > FRONT * d)
                    })
                });
                if !any_not_in_front {
                    assert!(
                        sb.uses(ci),
                        "{case}: cluster {ci} wholly in front, yet not binned"
                    );
                }
                if !sb.uses(ci) {
                    continue;
                }
                tested += 1;
                cut += any_not_in_front as usize;
                let shell = pc.shell_view();
                for y0 in (0..h).step_by(8) {
                    sb.band(y0, &mut bc);
                    for y in y0..(y0 + 8).min(h) {
                        for x in 0..w {
                            let ray = TraversalRay::new(gen.eye, gen.dir(x, y));
                            let (s, e) = bc.range(x, y);
                            let mine: Vec<u32> = bc.items()[s..e]
                                .iter()
                                .filter(|&&(c, _)| c == ci as u32)
                                .map(|&(_, t)| t)
                                .collect();
                            candidates += mine.len();
                            for tri in 0..pc.topo.shell.tris.len() as u32 {
                                if let Some((t, _)) = shell.crossing(&ray.frame, tri) {
                                    if t >= -1e-9 {
                                        crossed += 1;
                                        crossed_cut +=
                                            pc.topo.shell.tris[tri as usize].v.iter().any(|&v| {
                                                let (_, z, d) = gen.project(pos[v as usize]);
                                                !(z > FRONT * d)
                                            }) as usize;
                                        assert!(
                                            mine.contains(&tri),
                                            "{case}: pixel ({x}, {y}), cluster {ci}: crossed \
                                             triangle {tri} (t {t}) is not a candidate"
                                        );
                                    }
                                }
                            }
                        }
                    }
                }
            }
            assert!(
                case == "on shell" || (tested > 0 && crossed > 100),
                "{case}: {tested} clusters, {crossed} crossings"
            );
            // The projected triangles' edges keep the candidates near the crossings: with the
            // pixel rectangles alone these views give 2.7–3.0 candidates per crossing, with the
            // edges 1.1 (eye outside; inside) and 1.6 (inside, wide: more triangles across the
            // eye's plane, clipped, whose rectangles are taken whole).
            assert!(
                case == "on shell" || candidates <= crossed * 2,
                "{case}: {candidates} candidates for {crossed} crossings"
            );
            match case {
                // The eye's plane cuts clusters, and they are binned (clipped), none walks.
                "inside" | "inside, wide" => assert!(
                    cut > 0 && sb.bvh_clusters() == 0 && (case == "inside" || crossed_cut > 20),
                    "{case}: {cut} cut clusters, {crossed_cut} crossings of their cut triangles"
                ),
                "outside" => assert!(cut == 0 && sb.bvh_clusters() == 0),
                // The plane of the triangle under the eye passes through it.
                _ => assert!(!sb.uses(1), "{case}: cluster 1 binned"),
            }
        }
    }
}
