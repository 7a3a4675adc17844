//! Boundary-layer meshes written by another mesher (gmsh 4.15.2 + meshio, tests/data/boundary_layer):
//! thin prisms and hexes on a curved body, pyramids on the layer's quad tops, tets in a far field
//! whose element sizes span three orders of magnitude. They render by default
//! (`mesh.validation = "render"`), lose no segment, and their path lengths equal the exact chords
//! through the mesh's boundary polyhedron, computed here independently: the faces seen once
//! (by global vertex ids, over all clusters), quads split by the global-id rule, f64 ray–triangle
//! tests, no topology or marcher code.

mod common;

use shellmarch_ingest::{read, ReadOptions};
use shellmarch_mesh::{ElemType, Mesh};
use shellmarch_render::camera::Camera;
use shellmarch_render::scene::Scene;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data/boundary_layer")
        .join(name)
}

fn load(name: &str, clusters_by: Option<&str>) -> Mesh {
    let opts = ReadOptions {
        clusters_by: clusters_by.map(str::to_string),
        ..Default::default()
    };
    read(&data(name), &opts)
        .unwrap_or_else(|e| panic!("{name}: {e}"))
        .mesh
}

/// Faces of each type, counter-clockwise seen from outside for VTK's orientation (written out
/// here, not taken from the mesh crate).
fn faces(t: ElemType) -> &'static [&'static [usize]] {
    match t {
        ElemType::Tet => &[&[0, 1, 3], &[1, 2, 3], &[2, 0, 3], &[0, 2, 1]],
        ElemType::Pyramid => &[
            &[0, 3, 2, 1],
            &[0, 1, 4],
            &[1, 2, 4],
            &[2, 3, 4],
            &[3, 0, 4],
        ],
        ElemType::Wedge => &[
            &[0, 2, 1],
            &[3, 4, 5],
            &[0, 1, 4, 3],
            &[1, 2, 5, 4],
            &[2, 0, 3, 5],
        ],
        ElemType::Hex => &[
            &[0, 4, 7, 3],
            &[1, 2, 6, 5],
            &[0, 1, 5, 4],
            &[3, 7, 6, 2],
            &[0, 3, 2, 1],
            &[4, 5, 6, 7],
        ],
    }
}

