//! The lander: a sphere-cone capsule in a box, meshed conforming by construction.
//!
//! An O-grid of radial columns: a cube-sphere lattice of `6 n²` quads on the far-field box (its
//! vertices projected from the grid centre) gives directions; each column runs along a straight
//! ray from the body surface to the box, cut into `m` cell layers. Cell layer `k` decides the
//! element type:
//!
//! | layers | cells | elements per cell |
//! |---|---|---|
//! | `0 .. m_bl` | boundary layer, geometric growth from `h0` | 2 wedges |
//! | `m_bl` | transition: triangles below, quads above | 5 pyramids + 2 tets (centre vertex) |
//! | next `m_h` | structured near-body block | 1 hex |
//! | next | transition: quads below, triangles above | 5 pyramids + 2 tets (centre vertex) |
//! | the rest, to the box | far field | 6 tets |
//!
//! Vertex ids are `layer · Ns + surface vertex` (then the centre vertices), and every quad that is
//! cut into triangles is cut through its smallest id (see `split`), so neighbours always agree.
//!
//! (Over 800 lines: the body, the far-field grid, the layers and the partitions share the
//! generator's private column layout and id scheme, kept in one place.)

use crate::partition::{assign, build_clusters, grow, splitmix64, Global};
use crate::split::{hex_centre_split, hex_to_tets, hex_to_wedges};
use crate::{GenerateError, Partition};
use rayon::prelude::*;
use shellmarch_mesh::{Association, Elements, Field, GlobalIdSource, Mesh};
use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};

/// What [`lander`] builds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LanderParams {
    /// Requested element count; the resolution is chosen to land near it (within a few percent
    /// from 10⁴ up, ±30 % down to 10³; the smallest mesh has about 600 elements).
    pub elements: usize,
    /// Number of clusters (partitions).
    pub clusters: usize,
    /// How elements are assigned to clusters.
    pub partition: Partition,
    /// Jitters far-field vertices along their rays and picks the partition seeds.
    pub seed: u64,
}

impl LanderParams {
    /// The demo: about 200 k elements in 8 graph-grown clusters.
    pub const fn demo() -> Self {
        LanderParams {
            elements: 200_000,
            clusters: 8,
            partition: Partition::Graph,
            seed: 1,
        }
    }
    /// A small mesh for tests: about 10⁴ elements, 4 clusters.
    pub const fn small() -> Self {
        LanderParams {
            elements: 10_000,
            clusters: 4,
            partition: Partition::Graph,
            seed: 1,
        }
    }
}

impl Default for LanderParams {
    fn default() -> Self {
        Self::demo()
    }
}

/// The lander's geometry: capsule, box, grid centre. Units: the capsule's maximum radius is 1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LanderGeometry {
    /// Centre of the O-grid (inside the body): every grid line is a ray from here.
    pub centre: [f64; 3],
    /// Far-field box.
    pub box_min: [f64; 3],
    pub box_max: [f64; 3],
    /// Nose (spherical cap) radius; the nose tip is at x = `x_nose`, flow goes toward +x.
    pub nose_radius: f64,
    pub x_nose: f64,
    /// Forebody cone half-angle (degrees from the axis).
    pub cone_half_angle_deg: f64,
    /// Shoulder: maximum radius and rounding radius.
    pub max_radius: f64,
    pub shoulder_radius: f64,
    /// Backshell cone angle (degrees, converging toward +x), the flat base's radius and the
    /// rounding radius of the base corner.
    pub backshell_angle_deg: f64,
    pub base_radius: f64,
    pub base_corner_radius: f64,
}

/// Derived profile constants.
#[derive(Clone, Copy, Debug)]
struct Profile {
    xn: f64,
    rn: f64,
    xc: f64,
    x_t: f64,
    r_t: f64,
    tan_c: f64,
    xs: f64,
    ys: f64,
    rs: f64,
    x1: f64,
    x2: f64,
    r2: f64,
    tan_b: f64,
    x3: f64,
    xcc: f64,
    ycc: f64,
    rc: f64,
    x_base: f64,
}

impl LanderGeometry {
    pub const fn standard() -> Self {
        LanderGeometry {
            centre: [0.15, 0.0, 0.0],
            box_min: [-4.0, -5.0, -5.0],
            box_max: [10.0, 5.0, 5.0],
            nose_radius: 0.5,
            x_nose: -0.5,
            cone_half_angle_deg: 60.0,
            max_radius: 1.0,
            shoulder_radius: 0.08,
            backshell_angle_deg: 35.0,
            base_radius: 0.4,
            base_corner_radius: 0.08,
        }
    }

