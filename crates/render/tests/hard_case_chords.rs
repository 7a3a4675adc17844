//! Every hard case whose shape is known exactly, through the CPU path in `path_length` mode:
//! no lost segments, and each pixel's path length equals the chord of the known solid,
//! computed here by clipping the pixel's ray against the solid's half-spaces (Cyrus–Beck), with
//! no mesh code involved:
//!
//! - `single_tet`: the tet x, y, z ≥ 0, x + y + z ≤ 1;
//! - `single_hex`, `unit_cube_tets`: the unit cube;
//! - `seam_gap` / `seam_overlap`: the unit cube whose half x > ½ has its x = ½ face moved by
//!   +/− `SEAM_OFFSET`: the chord minus / plus the ray's length inside that sliver of x;
//! - `inverted` with `mesh.repair = true`: the box [0, 2] × [0, 1]² (4 × 2 × 2 cells of ½),
//!   every inverted element reoriented. A repair that left an element inside out, or dropped
//!   it, changes the chords through it.
//!
//! Tolerance: |Δ| ≤ 1e-6·chord + 1e-7 on every pixel. The CPU path intersects f64 rays with f64
//! faces (relative error ~1e-15), and the EXR stores f32 (relative rounding 6e-8 of the value,
//! ≤ 2.6e-7 absolute for chords ≤ √3·… ≤ 3.5): 1e-6·chord is ~16× that rounding; 1e-7 covers the
//! f32 rounding of short chords and grazing rays, where the chord tends to 0 on both sides.

mod common;

use std::path::Path;

use shellmarch_generate::{hard_case, SEAM_OFFSET};
use shellmarch_render::camera::Camera;
use shellmarch_render::scene::Scene;

/// A half-space n·x ≤ c.
type Half = ([f64; 3], f64);

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Length of the ray eye + t·d (t ≥ 0, d unit) inside the convex solid ∩ half-spaces.
fn chord(hs: &[Half], eye: [f64; 3], d: [f64; 3]) -> f64 {
    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
    for &(n, c) in hs {
        let den = dot(n, d);
        let num = c - dot(n, eye);
        if den == 0.0 {
            if num < 0.0 {
                return 0.0;
            }
            continue;
        }
        let t = num / den;
        if den > 0.0 {
            t1 = t1.min(t);
        } else {
            t0 = t0.max(t);
        }
    }
    (t1 - t0).max(0.0)
}

fn boxed(lo: [f64; 3], hi: [f64; 3]) -> Vec<Half> {
    let mut v = Vec::new();
    for k in 0..3 {
        let mut n = [0.0; 3];
        n[k] = 1.0;
        v.push((n, hi[k]));
        n[k] = -1.0;
        v.push((n, -lo[k]));
    }
    v
}

/// The reference path length of one ray through the named hard case.
fn reference(name: &str, eye: [f64; 3], d: [f64; 3]) -> f64 {
    let cube = boxed([0.0; 3], [1.0; 3]);
    match name {
        "single_tet" => chord(
            &[
                ([-1.0, 0.0, 0.0], 0.0),
                ([0.0, -1.0, 0.0], 0.0),
                ([0.0, 0.0, -1.0], 0.0),
                ([1.0, 1.0, 1.0], 1.0),
            ],
            eye,
            d,
        ),
        "single_hex" | "unit_cube_tets" => chord(&cube, eye, d),
        "seam_gap" | "seam_overlap" => {
            // The sliver between x = ½ and x = ½ ± offset, inside the cube's y-z extent.
            let (a, b) = if name == "seam_gap" {
                (0.5, 0.5 + SEAM_OFFSET)
            } else {
                (0.5 - SEAM_OFFSET, 0.5)
            };
            let sliver = chord(&boxed([a, 0.0, 0.0], [b, 1.0, 1.0]), eye, d);
            // Only the x > ½ half's face at x = ½ moves; its far face stays at x = 1.
            let whole = chord(&cube, eye, d);
            if name == "seam_gap" {
                whole - sliver
            } else {
                whole + sliver
            }
        }
        "inverted" => chord(&boxed([0.0; 3], [2.0, 1.0, 1.0]), eye, d),
        other => panic!("no reference for {other}"),
    }
}

