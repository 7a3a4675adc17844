//! Lost-ray recovery: where an element has no exit for the ray (or was revisited without
//! progress), the march goes on in a face neighbour, or a neighbour's neighbour, that the ray
//! crosses at that t by the exact tests.

use crate::cluster::{Elem, ElemState, MarchCluster};
use crate::exit::split_slots;
use crate::ray::RayFrame;
use shellmarch_topology::pack;

impl<'a> MarchCluster<'a> {
    /// Lost-ray recovery: `e` has no exit for the ray at `t0` (or was revisited without
    /// progress). Among its face neighbours, then theirs (two rings), skipping `avoid` (the
    /// mailbox: recently visited elements), the first that the ray crosses at `t0`
    /// ([`MarchCluster::crosses_at`]), with the face it enters through.
    #[cold]
    #[inline(never)]
    pub(crate) fn recover(
        &self,
        ray: &RayFrame,
        e: &Elem,
        t0: f64,
        avoid: &[u32],
    ) -> Option<(ElemState, usize)> {
        let here = pack(e.t, e.i as u32);
        let nf = e.t.num_faces();
        let mut ring1: [Option<ElemState>; 6] = [None; 6];
        for (f, r) in ring1.iter_mut().enumerate().take(nf) {
            let Ok(Some((n1, _))) = self.step(e, f) else {
                continue;
            };
            *r = Some(n1);
            if n1.rec == here || avoid.contains(&n1.rec) {
                continue;
            }
            let e1 = self.load(ray, &n1);
            if let Some(en) = self.crosses_at(&e1, t0) {
                return Some((n1, en));
            }
        }
        for n1 in ring1.iter().flatten() {
            let e1 = self.load(ray, n1);
            for f in 0..e1.t.num_faces() {
                let Ok(Some((n2, _))) = self.step(&e1, f) else {
                    continue;
                };
                if n2.rec == here || avoid.contains(&n2.rec) {
                    continue;
                }
                let e2 = self.load(ray, &n2);
                if let Some(en) = self.crosses_at(&e2, t0) {
                    return Some((n2, en));
                }
            }
        }
        None
    }

    /// Does the ray cross `e` at `t0`: an entry face by the exact test (reversed triangles) at
    /// or before `t0` (within slack), and an exit by the exact test at or after `t0 − tol`
    /// (no nudges)? Returns the entry face (the latest one).
    pub(crate) fn crosses_at(&self, e: &Elem, t0: f64) -> Option<usize> {
        let tol = 1e-12 * (t0.abs() + 1.0) + e.tol_abs;
        let t_max = t0 + 64.0 * tol;
        let mut best: Option<(usize, f64)> = None;
        for (f, fv) in e.t.faces().iter().enumerate() {
            let mut consider = |tri: [usize; 3]| {
                // Reversed: passes the exit test where the ray comes in.
                if let Some((t, _, _)) = self.exit_tri(e, tri[0], tri[2], tri[1]) {
                    if t <= t_max && best.is_none_or(|b| t > b.1) {
                        best = Some((f, t));
                    }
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
                for tri in split_slots(slots, &e.ids, self.global_ids) {
                    consider(tri);
                }
            }
        }
        let (en, _) = best?;
        self.exit_face_hit(e, en, t0, true)?;
        Some(en)
    }
}
