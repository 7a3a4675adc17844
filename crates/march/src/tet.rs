//! The tet walk (the CPU fast path of `volume` with a point field, see the crate doc) and the
//! tet tables it and the general path share: face slots, barycentric weight indices, the packed
//! per-order-tag rows, and the reconstruction of a tet neighbour from its XOR record.

use crate::cluster::{Elem, ElemState, MarchCluster};
use crate::integrate::sample_linear;
use crate::lane::{MarchLane, MAILBOX};
use crate::params::MarchParams;
use shellmarch_mesh::{ElemType, FACE_NONE};

/// The tet fast path's element in VTK order: per slot the ray-centric x, y, z and the field
/// value, the ids and the element index (what the general path's [`Elem`] is built from).
#[derive(Clone, Copy)]
pub(crate) struct TetFast {
    pub(crate) q: [[f64; 4]; 4],
    pub(crate) ids: [u32; 4],
    pub(crate) i: u32,
}

impl TetFast {
    /// The general path's element for this tet (the same values).
    pub(crate) fn elem(&self, tol_abs: f64) -> Elem {
        let mut p = [[0.0; 3]; 8];
        let mut sv = [0.0; 4];
        for k in 0..4 {
            p[k] = [self.q[k][0], self.q[k][1], self.q[k][2]];
            sv[k] = self.q[k][3];
        }
        let mut ids = [0; 8];
        ids[..4].copy_from_slice(&self.ids);
        Elem {
            t: ElemType::Tet,
            i: self.i as usize,
            n: 4,
            ids,
            p,
            sv,
            has_sv: true,
            tol_abs,
        }
    }
}

/// The tet fast path's state ([`MarchCluster::tet_step`]): the face through which the ray
/// entered tet `i`, as three slots in counter-clockwise order as the ray sees them, so that
/// the three edge functions `e = [E(q0,q1), E(q1,q2), E(q2,q0)]` are all > 0. The tet's
/// fourth vertex is `vx ⊕ id0 ⊕ id1 ⊕ id2` from its 4-byte XOR record; the exit face is the
/// entry face with one slot replaced by it, which keeps the counter-clockwise order — no
/// reconstruction of the VTK order, no permutation of slots per step.
#[derive(Clone, Copy)]
pub(crate) struct TetWalk {
    /// Per slot: ray-centric x, y, z and the field value.
    pub(crate) q: [[f64; 4]; 3],
    pub(crate) id: [u32; 3],
    pub(crate) e: [f64; 3],
    pub(crate) i: u32,
}