    fn profile(&self) -> Profile {
        let rn = self.nose_radius;
        let xc = self.x_nose + rn;
        let (sc, cc) = self.cone_half_angle_deg.to_radians().sin_cos();
        let tan_c = sc / cc;
        let x_t = xc - rn * sc;
        let r_t = rn * cc;
        let rs = self.shoulder_radius;
        let ys = self.max_radius - rs;
        // Shoulder circle tangent to the cone: tangent point (xs − rs·sin, ys + rs·cos).
        let xs = x_t + rs * sc + (ys + rs * cc - r_t) / tan_c;
        let x1 = xs - rs * sc;
        let (sb, cb) = self.backshell_angle_deg.to_radians().sin_cos();
        let tan_b = sb / cb;
        let x2 = xs + rs * sb;
        let r2 = ys + rs * cb;
        // Base corner circle: tangent to the backshell and to the base plane.
        let rc = self.base_corner_radius;
        let ycc = self.base_radius;
        let xcc = x2 + (r2 - ycc - rc * cb) / tan_b - rc * sb;
        let x3 = xcc + rc * sb;
        let x_base = xcc + rc;
        Profile {
            xn: self.x_nose,
            rn,
            xc,
            x_t,
            r_t,
            tan_c,
            xs,
            ys,
            rs,
            x1,
            x2,
            r2,
            tan_b,
            x3,
            xcc,
            ycc,
            rc,
            x_base,
        }
    }

    /// The body's radius at axial position `x`, or `None` beyond nose and base.
    pub fn body_radius_at(&self, x: f64) -> Option<f64> {
        let p = self.profile();
        profile_radius(&p, x)
    }

    /// Whether `p` is inside the (closed) capsule.
    pub fn body_contains(&self, p: [f64; 3]) -> bool {
        let pr = self.profile();
        let rho = (p[1] * p[1] + p[2] * p[2]).sqrt();
        profile_radius(&pr, p[0]).is_some_and(|r| rho <= r)
    }

    /// Axial extent of the body, `(x_nose, x_base)`.
    pub fn body_x_range(&self) -> (f64, f64) {
        let p = self.profile();
        (p.xn, p.x_base)
    }

    /// Whether `p` lies on the far-field box, to within `tol`.
    pub fn on_box(&self, p: [f64; 3], tol: f64) -> bool {
        (0..3)
            .any(|k| (p[k] - self.box_min[k]).abs() <= tol || (p[k] - self.box_max[k]).abs() <= tol)
    }
}

fn profile_radius(p: &Profile, x: f64) -> Option<f64> {
    if !(x >= p.xn && x <= p.x_base) {
        return None;
    }
    Some(if x <= p.x_t {
        (p.rn * p.rn - (x - p.xc) * (x - p.xc)).max(0.0).sqrt()
    } else if x <= p.x1 {
        p.r_t + (x - p.x_t) * p.tan_c
    } else if x <= p.x2 {
        p.ys + (p.rs * p.rs - (x - p.xs) * (x - p.xs)).max(0.0).sqrt()
    } else if x <= p.x3 {
        p.r2 - (x - p.x2) * p.tan_b
    } else {
        p.ycc + (p.rc * p.rc - (x - p.xcc) * (x - p.xcc)).max(0.0).sqrt()
    })
}

/// Statistics of a lander mesh, from its parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct LanderStats {
    /// Cube-sphere resolution: `6 n²` columns.
    pub n: usize,
    /// Cell layers: boundary layer (wedges), hex block, far-field tets (plus 2 transition layers).
    pub layers_bl: usize,
    pub layers_hex: usize,
    pub layers_tet: usize,
    /// Element counts: tets, pyramids, wedges, hexes.
    pub tets: usize,
    pub pyramids: usize,
    pub wedges: usize,
    pub hexes: usize,
    pub vertices: usize,
    /// First wall-normal (radial) spacing, growth ratio and total thickness of the boundary layer.
    pub first_layer_height: f64,
    pub bl_growth: f64,
    pub bl_thickness: f64,
    /// Longest edge over shortest edge of the boundary-layer wedges, smallest and largest.
    pub min_aspect_ratio_bl: f64,
    pub max_aspect_ratio_bl: f64,
}

impl LanderStats {
    pub fn elements(&self) -> usize {
        self.tets + self.pyramids + self.wedges + self.hexes
    }
}

