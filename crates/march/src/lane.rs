//! Lanes: a segment's march as a resumable state ([`MarchLane`]), its steps on the general path
//! (every element type, the mailbox, recovery, integration), the hand-over to and from the tet
//! walk, and the one-call marches built on it ([`MarchCluster::march`] and friends).

use crate::cluster::{Elem, ElemState, MarchCluster};
use crate::optics::Accum;
use crate::params::{MarchParams, Mode, SegmentResult};
use crate::ray::RayFrame;
use crate::tet::{TetWalk, FRESH, NO_SRC, TET_TRI};
use crate::NO_FACE;
use shellmarch_mesh::{Association, ElemType, FACE_NONE};
use shellmarch_topology::unpack;

/// Elements remembered per lane to break cycles ([`MarchCluster::lane_step`]).
pub const MAILBOX: usize = 4;

/// One segment's march in progress (see [`MarchCluster::lane`]).
#[derive(Clone)]
pub struct MarchLane {
    pub(crate) ray: RayFrame,
    pub(crate) st: ElemState,
    pub(crate) entry: usize,
    pub(crate) t0: f64,
    pub(crate) acc: Accum,
    pub(crate) value: f64,
    pub(crate) steps: u32,
    pub(crate) lost: bool,
    pub(crate) nudges: u32,
    pub(crate) recovered: u32,
    /// Mailbox: the last [`MAILBOX`] elements visited and the t each was entered at.
    pub(crate) mbox: [u32; MAILBOX],
    pub(crate) mbox_t: [f64; MAILBOX],
    pub(crate) mpos: usize,
    pub(crate) scalars: bool,
    pub(crate) s_in: Option<f64>,
    /// `Volume`: the index k of the next sample t_k = k·dt not yet taken (NaN before the first
    /// element): the sample grid is walked once per segment, no `ceil` per element.
    pub(crate) k_next: f64,
    /// `Volume`'s dt when the tet fast path applies (a point field), else 0.
    pub(crate) dt: f64,
    /// The cluster's [`SampleTable`] fits this march (its transfer function and dt).
    pub(crate) table: bool,
    /// Two element buffers, alternating: the current element and the one before it.
    pub(crate) bufs: [Elem; 2],
    pub(crate) cur: usize,
    pub(crate) have_prev: bool,
    /// Where the current tet's slots come from in the previous element ([`FRESH`], [`NO_SRC`]).
    pub(crate) src: [u8; 4],
    /// The current element is a tet held in `tet` (the fast path's state, [`MarchCluster::tet_step`]).
    pub(crate) tet_on: bool,
    pub(crate) tet: TetWalk,
    /// `bufs[cur]` already holds the current element (handed over by the fast path).
    pub(crate) loaded: bool,
    pub(crate) fast_steps: u32,
    pub(crate) done: bool,
}

impl MarchLane {
    /// Whether the march has finished.
    pub fn is_done(&self) -> bool {
        self.done
    }
    /// Elements this lane marched on the tet fast path ([`MarchCluster::lane_step`]).
    pub fn fast_steps(&self) -> u32 {
        self.fast_steps
    }
    /// Turns the tet fast path off for this lane (tests: the general path must give the same
    /// bits).
    pub fn general_only(mut self) -> MarchLane {
        self.dt = 0.0;
        self.tet_on = false;
        self
    }
}

impl<'a> MarchCluster<'a> {
    /// Like [`MarchCluster::march`] for a segment that starts at the ray origin inside element
    /// `st` (from [`MarchCluster::locate_origin`]): no entry face, t from 0.
    pub fn march_from_origin(
        &self,
        ray: &RayFrame,
        st: &ElemState,
        prm: &MarchParams,
    ) -> SegmentResult {
        self.march_state(ray, *st, NO_FACE, 0.0, prm)
    }

    /// Marches a segment that enters the cluster through shell triangle `tri` at `t_in`: the
    /// element behind it is reconstructed from its compact record and the whole shell face.
    pub fn march_shell(
        &self,
        ray: &RayFrame,
        tri: usize,
        t_in: f64,
        prm: &MarchParams,
    ) -> SegmentResult {
        match self.shell_entry(tri) {
            Some((st, face)) => self.march_state(ray, st, face, t_in, prm),
            None => lost_at(t_in),
        }
    }

