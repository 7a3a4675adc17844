//! Exit selection: the face through which the ray leaves an element, by the exact 2D edge
//! tests in the ray-centric frame (a tet's six edge functions at once), with the tolerance
//! behind the entry t and the nudge rule.

use crate::cluster::{Elem, MarchCluster};
use crate::tet::{tet_face_t, TET_TRI, TET_W};
use shellmarch_mesh::{edge_pos, split_quad, ElemType};

/// The exit found by [`MarchCluster::exit_face_hit`]: face, t, and the exit triangle's slots with
/// their (unnormalised) barycentric weights `w` (sum `ws`; `ws <= 0` for a grazing exit).
#[derive(Clone, Copy)]
pub(crate) struct ExitHit {
    pub(crate) f: usize,
    pub(crate) t: f64,
    pub(crate) tri: [usize; 3],
    pub(crate) w: [f64; 3],
    pub(crate) ws: f64,
    /// Taken although behind `t_in − tol` (no exit ahead; its t is rounding): a "nudge".
    pub(crate) nudge: bool,
}

/// The exit choice among an element's candidate faces: the nearest exit at or past `t_in − tol`,
/// else (unless `strict`) the latest one behind it, taken as a nudge.
#[derive(Default)]
pub(crate) struct ExitPick {
    pub(crate) best: Option<ExitHit>,
    pub(crate) back: Option<ExitHit>,
}

impl ExitPick {
    #[inline]
    pub(crate) fn offer(&mut self, h: ExitHit, t_in: f64, tol: f64) {
        if h.t >= t_in - tol {
            if self.best.is_none_or(|b| h.t < b.t) {
                self.best = Some(h);
            }
        } else if self.back.is_none_or(|b| h.t > b.t) {
            self.back = Some(ExitHit { nudge: true, ..h });
        }
    }

    /// The pick when `h` is the only candidate (what `offer` then `finish` give, without the
    /// two slots): ahead of `t_in − tol` it is the exit, else a nudge unless `strict`.
    #[inline]
    pub(crate) fn only(h: ExitHit, t_in: f64, tol: f64, strict: bool) -> Option<ExitHit> {
        let ahead = h.t >= t_in - tol;
        (ahead || !strict).then_some(ExitHit { nudge: !ahead, ..h })
    }

    #[inline]
    pub(crate) fn finish(self, strict: bool) -> Option<ExitHit> {
        if self.best.is_none() && !strict {
            return self.back;
        }
        self.best
    }
}

impl<'a> MarchCluster<'a> {
    /// Positive side of directed edge a→b, see [`edge_pos`] (global ids read only on a tie).
    #[inline]
    pub(crate) fn pos(&self, e: &Elem, a: usize, b: usize) -> bool {
        let (pa, pb) = (e.p[a], e.p[b]);
        let ev = pa[0] * pb[1] - pa[1] * pb[0];
        if ev != 0.0 {
            return ev > 0.0;
        }
        let g = self.global_ids;
        edge_pos(pa, pb, g[e.ids[a] as usize], g[e.ids[b] as usize])
    }

    /// Does the ray leave through triangle (a,b,c) (slots, CCW from outside)? Returns its t and
    /// barycentric weights.
    #[inline]
    pub(crate) fn exit_tri(
        &self,
        e: &Elem,
        a: usize,
        b: usize,
        c: usize,
    ) -> Option<(f64, [f64; 3], f64)> {
        if !(self.pos(e, a, b) && self.pos(e, b, c) && self.pos(e, c, a)) {
            return None;
        }
        let ed = |x: usize, y: usize| e.p[x][0] * e.p[y][1] - e.p[x][1] * e.p[y][0];
        let (wa, wb, wc) = (ed(b, c), ed(c, a), ed(a, b));
        let s = wa + wb + wc;
        let t = if s > 0.0 {
            // Clamped to the face's depth range: the weights are positive, so t is a convex
            // combination of the vertices' z, and anything outside is rounding.
            let (za, zb, zc) = (e.p[a][2], e.p[b][2], e.p[c][2]);
            ((wa * za + wb * zb + wc * zc) / s)
                .max(za.min(zb).min(zc))
                .min(za.max(zb).max(zc))
        } else {
            // Ray in the face's plane (grazing): leave at the face's farthest point.
            e.p[a][2].max(e.p[b][2]).max(e.p[c][2])
        };
        Some((t, [wa, wb, wc], s))
    }