/// The boundary polyhedron: faces seen once over the whole mesh (keyed by global ids), quads split
/// along the diagonal through the vertex with the smallest global id; triangles outward.
fn boundary(mesh: &Mesh) -> Vec<[[f64; 3]; 3]> {
    // Sorted global ids -> (times seen, positions and global ids in the first face's order).
    type Seen = HashMap<Vec<u64>, (usize, Vec<[f64; 3]>, Vec<u64>)>;
    let mut seen: Seen = HashMap::new();
    for c in &mesh.clusters {
        for t in ElemType::ALL {
            for i in 0..c.elements.count(t) {
                let v = c.elements.vertices(t, i);
                for f in faces(t) {
                    let g: Vec<u64> = f.iter().map(|&k| c.global_ids[v[k] as usize]).collect();
                    let p: Vec<[f64; 3]> = f.iter().map(|&k| c.positions[v[k] as usize]).collect();
                    let mut key = g.clone();
                    key.sort_unstable();
                    seen.entry(key).or_insert((0, p, g)).0 += 1;
                }
            }
        }
    }
    let mut tris = Vec::new();
    for (n, p, g) in seen.into_values() {
        if n != 1 {
            continue;
        }
        if p.len() == 3 {
            tris.push([p[0], p[1], p[2]]);
        } else {
            let k = (0..4).min_by_key(|&j| g[j]).unwrap();
            let q = |j: usize| p[(k + j) % 4];
            tris.push([q(0), q(1), q(2)]);
            tris.push([q(0), q(2), q(3)]);
        }
    }
    tris
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Length of the ray `o + t·d`, t > 0, inside the boundary polyhedron: Möller–Trumbore against
/// every triangle, each hit +1 where the ray enters (outward normal against d) and −1 where it
/// leaves; the count is 0 at t = ∞, which fixes it at t = 0 (the eye may be inside).
fn chord(tris: &[[[f64; 3]; 3]], o: [f64; 3], d: [f64; 3]) -> f64 {
    let mut hits: Vec<(f64, i32)> = Vec::new();
    for [a, b, c] in tris {
        let (e1, e2) = (sub(*b, *a), sub(*c, *a));
        let p = cross(d, e2);
        let det = dot(e1, p);
        if det == 0.0 {
            continue;
        }
        let s = sub(o, *a);
        let u = dot(s, p) / det;
        let q = cross(s, e1);
        let v = dot(d, q) / det;
        if !(0.0..=1.0).contains(&u) || v < 0.0 || u + v > 1.0 {
            continue;
        }
        let t = dot(e2, q) / det;
        if t > 0.0 {
            let n = cross(e1, e2);
            hits.push((t, if dot(n, d) < 0.0 { 1 } else { -1 }));
        }
    }
    hits.sort_by(|a, b| a.0.total_cmp(&b.0));
    // A ray through an edge between two boundary triangles facing the same way hits both.
    hits.dedup_by(|b, a| b.1 == a.1 && (b.0 - a.0).abs() <= 1e-12 * (1.0 + a.0));
    let mut count: i32 = -hits.iter().map(|h| h.1).sum::<i32>();
    let (mut len, mut t_prev) = (0.0, 0.0);
    for (t, s) in hits {
        if count > 0 {
            len += t - t_prev;
        }
        count += s;
        t_prev = t;
    }
    len
}

/// `volume` with a transfer function that keeps most rays below full opacity: the layer, the
/// transition and the far field all show.
const VOLUME: &str = "mode = \"volume\"\nstep = 0.02\n[transfer_function]\nrange = [1.0, 4.0]\nunit_distance = 8.0\n";

fn scene(cam: &Camera, mesh_extra: &str, render_extra: &str) -> Scene {
    let text = format!(
        "[mesh]\npath = \"bl\"\nfield = \"radius\"\n{mesh_extra}[camera]\neye = {:?}\ntarget = {:?}\nfovy_deg = {}\nwidth = {}\nheight = {}\n[render]\nbackend = \"cpu\"\n{render_extra}",
        cam.eye, cam.target, cam.fovy_deg, cam.width, cam.height
    );
    Scene::parse(&text, Path::new("bl.toml")).unwrap()
}

/// Eye in the far field beside the body, and eye outside the box looking at the body.
fn cameras() -> [Camera; 2] {
    [
        Camera {
            eye: [-2.0, -3.0, 1.5],
            target: [1.3, 0.0, 0.0],
            up: [0.0, 0.0, 1.0],
            fovy_deg: 50.0,
            width: 40,
            height: 40,
        },
        Camera {
            eye: [-14.0, -17.0, 9.0],
            target: [1.3, 0.0, 0.0],
            up: [0.0, 0.0, 1.0],
            fovy_deg: 9.0,
            width: 40,
            height: 40,
        },
    ]
}

/// Renders `mesh` in `path_length` mode and compares every pixel with the chord; returns the
/// report's JSON.
fn check_chords(
    name: &str,
    mesh: &Mesh,
    tris: &[[[f64; 3]; 3]],
    cam: &Camera,
) -> serde_json::Value {
    let (rep, ch) = common::render_exr(mesh, &scene(cam, "", "mode = \"path_length\"\n"));
    assert_eq!(rep["lost_segments"], 0, "{name}: lost segments");
    // No segment takes more than a small multiple of the cluster's element count^(1/3) steps
    // (about 4× measured; 8× allowed).
    let n = mesh
        .clusters
        .iter()
        .map(|c| c.elements.total())
        .max()
        .unwrap() as f64;
    let most = rep["per_rank"][0]["frame"]["max_segment_steps"]
        .as_f64()
        .unwrap();
    assert!(
        most > 0.0 && most <= 8.0 * n.cbrt(),
        "{name}: {most} steps in one segment, n^(1/3) = {:.0}",
        n.cbrt()
    );
    let g = cam.basis();
    let mut bad = Vec::new();
    let mut met = 0;
    for j in 0..cam.height {
        for i in 0..cam.width {
            let p = (j * cam.width + i) as usize;
            let want = chord(tris, cam.eye, g.dir(i, j));
            let got = ch["R"][p] as f64;
            // f32 fragments summed over a few segments: path lengths up to ~30, a few ulp of
            // f32 each (ulp(32) = 3.8e-6); the same tolerance as the other chord tests.
            if (got - want).abs() > 1e-5 * want.max(1.0) {
                bad.push(format!("pixel ({i},{j}): path length {got}, chord {want}"));
            }
            met += (want > 0.0) as usize;
        }
    }
    assert!(
        bad.is_empty(),
        "{name} eye {:?}: {} of {} pixels off:\n{}",
        cam.eye,
        bad.len(),
        met,
        bad[..bad.len().min(20)].join("\n")
    );
    assert!(met > 200, "{name}: only {met} pixels meet the mesh");
    rep
}

#[test]
fn fixtures_render_by_default_with_the_exact_chords() {
    for (name, by) in [
        ("bl_small.vtu", None),
        ("bl_small.pvtu", None),
        ("bl_medium.vtu", Some("part")),
    ] {
        let mesh = load(name, by);
        let tris = boundary(&mesh);
        for cam in cameras() {
            let rep = check_chords(name, &mesh, &tris, &cam);
            let v = &rep["per_rank"][0]["validation"];
            // Every element of these files is positive by VTK's measure (and by its corner
            // tets, checked when the files were written): nothing to reorient.
            assert_eq!(v["mirrored"], 0, "{name}: {v}");
        }
    }
}

#[test]
fn tangled_elements_are_reported_in_the_report() {
    // bl_small's warped layer hexes: tangled as the marcher splits their quads; rendered as
    // they are, and the report names them.
    let mesh = load("bl_small.vtu", None);
    let cam = &cameras()[0];
    let (rep, _) = common::render_exr(&mesh, &scene(cam, "", "mode = \"path_length\"\n"));
    let v = &rep["per_rank"][0]["validation"];
    let n = v["tangled"].as_u64().unwrap();
    assert!(n > 0, "{v}");
    let ex = v["tangled_examples"].as_array().unwrap();
    assert!(
        !ex.is_empty() && ex[0].as_str().unwrap().contains("hexahedron"),
        "{v}"
    );
}

#[test]
fn one_and_eight_clusters_agree() {
    let one = load("bl_medium.vtu", None);
    let eight = load("bl_medium.vtu", Some("part"));
    assert_eq!(one.clusters.len(), 1);
    assert_eq!(eight.clusters.len(), 8);
    let cam = &cameras()[0];
    // No early termination: a segment that stops at 0.99 leaves up to 1 % behind, which a
    // split segment (each cluster's part stopping on its own) leaves elsewhere.
    for mode in [
        "mode = \"path_length\"\n",
        &format!("early_termination = 1.0\n{VOLUME}"),
    ] {
        let sc = scene(cam, "", mode);
        let (r1, a) = common::render_exr(&one, &sc);
        let (r8, b) = common::render_exr(&eight, &sc);
        assert_eq!(r1["lost_segments"], 0);
        assert_eq!(r8["lost_segments"], 0);
        let (a, b) = (common::rgba(&a), common::rgba(&b));
        let mut worst = 0.0f32;
        for (x, y) in a.iter().zip(&b) {
            for k in 0..4 {
                worst = worst.max((x[k] - y[k]).abs());
            }
        }
        // The bound: segments split at cluster seams sum (or composite) to the same
        // values within f32 rounding of a few fragments.
        assert!(worst <= 1e-5, "{mode}: 1 vs 8 clusters differ by {worst}");
    }
}

#[test]
fn mirrored_on_purpose_renders_the_same() {
    let mesh = load("bl_small.vtu", None);
    let mut bad = mesh.clone();
    let mut mirrored = 0u64;
    let e = &mut bad.clusters[0].elements;
    for i in (0..e.tets.len()).step_by(97) {
        ElemType::Tet.reorient(&mut e.tets[i]);
        mirrored += 1;
    }
    for i in (0..e.pyramids.len()).step_by(13) {
        ElemType::Pyramid.reorient(&mut e.pyramids[i]);
        mirrored += 1;
    }
    for i in (0..e.wedges.len()).step_by(17) {
        ElemType::Wedge.reorient(&mut e.wedges[i]);
        mirrored += 1;
    }
    for i in (0..e.hexes.len()).step_by(19) {
        ElemType::Hex.reorient(&mut e.hexes[i]);
        mirrored += 1;
    }
    let cam = &cameras()[0];
    for mode in [
        "mode = \"path_length\"\n",
        "mode = \"volume\"\nstep = 0.02\n",
    ] {
        let sc = scene(cam, "", mode);
        let (r0, a) = common::render_exr(&mesh, &sc);
        let (r1, b) = common::render_exr(&bad, &sc);
        assert_eq!(r1["lost_segments"], 0);
        // Every element mirrored on purpose is reoriented back (none of them is one of the
        // few tangled hexes, which would stay as they are), and the untouched file needs none.
        assert_eq!(r0["per_rank"][0]["validation"]["mirrored"], 0);
        assert_eq!(r1["per_rank"][0]["validation"]["mirrored"], mirrored);
        // Reorienting twice is the identity: the same elements, bit for bit.
        assert_eq!(common::bits(&a), common::bits(&b), "{mode}");
    }
}

#[test]
fn preparation_is_the_same_on_one_and_three_threads() {
    // 8 clusters, elements mirrored on purpose in two of them: the clusters are prepared
    // `threads` at a time in parallel and merged in cluster order, so the image (default step
    // included), the validation counts and their examples must not depend on the thread count.
    let mut mesh = load("bl_medium.vtu", Some("part"));
    for c in [2usize, 5] {
        let e = &mut mesh.clusters[c].elements;
        for i in (0..e.tets.len()).step_by(101) {
            ElemType::Tet.reorient(&mut e.tets[i]);
        }
        for i in (0..e.wedges.len()).step_by(23) {
            ElemType::Wedge.reorient(&mut e.wedges[i]);
        }
    }
    let sc = scene(&cameras()[0], "", "mode = \"volume\"\n");
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| common::render_exr(&mesh, &sc))
    };
    let (r1, a) = run(1);
    let (r3, b) = run(3);
    let v1 = &r1["per_rank"][0]["validation"];
    assert!(v1["mirrored"].as_u64().unwrap() > 0, "{v1}");
    assert_eq!(v1, &r3["per_rank"][0]["validation"]);
    assert_eq!(r1["step"], r3["step"]);
    // The benchmarks' reckoning of the default step (from the unprepared clusters) is the
    // render's.
    let dt = shellmarch_render::step::default_dt_of(&mesh.clusters, &sc);
    assert_eq!(r1["step"].as_f64(), Some(dt));
    assert_eq!(r1["lost_segments"], 0);
    assert_eq!(common::bits(&a), common::bits(&b));
}