    /// Marches one segment that enters element `rec` (packed) through face `entry_face` at
    /// `t_in`, whose vertex ids are `entry_ids` (any rotation or direction); the element is
    /// reconstructed from its compact record and those ids. The caller supplies the ray.
    pub fn march(
        &self,
        ray: &RayFrame,
        rec: u32,
        entry_face: usize,
        entry_ids: &[u32],
        t_in: f64,
        prm: &MarchParams,
    ) -> SegmentResult {
        let (t, i) = unpack(rec);
        match self.reconstruct(t, i as usize, entry_ids) {
            Some(st)
                if entry_face < t.num_faces() && st.find_face(entry_ids) == Some(entry_face) =>
            {
                self.march_state(ray, st, entry_face, t_in, prm)
            }
            _ => lost_at(t_in),
        }
    }

    /// Marches from a known march state entered through `entry_face` ([`NO_FACE`]: from the
    /// ray origin inside it).
    pub fn march_state(
        &self,
        ray: &RayFrame,
        start: ElemState,
        entry_face: usize,
        t_in: f64,
        prm: &MarchParams,
    ) -> SegmentResult {
        // No visitor: `lane_advance_one`, which skips rebuilding each tet of the fast path in
        // VTK order for the visitor (the same results).
        let mut lane = self.lane(ray, start, entry_face, t_in, prm);
        while self.lane_advance_one(&mut lane, prm) {}
        self.lane_result(&lane, prm)
    }

    /// [`MarchCluster::march_state`] calling `visit` with the march state of every element
    /// visited, in order (tests compare the reconstructed ids with the original elements).
    pub fn march_visit(
        &self,
        ray: &RayFrame,
        start: ElemState,
        entry_face: usize,
        t_in: f64,
        prm: &MarchParams,
        mut visit: impl FnMut(&ElemState),
    ) -> SegmentResult {
        let mut lane = self.lane(ray, start, entry_face, t_in, prm);
        while self.lane_step(&mut lane, prm, &mut visit) {}
        self.lane_result(&lane, prm)
    }

    /// A segment's march as a resumable state ([`MarchLane`]): the caller advances several
    /// lanes (rays) in turn, so the dependent loads of one ray's step overlap with another's.
    /// Each lane computes exactly what [`MarchCluster::march_state`] computes.
    pub fn lane(
        &self,
        ray: &RayFrame,
        start: ElemState,
        entry_face: usize,
        t_in: f64,
        prm: &MarchParams,
    ) -> MarchLane {
        let blank = Elem {
            t: ElemType::Tet,
            i: 0,
            n: 0,
            ids: [0; 8],
            p: [[0.0; 3]; 8],
            sv: [0.0; 4],
            has_sv: false,
            tol_abs: 0.0,
        };
        self.prefetch_elem(&start);
        MarchLane {
            ray: *ray,
            st: start,
            entry: entry_face,
            t0: t_in,
            acc: Accum::new(),
            value: 0.0,
            steps: 0,
            lost: false,
            nudges: 0,
            recovered: 0,
            mbox: [FACE_NONE; MAILBOX],
            mbox_t: [0.0; MAILBOX],
            mpos: 0,
            // Tets with a point field: the field is linear in the element, so the march carries
            // the value where the ray crosses the face into the next element (interpolated on
            // that face from the exit triangle's barycentrics) instead of inverse-mapping both
            // chord ends.
            scalars: matches!(prm.mode, Mode::Volume { .. } | Mode::Exact)
                && self.association == Association::Point,
            s_in: None,
            k_next: f64::NAN,
            dt: match prm.mode {
                Mode::Volume { dt } if self.association == Association::Point && dt > 0.0 => dt,
                _ => 0.0,
            },
            table: match (prm.mode, self.sample_table) {
                (Mode::Volume { dt }, Some(t)) => t.matches(&prm.tf, dt / prm.tf.unit_distance),
                _ => false,
            },
            bufs: [blank, blank],
            cur: 0,
            have_prev: false,
            src: [NO_SRC; 4],
            tet_on: false,
            tet: TetWalk {
                q: [[0.0; 4]; 3],
                id: [0; 3],
                e: [0.0; 3],
                i: 0,
            },
            loaded: false,
            fast_steps: 0,
            done: false,
        }
    }