/// Resolution and radial distribution.
struct Layout {
    geo: LanderGeometry,
    n: usize,
    m_bl: usize,
    m_h: usize,
    m_t: usize,
    /// Cell layers.
    m: usize,
    ns: usize,
    nq: usize,
    /// Surface quads (surface vertex ids), counter-clockwise seen from outside.
    quads: Vec<[u32; 4]>,
    /// Per surface vertex: ray direction, body distance, exact box point, box distance, and
    /// the stretching exponent of the outer layers.
    dir: Vec<[f64; 3]>,
    rb: Vec<f64>,
    wbox: Vec<[f64; 3]>,
    rbox: Vec<f64>,
    beta: Vec<f64>,
    /// Boundary-layer node distances from the wall, `0..=m_bl`.
    tbl: Vec<f64>,
    h0: f64,
    q_bl: f64,
    seed: u64,
}

/// Elements per column for a resolution.
fn per_column(m_bl: usize, m_h: usize, m_t: usize) -> usize {
    2 * m_bl + 14 + m_h + 6 * m_t
}

fn choose_resolution(elements: usize) -> (usize, usize, usize, usize) {
    let e = elements.max(100) as f64;
    let n0 = (e / 48.0).cbrt().round().max(2.0) as usize;
    let mut best = (f64::INFINITY, 0, 0, 0, 0);
    for n in n0.saturating_sub(2).max(2)..=n0 + 2 + n0 / 10 {
        let m_bl = ((n as f64 / 4.0).round() as usize).max(2);
        let m_h = ((n as f64 / 4.0).round() as usize).max(1);
        let col = e / (6 * n * n) as f64;
        let m_t = ((col - (2 * m_bl + 14 + m_h) as f64) / 6.0)
            .round()
            .max(1.0) as usize;
        let total = (6 * n * n * per_column(m_bl, m_h, m_t)) as f64;
        let mut score = (total - e).abs() / e + 0.1 * (m_t as f64 / n as f64 - 1.2).abs();
        // Keep pyramids (10 per column) above 1 % of the elements at every size.
        if 10.0 / (per_column(m_bl, m_h, m_t) as f64) < 0.011 {
            score += 1.0;
        }
        if score < best.0 {
            best = (score, n, m_bl, m_h, m_t);
        }
    }
    (best.1, best.2, best.3, best.4)
}

/// The cube-sphere lattice on the surface of `[0,n]³`: unique vertex ids and outward quads.
/// Returns (lattice coordinates per vertex, quads).
#[allow(clippy::needless_range_loop)]
fn cube_surface(n: usize) -> (Vec<[usize; 3]>, Vec<[u32; 4]>) {
    let n1 = n + 1;
    let mut table = vec![vec![u32::MAX; n1 * n1]; 6];
    let mut coords: Vec<[usize; 3]> = Vec::with_capacity(6 * n * n + 2);
    let tangents = |f: usize| -> (usize, usize, usize) {
        let ax = f / 2;
        let (u, v) = match ax {
            0 => (1, 2),
            1 => (0, 2),
            _ => (0, 1),
        };
        (ax, u, v)
    };
    for f in 0..6 {
        let (ax, u, v) = tangents(f);
        for b in 0..n1 {
            for a in 0..n1 {
                let mut l = [0usize; 3];
                l[ax] = (f % 2) * n;
                l[u] = a;
                l[v] = b;
                // Owner: the first face containing the point.
                let g = (0..6).find(|&g| l[g / 2] == (g % 2) * n).unwrap();
                let id = if g < f {
                    let (_, gu, gv) = tangents(g);
                    table[g][l[gu] + n1 * l[gv]]
                } else {
                    coords.push(l);
                    (coords.len() - 1) as u32
                };
                table[f][a + n1 * b] = id;
            }
        }
    }
    let mut quads = Vec::with_capacity(6 * n * n);
    for f in 0..6 {
        let (ax, _, _) = tangents(f);
        // e_u × e_v = ±e_ax; outward is +e_ax on the far side.
        let cross = if ax == 1 { -1 } else { 1 };
        let outward = if f % 2 == 1 { 1 } else { -1 };
        let t = &table[f];
        for b in 0..n {
            for a in 0..n {
                let q = [
                    t[a + n1 * b],
                    t[a + 1 + n1 * b],
                    t[a + 1 + n1 * (b + 1)],
                    t[a + n1 * (b + 1)],
                ];
                quads.push(if cross * outward > 0 {
                    q
                } else {
                    [q[0], q[3], q[2], q[1]]
                });
            }
        }
    }
    (coords, quads)
}

fn stretch(beta: f64, x: f64) -> f64 {
    if beta.abs() < 1e-9 {
        x
    } else {
        (beta * x).exp_m1() / beta.exp_m1()
    }
}

