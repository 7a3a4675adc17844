//! Small meshes for numerical-stability tests. Every one has the `linear` point field
//! (`x + 2y + 3z`) and global ids (`GlobalIdSource::File`).

use crate::partition::{build_clusters, splitmix64, Global};
use crate::split::{hex_centre_split, hex_to_tets, hex_to_wedges};
use crate::{lander, GenerateError, LanderParams, Partition};
use shellmarch_mesh::{Association, ElemType, Elements, Field, GlobalIdSource, Mesh};

/// Names accepted by [`hard_case`].
pub const HARD_CASES: &[&str] = &[
    "slivers",
    "nonplanar_hex",
    "seam_gap",
    "seam_overlap",
    "inverted",
    "offset_1e5",
    "single_tet",
    "single_hex",
    "unit_cube_tets",
    "roundoff_slivers",
];

/// The elements that `"inverted"` has inverted: (type, index within the type). All other
/// elements of that mesh are positive. Counts: 2 tets, 1 pyramid, 2 wedges, 1 hex.
pub const INVERTED_ELEMENTS: &[(ElemType, usize)] = &[
    (ElemType::Tet, 0),
    (ElemType::Tet, 20),
    (ElemType::Pyramid, 3),
    (ElemType::Wedge, 1),
    (ElemType::Wedge, 6),
    (ElemType::Hex, 2),
];

/// How far `"seam_gap"` pulls its clusters apart and `"seam_overlap"` pushes them into each other
/// (the meshes are unit cubes).
pub const SEAM_OFFSET: f64 = 1e-6;

/// The coordinate offset of `"offset_1e5"`.
pub const OFFSET_1E5: f64 = 1e5;

/// `"slivers"`: the number of sliver tets and the heights of their vertices off the plane
/// (`±10^-(3+i)` for lattice column `i`, 1e-3 down to 1e-7, all edges ≥ 1).
pub const SLIVERS: usize = 16;

/// `"roundoff_slivers"`: every coordinate is offset by this (the flat elements' vertices lie on
/// a plane far from the origin, so their computed volume is round-off).
pub const ROUNDOFF_OFFSET: f64 = 1e5;

/// `"roundoff_slivers"`: the four convex regions the mesh fills exactly, in local coordinates
/// (add [`ROUNDOFF_OFFSET`] to every coordinate): `[x0, x1, sx, sy]` is the region
/// `x ∈ [x0, x1]`, `y ∈ [0, 4]`, `wall ≤ z ≤ ROUNDOFF_TOP` under the wall plane
/// `wall(x, y) = sx·(x − x0) + sy·y`. Regions 0 and 2 have a dyadic wall (flat volumes exactly
/// 0), 1 and 3 an irrational one (flat volumes round-off of either sign; their interior wall
/// vertices are also moved within the wall plane by up to ±0.1 in x and y). Regions 0, 1: hexes on
/// a layer of flat wedges; 2, 3: pyramids and tets on a layer of flat tets.
pub const ROUNDOFF_BOXES: [[f64; 4]; 4] = [
    [0.0, 8.0, 1.0 / 16.0, 0.0],
    [
        10.0,
        18.0,
        std::f64::consts::SQRT_2 / 20.0,
        0.086_602_540_378_443_87,
    ],
    [20.0, 24.0, 1.0 / 16.0, 0.0],
    [
        26.0,
        30.0,
        std::f64::consts::SQRT_2 / 20.0,
        0.086_602_540_378_443_87,
    ],
];

/// `"roundoff_slivers"`: height of the flat top of every region (local z).
pub const ROUNDOFF_TOP: f64 = 2.0;

/// `"nonplanar_hex"`: each vertex of a 4×4×4 hex grid of the unit cube (spacing 0.25) is moved by
/// up to this fraction of the spacing per coordinate, so quad faces are warped.
pub const NONPLANAR_JITTER: f64 = 0.2;

