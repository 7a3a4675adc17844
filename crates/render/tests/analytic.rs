//! The CPU pipeline against answers computed independently of it: chord lengths by the slab
//! method, Beer–Lambert opacity for constant transfer functions, and seam watertightness (the
//! same mesh in 1 or many clusters gives the same path lengths).

mod common;

use shellmarch_composite::LocalComm;
use shellmarch_generate::{hard_case, lander, partition, LanderParams, Partition};
use shellmarch_mesh::Mesh;
use shellmarch_render::camera::Camera;
use shellmarch_render::scene::Scene;
use shellmarch_render::{render_clusters, RenderOptions};
use std::path::Path;
use std::time::Instant;

fn scene(extra: &str, cam: &Camera, field: &str) -> Scene {
    let text = format!(
        "[mesh]\npath = \"memory\"\nfield = \"{field}\"\n[camera]\neye = {:?}\ntarget = {:?}\nup = {:?}\nfovy_deg = {}\nwidth = {}\nheight = {}\n{extra}",
        cam.eye, cam.target, cam.up, cam.fovy_deg, cam.width, cam.height
    );
    Scene::parse(&text, Path::new("test-scene.toml")).unwrap()
}

/// Renders and returns (rgba, fragments per pixel, lost segments).
fn render(mesh: &Mesh, sc: &Scene) -> (Vec<[f32; 4]>, Vec<u32>, u64) {
    let (rep, ch) = common::render_exr(mesh, sc);
    let frags = ch["fragments"].iter().map(|&x| x as u32).collect();
    (
        common::rgba(&ch),
        frags,
        rep["lost_segments"].as_u64().unwrap(),
    )
}

/// Chord of the ray through the unit cube [lo, hi]³ (slab method), 0 if missed.
fn slab_chord(lo: f64, hi: f64, o: [f64; 3], d: [f64; 3]) -> f64 {
    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
    for k in 0..3 {
        if d[k] == 0.0 {
            if o[k] < lo || o[k] > hi {
                return 0.0;
            }
            continue;
        }
        let a = (lo - o[k]) / d[k];
        let b = (hi - o[k]) / d[k];
        t0 = t0.max(a.min(b));
        t1 = t1.min(a.max(b));
    }
    (t1 - t0).max(0.0)
}

fn cameras() -> Vec<Camera> {
    let c = |eye: [f64; 3], up: [f64; 3]| Camera {
        eye,
        target: [0.5, 0.5, 0.5],
        up,
        fovy_deg: 40.0,
        width: 33,
        height: 33,
    };
    vec![
        // Axis-aligned, odd size: the centre row and column run exactly through grid edges and vertices.
        c([0.5, 0.5, -2.5], [0.0, 1.0, 0.0]),
        c([3.0, 0.5, 0.5], [0.0, 0.0, 1.0]),
        // Along a face diagonal and along the space diagonal (through the cube's corners).
        c([2.5, 2.5, 0.5], [0.0, 0.0, 1.0]),
        c([2.9, 2.9, 2.9], [0.0, 0.0, 1.0]),
        c([-1.3, 2.2, 1.7], [0.0, 0.0, 1.0]),
        // Eye inside the mesh: the volume in front of it is rendered (chord from the eye).
        Camera {
            eye: [0.3, 0.55, 0.4],
            target: [0.9, 0.5, 0.6],
            up: [0.0, 0.0, 1.0],
            fovy_deg: 100.0,
            width: 33,
            height: 33,
        },
        // Eye exactly on an interior vertex of the 2×2×2 grid.
        Camera {
            eye: [0.5, 0.5, 0.5],
            target: [1.0, 0.8, 0.7],
            up: [0.0, 0.0, 1.0],
            fovy_deg: 90.0,
            width: 21,
            height: 21,
        },
    ]
}

