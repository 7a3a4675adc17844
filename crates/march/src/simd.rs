//! The tet walk of `MarchCluster::tet_step` for sixteen lanes at once (AVX-512, two vectors
//! of eight): see the crate doc, "The SIMD walk".

use crate::integrate::sample_linear_slow;
use crate::tet::TET_WALK_ROW;
use crate::{MarchCluster, MarchLane, MarchParams, MAILBOX};
use std::marker::PhantomData;

/// Lanes a [`WalkBlock`] holds.
pub const WALK_LANES: usize = 16;
const W: usize = WALK_LANES;
/// Lanes per vector, and vectors per block.
const V: usize = 8;
const H: usize = W / V;
/// A bit per lane.
type Mask = u16;
const _: () = assert!(MAILBOX == 4 && H == 2);

/// The walk state of up to [`WALK_LANES`] lanes, one lane per vector element (structure of
/// arrays), and what each lane's step reads: its ray frame and the addresses and lengths of its
/// cluster's arrays (lanes may be in different clusters).
#[repr(C, align(64))]
struct Soa {
    q: [[[f64; W]; 4]; 3],
    e: [[f64; W]; 3],
    t0: [f64; W],
    sa: [f64; W],
    k: [f64; W],
    dt: [f64; W],
    tol_abs: [f64; W],
    o: [[f64; W]; 3],
    u: [[f64; W]; 3],
    v: [[f64; W]; 3],
    d: [[f64; W]; 3],
    mbt: [[f64; W]; MAILBOX],
    // The last step's values, for a lane with samples to take ([`WalkBlock::settle`]).
    t0_old: [f64; W],
    sa_old: [f64; W],
    t1: [f64; W],
    sb: [f64; W],
    p_tets: [u64; W],
    p_order: [u64; W],
    p_pos: [u64; W],
    p_sc: [u64; W],
    p_nb: [u64; W],
    n_tets: [u64; W],
    n_pts: [u64; W],
    n_nb: [u64; W],
    id: [[u32; W]; 3],
    i: [u32; W],
    i_old: [u32; W],
    mb: [[u32; W]; MAILBOX],
    mpos: [u32; W],
    steps: [u32; W],
    fast: [u32; W],
    nudges: [u32; W],
}

/// Up to [`WALK_LANES`] lanes on the tet walk, stepped together with AVX-512
/// ([`WalkBlock::step`]); bitwise the steps [`MarchCluster::lane_advance_one`] takes. A lane
/// is moved in with [`MarchCluster::walk_import`] and back with [`WalkBlock::export`]; while
/// it is held, its [`MarchLane`]'s walk state is stale.
pub struct WalkBlock<'a> {
    on: Mask,
    s: Box<Soa>,
    _data: PhantomData<&'a ()>,
}

/// What one [`WalkBlock::step`] leaves to the caller, as lane bit masks.
#[derive(Clone, Copy, Debug, Default)]
pub struct WalkEvents {
    /// Lanes whose step was not taken (anything unusual, a non-tet or no neighbour, the step
    /// limit): [`WalkBlock::export`] them and take the step with `lane_advance_one`.
    pub evict: Mask,
    /// Lanes whose step was taken and holds `volume` samples: [`WalkBlock::settle`] them.
    pub settle: Mask,
}