impl<'a> MarchCluster<'a> {
    /// One tet of a `volume` march with a point field, from the lane's [`TetWalk`] state: the
    /// bulk of every march. The tet's fourth vertex from its XOR record, three edge functions
    /// (the new vertex against the entry face's three), the exit face from their signs, the
    /// exit t and field value from the exit face's barycentrics, the samples, and the step to
    /// the neighbour across the exit face (looked up by the rank of the vertex it leaves
    /// behind, with the order tag). The decisions are the general path's (`exit_tet`'s
    /// one-face case: the same edge functions, exactly negated where the vertex order
    /// differs); the exit t and field value are the same weighted sums taken in another order
    /// (within a few ulps, `tests/fast_path.rs`). `None` before any state has changed when the
    /// general path must decide (a zero edge function — the tie rule —, no single exit face, an
    /// inverted tet, a mailbox cycle, a grazing exit, no field value carried in); the march
    /// then goes on in the general path from the same element ([`MarchCluster::tet_export`]).
    // `!(x > y)` on purpose: NaN goes to the general path.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    #[inline(always)]
    pub(crate) fn tet_step(&self, lane: &mut MarchLane, prm: &MarchParams) -> Option<bool> {
        let i = lane.tet.i as usize;
        let vx = self.compact.tets.get(i)?.vx;
        let order = *self.compact.order[0].get(i)? as usize;
        let [a, b, c] = lane.tet.id;
        let d = vx ^ a ^ b ^ c;
        let pw = *self.positions.get(d as usize)?;
        let sd = *self.scalar.get(d as usize)?;
        let row = *TET_WALK_ROW.get(order)?;
        let gt = |x: u32, y: u32| (x > y) as u32;
        let (ab, ac, ad) = (gt(a, b), gt(a, c), gt(a, d));
        let (bc, bd, cd) = (gt(b, c), gt(b, d), gt(c, d));
        // The slot order (a, b, c, d) is an even permutation of the VTK order exactly when
        // the tet is positively oriented as the ray sees it (the general path's exit faces are
        // then this walk's). Odd — an inverted tet — goes to the general path, as do repeated
        // ids (a corrupt record).
        if (ab ^ ac ^ ad ^ bc ^ bd ^ cd ^ row) & 1 != 0 || (d == a) | (d == b) | (d == c) {
            return None;
        }
        let rec = (i as u32) << 2;
        let t0 = lane.t0;
        let mut cycle = false;
        for k in 0..MAILBOX {
            cycle |= (lane.mbox[k] == rec) & (t0 <= lane.mbox_t[k]);
        }
        let sa = lane.s_in?;
        if cycle {
            return None;
        }
        let pd = lane.ray.project(pw);
        // E(q_j, d) = q_j.x·d.y − q_j.y·d.x: bitwise the general path's E of that edge, or
        // its exact negation.
        let q = &lane.tet.q;
        let ed = |j: usize| q[j][0] * pd[1] - q[j][1] * pd[0];
        let (c0, c1, c2) = (ed(0), ed(1), ed(2));
        let nz = |x: f64| (x > 0.0) | (x < 0.0);
        if !(nz(c0) & nz(c1) & nz(c2) & pd[2].is_finite()) {
            return None;
        }
        let (p0, p1, p2) = (c0 > 0.0, c1 > 0.0, c2 > 0.0);
        // The exit face (q0, q1, d), (d, q1, q2) or (q0, d, q2) contains the ray's point when
        // its edge functions are > 0; given the entry face's, at most one does. `s` is the slot
        // d takes, `ne` the exit face's edge functions in slot order, `r` the rank of the
        // vertex left behind among the four.
        let e = lane.tet.e;
        // Branch-free: which face it is varies from step to step at random (a branch on it is
        // mispredicted about once per step). Selections are sums of products with 0.0 / 1.0
        // (exact: every operand is finite and the unselected products are ±0), which the
        // compiler cannot turn back into branches.
        let (m2, m0, m1) = (!p0 & p1, !p1 & p2, p0 & !p2);
        if (m0 as u32 + m1 as u32 + m2 as u32) != 1 {
            return None;
        }
        let (f2, f0, f1) = (m2 as u8 as f64, m0 as u8 as f64, m1 as u8 as f64);
        let s = 2 * m2 as usize + m1 as usize;
        let ne = [
            f2 * e[0] - f0 * c1 + f1 * c0,
            f2 * c1 + f0 * e[1] - f1 * c2,
            -(f2 * c0) + f0 * c2 + f1 * e[2],
        ];
        let r = m2 as u32 * (2 + cd - ac - bc)
            + m0 as u32 * (ab + ac + ad)
            + m1 as u32 * (1 + bc + bd - ab);
        // Barycentric weight of slot j: the edge function of the opposite edge.
        let wt = [ne[1], ne[2], ne[0]];
        let ws = wt[0] + wt[1] + wt[2];
        if !(ws > 0.0) {
            return None;
        }
        // Committed: from here on this is the element's march. Slot s takes the new vertex
        // (the exit face is the next tet's entry face, still counter-clockwise).
        let q = lane.tet.q;
        // Slot j's z and field value after the replacement (the same sums of products).
        let fs = [f0, f1, f2];
        let pick = |j: usize, k: usize| (1.0 - fs[j]) * q[j][k] + fs[j] * [pd[2], sd][k - 2];
        let (za, zb, zc) = (pick(0, 2), pick(1, 2), pick(2, 2));
        let (sa0, sb0, sc0) = (pick(0, 3), pick(1, 3), pick(2, 3));
        let q_old = q[s];
        lane.tet.q[s] = [pd[0], pd[1], pd[2], sd];
        lane.tet.id[s] = d;
        lane.tet.e = ne;
        // `f64::min`/`max` for finite z (a NaN quotient yields the bound, as `max` does).
        let (mn, mx) = (
            |a: f64, b: f64| if a < b { a } else { b },
            |a: f64, b: f64| {
                if a > b {
                    a
                } else {
                    b
                }
            },
        );
        let t = mn(
            mx(
                (wt[0] * za + wt[1] * zb + wt[2] * zc) / ws,
                mn(mn(za, zb), zc),
            ),
            mx(mx(za, zb), zc),
        );
        let sb = (wt[0] * sa0 + wt[1] * sb0 + wt[2] * sc0) / ws;
        lane.fast_steps += 1;
        lane.mbox[lane.mpos] = rec;
        lane.mbox_t[lane.mpos] = t0;
        lane.mpos = (lane.mpos + 1) % MAILBOX;
        let tol = 1e-12 * (t0.abs() + 1.0) + lane.ray.tol_abs();
        lane.nudges += !(t >= t0 - tol) as u32;
        let t1 = t.max(t0);
        lane.s_in = Some(sb);
        sample_linear(
            lane.dt,
            t0,
            t1,
            sa,
            sb,
            prm,
            &mut lane.acc,
            &mut lane.k_next,
            self.sample_table.filter(|_| lane.table),
        );
        lane.t0 = t1;
        if lane.acc.opacity() >= prm.early_termination {
            lane.done = true;
            return Some(false);
        }
        // The neighbour across the exit face: the face opposite the vertex left behind.
        let f = row_face(row, r as usize);
        let nb = self.conn.neighbors[self.conn.base[0] + i * 4 + f];
        if nb == FACE_NONE {
            lane.done = true;
            return Some(false);
        }
        if nb & 3 != ElemType::Tet as u32 {
            // Into another type: the general path from here, with this tet (as it was, the
            // left-behind vertex in slot s, d fourth) as its element.
            let mut w = lane.tet;
            w.q[s] = q_old;
            w.id[s] = [a, b, c][s];
            lane.bufs[lane.cur] = self.tet_vtk(&w, d, pd, sd, order).elem(lane.ray.tol_abs());
            lane.tet_on = false;
            return Some(self.lane_advance(lane, f));
        }
        let ni = (nb >> 2) as usize;
        // Its record and neighbour row: the next step starts with the one and ends with the
        // other.
        if let Some(r) = self.compact.tets.get(ni) {
            prefetch(r);
        }
        if let Some(r) = self.conn.neighbors.get(self.conn.base[0] + ni * 4) {
            prefetch(r);
        }
        lane.tet.i = ni as u32;
        Some(true)
    }