    /// The lane of a segment entering through shell triangle `tri` at `t_in`
    /// ([`MarchCluster::march_shell`] as a lane).
    pub fn lane_shell(
        &self,
        ray: &RayFrame,
        tri: usize,
        t_in: f64,
        prm: &MarchParams,
    ) -> Option<MarchLane> {
        let (st, face) = self.shell_entry(tri)?;
        Some(self.lane(ray, st, face, t_in, prm))
    }

    /// One element of `lane`'s march; `false` once the lane is finished (then
    /// [`MarchCluster::lane_result`] gives its segment result). `visit` sees the march state
    /// of the element about to be crossed (rebuilt in VTK order on the tet fast path, so
    /// [`MarchCluster::lane_advance_one`] is the renderer's cheaper call).
    #[inline(always)]
    pub fn lane_step(
        &self,
        lane: &mut MarchLane,
        prm: &MarchParams,
        visit: &mut impl FnMut(&ElemState),
    ) -> bool {
        self.lane_step_impl::<true>(lane, prm, visit)
    }

    /// [`MarchCluster::lane_step`] with no visitor (the same results).
    #[inline(always)]
    pub fn lane_advance_one(&self, lane: &mut MarchLane, prm: &MarchParams) -> bool {
        self.lane_step_impl::<false>(lane, prm, &mut |_| {})
    }

    #[inline(always)]
    pub(crate) fn lane_step_impl<const VISIT: bool>(
        &self,
        lane: &mut MarchLane,
        prm: &MarchParams,
        visit: &mut impl FnMut(&ElemState),
    ) -> bool {
        if lane.done {
            return false;
        }
        if lane.steps >= prm.max_steps {
            lane.lost = true;
            lane.done = true;
            return false;
        }
        lane.steps += 1;
        if VISIT && lane.tet_on {
            if let Some((_, entry, st)) = self.tet_export(lane) {
                lane.st = st;
                lane.entry = entry;
            }
        }
        visit(&lane.st);
        if lane.tet_on {
            if let Some(go) = self.tet_step(lane, prm) {
                return go;
            }
            // Not for the fast path: the general path takes this element over.
            if !self.tet_handover(lane) {
                return false;
            }
        }
        self.general_step(lane, prm)
    }

    /// One element of the general path (every type; the tet fast path's fallback). Out of
    /// line: it runs for a few per cent of the steps, and keeping it out of the walk's loop
    /// keeps that loop small.
    #[inline(never)]
    pub(crate) fn general_step(&self, lane: &mut MarchLane, prm: &MarchParams) -> bool {
        let ray = &lane.ray;
        let (b0, b1) = lane.bufs.split_at_mut(1);
        let (e, p) = if lane.cur == 0 {
            (&mut b0[0], &b1[0])
        } else {
            (&mut b1[0], &b0[0])
        };
        if lane.loaded {
            // Already in place (handed over by the tet fast path).
            lane.loaded = false;
        } else if lane.have_prev {
            self.load_after(ray, &lane.st, p, e, lane.scalars, lane.src);
        } else {
            *e = self.load_sv(ray, &lane.st, lane.scalars);
        }
        let e = &*e;
        let t0 = lane.t0;
        // Mailbox: an element revisited within the last MAILBOX steps with no progress along
        // the ray since (a cycle from inconsistent winding or round-off nudges) is treated as
        // lost here and recovered. A revisit with progress (a warped quad face left through its
        // other half) is a real one.
        let rec = lane.st.rec;
        let mut cycle = false;
        for k in 0..MAILBOX {
            cycle |= (lane.mbox[k] == rec) & (t0 <= lane.mbox_t[k]);
        }
        lane.mbox[lane.mpos] = rec;
        lane.mbox_t[lane.mpos] = t0;
        lane.mpos = (lane.mpos + 1) % MAILBOX;
        let hit = if cycle {
            None
        } else {
            self.exit_face_hit(e, lane.entry, t0, false)
        };
        let Some(hit) = hit else {
            // No exit at all: go on in a neighbour (two rings) that the ray crosses at t0.
            if let Some((st, en)) = self.recover(ray, e, t0, &lane.mbox) {
                lane.recovered += 1;
                lane.st = st;
                lane.entry = en;
                lane.have_prev = false;
                return true;
            }
            lane.lost = true;
            lane.done = true;
            return false;
        };
        lane.nudges += hit.nudge as u32;
        let (f, t1) = (hit.f, hit.t.max(t0));
        let ends = if lane.scalars && e.t == ElemType::Tet {
            let sa = match lane.s_in {
                Some(s) => s,
                None => self.scalar_at_point(e, ray.at(t0)),
            };
            let sb = match self.scalar_on_exit(e, &hit) {
                Some(s) => s,
                None => self.scalar_at_point(e, ray.at(t1)),
            };
            Some((sa, sb))
        } else {
            None
        };
        lane.s_in = ends.map(|x| x.1);
        self.integrate(
            ray,
            e,
            t0,
            t1,
            ends,
            prm,
            &mut lane.acc,
            &mut lane.value,
            &mut lane.k_next,
            lane.table,
        );
        lane.t0 = t1;
        if lane.acc.opacity() >= prm.early_termination {
            lane.done = true;
            return false;
        }
        self.lane_advance(lane, f)
    }