#[test]
fn strict_refuses_naming_examples() {
    let cam = &cameras()[0];
    let sc = scene(cam, "validation = \"strict\"\n", "mode = \"path_length\"\n");
    let err = common::try_render(&load("bl_small.vtu", None), &sc)
        .expect_err("refused")
        .to_string();
    assert!(
        err.contains("tangled") && err.contains("hexahedron"),
        "{err}"
    );
    let err = common::try_render(&load("bl_gmsh_small.vtu", None), &sc)
        .expect_err("refused")
        .to_string();
    // Today's message for the pyramids that VTK's centroid-fan volume calls inverted.
    assert!(
        err.contains("5 inverted") && err.contains("pyramid") && err.contains("mesh.repair"),
        "{err}"
    );
}

fn gpu_available(test: &str) -> bool {
    match shellmarch_render::gpu_frame::open_device(true, &shellmarch_testkit::device_options()) {
        Ok(_) => true,
        Err(e) => {
            if std::env::var("SHELLMARCH_REQUIRE_GPU").as_deref() == Ok("1") {
                panic!("{test}: no Vulkan device ({e}) and SHELLMARCH_REQUIRE_GPU=1");
            }
            eprintln!("SKIP {test}: no Vulkan device: {e}");
            false
        }
    }
}

/// PSNR in dB of `a` against `b`, RGBA, peak 1.
fn psnr(a: &[[f32; 4]], b: &[[f32; 4]]) -> f64 {
    let mut se = 0.0f64;
    for (x, y) in a.iter().zip(b) {
        for k in 0..4 {
            se += ((x[k] - y[k]) as f64).powi(2);
        }
    }
    let mse = se / (4 * a.len()) as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (1.0 / mse).log10()
    }
}