impl Layout {
    fn new(p: &LanderParams) -> Result<Layout, GenerateError> {
        if p.elements > 2_000_000_000 {
            return Err(GenerateError::TooLarge {
                elements: p.elements,
                why: "vertex ids must fit in u32",
            });
        }
        let geo = LanderGeometry::standard();
        let (n, m_bl, m_h, m_t) = choose_resolution(p.elements);
        let m = m_bl + 1 + m_h + 1 + m_t;
        let (coords, quads) = cube_surface(n);
        let ns = coords.len();
        let nq = quads.len();
        let o = geo.centre;
        let prof = geo.profile();
        let lat = |l: usize| -> f64 {
            if l == 0 {
                -1.0
            } else if l == n {
                1.0
            } else {
                (FRAC_PI_4 * (2.0 * l as f64 / n as f64 - 1.0)).tan()
            }
        };
        // Reference tangential spacing at the body and the boundary layer.
        let dref = FRAC_PI_2 * 0.8 / n as f64;
        // Wall aspect ratio of the first layer: 400, lowered above n ≈ 40 (to 150 at n ≥ 55) so
        // the thinnest wedges keep a volume above `Cluster::validate`'s absolute degeneracy
        // tolerance (1e-12 × bounding-box diagonal³) as long as possible.
        let wall_aspect = (2.5e7 / (n as f64).powi(3)).clamp(150.0, 400.0);
        let h0 = dref / wall_aspect;
        let q_bl = if m_bl >= 2 {
            (wall_aspect / 3.0)
                .powf(1.0 / (m_bl - 1) as f64)
                .clamp(1.05, 1.6)
        } else {
            1.0
        };
        let mut tbl = vec![0.0; m_bl + 1];
        for k in 0..m_bl {
            tbl[k + 1] = tbl[k] + h0 * q_bl.powi(k as i32);
        }
        let h_grow = h0 * q_bl.powi(m_bl as i32);
        let outer = m - m_bl;
        let cols: Vec<([f64; 3], f64, [f64; 3], f64)> = coords
            .par_iter()
            .map(|l| {
                let q = [lat(l[0]), lat(l[1]), lat(l[2])];
                let mut w = [0.0; 3];
                for k in 0..3 {
                    w[k] = if q[k] == 1.0 {
                        geo.box_max[k]
                    } else if q[k] == -1.0 {
                        geo.box_min[k]
                    } else if q[k] >= 0.0 {
                        o[k] + q[k] * (geo.box_max[k] - o[k])
                    } else {
                        o[k] + q[k] * (o[k] - geo.box_min[k])
                    };
                }
                let v = [w[0] - o[0], w[1] - o[1], w[2] - o[2]];
                let rbox = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                let d = v.map(|x| x / rbox);
                // Body distance by bisection (the capsule is convex, the centre inside).
                let inside = |t: f64| {
                    let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
                    let rho = (p[1] * p[1] + p[2] * p[2]).sqrt();
                    profile_radius(&prof, p[0]).is_some_and(|r| rho <= r)
                };
                let (mut lo, mut hi) = (0.0, 3.0);
                for _ in 0..64 {
                    let mid = 0.5 * (lo + hi);
                    if inside(mid) {
                        lo = mid
                    } else {
                        hi = mid
                    }
                }
                (d, lo, w, rbox)
            })
            .collect();
        // Longest body-surface edge at each surface vertex: the transition layer above the
        // boundary layer must be at least about that thick, or the centre vertex of a cell on a
        // curved (warped) wall could fall below one of its bottom triangles.
        let body = |s: usize| {
            let (d, rb) = (cols[s].0, cols[s].1);
            [o[0] + rb * d[0], o[1] + rb * d[1], o[2] + rb * d[2]]
        };
        let mut edge = vec![0.0f64; ns];
        for q in &quads {
            for i in 0..4 {
                let (a, b) = (q[i] as usize, q[(i + 1) % 4] as usize);
                let (pa, pb) = (body(a), body(b));
                let l =
                    ((pa[0] - pb[0]).powi(2) + (pa[1] - pb[1]).powi(2) + (pa[2] - pb[2]).powi(2))
                        .sqrt();
                edge[a] = edge[a].max(l);
                edge[b] = edge[b].max(l);
            }
        }
        #[allow(clippy::type_complexity)]
        let cols: Vec<([f64; 3], f64, [f64; 3], f64, f64)> = cols
            .into_par_iter()
            .zip(edge.par_iter())
            .map(|((d, rb, w, rbox), &edge)| {
                let h1 = h_grow.max(0.8 * edge);
                // Outer layers: exponential stretching whose first step continues the BL growth.
                let span = rbox - rb - tbl[m_bl];
                let first = |b: f64| span * stretch(b, 1.0 / outer as f64);
                let beta = if first(0.0) <= h1 {
                    0.0
                } else {
                    let (mut lo, mut hi) = (0.0, 40.0);
                    for _ in 0..60 {
                        let mid = 0.5 * (lo + hi);
                        if first(mid) > h1 {
                            lo = mid
                        } else {
                            hi = mid
                        }
                    }
                    // Keep the far field from getting much coarser than the tangential spacing.
                    lo.min(6.0)
                };
                (d, rb, w, rbox, beta)
            })
            .collect();
        Ok(Layout {
            geo,
            n,
            m_bl,
            m_h,
            m_t,
            m,
            ns,
            nq,
            quads,
            dir: cols.iter().map(|c| c.0).collect(),
            rb: cols.iter().map(|c| c.1).collect(),
            wbox: cols.iter().map(|c| c.2).collect(),
            rbox: cols.iter().map(|c| c.3).collect(),
            // One stretching for all columns (the smallest, so every column's first outer layer
            // is thick enough): per-column exponents would make the layer surfaces wavy, and thin
            // transition cells on a wavy layer can lose their centre vertex's visibility.
            beta: vec![cols.iter().map(|c| c.4).fold(f64::INFINITY, f64::min); ns],
            tbl,
            h0,
            q_bl,
            seed: p.seed,
        })
    }

