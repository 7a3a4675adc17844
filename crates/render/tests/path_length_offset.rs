//! `mode = "path_length"` through the renderer against the exact chord through the mesh's own
//! boundary polyhedron, on every traversal this machine has (`cpu` always; `compute_bvh`,
//! `rt_pipeline`, `ray_query` on a Vulkan device that has them — lavapipe has all three), with the
//! camera outside, with mesh and camera translated by 1e5, and with the camera inside the mesh.
//!
//! The reference is computed here, independently of the code under test: the boundary faces are
//! the element faces (`ElemType::faces`, VTK order) whose sorted global vertex ids occur exactly
//! once in the whole mesh (a `HashMap`, no topology crate; seam faces between clusters occur twice
//! and cancel); quads are split along the diagonal through their smallest global id (the
//! convention of `docs/architecture.md`, reimplemented); the polyhedron is checked closed (every
//! edge in exactly two boundary triangles); each pixel ray (the camera's f64 rays) is intersected
//! in f64 with every boundary triangle, the hits sorted, and the inside intervals summed (parity:
//! an odd count means the eye is inside, the first interval starts at the eye).
//!
//! Tolerance: |Δ| ≤ 1e-6·diameter + 1e-5·chord + spread, for every pixel whose ray passes no
//! closer than `EDGE_CLEARANCE`·diameter to every boundary edge (quad diagonals included),
//! computed here by a segment-to-ray distance. `spread` is the chord's own sensitivity to the
//! ray's direction: the largest change of the f64 chord when the direction is tilted by
//! `DIR_EPS` in four directions perpendicular to it. Why: the GPU traces the pixel rule evaluated
//! in f32 in the shader (basis rounded to f32, a few products and sums, one division and one
//! inverse square root, which Vulkan allows to be 2.5 and 2 ulps off: not correctly rounded on
//! NVIDIA), so its direction lies within a few f32 ulps of the f64 ray's, ≲ 1e-6·diameter of
//! lateral offset at these distances. Where a ray crosses faces at a grazing angle near the
//! silhouette the chord changes by ~50× that offset (a 0.38-long chord on the capsule's flank,
//! measured on an H200: 3.4e-5 from the f64 chord); `spread` admits that there and is far
//! below the other terms elsewhere (at most 5 % of the tested pixels may have a spread above
//! 1e-5·diameter, ten times the tolerance's first term, asserted, so the widened tolerance stays
//! the exception; the spread's median and 95th percentile are printed). The clearance: 1e-4·diameter is ≥ 100× the offset, so no tested ray can change
//! sides of a boundary edge between the reference and the renderer. Rays closer than that may
//! legitimately differ (a silhouette graze counted or not).
//!
//! GPU traversals print `SKIP ...` when the device lacks them; no Vulkan device at all is a
//! failure with `SHELLMARCH_REQUIRE_GPU=1`. Known wrong results on a named driver are listed in
//! `tests/gpu-expected-failures.toml` (XFAIL).

mod common;

use std::collections::HashMap;
use std::path::Path;

use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_mesh::{ElemType, Mesh};
use shellmarch_render::camera::Camera;
use shellmarch_render::scene::Scene;
use shellmarch_render::RenderError;
use shellmarch_testkit::Feature;

/// Minimum distance (× scene diameter) between a tested pixel's ray and every boundary edge.
const EDGE_CLEARANCE: f64 = 1e-4;

/// Tilt of the ray direction (radians) over which the reference's sensitivity is measured: 4 f32
/// ulps of a unit vector's components (2⁻²⁴ ≈ 6e-8 each), the GPU pixel rule's error bound.
const DIR_EPS: f64 = 2.5e-7;

type V3 = [f64; 3];

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn add_scaled(a: V3, d: V3, t: f64) -> V3 {
    [a[0] + d[0] * t, a[1] + d[1] * t, a[2] + d[2] * t]
}

/// The boundary polyhedron: triangles (f64 positions) and their edges (each once).
struct Boundary {
    tris: Vec<[V3; 3]>,
    edges: Vec<(V3, V3)>,
}

/// How often a face occurs, and its vertices in face order as (global id, position).
type FaceUse = (u32, Vec<(u64, V3)>);