/// One of the hard cases, by name (see [`HARD_CASES`]):
///
/// - `slivers`: a slab of 4×4 octahedra with a sliver tet at each centre (16 slivers, edges ≥ 1,
///   vertex heights ±1e-3 … ±1e-7 off the mid-plane), two tets above and two below each, and tets filling between the
///   octahedra; conforming, all positive.
/// - `nonplanar_hex`: 64 hexes of the unit cube, vertices jittered by ±0.2 of the spacing:
///   positive, conforming, every quad face non-planar: the 4th vertex lies off the plane of the
///   first three by a median 0.17 and at most 0.65 of the 0.25 spacing.
/// - `seam_gap` / `seam_overlap`: a 4×4×4 tet grid of the unit cube in two clusters split at
///   x = ½; cluster 1's seam vertices moved by +1e-6 (gap) or −1e-6 (overlap) in x and given new
///   global ids, so the seams do not match.
/// - `inverted`: a 4×2×2 grid of hexes, wedges, pyramids + tets and tets (by x column) with the
///   elements of [`INVERTED_ELEMENTS`] inverted.
/// - `offset_1e5`: a ~2000-element lander (2 clusters) with every coordinate offset by 1e5.
/// - `roundoff_slivers`: four boxes on tilted walls ([`ROUNDOFF_BOXES`]), every coordinate
///   offset by [`ROUNDOFF_OFFSET`]. On each wall sits a layer of **flat** elements whose
///   vertices all lie on the wall plane, so their exact volume is 0 and the computed one is
///   exactly 0 (dyadic walls) or round-off of either sign (irrational walls): 16 wedges per wedge
///   box (wedge `A B C` with `C` between `A` and `B` on the wall, under two hexes: a boundary-
///   layer cell of zero height), 16 tets per tet box (the four corners of a wall quad, under the
///   two tets of a hex split along the other diagonal; pyramids fill the rest of each hex around
///   its centre). Conforming; every element is wound as if the flat ones had positive height
///   (odd wall vertices of a wedge box and the checkerboard "up" corners of a tet box raised).
/// - `single_tet`: the unit right tet; `single_hex`: the unit cube; `unit_cube_tets`: the unit
///   cube as a 2×2×2 grid of 6-tet cubes (48 tets).
pub fn hard_case(name: &str) -> Result<Mesh, GenerateError> {
    let unit = |i: usize, j: usize, k: usize, n: usize| {
        [
            i as f64 / n as f64,
            j as f64 / n as f64,
            k as f64 / n as f64,
        ]
    };
    match name {
        "single_tet" => {
            let mut e = Elements::default();
            e.tets.push([0, 1, 2, 3]);
            let p = vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [0.0, 0.0, 1.0],
            ];
            one(global(p, e))
        }
        "single_hex" => one(structured(
            [1, 1, 1],
            |i, j, k| unit(i, j, k, 1),
            |_, _, _| Kind::Hex,
        )),
        "unit_cube_tets" => one(structured(
            [2, 2, 2],
            |i, j, k| unit(i, j, k, 2),
            |_, _, _| Kind::Tet,
        )),
        "nonplanar_hex" => one(structured(
            [4, 4, 4],
            |i, j, k| {
                let mut p = unit(i, j, k, 4);
                let id = (i + 5 * (j + 5 * k)) as u64;
                for (c, x) in p.iter_mut().enumerate() {
                    let u = (splitmix64(id * 3 + c as u64 + 77) >> 11) as f64 / (1u64 << 53) as f64;
                    *x += NONPLANAR_JITTER * 0.25 * (2.0 * u - 1.0);
                }
                p
            },
            |_, _, _| Kind::Hex,
        )),
        "seam_gap" => seam(SEAM_OFFSET),
        "seam_overlap" => seam(-SEAM_OFFSET),
        "inverted" => {
            let g = structured(
                [4, 2, 2],
                |i, j, k| unit(i, j, k, 2),
                |i, _, _| [Kind::Hex, Kind::Wedge, Kind::Centre, Kind::Tet][i],
            );
            let mut m = one(g)?;
            let e = &mut m.clusters[0].elements;
            for &(t, i) in INVERTED_ELEMENTS {
                match t {
                    ElemType::Tet => t.reorient(&mut e.tets[i]),
                    ElemType::Pyramid => t.reorient(&mut e.pyramids[i]),
                    ElemType::Wedge => t.reorient(&mut e.wedges[i]),
                    ElemType::Hex => t.reorient(&mut e.hexes[i]),
                }
            }
            Ok(m)
        }
        "slivers" => one(slivers()),
        "roundoff_slivers" => one(roundoff_slivers()),
        "offset_1e5" => {
            let mut m = lander(&LanderParams {
                elements: 2000,
                clusters: 2,
                partition: Partition::Sfc,
                seed: 1,
            })?;
            for c in &mut m.clusters {
                for p in &mut c.positions {
                    for x in p.iter_mut() {
                        *x += OFFSET_1E5;
                    }
                }
                let lin = linear(&c.positions);
                *c.fields.iter_mut().find(|f| f.name == "linear").unwrap() = lin;
            }
            Ok(m)
        }
        _ => Err(GenerateError::UnknownHardCase(name.to_string())),
    }
}