    /// Distance from the centre of node `k` of column `s`, before jitter.
    fn radius(&self, s: usize, k: usize) -> f64 {
        if k <= self.m_bl {
            self.rb[s] + self.tbl[k]
        } else if k == self.m {
            self.rbox[s]
        } else {
            let t0 = self.tbl[self.m_bl];
            let span = self.rbox[s] - self.rb[s] - t0;
            let x = (k - self.m_bl) as f64 / (self.m - self.m_bl) as f64;
            self.rb[s] + t0 + span * stretch(self.beta[s], x)
        }
    }

    /// First node layer strictly inside the tet region (jittered up to `m - 1`).
    fn jitter_from(&self) -> usize {
        self.m_bl + self.m_h + 3
    }

    fn grid_vertices(&self) -> usize {
        self.ns * (self.m + 1)
    }

    fn vertices(&self) -> usize {
        self.grid_vertices() + 2 * self.nq
    }

    fn position(&self, v: usize) -> [f64; 3] {
        let (k, s) = (v / self.ns, v % self.ns);
        if k == self.m {
            return self.wbox[s];
        }
        let mut r = self.radius(s, k);
        if k >= self.jitter_from() && k < self.m {
            let gap = (self.radius(s, k + 1) - r).min(r - self.radius(s, k - 1));
            let u =
                (splitmix64(self.seed ^ splitmix64(v as u64)) >> 11) as f64 / (1u64 << 53) as f64;
            r += 0.15 * gap * (2.0 * u - 1.0);
        }
        let o = self.geo.centre;
        let d = self.dir[s];
        [o[0] + r * d[0], o[1] + r * d[1], o[2] + r * d[2]]
    }

    /// The hex of cell `(k, q)` in global vertex ids.
    #[inline]
    fn hex(&self, k: usize, q: usize) -> [u32; 8] {
        let b = (k * self.ns) as u32;
        let t = ((k + 1) * self.ns) as u32;
        let s = self.quads[q];
        [
            b + s[0],
            b + s[1],
            b + s[2],
            b + s[3],
            t + s[0],
            t + s[1],
            t + s[2],
            t + s[3],
        ]
    }

    /// Layers of the two transition rows.
    fn transition_layer(&self, which: usize) -> usize {
        if which == 0 {
            self.m_bl
        } else {
            self.m_bl + self.m_h + 1
        }
    }

    fn centre_id(&self, which: usize, q: usize) -> u32 {
        (self.grid_vertices() + which * self.nq + q) as u32
    }

    fn counts(&self) -> [usize; 4] {
        let nq = self.nq;
        [
            (4 + 6 * self.m_t) * nq,
            10 * nq,
            2 * self.m_bl * nq,
            self.m_h * nq,
        ]
    }

    /// Elements produced by a cell of layer `k`.
    fn cell_weight(&self, k: usize) -> u64 {
        if k < self.m_bl {
            2
        } else if k == self.m_bl || k == self.m_bl + self.m_h + 1 {
            7
        } else if k <= self.m_bl + self.m_h {
            1
        } else {
            6
        }
    }