    /// Tet `w.i` of a walk in VTK order, with its fourth vertex `d` (projected `pd`, field
    /// value `sd`) and order tag `order` (< 24).
    #[inline(always)]
    pub(crate) fn tet_vtk(
        &self,
        w: &TetWalk,
        d: u32,
        pd: [f64; 3],
        sd: f64,
        order: usize,
    ) -> TetFast {
        let ids = [w.id[0], w.id[1], w.id[2], d];
        let qs = [w.q[0], w.q[1], w.q[2], [pd[0], pd[1], pd[2], sd]];
        let rank = |k: usize| (0..4).filter(|&j| ids[j] < ids[k]).count() as u8;
        let r = [rank(0), rank(1), rank(2), rank(3)];
        let perm = shellmarch_compact::TET_PERMS[order];
        let mut out = TetFast {
            q: [[0.0; 4]; 4],
            ids: [0; 4],
            i: w.i,
        };
        for k in 0..4 {
            // VTK slot k holds the id of rank perm[k].
            let j = (0..4).find(|&j| r[j] == perm[k]).unwrap_or(k);
            out.q[k] = qs[j];
            out.ids[k] = ids[j];
        }
        out
    }

    /// The walk's current tet as the general path's element, entry face and march state
    /// (`None`: its record does not give four distinct valid vertices).
    pub(crate) fn tet_export(&self, lane: &MarchLane) -> Option<(Elem, usize, ElemState)> {
        let w = &lane.tet;
        let i = w.i as usize;
        let vx = self.compact.tets.get(i)?.vx;
        let order = *self.compact.order[0].get(i)? as usize;
        let d = vx ^ w.id[0] ^ w.id[1] ^ w.id[2];
        if order >= 24 || w.id.contains(&d) {
            return None;
        }
        let pd = lane.ray.project(*self.positions.get(d as usize)?);
        let sd = *self.scalar.get(d as usize)?;
        let tf = self.tet_vtk(w, d, pd, sd, order);
        let rd = w.id.iter().filter(|&&x| x < d).count();
        let entry = tet_face_opp_rank(order, rd);
        let mut ids = [0; 8];
        ids[..4].copy_from_slice(&tf.ids);
        Some((
            tf.elem(lane.ray.tol_abs()),
            entry,
            ElemState {
                rec: (i as u32) << 2,
                ids,
            },
        ))
    }