    /// The exit face (VTK face index) and t, ignoring `entry`; the nearest one past `t_in`.
    pub(crate) fn exit_face(
        &self,
        e: &Elem,
        entry: usize,
        t_in: f64,
    ) -> Option<(usize, f64, bool)> {
        self.exit_face_hit(e, entry, t_in, false)
            .map(|h| (h.f, h.t, h.nudge))
    }

    /// [`MarchCluster::exit_face`] with the exit triangle and its barycentric weights.
    ///
    /// The tolerance behind `t_in` is relative to t and absolute in the coordinates' magnitude
    /// (`Elem::tol_abs`). When no exit lies ahead but the exact test passes a face behind
    /// `t_in − tol` (a flat or round-off-folded element, a face nearly containing the ray), the
    /// latest such face is taken with `nudge` set (the march clamps t to `t_in`), unless
    /// `strict` (recovery probes).
    #[inline]
    pub(crate) fn exit_face_hit(
        &self,
        e: &Elem,
        entry: usize,
        t_in: f64,
        strict: bool,
    ) -> Option<ExitHit> {
        let tol = 1e-12 * (t_in.abs() + 1.0) + e.tol_abs;
        if e.t == ElemType::Tet {
            if let Some(h) = self.exit_tet(e, entry, t_in, tol, strict) {
                return h;
            }
        } else if let Some(h) = self.exit_poly(e, entry, t_in, tol, strict) {
            return h;
        }
        self.exit_general(e, entry, t_in, tol, strict)
    }

    /// The general exit loop of [`MarchCluster::exit_face_hit`]: every face triangle by
    /// [`MarchCluster::exit_tri`], with the tie rule.
    pub(crate) fn exit_general(
        &self,
        e: &Elem,
        entry: usize,
        t_in: f64,
        tol: f64,
        strict: bool,
    ) -> Option<ExitHit> {
        let mut pick = ExitPick::default();
        let g = self.global_ids;
        for (f, fv) in e.t.faces().iter().enumerate() {
            // The entry triangle can never pass the exit test (it is seen clockwise), so the
            // entry face is skipped only as a shortcut, and only when it is a triangle: a warped
            // quad split into two triangles can fold so that the ray leaves through the other
            // half of the face it came in by.
            if f == entry && fv.len() == 3 {
                continue;
            }
            let mut consider = |tri: [usize; 3]| {
                if let Some((t, w, ws)) = self.exit_tri(e, tri[0], tri[1], tri[2]) {
                    let h = ExitHit {
                        f,
                        t,
                        tri,
                        w,
                        ws,
                        nudge: false,
                    };
                    pick.offer(h, t_in, tol);
                }
            };
            if fv.len() == 3 {
                consider([fv[0] as usize, fv[1] as usize, fv[2] as usize]);
            } else {
                let slots = [
                    fv[0] as usize,
                    fv[1] as usize,
                    fv[2] as usize,
                    fv[3] as usize,
                ];
                for tri in split_slots(slots, &e.ids, g) {
                    consider(tri);
                }
            }
        }
        pick.finish(strict)
    }