    /// The cell (k·nq + q) of every element, in element order (tets, pyramids, wedges, hexes).
    fn element_cell(&self, t: usize, i: usize) -> usize {
        let nq = self.nq;
        match t {
            0 => {
                if i < 4 * nq {
                    let (which, q) = ((i / 2) / nq, (i / 2) % nq);
                    self.transition_layer(which) * nq + q
                } else {
                    let c = (i - 4 * nq) / 6;
                    (self.m_bl + self.m_h + 2) * nq + c
                }
            }
            1 => {
                let (which, q) = ((i / 5) / nq, (i / 5) % nq);
                self.transition_layer(which) * nq + q
            }
            2 => i / 2,
            _ => (self.m_bl + 1) * nq + i,
        }
    }

    fn elements(&self) -> Elements {
        let nq = self.nq;
        let [nt, np, nw, nh] = self.counts();
        let mut tets = vec![[0u32; 4]; nt];
        let mut pyramids = vec![[0u32; 5]; np];
        let mut wedges = vec![[0u32; 6]; nw];
        let mut hexes = vec![[0u32; 8]; nh];
        wedges.par_chunks_mut(2).enumerate().for_each(|(c, w)| {
            let h = self.hex(c / nq, c % nq);
            w.copy_from_slice(&hex_to_wedges(h));
        });
        hexes.par_iter_mut().enumerate().for_each(|(c, h)| {
            *h = self.hex(self.m_bl + 1 + c / nq, c % nq);
        });
        let (ttrans, tfar) = tets.split_at_mut(4 * nq);
        pyramids
            .par_chunks_mut(5)
            .zip(ttrans.par_chunks_mut(2))
            .enumerate()
            .for_each(|(c, (py, te))| {
                let (which, q) = (c / nq, c % nq);
                let h = self.hex(self.transition_layer(which), q);
                let mut tri = [false; 6];
                tri[if which == 0 { 4 } else { 5 }] = true;
                let (mut a, mut b) = (0, 0);
                hex_centre_split(
                    &h,
                    self.centre_id(which, q),
                    tri,
                    |p| {
                        py[a] = p;
                        a += 1
                    },
                    |t| {
                        te[b] = t;
                        b += 1
                    },
                );
            });
        let k0 = self.m_bl + self.m_h + 2;
        tfar.par_chunks_mut(6).enumerate().for_each(|(c, te)| {
            te.copy_from_slice(&hex_to_tets(self.hex(k0 + c / nq, c % nq)));
        });
        Elements {
            tets,
            pyramids,
            wedges,
            hexes,
        }
    }

    fn positions(&self) -> Vec<[f64; 3]> {
        let ng = self.grid_vertices();
        let mut p: Vec<[f64; 3]> = (0..ng).into_par_iter().map(|v| self.position(v)).collect();
        let centres: Vec<[f64; 3]> = (0..2 * self.nq)
            .into_par_iter()
            .map(|c| {
                let h = self.hex(self.transition_layer(c / self.nq), c % self.nq);
                let mut s = [0.0; 3];
                for &v in &h {
                    for k in 0..3 {
                        s[k] += p[v as usize][k] / 8.0;
                    }
                }
                s
            })
            .collect();
        p.extend(centres);
        p
    }

    fn stats(&self) -> LanderStats {
        let [tets, pyramids, wedges, hexes] = self.counts();
        let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
        if self.m_bl > 0 {
            let (a, b) = (0..self.m_bl * self.nq)
                .into_par_iter()
                .map(|c| {
                    let mut lo = f64::INFINITY;
                    let mut hi = 0.0f64;
                    for w in hex_to_wedges(self.hex(c / self.nq, c % self.nq)) {
                        let p = w.map(|v| self.position(v as usize));
                        let ar = wedge_aspect(&p);
                        lo = lo.min(ar);
                        hi = hi.max(ar);
                    }
                    (lo, hi)
                })
                .reduce(|| (f64::INFINITY, 0.0), |x, y| (x.0.min(y.0), x.1.max(y.1)));
            lo = a;
            hi = b;
        }
        LanderStats {
            n: self.n,
            layers_bl: self.m_bl,
            layers_hex: self.m_h,
            layers_tet: self.m_t,
            tets,
            pyramids,
            wedges,
            hexes,
            vertices: self.vertices(),
            first_layer_height: self.h0,
            bl_growth: self.q_bl,
            bl_thickness: self.tbl[self.m_bl],
            min_aspect_ratio_bl: lo,
            max_aspect_ratio_bl: hi,
        }
    }

