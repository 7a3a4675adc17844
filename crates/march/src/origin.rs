//! Origin location: the element that holds the ray origin (an eye inside the cluster), found by
//! walking backwards from the shell face where the ray leaves, and the kernel test that lets a
//! frame find it once per cluster.

use crate::cluster::{ElemState, MarchCluster};
use crate::exit::split_slots;
use crate::lane::MAILBOX;
use crate::ray::RayFrame;
use shellmarch_mesh::FACE_NONE;

impl<'a> MarchCluster<'a> {
    /// Finds the element that contains the ray origin (the eye inside the cluster), walking
    /// backwards from the shell face where the ray leaves: the reversed ray enters through that
    /// face and is marched until it passes the origin. Returns the element's march state, or
    /// `None` when the walk leaves the cluster first (the origin is in a hole of this cluster)
    /// or gets lost. `exit_tri` is the shell triangle where the ray leaves, `t_exit` its t.
    pub fn locate_origin(
        &self,
        ray: &RayFrame,
        exit_tri: usize,
        t_exit: f64,
        max_steps: u32,
    ) -> Option<ElemState> {
        let (st, face) = self.shell_entry(exit_tri)?;
        self.locate_origin_from(ray, st, face, t_exit, max_steps)
    }

    /// Whether `p` lies strictly inside every face plane of element `st` (quads split by the
    /// global-id rule), each by more than `1e-9` of the element's size: then `p` is in the
    /// element's kernel, so every ray from `p` starts in it and [`MarchCluster::locate_origin`]
    /// would find it for any direction (in a conforming mesh). Frames locate the eye's element
    /// once per cluster with it instead of once per ray.
    pub fn strictly_contains(&self, st: &ElemState, p: [f64; 3]) -> bool {
        let t = st.elem_type();
        let n = t.num_vertices();
        let mut q = [[0.0; 3]; 8];
        for (qk, &id) in q.iter_mut().zip(&st.ids[..n]) {
            let Some(&x) = self.positions.get(id as usize) else {
                return false;
            };
            *qk = [x[0] - p[0], x[1] - p[1], x[2] - p[2]];
        }
        let h = q[1..n]
            .iter()
            .flat_map(|qk| (0..3).map(move |j| (qk[j] - q[0][j]).abs()))
            .fold(0.0f64, f64::max);
        // Outward (counter-clockwise from outside) triangle (a, b, c): p is inside its plane
        // when det(a − p, b − p, c − p) > 0, here by more than 1e-9·h³.
        let inside = |a: usize, b: usize, c: usize| {
            let (a, b, c) = (q[a], q[b], q[c]);
            let det = a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                + a[2] * (b[0] * c[1] - b[1] * c[0]);
            det > 1e-9 * h * h * h
        };
        t.faces().iter().all(|fv| {
            if fv.len() == 3 {
                inside(fv[0] as usize, fv[1] as usize, fv[2] as usize)
            } else {
                let slots = [
                    fv[0] as usize,
                    fv[1] as usize,
                    fv[2] as usize,
                    fv[3] as usize,
                ];
                split_slots(slots, &st.ids, self.global_ids)
                    .iter()
                    .all(|tri| inside(tri[0], tri[1], tri[2]))
            }
        })
    }

    /// [`MarchCluster::locate_origin`] from a shell exit named by its element's state (e.g.
    /// reconstructed from [`ShellFaces`]) and face.
    pub fn locate_origin_from(
        &self,
        ray: &RayFrame,
        exit: ElemState,
        exit_face: usize,
        t_exit: f64,
        max_steps: u32,
    ) -> Option<ElemState> {
        let back = RayFrame::new(ray.o, [-ray.d[0], -ray.d[1], -ray.d[2]]);
        let mut st = exit;
        let mut entry = exit_face;
        // On the reversed ray the exit point is at s = −t_exit; the origin at s = 0.
        let mut s0 = -t_exit;
        // The march's mailbox and recovery (see `lane_step`), on the reversed ray.
        let mut mbox = [FACE_NONE; MAILBOX];
        let mut mbox_t = [0.0; MAILBOX];
        for step in 0..max_steps as usize {
            let e = self.load(&back, &st);
            let cycle = (0..MAILBOX).any(|k| mbox[k] == st.rec && s0 <= mbox_t[k]);
            mbox[step % MAILBOX] = st.rec;
            mbox_t[step % MAILBOX] = s0;
            let hit = if cycle {
                None
            } else {
                self.exit_face(&e, entry, s0)
            };
            let Some((f, s1, _)) = hit else {
                let (next, nf) = self.recover(&back, &e, s0, &mbox)?;
                st = next;
                entry = nf;
                continue;
            };
            if s1 >= 0.0 {
                return Some(st);
            }
            s0 = s1.max(s0);
            match self.step(&e, f).ok()? {
                Some((next, nf)) => {
                    st = next;
                    entry = nf;
                }
                // Leaving the cluster within rounding of the origin (an eye on a shell face,
                // e.g. on the wall of a flat element at large coordinates): the origin is here.
                None if s1 >= -(1e-12 * (s1.abs() + 1.0) + back.tol_abs()) => return Some(st),
                None => return None,
            }
        }
        None
    }
}