fn boundary(mesh: &Mesh) -> Boundary {
    // Sorted global ids of a face → (occurrences, its vertices in face order as (gid, position)).
    let mut faces: HashMap<Vec<u64>, FaceUse> = HashMap::new();
    for c in &mesh.clusters {
        let e = &c.elements;
        let mut add = |t: ElemType, conn: &[u32]| {
            for f in t.faces() {
                let verts: Vec<(u64, V3)> = f
                    .iter()
                    .map(|&l| {
                        let v = conn[l as usize] as usize;
                        (c.global_ids[v], c.positions[v])
                    })
                    .collect();
                let mut key: Vec<u64> = verts.iter().map(|v| v.0).collect();
                key.sort_unstable();
                let ent = faces.entry(key).or_insert((0, verts));
                ent.0 += 1;
            }
        };
        e.tets.iter().for_each(|v| add(ElemType::Tet, v));
        e.pyramids.iter().for_each(|v| add(ElemType::Pyramid, v));
        e.wedges.iter().for_each(|v| add(ElemType::Wedge, v));
        e.hexes.iter().for_each(|v| add(ElemType::Hex, v));
    }
    assert!(
        faces.values().all(|f| f.0 <= 2),
        "a face shared by more than two elements"
    );
    let mut tris = Vec::new();
    let mut tri_ids = Vec::new();
    for (_, verts) in faces.values().filter(|f| f.0 == 1) {
        let g: Vec<u64> = verts.iter().map(|v| v.0).collect();
        let p: Vec<V3> = verts.iter().map(|v| v.1).collect();
        match verts.len() {
            3 => {
                tris.push([p[0], p[1], p[2]]);
                tri_ids.push([g[0], g[1], g[2]]);
            }
            4 => {
                // Diagonal through the vertex with the smallest global id.
                let m = (0..4).min_by_key(|&k| g[k]).unwrap();
                let (a, b, c, d) = (m, (m + 1) % 4, (m + 2) % 4, (m + 3) % 4);
                tris.push([p[a], p[b], p[c]]);
                tris.push([p[a], p[c], p[d]]);
                tri_ids.push([g[a], g[b], g[c]]);
                tri_ids.push([g[a], g[c], g[d]]);
            }
            n => panic!("face with {n} vertices"),
        }
    }
    // Closed: every edge of the triangulated boundary lies in exactly two triangles.
    let mut edge_count: HashMap<(u64, u64), (u32, V3, V3)> = HashMap::new();
    for (t, ids) in tris.iter().zip(&tri_ids) {
        for k in 0..3 {
            let (i, j) = (ids[k], ids[(k + 1) % 3]);
            let key = (i.min(j), i.max(j));
            edge_count.entry(key).or_insert((0, t[k], t[(k + 1) % 3])).0 += 1;
        }
    }
    let open = edge_count.values().filter(|e| e.0 != 2).count();
    assert_eq!(open, 0, "the boundary polyhedron is not closed");
    Boundary {
        tris,
        edges: edge_count.values().map(|e| (e.1, e.2)).collect(),
    }
}

/// Ray parameter of the hit of (o, d) with triangle t (f64 Möller–Trumbore, both sides), t > 0.
fn hit(o: V3, d: V3, t: &[V3; 3]) -> Option<f64> {
    let e1 = sub(t[1], t[0]);
    let e2 = sub(t[2], t[0]);
    let p = cross(d, e2);
    let det = dot(e1, p);
    if det == 0.0 {
        return None;
    }
    let s = sub(o, t[0]);
    let u = dot(s, p) / det;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let q = cross(s, e1);
    let v = dot(d, q) / det;
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    let tt = dot(e2, q) / det;
    (tt > 0.0).then_some(tt)
}

/// The chord: summed inside intervals along the ray from the eye.
fn chord(b: &Boundary, o: V3, d: V3) -> f64 {
    let mut ts: Vec<f64> = b.tris.iter().filter_map(|t| hit(o, d, t)).collect();
    ts.sort_by(f64::total_cmp);
    if ts.len() % 2 == 1 {
        ts.insert(0, 0.0);
    }
    ts.chunks_exact(2).map(|w| w[1] - w[0]).sum()
}