impl<'a> WalkBlock<'a> {
    /// An empty block; `None` where the CPU has no AVX-512 (F and VL): the scalar walk then.
    pub fn new() -> Option<WalkBlock<'a>> {
        #[cfg(all(target_arch = "x86_64", shellmarch_avx512))]
        if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512vl") {
            // SAFETY: every field is plain numbers; all zeros is a valid value.
            let s: Box<Soa> = unsafe { Box::new(std::mem::zeroed()) };
            return Some(WalkBlock {
                on: 0,
                s,
                _data: PhantomData,
            });
        }
        None
    }

    /// Whether lane slot `k` is held.
    #[inline]
    pub fn holds(&self, k: usize) -> bool {
        self.on >> k & 1 != 0
    }

    /// The held lanes as a bit mask.
    #[inline]
    pub fn held(&self) -> Mask {
        self.on
    }

    /// Writes slot `k`'s walk state back into `lane` (the lane it was imported from) and frees
    /// the slot.
    pub fn export(&mut self, k: usize, lane: &mut MarchLane) {
        let s = &*self.s;
        for j in 0..3 {
            for c in 0..4 {
                lane.tet.q[j][c] = s.q[j][c][k];
            }
            lane.tet.id[j] = s.id[j][k];
            lane.tet.e[j] = s.e[j][k];
        }
        lane.tet.i = s.i[k];
        lane.t0 = s.t0[k];
        lane.s_in = Some(s.sa[k]);
        lane.k_next = s.k[k];
        for m in 0..MAILBOX {
            lane.mbox[m] = s.mb[m][k];
            lane.mbox_t[m] = s.mbt[m][k];
        }
        lane.mpos = s.mpos[k] as usize;
        lane.steps = s.steps[k];
        lane.fast_steps = s.fast[k];
        lane.nudges = s.nudges[k];
        self.on &= !(1 << k);
    }

    /// One walk step of every held lane ([`WalkEvents`] says which need the caller).
    #[inline]
    pub fn step(&mut self, prm: &MarchParams) -> WalkEvents {
        if self.on == 0 {
            return WalkEvents::default();
        }
        #[cfg(all(target_arch = "x86_64", shellmarch_avx512))]
        // SAFETY: the block exists only where AVX-512 F and VL are present (`new`); every
        // gather is masked to lanes whose index is below its array's length, and the arrays
        // outlive the block (`'a`).
        unsafe {
            step_avx512(&mut self.s, self.on, prm.max_steps)
        }
        #[cfg(not(all(target_arch = "x86_64", shellmarch_avx512)))]
        unreachable!()
    }

    /// Takes the samples of slot `k`'s last step (`lane` is the lane it holds, `mc` its
    /// cluster) and `false` if the lane then reached `early_termination`: it is then exported
    /// and done (`lane_advance_one` returns `false`), as after the scalar step.
    pub fn settle(
        &mut self,
        k: usize,
        mc: &MarchCluster<'a>,
        lane: &mut MarchLane,
        prm: &MarchParams,
    ) -> bool {
        let s = &mut *self.s;
        let mut kn = s.k[k];
        sample_linear_slow(
            s.dt[k],
            s.t0_old[k],
            s.t1[k],
            s.sa_old[k],
            s.sb[k],
            prm,
            &mut lane.acc,
            &mut kn,
            s.k[k],
            mc.sample_table.filter(|_| lane.table),
        );
        s.k[k] = kn;
        if lane.acc.opacity() >= prm.early_termination {
            // The scalar step stops before moving on to the neighbour.
            s.i[k] = s.i_old[k];
            self.export(k, lane);
            lane.done = true;
            return false;
        }
        true
    }
}

impl<'a> MarchCluster<'a> {
    /// Moves `lane` (a lane of this cluster) into slot `k` of `blk` if it is on the tet walk in
    /// a state the block steps (`false`: it stays with the scalar step). The slot must be free.
    pub fn walk_import(
        &self,
        blk: &mut WalkBlock<'a>,
        k: usize,
        lane: &MarchLane,
        prm: &MarchParams,
    ) -> bool {
        let Some(sa) = lane.s_in else {
            return false;
        };
        if lane.done
            || !lane.tet_on
            || lane.k_next.is_nan()
            || lane.acc.opacity() >= prm.early_termination
            || lane.mpos >= MAILBOX
        {
            return false;
        }
        let s = &mut *blk.s;
        let w = &lane.tet;
        for j in 0..3 {
            for c in 0..4 {
                s.q[j][c][k] = w.q[j][c];
            }
            s.id[j][k] = w.id[j];
            s.e[j][k] = w.e[j];
        }
        s.i[k] = w.i;
        s.t0[k] = lane.t0;
        s.sa[k] = sa;
        s.k[k] = lane.k_next;
        s.dt[k] = lane.dt;
        let r = &lane.ray;
        s.tol_abs[k] = r.tol_abs();
        for c in 0..3 {
            s.o[c][k] = r.o[c];
            s.u[c][k] = r.u()[c];
            s.v[c][k] = r.v()[c];
            s.d[c][k] = r.d[c];
        }
        for m in 0..MAILBOX {
            s.mb[m][k] = lane.mbox[m];
            s.mbt[m][k] = lane.mbox_t[m];
        }
        s.mpos[k] = lane.mpos as u32;
        s.steps[k] = lane.steps;
        s.fast[k] = lane.fast_steps;
        s.nudges[k] = lane.nudges;
        let nb0 = self.conn.base[0];
        s.p_tets[k] = self.compact.tets.as_ptr() as u64;
        s.p_order[k] = self.compact.order[0].as_ptr() as u64;
        s.n_tets[k] = self.compact.tets.len().min(self.compact.order[0].len()) as u64;
        s.p_pos[k] = self.positions.as_ptr() as u64;
        s.p_sc[k] = self.scalar.as_ptr() as u64;
        s.n_pts[k] = self.positions.len().min(self.scalar.len()) as u64;
        s.p_nb[k] = self.conn.neighbors.as_ptr().wrapping_add(nb0) as u64;
        s.n_nb[k] = self.conn.neighbors.len().saturating_sub(nb0) as u64;
        blk.on |= 1 << k;
        true
    }
}