fn scene(cam: &Camera, repair: bool) -> Scene {
    let text = format!(
        "[mesh]\npath = \"memory\"\nfield = \"linear\"\nrepair = {repair}\n[camera]\neye = {:?}\n\
         target = {:?}\nup = {:?}\nfovy_deg = {}\nwidth = {}\nheight = {}\n[render]\n\
         mode = \"path_length\"\nbackend = \"cpu\"\n",
        cam.eye, cam.target, cam.up, cam.fovy_deg, cam.width, cam.height
    );
    Scene::parse(&text, Path::new("hard-case-chords.toml")).unwrap()
}

fn check(name: &str, bounds: [f64; 6], repair: bool) {
    let mesh = hard_case(name).unwrap();
    let b = mesh.bounds().unwrap();
    for k in 0..6 {
        // The generator's stated shape (the seam cases move an inner face only).
        assert!((b[k] - bounds[k]).abs() <= 1e-12, "{name}: bounds {b:?}");
    }
    let c = [
        0.5 * (b[0] + b[3]),
        0.5 * (b[1] + b[4]),
        0.5 * (b[2] + b[5]),
    ];
    let r = ((b[3] - b[0]).powi(2) + (b[4] - b[1]).powi(2) + (b[5] - b[2]).powi(2)).sqrt();
    // Two oblique views (none along an axis or a face diagonal).
    for dir in [[1.0, -1.7, 0.8], [-0.6, 0.9, 1.3]] {
        let l = dot(dir, dir).sqrt();
        let cam = Camera {
            eye: [
                c[0] + 1.6 * r * dir[0] / l,
                c[1] + 1.6 * r * dir[1] / l,
                c[2] + 1.6 * r * dir[2] / l,
            ],
            target: c,
            up: [0.0, 0.0, 1.0],
            fovy_deg: 40.0,
            width: 40,
            height: 36,
        };
        let (rep, ch) = common::try_render(&mesh, &scene(&cam, repair))
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(rep.lost_segments, 0, "{name} from {dir:?}: lost segments");
        let g = cam.basis();
        let (mut hits, mut worst) = (0usize, 0f64);
        for j in 0..cam.height {
            for i in 0..cam.width {
                let want = reference(name, g.eye, g.dir(i, j));
                let got = ch["R"][(j * cam.width + i) as usize] as f64;
                let err = (got - want).abs();
                let tol = 1e-6 * want + 1e-7;
                assert!(
                    err <= tol,
                    "{name} from {dir:?}: pixel ({i}, {j}): path length {got} vs chord {want} \
                     (|Δ| {err:.3e} > {tol:.3e})"
                );
                hits += (want > 0.0) as usize;
                worst = worst.max(err);
            }
        }
        assert!(
            hits * 10 >= (cam.width * cam.height) as usize,
            "{name}: only {hits} rays meet the solid"
        );
        shellmarch_testkit::note(&format!(
            "{name} from {dir:?}: {hits} rays through the solid, max |Δ| {worst:.2e}"
        ));
    }
}

#[test]
fn single_tet_matches_its_chords() {
    check("single_tet", [0.0, 0.0, 0.0, 1.0, 1.0, 1.0], false);
}

#[test]
fn unit_cubes_match_their_chords() {
    check("single_hex", [0.0, 0.0, 0.0, 1.0, 1.0, 1.0], false);
    check("unit_cube_tets", [0.0, 0.0, 0.0, 1.0, 1.0, 1.0], false);
}

#[test]
fn seam_gap_and_overlap_match_their_chords() {
    check("seam_gap", [0.0, 0.0, 0.0, 1.0, 1.0, 1.0], false);
    check("seam_overlap", [0.0, 0.0, 0.0, 1.0, 1.0, 1.0], false);
}

#[test]
fn repaired_inverted_elements_match_the_box_chords() {
    check("inverted", [0.0, 0.0, 0.0, 2.0, 1.0, 1.0], true);
}