    /// [`MarchCluster::exit_face_hit`] for a tet, from its six edge functions computed once and
    /// tested without branching per edge. `E(b, a) = −E(a, b)` exactly, so each face's three
    /// directed edges and barycentric weights are bitwise those of [`MarchCluster::exit_tri`].
    /// Returns `None` (decide with the general path) when an edge function is exactly zero: the
    /// symbolic-perturbation tie rule lives there.
    #[inline]
    pub(crate) fn exit_tet(
        &self,
        e: &Elem,
        entry: usize,
        t_in: f64,
        tol: f64,
        strict: bool,
    ) -> Option<Option<ExitHit>> {
        let p = &e.p;
        let ed = |a: usize, b: usize| p[a][0] * p[b][1] - p[a][1] * p[b][0];
        let (e01, e02, e03) = (ed(0, 1), ed(0, 2), ed(0, 3));
        let (e12, e13, e23) = (ed(1, 2), ed(1, 3), ed(2, 3));
        if (e01 == 0.0) | (e02 == 0.0) | (e03 == 0.0) | (e12 == 0.0) | (e13 == 0.0) | (e23 == 0.0) {
            return None;
        }
        // Which faces pass, from the edge functions' sign bits (bit k of `ps`/`ng`: edge k of
        // e01, e02, e03, e12, e13, e23 is > 0 / < 0; NaN is neither, so it passes nothing).
        // Face f (VTK order, counter-clockwise from outside) has the weights
        // (E(b,c), E(c,a), E(a,b)) of `TET_W[f]` (indices into `ew`: the six edge functions, then
        // their negations); it passes when all three are > 0.
        let ev = [e01, e02, e03, e12, e13, e23];
        let (mut ps, mut ng) = (0u32, 0u32);
        for (k, &x) in ev.iter().enumerate() {
            ps |= ((x > 0.0) as u32) << k;
            ng |= ((x < 0.0) as u32) << k;
        }
        let pass = |w: [u8; 3]| {
            let bit = |i: u8| {
                if i < 6 {
                    ps >> i
                } else {
                    ng >> (i - 6)
                }
            };
            bit(w[0]) & bit(w[1]) & bit(w[2]) & 1
        };
        let skip = if entry < 4 { 1u32 << entry } else { 0 };
        let mask =
            (pass(TET_W[0]) | pass(TET_W[1]) << 1 | pass(TET_W[2]) << 2 | pass(TET_W[3]) << 3)
                & !skip;
        let ew = [
            e01, e02, e03, e12, e13, e23, -e01, -e02, -e03, -e12, -e13, -e23,
        ];
        let weights = |f: usize| {
            let wi = TET_W[f];
            [
                ew[wi[0] as usize % 12],
                ew[wi[1] as usize % 12],
                ew[wi[2] as usize % 12],
            ]
        };
        if mask.count_ones() == 1 {
            // The usual case: one exit face; the loop below would pick it (or none).
            let f = mask.trailing_zeros() as usize & 3;
            let tri = TET_TRI[f];
            let w = weights(f);
            let ws = w[0] + w[1] + w[2];
            let t = tet_face_t(p, tri, w, ws);
            let h = ExitHit {
                f,
                t,
                tri,
                w,
                ws,
                nudge: false,
            };
            return Some(ExitPick::only(h, t_in, tol, strict));
        }
        let faces: [([usize; 3], [f64; 3]); 4] = [0, 1, 2, 3].map(|f| (TET_TRI[f], weights(f)));
        let mut pick = ExitPick::default();
        for (f, (tri, w)) in faces.into_iter().enumerate() {
            if f == entry || !((w[0] > 0.0) & (w[1] > 0.0) & (w[2] > 0.0)) {
                continue;
            }
            let ws = w[0] + w[1] + w[2];
            let t = tet_face_t(p, tri, w, ws);
            let h = ExitHit {
                f,
                t,
                tri,
                w,
                ws,
                nudge: false,
            };
            pick.offer(h, t_in, tol);
        }
        Some(pick.finish(strict))
    }
}