#[test]
fn path_length_equals_the_slab_chord_through_the_unit_cube() {
    // Tolerance: fragments carry f32 colour, so 1e-6 relative to the cube size is the floor.
    for name in ["unit_cube_tets", "single_hex"] {
        let mesh = hard_case(name).unwrap();
        for cam in cameras() {
            let sc = scene("[render]\nmode = \"path_length\"\n", &cam, "linear");
            let (img, frags, lost) = render(&mesh, &sc);
            assert_eq!(lost, 0, "{name}: lost segments from {:?}", cam.eye);
            let g = cam.basis();
            let mut worst = 0.0f64;
            for j in 0..cam.height {
                for i in 0..cam.width {
                    let p = (j * cam.width + i) as usize;
                    let want = slab_chord(0.0, 1.0, cam.eye, g.dir(i, j));
                    let got = img[p][0] as f64;
                    if (got - want).abs() > 2e-6 {
                        eprintln!("{name} eye {:?} pixel ({i},{j}) dir {:?}: got {got} want {want} frags {}", cam.eye, g.dir(i, j), frags[p]);
                    }
                    worst = worst.max((got - want).abs());
                    assert_eq!(
                        img[p][3] == 1.0,
                        frags[p] > 0,
                        "alpha marks pixels that met the mesh"
                    );
                }
            }
            assert!(
                worst < 2e-6,
                "{name} from {:?}: worst chord error {worst}",
                cam.eye
            );
        }
    }
}

#[test]
fn exact_mode_with_constant_opacity_is_beer_lambert_over_the_chord() {
    let mesh = hard_case("unit_cube_tets").unwrap();
    let a = 0.35;
    for cam in cameras() {
        let sc = scene(
            &format!("[transfer_function]\nrange = [0.0, 1.0]\npoints = [[0.0, 0.2, 0.4, 0.6, {a}], [1.0, 0.2, 0.4, 0.6, {a}]]\nunit_distance = 0.5\n[render]\nmode = \"exact\"\nearly_termination = 1.0\n"),
            &cam,
            "linear",
        );
        let (img, _, lost) = render(&mesh, &sc);
        assert_eq!(lost, 0);
        let g = cam.basis();
        for j in 0..cam.height {
            for i in 0..cam.width {
                let p = (j * cam.width + i) as usize;
                let chord = slab_chord(0.0, 1.0, cam.eye, g.dir(i, j));
                let want = 1.0 - (1.0f64 - a).powf(chord / 0.5);
                assert!(
                    (img[p][3] as f64 - want).abs() < 2e-6,
                    "pixel ({i},{j}): {} vs {want}",
                    img[p][3]
                );
                // Constant colour: premultiplied = colour × opacity.
                assert!((img[p][1] as f64 - 0.4 * want).abs() < 2e-6);
            }
        }
    }
}

#[test]
fn seams_are_watertight_one_cluster_equals_many() {
    // The same lander as 1 cluster and as 6 graph / interleaved clusters: path lengths must
    // agree (a ray can neither slip through a seam nor be counted twice there).
    let one = lander(&LanderParams {
        elements: 6000,
        clusters: 1,
        partition: Partition::Graph,
        seed: 3,
    })
    .unwrap();
    let cam = Camera {
        eye: [18.0, -22.0, 9.0],
        target: [2.0, 0.0, 0.0],
        up: [0.0, 0.0, 1.0],
        fovy_deg: 35.0,
        width: 48,
        height: 40,
    };
    let sc = scene("[render]\nmode = \"path_length\"\n", &cam, "pressure");
    let (ref_img, _, lost) = render(&one, &sc);
    assert_eq!(lost, 0, "lost segments in the single-cluster lander");
    let met = ref_img.iter().filter(|p| p[3] > 0.0).count();
    assert!(met > 500, "the camera sees the lander ({met} pixels)");
    for how in [Partition::Graph, Partition::Interleaved] {
        let many = partition(&one, 6, how, 7).unwrap();
        assert_eq!(many.clusters.len(), 6);
        let (img, frags, lost) = render(&many, &sc);
        assert_eq!(lost, 0, "{how:?}: lost segments");
        let mut worst = 0.0f64;
        for (a, b) in ref_img.iter().zip(&img) {
            worst = worst.max((a[0] as f64 - b[0] as f64).abs() / (a[0] as f64).max(1.0));
        }
        // f32 fragments summed in a different grouping: a few ulps of the chord.
        assert!(
            worst < 1e-5,
            "{how:?}: path lengths differ by {worst} relative"
        );
        if how == Partition::Interleaved {
            assert!(
                frags.iter().copied().max().unwrap() >= 4,
                "interleaved partitions re-enter clusters"
            );
        }
    }
}