    /// Cell-graph partition: greedy growing over the structured cells (radial and lateral
    /// neighbours), weighted by elements per cell. Elements inherit their cell's cluster.
    fn graph_partition(&self, k: usize, seed: u64) -> Vec<u32> {
        let nq = self.nq;
        // Lateral neighbours of each surface quad via shared edges.
        let mut edges: Vec<(u32, u32, u32)> = Vec::with_capacity(4 * nq);
        for (q, s) in self.quads.iter().enumerate() {
            for i in 0..4 {
                let (a, b) = (s[i], s[(i + 1) % 4]);
                edges.push((a.min(b), a.max(b), q as u32));
            }
        }
        edges.par_sort_unstable();
        let mut qn: Vec<Vec<u32>> = vec![Vec::with_capacity(4); nq];
        for w in edges.chunks(2) {
            debug_assert!(w.len() == 2 && w[0].0 == w[1].0 && w[0].1 == w[1].1);
            qn[w[0].2 as usize].push(w[1].2);
            qn[w[1].2 as usize].push(w[0].2);
        }
        let m = self.m;
        grow(
            m * nq,
            k,
            seed,
            |c| self.cell_weight(c / nq),
            |c, out| {
                let (l, q) = (c / nq, c % nq);
                if l > 0 {
                    out.push(c - nq);
                }
                if l + 1 < m {
                    out.push(c + nq);
                }
                out.extend(qn[q].iter().map(|&x| l * nq + x as usize));
            },
        )
    }
}

fn wedge_aspect(p: &[[f64; 3]; 6]) -> f64 {
    const E: [(usize, usize); 9] = [
        (0, 1),
        (1, 2),
        (2, 0),
        (3, 4),
        (4, 5),
        (5, 3),
        (0, 3),
        (1, 4),
        (2, 5),
    ];
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    for (a, b) in E {
        let d = ((p[a][0] - p[b][0]).powi(2)
            + (p[a][1] - p[b][1]).powi(2)
            + (p[a][2] - p[b][2]).powi(2))
        .sqrt();
        lo = lo.min(d);
        hi = hi.max(d);
    }
    hi / lo
}

/// Point fields of the lander at a position: pressure, shock, linear, velocity.
pub(crate) struct Flow {
    geo: LanderGeometry,
    a: f64,
}

impl Flow {
    pub(crate) fn new() -> Flow {
        Flow {
            geo: LanderGeometry::standard(),
            a: 0.75,
        }
    }

    /// Signed distance-like coordinate across the bow shock: negative upstream.
    fn shock_coord(&self, p: [f64; 3]) -> f64 {
        // Billig-style hyperbola: vertex 0.15 ahead of the nose, asymptotic angle 25°.
        let x0 = self.geo.x_nose - 0.15;
        let rc = 1.3;
        let cot2 = 1.0 / 25f64.to_radians().tan().powi(2);
        let rho = (p[1] * p[1] + p[2] * p[2]).sqrt();
        let xs = x0 + rc * cot2 * ((1.0 + rho * rho / (rc * rc * cot2)).sqrt() - 1.0);
        // Shock slope → cosine for a distance-like measure.
        let slope = rho / (rc * (1.0 + rho * rho / (rc * rc * cot2)).sqrt());
        (p[0] - xs) / (1.0 + slope * slope).sqrt()
    }

    /// Potential flow about a sphere of radius `a` at the grid centre, U = 1 along +x, with a wake
    /// deficit behind the base.
    fn velocity(&self, p: [f64; 3]) -> [f64; 3] {
        let o = self.geo.centre;
        let r = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
        let r2 = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).max(1e-6);
        let rr = r2.sqrt();
        let a3 = self.a.powi(3);
        let c = 1.0 + a3 / (2.0 * rr * r2);
        let f = 1.5 * a3 * r[0] / (r2 * r2 * rr);
        let mut u = [c - f * r[0], -f * r[1], -f * r[2]];
        let (_, xb) = self.geo.body_x_range();
        let rho2 = p[1] * p[1] + p[2] * p[2];
        let dx = p[0] - xb;
        let width = 0.6 + 0.08 * dx.max(0.0);
        let onset = 0.5 * (1.0 + (dx / 0.2).tanh());
        let deficit = 0.7 * onset * (-rho2 / (width * width)).exp() / (1.0 + 0.1 * dx.max(0.0));
        u[0] *= 1.0 - deficit;
        // Flow behind the shock is slowed.
        let s = 0.5 * (1.0 + (self.shock_coord(p) / 0.02).tanh());
        u.map(|x| x * (1.0 - 0.3 * s))
    }

    fn sample(&self, p: [f64; 3]) -> (f64, f64, f64, [f64; 3]) {
        let u = self.velocity(p);
        let sc = self.shock_coord(p);
        let shock = 1.0 + 4.0 * 0.5 * (1.0 + (sc / 0.02).tanh());
        // Pressure: Bernoulli on the undisturbed potential flow, behind a smeared shock, decaying
        // downstream of the body.
        let o = self.geo.centre;
        let r = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
        let r2 = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).max(1e-6);
        let rr = r2.sqrt();
        let a3 = self.a.powi(3);
        let c = 1.0 + a3 / (2.0 * rr * r2);
        let f = 1.5 * a3 * r[0] / (r2 * r2 * rr);
        let up = [c - f * r[0], -f * r[1], -f * r[2]];
        let cp = 1.0 - (up[0] * up[0] + up[1] * up[1] + up[2] * up[2]);
        let smooth_shock = 0.5 * (1.0 + (sc / 0.1).tanh());
        // Windward: Bernoulli; leeward (behind the body centre): a low, recovering base pressure.
        let lee = 0.5 * (1.0 + ((p[0] - o[0]) / 0.3).tanh());
        let windward = 0.5 + 0.5 * cp;
        let base = 0.15 + 0.25 * (1.0 - (-(p[0] - o[0]).max(0.0) / 4.0).exp());
        let pressure = 1.0 + 4.0 * smooth_shock * ((1.0 - lee) * windward + lee * base);
        let linear = p[0] + 2.0 * p[1] + 3.0 * p[2];
        (pressure, shock, linear, u)
    }
}