impl<'a> MarchCluster<'a> {
    /// [`MarchCluster::exit_face_hit`] for a pyramid, wedge or hex without the tie rule: each
    /// quad face's split is its rotation from the slot of the smallest global id
    /// (`split_quad`'s rule, read from the element's own ids once: no id searches per face),
    /// each triangle's three edge functions are computed once and tested together, into a bit
    /// mask of the triangles that pass (no branch per triangle); where one passes, it is the
    /// exit (or none, strict and behind), as in `exit_tet`. Otherwise the passing triangles
    /// are offered in the general loop's order with bitwise its weights and t, so the pick is
    /// the general loop's. `None` (decide with the general path) when an edge
    /// function is exactly zero: the symbolic-perturbation tie rule lives there.
    #[inline]
    pub(crate) fn exit_poly(
        &self,
        e: &Elem,
        entry: usize,
        t_in: f64,
        tol: f64,
        strict: bool,
    ) -> Option<Option<ExitHit>> {
        let g = self.global_ids;
        let mut gv = [0u64; 8];
        for (gk, &id) in gv.iter_mut().zip(&e.ids[..e.n]) {
            *gk = *g.get(id as usize)?;
        }
        let p = &e.p;
        let ed = |x: usize, y: usize| p[x][0] * p[y][1] - p[x][1] * p[y][0];
        // Every candidate triangle (face order, a quad's two halves in split order) with its
        // weights, computed once; which pass is a bit mask (no branch per triangle).
        let mut tris = [([0usize; 3], 0usize); 12];
        let mut ws = [[0.0f64; 3]; 12];
        let (mut nt, mut pass, mut zero) = (0usize, 0u32, false);
        for (f, fv) in e.t.faces().iter().enumerate() {
            let mut add = |a: usize, b: usize, c: usize| {
                let (wc, wa, wb) = (ed(a, b), ed(b, c), ed(c, a));
                zero |= (wa == 0.0) | (wb == 0.0) | (wc == 0.0);
                pass |= (((wa > 0.0) & (wb > 0.0) & (wc > 0.0)) as u32) << nt;
                tris[nt] = ([a, b, c], f);
                ws[nt] = [wa, wb, wc];
                nt += 1;
            };
            if fv.len() == 3 {
                if f != entry {
                    add(fv[0] as usize, fv[1] as usize, fv[2] as usize);
                }
            } else {
                let s = [
                    fv[0] as usize,
                    fv[1] as usize,
                    fv[2] as usize,
                    fv[3] as usize,
                ];
                // `split_quad`: the first slot of the smallest id, strictly smaller wins.
                let mut k = 0;
                for j in 1..4 {
                    if gv[s[j]] < gv[s[k]] {
                        k = j;
                    }
                }
                let (a, b, c, d) = (s[k], s[(k + 1) & 3], s[(k + 2) & 3], s[(k + 3) & 3]);
                add(a, b, c);
                add(a, c, d);
            }
        }
        if zero {
            return None;
        }
        // A passing triangle's weights are all > 0, so their sum is too: `exit_tri`'s t.
        let hit = |j: usize| {
            let (tri, f) = tris[j];
            let w = ws[j];
            let s = w[0] + w[1] + w[2];
            ExitHit {
                f,
                t: tet_face_t(p, tri, w, s),
                tri,
                w,
                ws: s,
                nudge: false,
            }
        };
        if pass.count_ones() == 1 {
            // The usual case: one triangle passes; the pick below would take it (or none).
            return Some(ExitPick::only(
                hit(pass.trailing_zeros() as usize),
                t_in,
                tol,
                strict,
            ));
        }
        let mut pick = ExitPick::default();
        while pass != 0 {
            let j = pass.trailing_zeros() as usize;
            pass &= pass - 1;
            pick.offer(hit(j), t_in, tol);
        }
        Some(pick.finish(strict))
    }
}