    /// The end of a lane step: on to the neighbour across face `f` of the current element.
    #[inline(always)]
    pub(crate) fn lane_advance(&self, lane: &mut MarchLane, f: usize) -> bool {
        let e = &lane.bufs[lane.cur];
        match self.step_src(e, f) {
            Ok(Some((next, nf, src))) => {
                if lane.dt > 0.0 && src[0] != NO_SRC && nf < 4 {
                    // A tet next, in `volume` mode with a point field: the fast path's state,
                    // its entry face counter-clockwise as the ray sees it.
                    let tri = TET_TRI[nf];
                    let mut q = [[0.0; 4]; 3];
                    let mut id = [0; 3];
                    for (j, &k) in tri.iter().enumerate() {
                        let vid = next.ids[k];
                        let sj = src[k] as usize & 7;
                        let pk = if src[k] == FRESH {
                            lane.ray.project(self.positions[vid as usize])
                        } else {
                            e.p[sj]
                        };
                        let sk = if src[k] != FRESH && e.has_sv {
                            e.sv[sj & 3]
                        } else {
                            self.scalar[vid as usize]
                        };
                        q[j] = [pk[0], pk[1], pk[2], sk];
                        id[j] = vid;
                    }
                    let ed = |a: [f64; 4], b: [f64; 4]| a[0] * b[1] - a[1] * b[0];
                    let ev = [ed(q[0], q[1]), ed(q[1], q[2]), ed(q[2], q[0])];
                    let finite = q.iter().all(|x| x[2].is_finite());
                    let walk = if !finite {
                        None
                    } else if ev.iter().all(|&x| x > 0.0) {
                        Some(TetWalk {
                            q,
                            id,
                            e: ev,
                            i: next.rec >> 2,
                        })
                    } else if ev.iter().all(|&x| x < 0.0) {
                        // Clockwise: slots 1 and 2 swapped; E(a, b) = −E(b, a) exactly.
                        Some(TetWalk {
                            q: [q[0], q[2], q[1]],
                            id: [id[0], id[2], id[1]],
                            e: [-ev[2], -ev[1], -ev[0]],
                            i: next.rec >> 2,
                        })
                    } else {
                        // On an edge or a vertex of the entry face: the general path.
                        None
                    };
                    if let Some(w) = walk {
                        lane.tet = w;
                        lane.tet_on = true;
                    }
                }
                if !lane.tet_on {
                    self.prefetch_elem(&next);
                }
                lane.st = next;
                lane.entry = nf;
                lane.src = src;
                lane.cur ^= 1;
                lane.have_prev = true;
                true
            }
            Ok(None) => {
                lane.done = true;
                false
            }
            Err(()) => {
                lane.lost = true;
                lane.done = true;
                false
            }
        }
    }

    /// The segment result of a finished lane.
    pub fn lane_result(&self, lane: &MarchLane, prm: &MarchParams) -> SegmentResult {
        let v = lane.value;
        let rgba = match prm.mode {
            Mode::PathLength | Mode::ElementCount => [v, v, v, 0.0],
            _ => lane.acc.rgba(),
        };
        SegmentResult {
            rgba,
            t_out: lane.t0,
            steps: lane.steps,
            lost: lane.lost,
            nudges: lane.nudges,
            recovered: lane.recovered,
        }
    }
}

pub(crate) fn lost_at(t: f64) -> SegmentResult {
    SegmentResult {
        rgba: [0.0; 4],
        t_out: t,
        steps: 0,
        lost: true,
        nudges: 0,
        recovered: 0,
    }
}