#[test]
fn hard_cases_lose_no_rays_and_agree_across_partitions() {
    // Warped quads (non-planar faces fold), slivers, far-from-origin coordinates: no segment may
    // be lost, and splitting the mesh into clusters must not change the path lengths.
    for name in ["nonplanar_hex", "slivers", "offset_1e5"] {
        let mesh = hard_case(name).unwrap();
        let b = mesh.bounds().unwrap();
        let c = [
            0.5 * (b[0] + b[3]),
            0.5 * (b[1] + b[4]),
            0.5 * (b[2] + b[5]),
        ];
        let r = ((b[3] - b[0]).powi(2) + (b[4] - b[1]).powi(2) + (b[5] - b[2]).powi(2)).sqrt();
        for dir in [[1.0f64, -1.5, 0.75], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]] {
            let l = dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2];
            let l = l.sqrt();
            let eye = [
                c[0] + 1.5 * r * dir[0] / l,
                c[1] + 1.5 * r * dir[1] / l,
                c[2] + 1.5 * r * dir[2] / l,
            ];
            let up = if dir[0] == 0.0 {
                [0.0, 1.0, 0.0]
            } else {
                [0.0, 0.0, 1.0]
            };
            let cam = Camera {
                eye,
                target: c,
                up,
                fovy_deg: 45.0,
                width: 41,
                height: 41,
            };
            let sc = scene("[render]\nmode = \"path_length\"\n", &cam, "linear");
            let (img, _, lost) = render(&mesh, &sc);
            assert_eq!(lost, 0, "{name} from {dir:?}: lost segments");
            let hits = img.iter().filter(|p| p[3] > 0.0).count();
            assert!(hits > 100, "{name}: camera sees the mesh ({hits})");
            let split = partition(&mesh, 4, Partition::Graph, 1).unwrap();
            let (img4, _, lost4) = render(&split, &sc);
            assert_eq!(lost4, 0, "{name} in 4 clusters: lost segments");
            for (a, b) in img.iter().zip(&img4) {
                assert!(
                    (a[0] - b[0]).abs() <= 1e-5 * a[0].max(1.0),
                    "{name}: {} vs {} in 4 clusters",
                    a[0],
                    b[0]
                );
            }
        }
    }
}

#[test]
fn inverted_elements_are_refused_strictly_or_reoriented() {
    let mesh = hard_case("inverted").unwrap();
    let cam = Camera {
        eye: [3.0, -4.0, 3.0],
        target: [1.0, 0.5, 0.5],
        up: [0.0, 0.0, 1.0],
        fovy_deg: 45.0,
        width: 32,
        height: 32,
    };
    let with = |extra: &str| {
        let text = format!(
            "[mesh]\npath = \"memory\"\nfield = \"linear\"\n{extra}[camera]\neye = {:?}\ntarget = {:?}\nwidth = 32\nheight = 32\nfovy_deg = 45.0\n[render]\nmode = \"path_length\"\n",
            cam.eye, cam.target
        );
        Scene::parse(&text, Path::new("inverted.toml")).unwrap()
    };
    let err = render_clusters(
        mesh.clusters.clone(),
        &with("validation = \"strict\"\n"),
        &LocalComm,
        &RenderOptions::default(),
        None,
        Instant::now(),
    )
    .expect_err("refused");
    let msg = err.to_string();
    assert!(
        msg.contains("inverted") && msg.contains("mesh.repair"),
        "{msg}"
    );
    // The hard case's inverted elements are whole elements with their vertex order mirrored:
    // the default policy reorients them, and so does the explicit repair; both render the same.
    let (img, _, lost) = render(&mesh, &with(""));
    assert_eq!(lost, 0, "reoriented mesh loses no segments");
    assert!(img.iter().filter(|p| p[3] > 0.0).count() > 100);
    let (img2, _, lost2) = render(&mesh, &with("repair = true\n"));
    assert_eq!(lost2, 0, "repaired mesh loses no segments");
    assert_eq!(img, img2, "default reorientation = explicit repair here");
}