    /// Hands the walk's current tet to the general path (`false`: it cannot be rebuilt; the
    /// lane is lost).
    pub(crate) fn tet_handover(&self, lane: &mut MarchLane) -> bool {
        lane.tet_on = false;
        match self.tet_export(lane) {
            Some((e, entry, st)) => {
                lane.bufs[lane.cur] = e;
                lane.entry = entry;
                lane.st = st;
                lane.loaded = true;
                true
            }
            None => {
                lane.lost = true;
                lane.done = true;
                false
            }
        }
    }
}

/// A tet's faces as slot triangles (`ElemType::Tet.faces()`, counter-clockwise from outside).
pub(crate) const TET_TRI: [[usize; 3]; 4] = [[0, 1, 3], [1, 2, 3], [2, 0, 3], [0, 2, 1]];
/// Their barycentric weights (E(b,c), E(c,a), E(a,b)) as indices into
/// `[e01, e02, e03, e12, e13, e23, −e01, …, −e23]` ([`MarchCluster::exit_tet`]).
pub(crate) const TET_W: [[u8; 3]; 4] = [[4, 8, 0], [5, 10, 3], [2, 11, 7], [9, 6, 1]];

/// Per tet order tag p (`shellmarch_compact::TET_PERMS[p]`: VTK slot k holds the id of rank
/// `PERM[p][k]` among the four), packed for the walk ([`MarchCluster::tet_step`]): bit 0 the
/// permutation's parity; bits `8r + 4 ..= 8r + 5` the face opposite the vertex of rank r
/// (VTK: face 1 is opposite v0, face 2 opposite v1, face 0 opposite v2, face 3 opposite v3).
pub(crate) const TET_WALK_ROW: [u32; 24] = {
    const OPP: [u32; 4] = [1, 2, 0, 3];
    let mut out = [0u32; 24];
    let mut p = 0;
    while p < 24 {
        let m = shellmarch_compact::TET_PERMS[p];
        let mut row = 0u32;
        let mut inv = 0u32;
        let mut k = 0;
        while k < 4 {
            row |= OPP[k] << (8 * m[k] as u32 + 4);
            let mut j = k + 1;
            while j < 4 {
                inv += (m[k] > m[j]) as u32;
                j += 1;
            }
            k += 1;
        }
        out[p] = row | (inv & 1);
        p += 1;
    }
    out
};