fn linear(p: &[[f64; 3]]) -> Field {
    Field::scalar(
        "linear",
        Association::Point,
        p.iter().map(|p| p[0] + 2.0 * p[1] + 3.0 * p[2]).collect(),
    )
}

fn global(positions: Vec<[f64; 3]>, elements: Elements) -> Global {
    let nv = positions.len();
    let point_fields = vec![linear(&positions)];
    Global {
        positions,
        ids: (0..nv as u64).collect(),
        id_source: GlobalIdSource::File,
        elements,
        point_fields,
        cell_fields: Vec::new(),
    }
}

fn one(g: Global) -> Result<Mesh, GenerateError> {
    let n = g.elements.total();
    build_clusters(&g, &vec![0; n], 1)
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Kind {
    Hex,
    /// Two wedges, triangles on the z faces.
    Wedge,
    Tet,
    /// Pyramids and tets around a centre vertex: accepts any neighbour.
    Centre,
}

/// A structured grid of `n[0]×n[1]×n[2]` cells, each split by its kind. Vertex ids are
/// `i + (nx+1)(j + (ny+1)k)`, so min-id diagonals are parallel along z and the splits conform.
fn structured(
    n: [usize; 3],
    pos: impl Fn(usize, usize, usize) -> [f64; 3],
    kind: impl Fn(usize, usize, usize) -> Kind,
) -> Global {
    let [nx, ny, nz] = n;
    let vid = |i: usize, j: usize, k: usize| (i + (nx + 1) * (j + (ny + 1) * k)) as u32;
    let mut positions = Vec::new();
    for k in 0..=nz {
        for j in 0..=ny {
            for i in 0..=nx {
                positions.push(pos(i, j, k));
            }
        }
    }
    let mut e = Elements::default();
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let h = [
                    vid(i, j, k),
                    vid(i + 1, j, k),
                    vid(i + 1, j + 1, k),
                    vid(i, j + 1, k),
                    vid(i, j, k + 1),
                    vid(i + 1, j, k + 1),
                    vid(i + 1, j + 1, k + 1),
                    vid(i, j + 1, k + 1),
                ];
                match kind(i, j, k) {
                    Kind::Hex => e.hexes.push(h),
                    Kind::Wedge => e.wedges.extend(hex_to_wedges(h)),
                    Kind::Tet => e.tets.extend(hex_to_tets(h)),
                    Kind::Centre => {
                        // Neighbours across faces −x, +x, −y, +y, −z, +z.
                        let nb = [
                            (i > 0).then(|| kind(i - 1, j, k)),
                            (i + 1 < nx).then(|| kind(i + 1, j, k)),
                            (j > 0).then(|| kind(i, j - 1, k)),
                            (j + 1 < ny).then(|| kind(i, j + 1, k)),
                            (k > 0).then(|| kind(i, j, k - 1)),
                            (k + 1 < nz).then(|| kind(i, j, k + 1)),
                        ];
                        let mut tri = [false; 6];
                        for f in 0..6 {
                            tri[f] = match nb[f] {
                                Some(Kind::Tet) => true,
                                Some(Kind::Wedge) => f >= 4,
                                _ => false,
                            };
                        }
                        let c = positions.len() as u32;
                        let mut s = [0.0; 3];
                        for &v in &h {
                            for d in 0..3 {
                                s[d] += positions[v as usize][d] / 8.0;
                            }
                        }
                        positions.push(s);
                        hex_centre_split(&h, c, tri, |p| e.pyramids.push(p), |t| e.tets.push(t));
                    }
                }
            }
        }
    }
    global(positions, e)
}