#[test]
fn vulkan_renders_the_fixtures_like_the_cpu() {
    if !gpu_available("vulkan_renders_the_fixtures_like_the_cpu") {
        return;
    }
    let mesh = load("bl_small.pvtu", None);
    // Lavapipe runs the GPU path at CPU speed: smaller images.
    for cam in cameras().map(|c| Camera {
        width: 24,
        height: 24,
        ..c
    }) {
        let path = |backend: &str| {
            let mut sc = scene(&cam, "", "mode = \"path_length\"\n");
            sc.render.backend = serde_json::from_value(serde_json::json!(backend)).unwrap();
            let (rep, ch) = common::render_exr(&mesh, &sc);
            (rep, common::rgba(&ch))
        };
        let (rg, g) = path("vulkan");
        let (_, c) = path("cpu");
        assert_eq!(rg["backend"], "vulkan");
        assert_eq!(
            rg["lost_segments"], 0,
            "Vulkan path length, eye {:?}",
            cam.eye
        );
        let mut worst = 0.0f32;
        for (x, y) in g.iter().zip(&c) {
            worst = worst.max((x[0] - y[0]).abs() / y[0].max(1.0));
        }
        // f32 positions and rays on the GPU against f64 on the CPU: chords through a layer of
        // cells 1e-2 thick at coordinates ~10 agree to ~1e-5 (vs 1e-5 on the unit cube,
        // gpu_vs_cpu.rs); the bound is 1e-4 relative.
        assert!(
            worst < 1e-4,
            "eye {:?}: worst path length difference {worst}",
            cam.eye
        );
        let vol = |backend: &str| {
            let mut sc = scene(&cam, "", VOLUME);
            sc.render.backend = serde_json::from_value(serde_json::json!(backend)).unwrap();
            let (rep, ch) = common::render_exr(&mesh, &sc);
            (rep, common::rgba(&ch))
        };
        let (rg, g) = vol("vulkan");
        let (_, c) = vol("cpu");
        assert_eq!(rg["lost_segments"], 0);
        let lit = c.iter().filter(|p| p[3] > 0.05).count();
        let amax = c.iter().map(|p| p[3]).fold(0.0f32, f32::max);
        eprintln!(
            "eye {:?}: {lit} pixels with opacity > 0.05, max {amax}",
            cam.eye
        );
        assert!(
            lit > 100,
            "eye {:?}: the volume is visible ({lit} pixels)",
            cam.eye
        );
        let db = psnr(&g, &c);
        eprintln!("eye {:?}: Vulkan vs CPU volume {db:.1} dB", cam.eye);
        assert!(
            db >= 60.0,
            "eye {:?}: Vulkan vs CPU volume {db:.1} dB",
            cam.eye
        );
    }
}