/// Distance between the half-line o + t·d (t ≥ 0, |d| = 1) and the segment [a, b].
fn ray_segment_distance(o: V3, d: V3, a: V3, b: V3) -> f64 {
    // Closest points of the two lines, clamped (Ericson, Real-Time Collision Detection 5.1.9):
    // segment 1 = the ray up to a far point, segment 2 = [a, b].
    let far = 1e3 * (dot(sub(a, o), sub(a, o)).sqrt() + dot(sub(b, o), sub(b, o)).sqrt() + 1.0);
    let d1 = [d[0] * far, d[1] * far, d[2] * far];
    let d2 = sub(b, a);
    let r = sub(o, a);
    let (aa, ee, f) = (dot(d1, d1), dot(d2, d2), dot(d2, r));
    let c = dot(d1, r);
    let bb = dot(d1, d2);
    let (s, t);
    if ee <= 0.0 {
        s = (-c / aa).clamp(0.0, 1.0);
        t = 0.0;
    } else {
        let den = aa * ee - bb * bb;
        let mut s0 = if den > 0.0 {
            ((bb * f - c * ee) / den).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let mut t0 = (bb * s0 + f) / ee;
        if t0 < 0.0 {
            t0 = 0.0;
            s0 = (-c / aa).clamp(0.0, 1.0);
        } else if t0 > 1.0 {
            t0 = 1.0;
            s0 = ((bb - c) / aa).clamp(0.0, 1.0);
        }
        s = s0;
        t = t0;
    }
    let p = add_scaled(o, d1, s);
    let q = add_scaled(a, d2, t);
    let w = sub(p, q);
    dot(w, w).sqrt()
}

fn note(msg: &str) {
    shellmarch_testkit::note(msg);
}

/// The renderer's own device (one per process), for its name and driver.
fn device() -> Result<shellmarch_vk::Context, String> {
    shellmarch_render::gpu_frame::open_device(true, &shellmarch_testkit::device_options())
        .map_err(|e| e.to_string())
}

fn scene(cam: &Camera, render: &str) -> Scene {
    let text = format!(
        "[mesh]\npath = \"memory\"\nfield = \"linear\"\n[camera]\neye = {:?}\ntarget = {:?}\nup = \
         {:?}\nfovy_deg = {}\nwidth = {}\nheight = {}\n[render]\nmode = \"path_length\"\n{render}",
        cam.eye, cam.target, cam.up, cam.fovy_deg, cam.width, cam.height
    );
    Scene::parse(&text, Path::new("path-length-offset.toml")).unwrap()
}

/// Renders; `Ok(None)` when the backend/traversal is unavailable here (then a SKIP line).
fn render(mesh: &Mesh, sc: &Scene, what: &str) -> Option<(Vec<f32>, u64)> {
    let (rep, ch) = match common::try_render(mesh, sc) {
        Ok(r) => r,
        Err(RenderError::Unsupported(m)) => {
            let test = format!("path_length_offset ({what})");
            // No device at all (a failure under SHELLMARCH_REQUIRE_GPU=1), or a device without
            // this traversal (a SKIP naming the feature).
            match device() {
                Err(e) => shellmarch_testkit::skip_no_device(&test, &format!("{e}; {m}")),
                Ok(ctx) => {
                    let feature = if what.ends_with("ray_query") {
                        Feature::RayQuery
                    } else {
                        Feature::RtPipeline
                    };
                    shellmarch_testkit::skip_lacking(
                        &test,
                        &ctx.features().device_name,
                        feature,
                        &m,
                    )
                }
            }
            return None;
        }
        Err(e) => panic!("{what}: {e}"),
    };
    Some((ch["R"].clone(), rep.lost_segments))
}

fn translated(mesh: &Mesh, off: f64) -> Mesh {
    let mut m = mesh.clone();
    for c in &mut m.clusters {
        for p in &mut c.positions {
            p.iter_mut().for_each(|x| *x += off);
        }
    }
    m
}

fn shift(cam: &Camera, off: f64) -> Camera {
    Camera {
        eye: cam.eye.map(|x| x + off),
        target: cam.target.map(|x| x + off),
        ..*cam
    }
}

/// The traversals: (name, `[render]` keys).
const TRAVERSALS: [(&str, &str); 4] = [
    ("cpu", "backend = \"cpu\"\n"),
    (
        "compute_bvh",
        "backend = \"vulkan\"\ntraversal = \"compute_bvh\"\n",
    ),
    (
        "rt_pipeline",
        "backend = \"vulkan\"\ntraversal = \"rt_pipeline\"\n",
    ),
    (
        "ray_query",
        "backend = \"vulkan\"\ntraversal = \"ray_query\"\n",
    ),
];

/// The largest change of the chord along (o, d) when d is tilted by `DIR_EPS` towards ±u and ±v
/// (an orthonormal pair perpendicular to d).
fn spread(b: &Boundary, o: V3, d: V3, c: f64) -> f64 {
    let a = if d[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let u = cross(d, a);
    let nu = dot(u, u).sqrt();
    let u = [u[0] / nu, u[1] / nu, u[2] / nu];
    let v = cross(d, u);
    [u, v]
        .iter()
        .flat_map(|w| [1.0, -1.0].map(|s| add_scaled(d, *w, s * DIR_EPS)))
        .map(|dt| {
            let n = dot(dt, dt).sqrt();
            (chord(b, o, [dt[0] / n, dt[1] / n, dt[2] / n]) - c).abs()
        })
        .fold(0.0, f64::max)
}

/// Per pixel: the reference chord and its `spread`, or `None` where the ray passes within the
/// clearance of a boundary edge.
fn reference(b: &Boundary, cam: &Camera, diameter: f64) -> (Vec<Option<(f64, f64)>>, usize) {
    let g = cam.basis();
    let mut out = Vec::new();
    let mut inside = 0;
    for j in 0..cam.height {
        for i in 0..cam.width {
            let d = g.dir(i, j);
            let near = b
                .edges
                .iter()
                .map(|e| ray_segment_distance(g.eye, d, e.0, e.1))
                .fold(f64::INFINITY, f64::min);
            if near < EDGE_CLEARANCE * diameter {
                out.push(None);
                continue;
            }
            let c = chord(b, g.eye, d);
            inside += (c > 0.0) as usize;
            out.push(Some((c, spread(b, g.eye, d, c))));
        }
    }
    (out, inside)
}

/// Checks every traversal of this machine on `mesh` from `cam`; `test` (the test function) and
/// the traversal name the case in tests/gpu-expected-failures.toml. Returns how many ran.
fn check(test: &str, name: &str, mesh: &Mesh, cam: &Camera, min_inside: usize) -> usize {
    let bd = mesh.bounds().unwrap();
    let diameter = (0..3)
        .map(|k| (bd[k + 3] - bd[k]).powi(2))
        .sum::<f64>()
        .sqrt();
    let b = boundary(mesh);
    let (want, hitting) = reference(&b, cam, diameter);
    let tested = want.iter().filter(|w| w.is_some()).count();
    let excluded = want.len() - tested;
    let mut spreads: Vec<f64> = want.iter().flatten().map(|w| w.1).collect();
    spreads.sort_by(f64::total_cmp);
    let pct = |q: f64| spreads[((spreads.len() - 1) as f64 * q) as usize];
    let sensitive = spreads.iter().filter(|&&x| x > 1e-5 * diameter).count();
    note(&format!(
        "{name}: chord spread under a {DIR_EPS:e} tilt: median {:.2e}, 95th percentile {:.2e}, max \
         {:.2e}; {sensitive} pixels above 1e-5·diameter",
        pct(0.5),
        pct(0.95),
        pct(1.0)
    ));
    assert!(
        sensitive * 20 <= tested,
        "{name}: {sensitive} of {tested} tested pixels have a chord spread above 1e-5·diameter"
    );
    // The clearance leaves most of the image to test, and the image sees the mesh.
    assert!(
        tested * 10 >= want.len() * 9,
        "{name}: only {tested} of {} pixels clear the edges",
        want.len()
    );
    assert!(
        hitting >= min_inside,
        "{name}: only {hitting} tested rays cross the mesh"
    );
    let mut ran = 0;
    for (trav, keys) in TRAVERSALS {
        let what = format!("{name}, {trav}");
        let Some((img, lost)) = render(mesh, &scene(cam, keys), &what) else {
            continue;
        };
        ran += 1;
        let run = || compare(&what, &want, &img, lost, cam, diameter);
        match device() {
            Ok(ctx) if trav != "cpu" => shellmarch_testkit::expect(test, trav, ctx.features(), run),
            _ => run(),
        }
        note(&format!(
            "{what}: {tested} pixels tested ({hitting} crossing the mesh, {excluded} within \
             {EDGE_CLEARANCE}·diameter of an edge, {sensitive} with a chord spread above \
             1e-5·diameter)"
        ));
    }
    ran
}

/// Every tested pixel of `img` against its reference chord `want` (chord, spread).
fn compare(
    what: &str,
    want: &[Option<(f64, f64)>],
    img: &[f32],
    lost: u64,
    cam: &Camera,
    diameter: f64,
) {
    let mut worst = 0f64;
    let mut worst_ratio = 0f64;
    for (p, w) in want.iter().enumerate() {
        let Some((w, spread)) = *w else { continue };
        let got = img[p] as f64;
        let err = (got - w).abs();
        let tol = 1e-6 * diameter + 1e-5 * w + spread;
        worst = worst.max(err);
        worst_ratio = worst_ratio.max(err / tol);
        assert!(
            err <= tol,
            "{what}: pixel {p} ({}, {}): path length {got} vs chord {w} (|Δ| {err:.3e} > \
             {tol:.3e}); lost segments {lost}",
            p as u32 % cam.width,
            p as u32 / cam.width
        );
    }
    note(&format!(
        "{what}: max |Δ| {worst:.3e} (diameter {diameter:.3}), max |Δ|/tol {worst_ratio:.3}, \
         lost segments {lost}"
    ));
}

fn mesh() -> Mesh {
    // Non-convex (the capsule is a hole in the box) and interleaved: every ray re-enters every
    // cluster, and seam faces between clusters must cancel in the boundary.
    lander(&LanderParams {
        elements: 3000,
        clusters: 4,
        partition: Partition::Interleaved,
        seed: 3,
    })
    .unwrap()
}

fn outside_cam(m: &Mesh) -> Camera {
    let b = m.bounds().unwrap();
    let mut cam = Camera::framing(&b, 40, 32);
    // Oblique, so that few rays run along the box's axis-aligned faces.
    cam.eye = [
        cam.eye[0] + 0.17 * (b[3] - b[0]),
        cam.eye[1] + 0.23 * (b[4] - b[1]),
        cam.eye[2] + 0.11 * (b[5] - b[2]),
    ];
    cam
}

fn inside_cam(m: &Mesh) -> Camera {
    let b = m.bounds().unwrap();
    let c = [
        0.5 * (b[0] + b[3]),
        0.5 * (b[1] + b[4]),
        0.5 * (b[2] + b[5]),
    ];
    Camera {
        eye: [c[0] + 0.31 * (b[3] - b[0]), c[1] + 0.07, c[2] + 0.013],
        target: c,
        up: [0.0, 0.0, 1.0],
        fovy_deg: 70.0,
        width: 32,
        height: 24,
    }
}

#[test]
fn path_length_equals_the_boundary_chord_at_the_origin() {
    let m = mesh();
    let cam = outside_cam(&m);
    assert!(
        check(
            "path_length_equals_the_boundary_chord_at_the_origin",
            "lander, origin",
            &m,
            &cam,
            40 * 32 / 4
        ) >= 1
    );
}

#[test]
fn path_length_equals_the_boundary_chord_translated_by_1e5() {
    let m = mesh();
    let cam = outside_cam(&m);
    let off = 1e5;
    assert!(
        check(
            "path_length_equals_the_boundary_chord_translated_by_1e5",
            "lander, +1e5",
            &translated(&m, off),
            &shift(&cam, off),
            40 * 32 / 4
        ) >= 1
    );
}

#[test]
fn path_length_equals_the_boundary_chord_with_the_eye_inside() {
    let m = mesh();
    let cam = inside_cam(&m);
    // The eye is inside the mesh: every ray starts inside (odd hit counts).
    let b = boundary(&m);
    let g = cam.basis();
    let d = g.dir(cam.width / 2, cam.height / 2);
    let n = b.tris.iter().filter_map(|t| hit(g.eye, d, t)).count();
    assert!(n % 2 == 1, "the eye is not inside the mesh ({n} hits)");
    assert!(
        check(
            "path_length_equals_the_boundary_chord_with_the_eye_inside",
            "lander, eye inside",
            &m,
            &cam,
            32 * 24 * 9 / 10
        ) >= 1
    );
    // And translated.
    let off = 1e5;
    assert!(
        check(
            "path_length_equals_the_boundary_chord_with_the_eye_inside",
            "lander, eye inside, +1e5",
            &translated(&m, off),
            &shift(&cam, off),
            32 * 24 * 9 / 10
        ) >= 1
    );
}