/// The face of tet order tag `order` opposite its vertex of rank `r` ([`TET_WALK_ROW`]).
#[inline]
pub(crate) fn tet_face_opp_rank(order: usize, r: usize) -> usize {
    row_face(TET_WALK_ROW[order], r)
}

/// The face opposite the vertex of rank `r`, from a [`TET_WALK_ROW`] entry.
#[inline(always)]
pub(crate) fn row_face(row: u32, r: usize) -> usize {
    (row >> (8 * r + 4)) as usize & 3
}

/// An exit triangle's t from its positive weights, clamped to its depth range: bitwise what
/// [`MarchCluster::exit_tri`] computes.
#[inline(always)]
pub(crate) fn tet_face_t(p: &[[f64; 3]; 8], tri: [usize; 3], w: [f64; 3], ws: f64) -> f64 {
    let (za, zb, zc) = (p[tri[0] & 7][2], p[tri[1] & 7][2], p[tri[2] & 7][2]);
    ((w[0] * za + w[1] * zb + w[2] * zc) / ws)
        .max(za.min(zb).min(zc))
        .min(za.max(zb).max(zc))
}

/// `shellmarch_compact::reconstruct_tet` for a tet record `vx` entered through face `f`, with a
/// sorting network instead of a slice sort (the march's hottest reconstruction).
#[inline]
pub(crate) fn tet_ids(vx: u32, order: u8, f: [u32; 3]) -> Option<[u32; 4]> {
    let [a, b, c] = f;
    let d = vx ^ a ^ b ^ c;
    if (a == b) | (a == c) | (a == d) | (b == c) | (b == d) | (c == d) {
        return None;
    }
    let p = shellmarch_compact::TET_PERMS.get(order as usize)?;
    let mut s = [a, b, c, d];
    // Compare-exchange by min/max: no data-dependent branches.
    let mut cs = |i: usize, j: usize| {
        let (x, y) = (s[i], s[j]);
        s[i] = x.min(y);
        s[j] = x.max(y);
    };
    cs(0, 1);
    cs(2, 3);
    cs(0, 2);
    cs(1, 3);
    cs(1, 2);
    Some([
        s[p[0] as usize],
        s[p[1] as usize],
        s[p[2] as usize],
        s[p[3] as usize],
    ])
}