/// Two clusters of a tet grid, cluster 1's seam vertices moved by `dx` and renumbered.
fn seam(dx: f64) -> Result<Mesh, GenerateError> {
    let n = 4;
    let g = structured(
        [n, n, n],
        |i, j, k| [i as f64 / 4.0, j as f64 / 4.0, k as f64 / 4.0],
        |_, _, _| Kind::Tet,
    );
    // Tets come 6 per cell in cell order (i fastest): cluster by i < n/2.
    let part: Vec<u32> = (0..g.elements.tets.len())
        .map(|t| (((t / 6) % n) >= n / 2) as u32)
        .collect();
    let mut m = build_clusters(&g, &part, 2)?;
    let c = &mut m.clusters[1];
    let nv = g.positions.len() as u64;
    for (p, id) in c.positions.iter_mut().zip(c.global_ids.iter_mut()) {
        if p[0] == 0.5 {
            p[0] += dx;
            *id += nv;
        }
    }
    let lin = linear(&c.positions);
    c.fields[0] = lin;
    Ok(m)
}

/// The sliver slab (see [`hard_case`]).
fn slivers() -> Global {
    let n = 4usize;
    let eps = |i: usize| 10f64.powi(-(3 + i as i32));
    let mut p: Vec<[f64; 3]> = Vec::new();
    // Square lattice vertices (n+1)², heights ±eps by parity.
    for j in 0..=n {
        for i in 0..=n {
            let s = if (i + j) % 2 == 0 { 1.0 } else { -1.0 };
            p.push([i as f64, j as f64, s * eps(i)]);
        }
    }
    let lv = |i: usize, j: usize| (i + (n + 1) * j) as u32;
    let top0 = p.len();
    for j in 0..n {
        for i in 0..n {
            p.push([i as f64 + 0.5, j as f64 + 0.5, 1.0]);
        }
    }
    let bot0 = p.len();
    for j in 0..n {
        for i in 0..n {
            p.push([i as f64 + 0.5, j as f64 + 0.5, -1.0]);
        }
    }
    let top = |i: usize, j: usize| (top0 + i + n * j) as u32;
    let bot = |i: usize, j: usize| (bot0 + i + n * j) as u32;
    let mut tets: Vec<[u32; 4]> = Vec::new();
    let mut slivers = Vec::new();
    for j in 0..n {
        for i in 0..n {
            let q = [lv(i, j), lv(i + 1, j), lv(i + 1, j + 1), lv(i, j + 1)];
            // The up diagonal joins the two corners with positive height.
            let (u0, u1, d0, d1) = if (i + j) % 2 == 0 {
                (q[0], q[2], q[1], q[3])
            } else {
                (q[1], q[3], q[0], q[2])
            };
            slivers.push([u0, u1, d0, d1]);
            tets.push([u0, u1, d0, top(i, j)]);
            tets.push([u0, u1, d1, top(i, j)]);
            tets.push([d0, d1, u0, bot(i, j)]);
            tets.push([d0, d1, u1, bot(i, j)]);
        }
    }
    // Gaps between neighbouring octahedra: one tet above and one below each interior edge.
    for j in 0..n {
        for i in 0..n {
            if i + 1 < n {
                let (a, b) = (lv(i + 1, j), lv(i + 1, j + 1));
                tets.push([a, b, top(i, j), top(i + 1, j)]);
                tets.push([a, b, bot(i, j), bot(i + 1, j)]);
            }
            if j + 1 < n {
                let (a, b) = (lv(i, j + 1), lv(i + 1, j + 1));
                tets.push([a, b, top(i, j), top(i, j + 1)]);
                tets.push([a, b, bot(i, j), bot(i, j + 1)]);
            }
        }
    }
    let mut e = Elements {
        tets: slivers.into_iter().chain(tets).collect(),
        ..Default::default()
    };
    // Orient each tet positively (the construction above fixes only the vertex sets).
    for t in &mut e.tets {
        let q = t.map(|v| p[v as usize]);
        if ElemType::Tet.signed_volume(&q) < 0.0 {
            t.swap(1, 2);
        }
    }
    global(p, e)
}

