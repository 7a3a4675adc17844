//! `roundoff_slivers` (flat wedges and tets on tilted walls 1e5 from the origin, computed volumes
//! exactly 0 or negative by round-off): the CPU path keeps and renders them — not refused, no
//! segment lost, no NaN — and the path length through every pixel equals the chord of the ray
//! through the four convex regions the mesh fills, clipped here in f64 from the generator's
//! specification (planes), not from the mesh.

mod common;

use shellmarch_generate::{hard_case, ROUNDOFF_BOXES, ROUNDOFF_OFFSET, ROUNDOFF_TOP};
use shellmarch_mesh::ElemType;
use shellmarch_render::camera::Camera;
use shellmarch_render::scene::Scene;
use std::path::Path;

fn scene(cam: &Camera) -> Scene {
    scene_with(cam, "")
}

fn scene_with(cam: &Camera, mesh_extra: &str) -> Scene {
    let text = format!(
        "[mesh]\npath = \"memory\"\nfield = \"linear\"\n{mesh_extra}[camera]\neye = {:?}\ntarget = {:?}\nup = {:?}\nfovy_deg = {}\nwidth = {}\nheight = {}\n[render]\nmode = \"path_length\"\nbackend = \"cpu\"\n",
        cam.eye, cam.target, cam.up, cam.fovy_deg, cam.width, cam.height
    );
    Scene::parse(&text, Path::new("roundoff.toml")).unwrap()
}

/// Chord of the ray `o + t·d` (`o` local, i.e. without the offset) through the regions.
fn chord(o: [f64; 3], d: [f64; 3]) -> f64 {
    let mut sum = 0.0;
    for [x0, x1, sx, sy] in ROUNDOFF_BOXES {
        // Half-spaces n·p ≤ c.
        let planes: [([f64; 3], f64); 6] = [
            ([-1.0, 0.0, 0.0], -x0),
            ([1.0, 0.0, 0.0], x1),
            ([0.0, -1.0, 0.0], 0.0),
            ([0.0, 1.0, 0.0], 4.0),
            ([0.0, 0.0, 1.0], ROUNDOFF_TOP),
            ([sx, sy, -1.0], sx * x0),
        ];
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for (n, c) in planes {
            let no = n[0] * o[0] + n[1] * o[1] + n[2] * o[2];
            let nd = n[0] * d[0] + n[1] * d[1] + n[2] * d[2];
            if nd == 0.0 {
                if no > c {
                    t1 = -1.0;
                }
                continue;
            }
            let t = (c - no) / nd;
            if nd > 0.0 {
                t1 = t1.min(t);
            } else {
                t0 = t0.max(t);
            }
        }
        sum += (t1 - t0).max(0.0);
    }
    sum
}

fn cam(eye: [f64; 3], target: [f64; 3], up: [f64; 3], fovy_deg: f64) -> Camera {
    let o = |p: [f64; 3]| p.map(|x| x + ROUNDOFF_OFFSET);
    Camera {
        eye: o(eye),
        target: o(target),
        up,
        fovy_deg,
        width: 48,
        height: 32,
    }
}

/// Renders `cm` and compares every pixel with the chord: `Ok((pixels that meet the mesh, worst
/// relative error))`, or every problem found.
fn check_camera(mesh: &shellmarch_mesh::Mesh, cm: &Camera) -> Result<(usize, f64), String> {
    check_scene(mesh, cm, &scene(cm))
}

fn check_scene(
    mesh: &shellmarch_mesh::Mesh,
    cm: &Camera,
    sc: &Scene,
) -> Result<(usize, f64), String> {
    let (rep, ch) = common::try_render(mesh, sc).map_err(|e| format!("refused: {e}"))?;
    let g = cm.basis();
    let eye = cm.eye.map(|x| x - ROUNDOFF_OFFSET);
    let (mut worst, mut met) = (0.0f64, 0);
    let mut bad: Vec<String> = Vec::new();
    for j in 0..cm.height {
        for i in 0..cm.width {
            let p = (j * cm.width + i) as usize;
            for k in ["R", "G", "B", "A"] {
                if !ch[k][p].is_finite() {
                    bad.push(format!("pixel ({i},{j}) {k} = {}", ch[k][p]));
                }
            }
            let want = chord(eye, g.dir(i, j));
            let got = ch["R"][p] as f64;
            // f32 fragments: path lengths up to ~30 summed over a few fragments, a few ulp of
            // f32 each (ulp(32) = 3.8e-6); the mesh's walls are exact to ~1e-11.
            if (got - want).abs() > 1e-5 * want.max(1.0) {
                bad.push(format!(
                    "pixel ({i},{j}) dir {:?}: path length {got}, chord {want}",
                    g.dir(i, j)
                ));
            }
            worst = worst.max((got - want).abs() / want.max(1.0));
            if want > 1e-3 {
                met += 1;
                if ch["fragments"][p] < 1.0 {
                    bad.push(format!(
                        "pixel ({i},{j}) meets the mesh but has no fragment"
                    ));
                }
            }
        }
    }
    if rep.lost_segments > 0 || !bad.is_empty() {
        return Err(format!(
            "eye {eye:?} (local): {} lost segments, {} problems:\n{}",
            rep.lost_segments,
            bad.len(),
            bad.join("\n")
        ));
    }
    eprintln!("eye {eye:?} (local): {met} pixels, worst relative error {worst:.2e}");
    Ok((met, worst))
}