/// Asks for the cache line of `x` ahead of its use (a hint; no effect on results).
#[inline(always)]
pub(crate) fn prefetch<T>(x: &T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch never faults and reads nothing architecturally.
    unsafe {
        core::arch::x86_64::_mm_prefetch::<{ core::arch::x86_64::_MM_HINT_T0 }>(
            x as *const T as *const i8,
        );
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = x;
}

/// Source tag of the vertex of a tet neighbour that is not on the shared face ([`tet_ids_src`]).
pub(crate) const FRESH: u8 = 8;
/// No source map (the neighbour is not a tet).
pub(crate) const NO_SRC: u8 = 0xff;

/// [`tet_ids`] with, per slot, where its id comes from: the entry face's ids `f` come with the
/// slots `fs` they hold in the element before, the fourth id with [`FRESH`]. Returns the ids in
/// VTK order and the source of each slot. No sort: each id's rank among the four (six
/// comparisons; the ids are distinct) says which slot the order tag's permutation puts it in;
/// the slots are filled by selects on `id << 8 | tag` keys (a scatter through memory stalls the
/// reload of the four slots as one vector).
#[inline(always)]
pub(crate) fn tet_ids_src(
    vx: u32,
    order: u8,
    f: [u32; 3],
    fs: [u8; 3],
) -> Option<([u32; 4], [u8; 4])> {
    let [a, b, c] = f;
    let d = vx ^ a ^ b ^ c;
    if (a == b) | (a == c) | (a == d) | (b == c) | (b == d) | (c == d) || order >= 24 {
        return None;
    }
    let (ab, ac, ad) = ((a > b) as u8, (a > c) as u8, (a > d) as u8);
    let (bc, bd, cd) = ((b > c) as u8, (b > d) as u8, (c > d) as u8);
    let ra = ab + ac + ad;
    let rb = (1 - ab) + bc + bd;
    let rc = (1 - ac) + (1 - bc) + cd;
    let perm = shellmarch_compact::TET_PERMS[order as usize];
    let key = |id: u32, tag: u8| (id as u64) << 8 | tag as u64;
    let (ka, kb, kc, kd) = (key(a, fs[0]), key(b, fs[1]), key(c, fs[2]), key(d, FRESH));
    let pick = |r: u8| {
        let mut x = kd;
        x = if ra == r { ka } else { x };
        x = if rb == r { kb } else { x };
        if rc == r {
            kc
        } else {
            x
        }
    };
    let k4 = [pick(perm[0]), pick(perm[1]), pick(perm[2]), pick(perm[3])];
    Some((k4.map(|x| (x >> 8) as u32), k4.map(|x| x as u8)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tet_ids_is_reconstruct_tet() {
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut rnd = |m: u32| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x % m as u64) as u32
        };
        let mut some = 0;
        for _ in 0..20_000 {
            // Small ids so that repeats (the None case) occur too.
            let v = [rnd(12), rnd(12), rnd(12), rnd(12)];
            let vx = v[0] ^ v[1] ^ v[2] ^ v[3] ^ (rnd(4) == 0) as u32;
            let order = rnd(26) as u8;
            let f = [v[rnd(4) as usize], v[1], v[2]];
            let rec = shellmarch_compact::Tet { vx };
            let want = shellmarch_compact::reconstruct_tet(&rec, order, &f);
            assert_eq!(tet_ids(vx, order, f), want, "{v:?} {vx} {order} {f:?}");
            // The tagged variant: the same ids, and each slot's tag is its id's source.
            let got = tet_ids_src(vx, order, f, [5, 6, 7]);
            assert_eq!(got.map(|g| g.0), want, "{v:?} {vx} {order} {f:?}");
            if let (Some((ids, src)), Some(_)) = (got, want) {
                let d = vx ^ f[0] ^ f[1] ^ f[2];
                for k in 0..4 {
                    let expect = match (0..3).find(|&j| f[j] == ids[k]) {
                        Some(j) => 5 + j as u8,
                        None => {
                            assert_eq!(ids[k], d);
                            FRESH
                        }
                    };
                    assert_eq!(src[k], expect, "{v:?} {vx} {order} {f:?} slot {k}");
                }
            }
            some += want.is_some() as u32;
        }
        assert!(some > 1000, "the test must exercise the Some case ({some})");
    }

    /// The walk's packed table against a brute force over every order tag: the face opposite
    /// the vertex of each rank is the VTK face (`TET_TRI`) without that vertex's slot, and bit 0
    /// is the permutation's parity (by counting transpositions of a selection sort).
    #[test]
    fn tet_walk_rows_name_the_opposite_faces_and_parities() {
        for (p, perm) in shellmarch_compact::TET_PERMS.iter().enumerate() {
            for r in 0..4u8 {
                let k = perm.iter().position(|&x| x == r).unwrap();
                let f = TET_TRI.iter().position(|t| !t.contains(&k)).unwrap();
                assert_eq!(tet_face_opp_rank(p, r as usize), f, "tag {p} rank {r}");
            }
            let mut a = *perm;
            let mut swaps = 0;
            for i in 0..4 {
                let j = (i..4).min_by_key(|&j| a[j]).unwrap();
                if j != i {
                    a.swap(i, j);
                    swaps += 1;
                }
            }
            assert_eq!(TET_WALK_ROW[p] & 1, swaps & 1, "tag {p} parity");
        }
    }
}