/// The round-off sliver boxes (see [`hard_case`]).
fn roundoff_slivers() -> Global {
    // Positions twice: `lift` (flat vertices raised or lowered by ±0.25 off the wall) decides
    // every element's winding; then the flat vertices go onto the wall.
    let mut lift: Vec<[f64; 3]> = Vec::new();
    let mut flat: Vec<[f64; 3]> = Vec::new();
    let mut push = |p: [f64; 3], dz: f64| -> u32 {
        flat.push(p);
        lift.push([p[0], p[1], p[2] + dz]);
        (flat.len() - 1) as u32
    };
    let ny = 4usize;
    let mut hexes: Vec<[u32; 8]> = Vec::new();
    let mut wedges: Vec<[u32; 6]> = Vec::new();
    let mut tets: Vec<[u32; 4]> = Vec::new();
    let mut pyramids: Vec<[u32; 5]> = Vec::new();
    for (bx, &[x0, x1, sx, sy]) in ROUNDOFF_BOXES.iter().enumerate() {
        let wall = |x: f64, y: f64| sx * (x - x0) + sy * y;
        let wedge_box = bx < 2;
        let nx = (x1 - x0) as usize;
        let mut w = vec![vec![0u32; ny + 1]; nx + 1];
        let mut t = vec![vec![0u32; ny + 1]; nx + 1];
        for i in 0..=nx {
            for j in 0..=ny {
                let (mut x, mut y) = (x0 + i as f64, j as f64);
                if sy != 0.0 {
                    // Irrational wall: jitter interior wall vertices within the plane (x, y no
                    // longer integers), so every coordinate of a flat element carries rounding.
                    let id = (bx * 1000 + i * 10 + j) as u64;
                    let u = |s: u64| (splitmix64(id * 2 + s) >> 11) as f64 / (1u64 << 53) as f64;
                    if i > 0 && i < nx {
                        x += 0.2 * (u(0) - 0.5);
                    }
                    if j > 0 && j < ny {
                        y += 0.2 * (u(1) - 0.5);
                    }
                }
                let dz = match (wedge_box, i % 2 == 1, (i + j) % 2 == 0) {
                    (true, true, _) => 0.25,
                    (true, false, _) => 0.0,
                    (false, _, true) => 0.25,
                    (false, _, false) => -0.25,
                };
                w[i][j] = push([x, y, wall(x, y)], dz);
                t[i][j] = push([x0 + i as f64, j as f64, ROUNDOFF_TOP], 0.0);
            }
        }
        for j in 0..ny {
            for i in 0..nx {
                let h = [
                    w[i][j],
                    w[i + 1][j],
                    w[i + 1][j + 1],
                    w[i][j + 1],
                    t[i][j],
                    t[i + 1][j],
                    t[i + 1][j + 1],
                    t[i][j + 1],
                ];
                if wedge_box {
                    // A flat wedge under every pair of hexes.
                    hexes.push(h);
                    if i % 2 == 0 {
                        let (a, c, b) = (i, i + 1, i + 2);
                        wedges.push([
                            w[a][j],
                            w[b][j],
                            w[c][j],
                            w[a][j + 1],
                            w[b][j + 1],
                            w[c][j + 1],
                        ]);
                    }
                    continue;
                }
                // A flat tet under a hex split around its centre: the hex's bottom face along
                // the diagonal of the "up" corners, the flat tet's wall faces along the other.
                let (u0, u1, d0, d1) = if (i + j) % 2 == 0 {
                    (h[0], h[2], h[1], h[3])
                } else {
                    (h[1], h[3], h[0], h[2])
                };
                let (x, y) = (x0 + i as f64 + 0.5, j as f64 + 0.5);
                let c = push([x, y, 0.5 * (wall(x, y) + ROUNDOFF_TOP)], 0.0);
                tets.push([u0, u1, d0, d1]);
                tets.push([u0, u1, d0, c]);
                tets.push([u0, u1, d1, c]);
                for (f, face) in ElemType::Hex.faces().iter().enumerate() {
                    if f == 4 {
                        continue; // the bottom (wall side) face: the two tets above
                    }
                    let q = face.iter().map(|&k| h[k as usize]).collect::<Vec<_>>();
                    pyramids.push([q[0], q[1], q[2], q[3], c]);
                }
            }
        }
    }
    fn orient<const N: usize>(t: ElemType, v: &mut [[u32; N]], p: &[[f64; 3]]) {
        for el in v {
            let q: Vec<[f64; 3]> = el.iter().map(|&k| p[k as usize]).collect();
            if t.signed_volume(&q) < 0.0 {
                t.reorient(el);
            }
        }
    }
    orient(ElemType::Tet, &mut tets, &lift);
    orient(ElemType::Pyramid, &mut pyramids, &lift);
    orient(ElemType::Wedge, &mut wedges, &lift);
    orient(ElemType::Hex, &mut hexes, &lift);
    let e = Elements {
        tets,
        pyramids,
        wedges,
        hexes,
    };
    for p in &mut flat {
        for x in p.iter_mut() {
            *x += ROUNDOFF_OFFSET;
        }
    }
    global(flat, e)
}