fn premise(mesh: &shellmarch_mesh::Mesh) {
    // Flat elements whose computed volume is ≤ 0 (0 exactly, and negative).
    let c = &mesh.clusters[0];
    let (mut zero, mut negative) = (0, 0);
    for (t, i, _) in c.elements.iter() {
        let v = c.element_volume(t, i);
        if matches!(t, ElemType::Tet | ElemType::Wedge) && v.abs() <= 1e-12 * 8f64.powi(3) {
            zero += (v == 0.0) as usize;
            negative += (v < 0.0) as usize;
        }
    }
    assert!(zero > 0 && negative > 0, "zero {zero} negative {negative}");
}

#[test]
fn roundoff_slivers_render_with_exact_chords() {
    let mesh = hard_case("roundoff_slivers").unwrap();
    premise(&mesh);
    let cams = [
        // Straight down onto the walls, through the tops.
        cam([15.0, 2.0, 14.0], [15.0, 2.0, 0.5], [0.0, 1.0, 0.0], 100.0),
        // From below: every ray enters through the flat elements' wall faces.
        cam([15.0, 2.0, -9.0], [15.0, 2.0, 1.0], [0.0, 1.0, 0.0], 100.0),
        // Oblique from above and the side.
        cam([-6.0, -9.0, 7.0], [15.0, 2.0, 1.0], [0.0, 0.0, 1.0], 60.0),
    ];
    let mut errors = Vec::new();
    for cm in cams {
        match check_camera(&mesh, &cm) {
            Ok((met, _)) => assert!(met > 100, "eye {:?}: {met} pixels see the mesh", cm.eye),
            Err(e) => errors.push(e),
        }
    }
    assert!(errors.is_empty(), "{}", errors.join("\n"));
}

/// Rays at a shallow angle to the walls (from below through the flat elements, and grazing
/// along x just above them), 96×64 each. Once lost 8 and 12 segments on the CPU (no exit face in
/// the entry element: e.g. wedge 28, computed volume −2.1e-12, folded by round-off, meets one
/// half of its exit quad 1.5e-11 *before* the entry, beyond the old exit tolerance
/// `1e-12·(t + 1)`, which ignored coordinates of 1e5, ulp 1.5e-11). The marcher now scales the
/// tolerance with the coordinates and takes such an exit behind the entry as a nudge (clamped).
#[test]
fn roundoff_slivers_shallow_rays_through_flat_elements() {
    let mesh = hard_case("roundoff_slivers").unwrap();
    premise(&mesh);
    let big = |mut c: Camera| {
        c.width = 96;
        c.height = 64;
        c
    };
    let mut errors = Vec::new();
    for cm in [
        big(cam(
            [15.0, -12.0, -3.0],
            [15.0, 2.0, 0.5],
            [0.0, 0.0, 1.0],
            90.0,
        )),
        big(cam(
            [-12.0, 2.0, 0.9],
            [40.0, 2.1, 0.6],
            [0.0, 0.0, 1.0],
            30.0,
        )),
    ] {
        match check_camera(&mesh, &cm) {
            Ok((met, _)) => assert!(met > 100, "eye {:?}: {met} pixels see the mesh", cm.eye),
            Err(e) => errors.push(e),
        }
    }
    assert!(errors.is_empty(), "{}", errors.join("\n"));
}

/// Grossly inverted elements among the flat ones are refused under `mesh.validation =
/// "strict"`; by default (mirrored as a whole) they are reoriented, and `mesh.repair` reorients
/// only them: the path lengths are the chords again either way.
#[test]
fn a_grossly_inverted_element_among_flat_ones_is_refused_or_repaired() {
    let mut mesh = hard_case("roundoff_slivers").unwrap();
    premise(&mesh);
    let e = &mut mesh.clusters[0].elements;
    ElemType::Hex.reorient(&mut e.hexes[3]);
    ElemType::Pyramid.reorient(&mut e.pyramids[7]);
    let cm = cam([-6.0, -9.0, 7.0], [15.0, 2.0, 1.0], [0.0, 0.0, 1.0], 60.0);
    let err = check_scene(&mesh, &cm, &scene_with(&cm, "validation = \"strict\"\n"))
        .expect_err("refused");
    assert!(
        err.contains("refused") && err.contains("2 inverted") && err.contains("mesh.repair"),
        "{err}"
    );
    let (met, _) = check_camera(&mesh, &cm).unwrap_or_else(|e| panic!("{e}"));
    assert!(met > 100, "{met} pixels see the mesh");
    let repaired = scene_with(&cm, "repair = true\n");
    let (met, _) = check_scene(&mesh, &cm, &repaired).unwrap_or_else(|e| panic!("{e}"));
    assert!(met > 100, "{met} pixels see the mesh");
}