/// [`TET_WALK_ROW`] padded to 32 entries (two registers for `vpermt2d`).
#[cfg(all(target_arch = "x86_64", shellmarch_avx512))]
const ROW32: [u32; 32] = {
    let mut out = [0u32; 32];
    let mut p = 0;
    while p < 24 {
        out[p] = TET_WALK_ROW[p];
        p += 1;
    }
    out
};

/// The step of `tet_step` for the lanes in `on`: the same operations in the same order per
/// lane (no FMA), so the same bits; a lane commits only where the scalar step would commit,
/// take no exceptional branch and move on to a tet neighbour. The two halves of the block (8
/// lanes each) go through every stage side by side: a step is a chain of three dependent
/// gathers (record, fourth vertex, neighbour), and each half's gathers wait while the other's
/// arithmetic runs.
#[cfg(all(target_arch = "x86_64", shellmarch_avx512))]
#[target_feature(enable = "avx2,avx512f,avx512vl")]
// The AVX-512 intrinsics are stable since 1.89: `build.rs` sets `shellmarch_avx512` only there.
#[allow(clippy::incompatible_msrv)]
unsafe fn step_avx512(s: &mut Soa, on: Mask, max_steps: u32) -> WalkEvents {
    use core::arch::x86_64::*;
    // `e!(h => expr)`: the expression for each half, as an array.
    macro_rules! e {
        ($h:ident => $x:expr) => {
            [
                {
                    let $h = 0usize;
                    $x
                },
                {
                    let $h = 1usize;
                    $x
                },
            ]
        };
    }
    macro_rules! ldf {
        ($a:expr, $h:expr) => {
            _mm512_loadu_pd($a.as_ptr().add(V * $h))
        };
    }
    macro_rules! stf {
        ($a:expr, $h:expr, $v:expr) => {
            _mm512_storeu_pd($a.as_mut_ptr().add(V * $h), $v)
        };
    }
    macro_rules! ldu {
        ($a:expr, $h:expr) => {
            _mm256_loadu_si256($a.as_ptr().add(V * $h) as *const __m256i)
        };
    }
    macro_rules! stu {
        ($a:expr, $h:expr, $v:expr) => {
            _mm256_storeu_si256($a.as_mut_ptr().add(V * $h) as *mut __m256i, $v)
        };
    }
    macro_rules! ldq {
        ($a:expr, $h:expr) => {
            _mm512_loadu_si512($a.as_ptr().add(V * $h) as *const _)
        };
    }
    macro_rules! mul {
        ($x:expr, $y:expr) => {
            _mm512_mul_pd($x, $y)
        };
    }
    macro_rules! add {
        ($x:expr, $y:expr) => {
            _mm512_add_pd($x, $y)
        };
    }
    macro_rules! sub {
        ($x:expr, $y:expr) => {
            _mm512_sub_pd($x, $y)
        };
    }
    macro_rules! mn {
        ($x:expr, $y:expr) => {
            _mm512_min_pd($x, $y)
        };
    }
    macro_rules! mx {
        ($x:expr, $y:expr) => {
            _mm512_max_pd($x, $y)
        };
    }
    macro_rules! gt {
        ($x:expr, $y:expr) => {
            _mm256_cmpgt_epu32_mask($x, $y)
        };
    }
    macro_rules! add32 {
        ($x:expr, $y:expr) => {
            _mm256_add_epi32($x, $y)
        };
    }
    macro_rules! sub32 {
        ($x:expr, $y:expr) => {
            _mm256_sub_epi32($x, $y)
        };
    }
    let base: *const u8 = core::ptr::null();
    let z256 = _mm256_setzero_si256();
    let zd = _mm512_setzero_pd();
    let oned = _mm512_set1_pd(1.0);
    let one = _mm256_set1_epi32(1);
    let inf = _mm512_set1_pd(f64::INFINITY);
    let neg_mask = _mm512_set1_epi64(i64::MIN);
    let onh: [u8; H] = e!(h => (on >> (V * h)) as u8);
    let i = e!(h => ldu!(s.i, h));
    let i64v = e!(h => _mm512_cvtepu32_epi64(i[h]));
    let ok_i = e!(h => _mm512_mask_cmplt_epu64_mask(onh[h], i64v[h], ldq!(s.n_tets, h)));
    // The record (4 bytes) and the order tag (the aligned word holding its byte).
    let vx = e!(h => _mm512_mask_i64gather_epi32::<1>(
        z256,
        ok_i[h],
        _mm512_add_epi64(ldq!(s.p_tets, h), _mm512_slli_epi64::<2>(i64v[h])),
        base as *const _,
    ));
    let oa = e!(h => _mm512_add_epi64(ldq!(s.p_order, h), i64v[h]));
    let ow = e!(h => _mm512_mask_i64gather_epi32::<1>(
        z256,
        ok_i[h],
        _mm512_andnot_si512(_mm512_set1_epi64(3), oa[h]),
        base as *const _,
    ));
    let (a, b, c) = (
        e!(h => ldu!(s.id[0], h)),
        e!(h => ldu!(s.id[1], h)),
        e!(h => ldu!(s.id[2], h)),
    );
    let d = e!(h => _mm256_xor_si256(_mm256_xor_si256(vx[h], a[h]), _mm256_xor_si256(b[h], c[h])));
    let d64 = e!(h => _mm512_cvtepu32_epi64(d[h]));
    let ok_d = e!(h => _mm512_cmplt_epu64_mask(d64[h], ldq!(s.n_pts, h)));
    let distinct = e!(h => _mm256_cmpneq_epu32_mask(d[h], a[h])
        & _mm256_cmpneq_epu32_mask(d[h], b[h])
        & _mm256_cmpneq_epu32_mask(d[h], c[h]));
    let gm = e!(h => ok_i[h] & ok_d[h] & distinct[h]);
    // The fourth vertex: position and field value.
    let pa = e!(h => _mm512_add_epi64(
        ldq!(s.p_pos, h),
        _mm512_add_epi64(_mm512_slli_epi64::<4>(d64[h]), _mm512_slli_epi64::<3>(d64[h])),
    ));
    macro_rules! g {
        ($h:expr, $off:expr) => {
            _mm512_mask_i64gather_pd::<1>(
                zd,
                gm[$h],
                _mm512_add_epi64(pa[$h], _mm512_set1_epi64($off)),
                base as *const _,
            )
        };
    }
    let px = e!(h => g!(h, 0));
    let py = e!(h => g!(h, 8));
    let pz = e!(h => g!(h, 16));
    let sd = e!(h => _mm512_mask_i64gather_pd::<1>(
        zd,
        gm[h],
        _mm512_add_epi64(ldq!(s.p_sc, h), _mm512_slli_epi64::<3>(d64[h])),
        base as *const _,
    ));
    // While those load: the order tag's row, the parity, the mailbox.
    let osh = e!(h => _mm256_slli_epi32::<3>(_mm512_cvtepi64_epi32(_mm512_and_si512(
        oa[h],
        _mm512_set1_epi64(3),
    ))));
    let order =
        e!(h => _mm256_and_si256(_mm256_srlv_epi32(ow[h], osh[h]), _mm256_set1_epi32(0xff)));
    let ok_o = e!(h => _mm256_cmplt_epu32_mask(order[h], _mm256_set1_epi32(24)));
    let row = e!(h => _mm512_castsi512_si256(_mm512_permutex2var_epi32(
        _mm512_loadu_si512(ROW32.as_ptr() as *const _),
        _mm512_castsi256_si512(order[h]),
        _mm512_loadu_si512(ROW32.as_ptr().add(16) as *const _),
    )));
    let ab = e!(h => gt!(a[h], b[h]));
    let ac = e!(h => gt!(a[h], c[h]));
    let ad = e!(h => gt!(a[h], d[h]));
    let bc = e!(h => gt!(b[h], c[h]));
    let bd = e!(h => gt!(b[h], d[h]));
    let cd = e!(h => gt!(c[h], d[h]));
    let rowpar = e!(h => _mm256_test_epi32_mask(row[h], one));
    let odd = e!(h => ab[h] ^ ac[h] ^ ad[h] ^ bc[h] ^ bd[h] ^ cd[h] ^ rowpar[h]);
    let rec = e!(h => _mm256_slli_epi32::<2>(i[h]));
    let t0 = e!(h => ldf!(s.t0, h));
    let mut ok = e!(h => gm[h] & ok_o[h] & !odd[h]);
    for m in 0..MAILBOX {
        for h in 0..H {
            let cyc = _mm256_cmpeq_epi32_mask(ldu!(s.mb[m], h), rec[h])
                & _mm512_cmp_pd_mask::<_CMP_LE_OQ>(t0[h], ldf!(s.mbt[m], h));
            ok[h] &= !cyc;
        }
    }
    // RayFrame::project.
    let qx = e!(h => sub!(px[h], ldf!(s.o[0], h)));
    let qy = e!(h => sub!(py[h], ldf!(s.o[1], h)));
    let qz = e!(h => sub!(pz[h], ldf!(s.o[2], h)));
    macro_rules! dot {
        ($w:expr, $h:expr) => {
            add!(
                add!(mul!(qx[$h], ldf!($w[0], $h)), mul!(qy[$h], ldf!($w[1], $h))),
                mul!(qz[$h], ldf!($w[2], $h))
            )
        };
    }
    let pd0 = e!(h => dot!(s.u, h));
    let pd1 = e!(h => dot!(s.v, h));
    let pd2 = e!(h => dot!(s.d, h));
    let mut q = [[[zd; 4]; 3]; H];
    for (h, qh) in q.iter_mut().enumerate() {
        for (j, qj) in qh.iter_mut().enumerate() {
            for (cc, x) in qj.iter_mut().enumerate() {
                *x = ldf!(s.q[j][cc], h);
            }
        }
    }
    macro_rules! ed {
        ($h:expr, $j:expr) => {
            sub!(mul!(q[$h][$j][0], pd1[$h]), mul!(q[$h][$j][1], pd0[$h]))
        };
    }
    let c0 = e!(h => ed!(h, 0));
    let c1 = e!(h => ed!(h, 1));
    let c2 = e!(h => ed!(h, 2));
    macro_rules! nz {
        ($x:expr) => {
            _mm512_cmp_pd_mask::<_CMP_NEQ_OQ>($x, zd)
        };
    }
    macro_rules! finite {
        ($x:expr) => {
            _mm512_cmp_pd_mask::<_CMP_LT_OQ>(_mm512_abs_pd($x), inf)
        };
    }
    macro_rules! pos {
        ($x:expr) => {
            _mm512_cmp_pd_mask::<_CMP_GT_OQ>($x, zd)
        };
    }
    for h in 0..H {
        ok[h] &= nz!(c0[h]) & nz!(c1[h]) & nz!(c2[h]) & finite!(pd2[h]) & finite!(t0[h]);
    }
    let p0 = e!(h => pos!(c0[h]));
    let p1 = e!(h => pos!(c1[h]));
    let p2 = e!(h => pos!(c2[h]));
    let m2 = e!(h => !p0[h] & p1[h]);
    let m0 = e!(h => !p1[h] & p2[h]);
    let m1 = e!(h => p0[h] & !p2[h]);
    for h in 0..H {
        ok[h] &= (m0[h] ^ m1[h] ^ m2[h]) & !(m0[h] & m1[h] & m2[h]);
    }
    // The neighbour across the face opposite the vertex of rank r: its gather first.
    macro_rules! b01 {
        ($m:expr) => {
            _mm256_maskz_mov_epi32($m, one)
        };
    }
    let r = e!(h => {
        let (ab, ac, ad) = (b01!(ab[h]), b01!(ac[h]), b01!(ad[h]));
        let (bc, bd, cd) = (b01!(bc[h]), b01!(bd[h]), b01!(cd[h]));
        let r2 = sub32!(sub32!(add32!(_mm256_set1_epi32(2), cd), ac), bc);
        let r0 = add32!(add32!(ab, ac), ad);
        let r1 = sub32!(add32!(add32!(one, bc), bd), ab);
        _mm256_mask_blend_epi32(m1[h], _mm256_mask_blend_epi32(m2[h], r0, r2), r1)
    });
    let sh = e!(h => add32!(_mm256_slli_epi32::<3>(r[h]), _mm256_set1_epi32(4)));
    let f = e!(h => _mm256_and_si256(_mm256_srlv_epi32(row[h], sh[h]), _mm256_set1_epi32(3)));
    let nbi =
        e!(h => _mm512_add_epi64(_mm512_slli_epi64::<2>(i64v[h]), _mm512_cvtepu32_epi64(f[h])));
    for h in 0..H {
        ok[h] &= _mm512_cmplt_epu64_mask(nbi[h], ldq!(s.n_nb, h));
    }
    let nb = e!(h => _mm512_mask_i64gather_epi32::<1>(
        z256,
        ok[h],
        _mm512_add_epi64(ldq!(s.p_nb, h), _mm512_slli_epi64::<2>(nbi[h])),
        base as *const _,
    ));
    // The exit face's edge functions, weights, t and field value.
    let f2 = e!(h => _mm512_maskz_mov_pd(m2[h], oned));
    let f0 = e!(h => _mm512_maskz_mov_pd(m0[h], oned));
    let f1 = e!(h => _mm512_maskz_mov_pd(m1[h], oned));
    let e0 = e!(h => ldf!(s.e[0], h));
    let e1 = e!(h => ldf!(s.e[1], h));
    let e2 = e!(h => ldf!(s.e[2], h));
    macro_rules! neg {
        ($x:expr) => {
            _mm512_castsi512_pd(_mm512_xor_si512(_mm512_castpd_si512($x), neg_mask))
        };
    }
    let ne0 = e!(h => add!(sub!(mul!(f2[h], e0[h]), mul!(f0[h], c1[h])), mul!(f1[h], c0[h])));
    let ne1 = e!(h => sub!(add!(mul!(f2[h], c1[h]), mul!(f0[h], e1[h])), mul!(f1[h], c2[h])));
    let ne2 = e!(h => add!(add!(neg!(mul!(f2[h], c0[h])), mul!(f0[h], c2[h])), mul!(f1[h], e2[h])));
    // Weights: w0 = ne1, w1 = ne2, w2 = ne0.
    let ws = e!(h => add!(add!(ne1[h], ne2[h]), ne0[h]));
    for h in 0..H {
        ok[h] &= _mm512_cmp_pd_mask::<_CMP_GT_OQ>(ws[h], zd);
    }
    let fs = [f0, f1, f2];
    macro_rules! pick {
        ($h:expr, $j:expr, $k:expr, $new:expr) => {
            add!(
                mul!(sub!(oned, fs[$j][$h]), q[$h][$j][$k]),
                mul!(fs[$j][$h], $new)
            )
        };
    }
    let za = e!(h => pick!(h, 0, 2, pd2[h]));
    let zb = e!(h => pick!(h, 1, 2, pd2[h]));
    let zc = e!(h => pick!(h, 2, 2, pd2[h]));
    let sa0 = e!(h => pick!(h, 0, 3, sd[h]));
    let sb0 = e!(h => pick!(h, 1, 3, sd[h]));
    let sc0 = e!(h => pick!(h, 2, 3, sd[h]));
    let t = e!(h => mn!(
        mx!(
            _mm512_div_pd(
                add!(add!(mul!(ne1[h], za[h]), mul!(ne2[h], zb[h])), mul!(ne0[h], zc[h])),
                ws[h]
            ),
            mn!(mn!(za[h], zb[h]), zc[h])
        ),
        mx!(mx!(za[h], zb[h]), zc[h])
    ));
    let sb = e!(h => _mm512_div_pd(
        add!(add!(mul!(ne1[h], sa0[h]), mul!(ne2[h], sb0[h])), mul!(ne0[h], sc0[h])),
        ws[h]
    ));
    let tol = e!(h => add!(
        mul!(_mm512_set1_pd(1e-12), add!(_mm512_abs_pd(t0[h]), oned)),
        ldf!(s.tol_abs, h)
    ));
    let nudge = e!(h => _mm512_cmp_pd_mask::<_CMP_NGE_UQ>(t[h], sub!(t0[h], tol[h])));
    // `f64::max` is `maxpd` but for ±0 (both zero: the scalar step).
    for h in 0..H {
        ok[h] &= !(_mm512_cmp_pd_mask::<_CMP_EQ_OQ>(t[h], zd)
            & _mm512_cmp_pd_mask::<_CMP_EQ_OQ>(t0[h], zd));
    }
    let t1 = e!(h => mx!(t[h], t0[h]));
    let steps = e!(h => ldu!(s.steps, h));
    let plain = e!(h => {
        let nb_tet = _mm256_cmpneq_epu32_mask(nb[h], _mm256_set1_epi32(-1))
            & !_mm256_test_epi32_mask(nb[h], _mm256_set1_epi32(3));
        let lim = _mm256_cmplt_epu32_mask(steps[h], _mm256_set1_epi32(max_steps as i32));
        ok[h] & onh[h] & nb_tet & lim
    });
    let settle = e!(h => plain[h]
        & !_mm512_cmp_pd_mask::<_CMP_GE_OQ>(mul!(ldf!(s.k, h), ldf!(s.dt, h)), t1[h]));
    // Commit.
    for h in 0..H {
        let pn = [pd0[h], pd1[h], pd2[h], sd[h]];
        let dsel = [m0[h], m1[h], m2[h]];
        for (j, &dj) in dsel.iter().enumerate() {
            let mj = plain[h] & dj;
            for (cc, &pv) in pn.iter().enumerate() {
                stf!(s.q[j][cc], h, _mm512_mask_blend_pd(mj, q[h][j][cc], pv));
            }
            stu!(
                s.id[j],
                h,
                _mm256_mask_blend_epi32(mj, ldu!(s.id[j], h), d[h])
            );
        }
        stf!(s.e[0], h, _mm512_mask_blend_pd(plain[h], e0[h], ne0[h]));
        stf!(s.e[1], h, _mm512_mask_blend_pd(plain[h], e1[h], ne1[h]));
        stf!(s.e[2], h, _mm512_mask_blend_pd(plain[h], e2[h], ne2[h]));
        let sa = ldf!(s.sa, h);
        if settle[h] != 0 {
            stf!(s.t0_old, h, t0[h]);
            stf!(s.sa_old, h, sa);
            stf!(s.t1, h, t1[h]);
            stf!(s.sb, h, sb[h]);
            stu!(s.i_old, h, i[h]);
        }
        stf!(s.t0, h, _mm512_mask_blend_pd(plain[h], t0[h], t1[h]));
        stf!(s.sa, h, _mm512_mask_blend_pd(plain[h], sa, sb[h]));
        let mpos = ldu!(s.mpos, h);
        for m in 0..MAILBOX {
            let mm = plain[h] & _mm256_cmpeq_epi32_mask(mpos, _mm256_set1_epi32(m as i32));
            stu!(
                s.mb[m],
                h,
                _mm256_mask_blend_epi32(mm, ldu!(s.mb[m], h), rec[h])
            );
            stf!(
                s.mbt[m],
                h,
                _mm512_mask_blend_pd(mm, ldf!(s.mbt[m], h), t0[h])
            );
        }
        stu!(
            s.mpos,
            h,
            _mm256_mask_and_epi32(
                mpos,
                plain[h],
                add32!(mpos, one),
                _mm256_set1_epi32(MAILBOX as i32 - 1)
            )
        );
        stu!(
            s.steps,
            h,
            _mm256_mask_add_epi32(steps[h], plain[h], steps[h], one)
        );
        let fast = ldu!(s.fast, h);
        stu!(s.fast, h, _mm256_mask_add_epi32(fast, plain[h], fast, one));
        let nud = ldu!(s.nudges, h);
        stu!(
            s.nudges,
            h,
            _mm256_mask_add_epi32(nud, plain[h] & nudge[h], nud, one)
        );
        stu!(
            s.i,
            h,
            _mm256_mask_blend_epi32(plain[h], i[h], _mm256_srli_epi32::<2>(nb[h]))
        );
    }
    let mut ev = WalkEvents::default();
    for h in 0..H {
        ev.evict |= ((onh[h] & !plain[h]) as Mask) << (V * h);
        ev.settle |= (settle[h] as Mask) << (V * h);
    }
    ev
}