/// Splits a quad face given by element slots with the shared diagonal rule, in slot space.
#[inline]
pub(crate) fn split_slots(s: [usize; 4], ids: &[u32; 8], gid: &[u64]) -> [[usize; 3]; 2] {
    let q = [ids[s[0]], ids[s[1]], ids[s[2]], ids[s[3]]];
    let tris = split_quad(q, gid);
    let slot = |v: u32| {
        s[q.iter()
            .position(|&x| x == v)
            .expect("split_quad returns the quad's vertices")]
    };
    [
        [slot(tris[0][0]), slot(tris[0][1]), slot(tris[0][2])],
        [slot(tris[1][0]), slot(tris[1][1]), slot(tris[1][2])],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use shellmarch_compact::Compacted;
    use shellmarch_mesh::Association;
    use shellmarch_topology::{Connectivity, Shell};

    /// `exit_poly` against the general loop on random pyramids, wedges and hexes in the ray
    /// frame — coordinates on a coarse grid so that exact zeros (ties) and folded, warped
    /// elements occur —, every entry face, t_in and strictness: wherever `exit_poly` decides, it
    /// decides bitwise what the general loop decides (elsewhere the general loop decides).
    #[test]
    fn exit_poly_is_the_general_loop() {
        let (compact, conn, shell) = (
            Compacted::default(),
            Connectivity::default(),
            Shell::default(),
        );
        let mut x = 0x2545_f491_4f6c_dd1du64;
        let mut rnd = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        let gids: Vec<u64> = (0..64).map(|_| rnd() % 1000).collect();
        // A grid of 5 values per axis around the ray (the origin of x, y) for half the
        // vertices (ties, exact sums); off the grid for the other half (rounded sums, so the
        // weights' and t's bits depend on the order of operations).
        let c = |r: u64| (r % 5) as f64 - 2.0;
        let coords: Vec<[f64; 3]> = (0..64)
            .map(|k| {
                let off = |r: u64| {
                    if k % 2 == 0 {
                        0.0
                    } else {
                        (r % 1_000_003) as f64 / 1_000_003.0 * 0.9
                    }
                };
                let (x, y, z) = (rnd(), rnd(), rnd());
                [
                    c(x) + off(x >> 20),
                    c(y) + off(y >> 20),
                    (z % 9) as f64 * 0.25 + off(z >> 20),
                ]
            })
            .collect();
        let positions = vec![[0.0; 3]; 64];
        let mc = MarchCluster::new(
            &positions,
            &gids,
            &compact,
            &conn,
            &shell,
            &[],
            Association::Point,
        );
        let (mut decided, mut declined, mut exits) = (0, 0, 0);
        for case in 0..30_000 {
            let t = [ElemType::Pyramid, ElemType::Wedge, ElemType::Hex][case % 3];
            let n = t.num_vertices();
            let mut ids = [0u32; 8];
            let mut p = [[0.0; 3]; 8];
            // A vertex's ray-frame coordinates depend on the vertex only (repeated ids, as
            // in a degenerate element, share them).
            for k in 0..n {
                ids[k] = (rnd() % 64) as u32;
                p[k] = coords[ids[k] as usize];
            }
            let e = Elem {
                t,
                i: 0,
                n,
                ids,
                p,
                sv: [0.0; 4],
                has_sv: false,
                tol_abs: 1e-13,
            };
            let entry = (rnd() % (t.num_faces() as u64 + 1)) as usize;
            let t_in = (rnd() % 5) as f64 * 0.25;
            let strict = rnd() % 2 == 0;
            let tol = 1e-12 * (t_in + 1.0) + e.tol_abs;
            let general = mc.exit_general(&e, entry, t_in, tol, strict);
            match mc.exit_poly(&e, entry, t_in, tol, strict) {
                Some(h) => {
                    decided += 1;
                    exits += h.is_some() as u32;
                    // The exit triangle by its vertex ids (with repeated ids, slots holding the
                    // same id are the same vertex).
                    let key = |h: Option<ExitHit>| {
                        h.map(|h| {
                            let tri = h.tri.map(|k| ids[k]);
                            (h.f, h.t.to_bits(), tri, h.w.map(f64::to_bits), h.nudge)
                        })
                    };
                    assert_eq!(key(h), key(general), "case {case}: {t:?} {ids:?} {p:?}");
                }
                None => declined += 1,
            }
        }
        // Both outcomes must have been exercised.
        assert!(
            decided > 3000 && declined > 3000 && exits > 1000,
            "{decided} {declined} {exits}"
        );
    }
}