/// The point fields `pressure`, `shock`, `linear`, `velocity` at the given positions.
pub(crate) fn flow_fields(pos: &[[f64; 3]]) -> Vec<Field> {
    let flow = Flow::new();
    let s: Vec<(f64, f64, f64, [f64; 3])> = pos.par_iter().map(|&p| flow.sample(p)).collect();
    vec![
        Field::scalar(
            "pressure",
            Association::Point,
            s.iter().map(|x| x.0).collect(),
        ),
        Field::scalar("shock", Association::Point, s.iter().map(|x| x.1).collect()),
        Field::scalar(
            "linear",
            Association::Point,
            s.iter().map(|x| x.2).collect(),
        ),
        Field {
            name: "velocity".into(),
            association: Association::Point,
            components: 3,
            values: s.iter().flat_map(|x| x.3).collect(),
        },
    ]
}

/// Builds the lander mesh.
pub fn lander(p: &LanderParams) -> Result<Mesh, GenerateError> {
    lander_with_progress(p, &|_, _| {})
}

/// [`lander`] with a progress callback `(stage, fraction of the whole job)`.
pub fn lander_with_progress(
    p: &LanderParams,
    progress: &dyn Fn(&str, f64),
) -> Result<Mesh, GenerateError> {
    progress("layout", 0.0);
    let lay = Layout::new(p)?;
    let total = lay.counts().iter().sum::<usize>();
    if p.clusters == 0 || p.clusters > total {
        return Err(GenerateError::BadClusterCount {
            clusters: p.clusters,
            elements: total,
        });
    }
    progress("vertices", 0.05);
    let positions = lay.positions();
    progress("fields", 0.2);
    let point_fields = flow_fields(&positions);
    progress("elements", 0.35);
    let elements = lay.elements();
    let nv = positions.len();
    let g = Global {
        positions,
        ids: (0..nv as u64).collect(),
        id_source: GlobalIdSource::File,
        elements,
        point_fields,
        cell_fields: Vec::new(),
    };
    progress("partition", 0.55);
    let part = match p.partition {
        Partition::Graph => {
            let cell_part = lay.graph_partition(p.clusters, p.seed);
            let counts = lay.counts();
            let mut part = Vec::with_capacity(total);
            for (t, &n) in counts.iter().enumerate() {
                part.par_extend(
                    (0..n)
                        .into_par_iter()
                        .map(|i| cell_part[lay.element_cell(t, i)]),
                );
            }
            part
        }
        how => assign(&g, p.clusters, how, p.seed)?,
    };
    progress("clusters", 0.75);
    let mesh = build_clusters(&g, &part, p.clusters)?;
    progress("done", 1.0);
    Ok(mesh)
}

/// Statistics of the lander for these parameters (resolution, counts, boundary-layer aspect
/// ratios), without building the mesh.
pub fn lander_stats(p: &LanderParams) -> LanderStats {
    match Layout::new(p) {
        Ok(l) => l.stats(),
        Err(_) => LanderStats {
            n: 0,
            layers_bl: 0,
            layers_hex: 0,
            layers_tet: 0,
            tets: 0,
            pyramids: 0,
            wedges: 0,
            hexes: 0,
            vertices: 0,
            first_layer_height: 0.0,
            bl_growth: 0.0,
            bl_thickness: 0.0,
            min_aspect_ratio_bl: 0.0,
            max_aspect_ratio_bl: 0.0,
        },
    }
}