/// gmsh's own transition (not conforming: tets overlapping across shared faces, faces shared by
/// four tets) loses segments on both paths (no walk is exact through it), but no march cycles to
/// the step limit: the CPU's mailbox and the GPU's catch a revisit without progress within a
/// few steps, so every segment stays within a small multiple of n^(1/3) steps.
#[test]
fn a_non_conforming_gmsh_mesh_never_runs_to_the_step_limit() {
    let mesh = load("bl_gmsh_small.vtu", None);
    let n = mesh.clusters[0].elements.total() as f64;
    let mut backends = vec!["cpu"];
    if gpu_available("a_non_conforming_gmsh_mesh_never_runs_to_the_step_limit") {
        backends.push("vulkan");
    }
    let cam = Camera {
        width: 24,
        height: 24,
        ..cameras()[0]
    };
    for backend in backends {
        let mut sc = scene(&cam, "", "mode = \"path_length\"\n");
        sc.render.backend = serde_json::from_value(serde_json::json!(backend)).unwrap();
        let (rep, _) = common::render_exr(&mesh, &sc);
        let f = &rep["per_rank"][0]["frame"];
        let most = f["max_segment_steps"].as_f64().unwrap();
        let segs = f["segments"].as_f64().unwrap();
        let lost = f["lost_segments"].as_f64().unwrap();
        eprintln!("{backend}: {segs} segments, {lost} lost, at most {most} steps per segment");
        assert!(
            most <= 8.0 * n.cbrt(),
            "{backend}: {most} steps in one segment"
        );
        // The overlaps are local: most segments get through (measured: under 1 % lost).
        assert!(
            lost <= 0.05 * segs,
            "{backend}: {lost} of {segs} segments lost"
        );
    }
}
