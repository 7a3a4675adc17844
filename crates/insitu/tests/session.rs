//! One-process session checks on a small lander (CPU backend): state built once across field
//! updates and views, `set_positions` equal to a fresh `set_mesh` of the moved mesh, f32 and
//! VTK-style input equal to f64 per-type input, views from code equal to views from TOML, and
//! bad input refused with the array named, leaving the session usable; on Vulkan, a field update
//! equal to a fresh session with that field.

use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_insitu::{
    Association, Backend, Config, Connectivity, Error, Frame, LocalComm, Part, Positions, Session,
    View,
};
use shellmarch_mesh::Cluster;

struct Own {
    id: u32,
    xyz: Vec<f64>,
    conn: [Vec<u32>; 4],
    gids: Vec<u64>,
    field: Vec<f64>,
}

fn solver() -> (Vec<Own>, [f64; 6]) {
    let m = lander(&LanderParams {
        elements: 3000,
        clusters: 3,
        partition: Partition::Graph,
        seed: 1,
    })
    .unwrap();
    let b = m.bounds().unwrap();
    let own = m
        .clusters
        .iter()
        .map(|c: &Cluster| Own {
            id: c.id,
            xyz: c.positions.as_flattened().to_vec(),
            conn: [
                c.elements.tets.as_flattened().to_vec(),
                c.elements.pyramids.as_flattened().to_vec(),
                c.elements.wedges.as_flattened().to_vec(),
                c.elements.hexes.as_flattened().to_vec(),
            ],
            gids: c.global_ids.clone(),
            field: c.positions.iter().map(|p| p[0] + 0.5 * p[1]).collect(),
        })
        .collect();
    (own, b)
}

fn parts<'a>(own: &'a [Own], xyz: Option<&'a [Vec<f64>]>) -> Vec<Part<'a>> {
    own.iter()
        .enumerate()
        .map(|(k, o)| Part {
            global_ids: Some(&o.gids),
            ..Part::new(
                o.id,
                Positions::F64(xyz.map_or(&o.xyz[..], |x| &x[k][..])),
                Connectivity::ByType {
                    tets: &o.conn[0],
                    pyramids: &o.conn[1],
                    wedges: &o.conn[2],
                    hexes: &o.conn[3],
                },
            )
        })
        .collect()
}

fn session() -> Session {
    let cfg = Config {
        backend: Backend::Cpu,
        threads: Some(2),
        ..Config::default()
    };
    Session::new(&LocalComm, cfg).unwrap()
}

fn view(b: &[f64; 6], eye_shift: f64) -> View {
    let c = [
        0.5 * (b[0] + b[3]),
        0.5 * (b[1] + b[4]),
        0.5 * (b[2] + b[5]),
    ];
    View::builder()
        .camera([c[0] + 9.0 + eye_shift, c[1] - 12.0, c[2] + 6.0], c)
        .size(48, 40)
        .preset("Cool to Warm")
        .range(-2.0, 6.0)
        .unit_distance(0.5)
        .build()
        .unwrap()
}

fn bits(f: &Frame) -> Vec<u32> {
    let img = f.image().unwrap();
    img.rgba
        .iter()
        .flat_map(|p| p.iter().map(|x| x.to_bits()))
        .chain(img.depth.iter().map(|x| x.to_bits()))
        .collect()
}

fn fields(own: &[Own], scale: f64) -> Vec<Vec<f64>> {
    own.iter()
        .map(|o| o.field.iter().map(|x| x * scale).collect())
        .collect()
}

fn set(s: &mut Session, f: &[Vec<f64>]) {
    let v: Vec<&[f64]> = f.iter().map(|x| &x[..]).collect();
    s.set_field("f", Association::Point, &v).unwrap();
}

#[test]
fn built_once_across_fields_and_views() {
    let (own, b) = solver();
    let mut s = session();
    s.set_mesh(&parts(&own, None)).unwrap();
    let (v1, v2) = (view(&b, 0.0), view(&b, 4.0));
    let mut last: Option<Vec<u32>> = None;
    for k in 0..3 {
        set(&mut s, &fields(&own, 1.0 + 0.3 * k as f64));
        let a = s.render(&v1).unwrap();
        let c = s.render(&v2).unwrap();
        assert_ne!(bits(&a), bits(&c), "two cameras, one image");
        if let Some(l) = &last {
            assert_ne!(l, &bits(&a), "the field changed, the image did not");
        }
        assert!(a.image().unwrap().rgba.iter().any(|p| p[3] > 0.0));
        last = Some(bits(&a));
    }
    let n = own.len() as u64;
    let k = s.counters();
    assert_eq!((k.topology_builds, k.bvh_builds), (n, n), "{k:?}");
    assert_eq!(k.scalar_updates, 3 * n);
    assert_eq!(k.frames, 6);
    assert_eq!(k.device_uploads, 0, "CPU backend");
    // The same field again gives the same bits: nothing left over from the other views.
    set(&mut s, &fields(&own, 1.0 + 0.3 * 2.0));
    assert_eq!(&bits(&s.render(&v1).unwrap()), last.as_ref().unwrap());
    assert!(s.timings()["set_mesh"] > 0.0 && s.timings().contains_key("set_mesh.topology"));
}

#[test]
fn set_positions_equals_a_fresh_mesh() {
    let (own, b) = solver();
    // Moved: a shear that keeps every element positively oriented.
    let moved: Vec<Vec<f64>> = own
        .iter()
        .map(|o| {
            o.xyz
                .chunks(3)
                .flat_map(|p| [p[0] + 0.05 * p[2], p[1], p[2] * 1.1])
                .collect()
        })
        .collect();
    let f = fields(&own, 1.0);
    let mut s = session();
    s.set_mesh(&parts(&own, None)).unwrap();
    set(&mut s, &f);
    let before = bits(&s.render(&view(&b, 0.0)).unwrap());
    s.set_positions(&parts(&own, Some(&moved))).unwrap();
    let after = s.render(&view(&b, 0.0)).unwrap();
    let mut fresh = session();
    fresh.set_mesh(&parts(&own, Some(&moved))).unwrap();
    set(&mut fresh, &f);
    let want = fresh.render(&view(&b, 0.0)).unwrap();
    assert_eq!(
        bits(&after),
        bits(&want),
        "set_positions != set_mesh of the moved mesh"
    );
    assert_ne!(before, bits(&after), "the move does not show");
    let n = own.len() as u64;
    let k = s.counters();
    assert_eq!(k.topology_builds, n, "topology rebuilt by set_positions");
    // The tree is refitted, not rebuilt (the image equals a fresh set_mesh's, above).
    assert_eq!((k.bvh_builds, k.bvh_refits, k.position_updates), (n, n, n));
    assert!(s.timings().contains_key("set_positions.bvh_refit"));
    // Different connectivity is refused, naming the part, and the session goes on.
    let mut other = parts(&own, Some(&moved));
    other[1].connectivity = other[0].connectivity;
    other[1].positions = other[0].positions;
    other[1].global_ids = other[0].global_ids;
    let e = s.set_positions(&other).unwrap_err();
    assert!(matches!(e, Error::TopologyChanged { part: 1 }), "{e}");
    assert_eq!(bits(&s.render(&view(&b, 0.0)).unwrap()), bits(&want));
}

#[test]
fn f32_and_vtk_input_equal_f64_per_type() {
    let (own, b) = solver();
    // f32 positions, and the same values as f64 per type.
    let xyz32: Vec<Vec<f32>> = own
        .iter()
        .map(|o| o.xyz.iter().map(|&x| x as f32).collect())
        .collect();
    let xyz64: Vec<Vec<f64>> = xyz32
        .iter()
        .map(|v| v.iter().map(|&x| x as f64).collect())
        .collect();
    let f = fields(&own, 1.0);
    let mut a = session();
    a.set_mesh(&parts(&own, Some(&xyz64))).unwrap();
    set(&mut a, &f);
    let want = bits(&a.render(&view(&b, 0.0)).unwrap());
    // VTK cells of each part in a mixed order (hexes first, then tets, pyramids, wedges), f32.
    let vtk: Vec<(Vec<i64>, Vec<i64>, Vec<u8>)> = own
        .iter()
        .map(|o| {
            let mut cells = Vec::new();
            let mut offsets = vec![0i64];
            let mut types = Vec::new();
            for (t, n, vtk) in [(3, 8, 12u8), (0, 4, 10), (1, 5, 14), (2, 6, 13)] {
                for e in o.conn[t].chunks(n) {
                    cells.extend(e.iter().map(|&v| v as i64));
                    offsets.push(cells.len() as i64);
                    types.push(vtk);
                }
            }
            (cells, offsets, types)
        })
        .collect();
    let vparts: Vec<Part> = own
        .iter()
        .zip(&vtk)
        .zip(&xyz32)
        .map(|((o, (c, off, t)), x)| Part {
            global_ids: Some(&o.gids),
            ..Part::new(
                o.id,
                Positions::F32(x),
                Connectivity::Vtk {
                    cells: c,
                    offsets: off,
                    types: t,
                },
            )
        })
        .collect();
    let mut v = session();
    v.set_mesh(&vparts).unwrap();
    set(&mut v, &f);
    assert_eq!(bits(&v.render(&view(&b, 0.0)).unwrap()), want);
    // Cell fields follow the solver's cell order: hexes first here.
    let cell_f: Vec<Vec<f64>> = vtk
        .iter()
        .map(|(_, _, t)| t.iter().enumerate().map(|(i, _)| (i % 7) as f64).collect())
        .collect();
    let cf: Vec<&[f64]> = cell_f.iter().map(|x| &x[..]).collect();
    v.set_field("c", Association::Cell, &cf).unwrap();
    let per_type: Vec<Vec<f64>> = own
        .iter()
        .zip(&vtk)
        .zip(&cell_f)
        .map(|((o, (_, _, t)), vals)| {
            // Element order is tets, pyramids, wedges, hexes; the VTK order was hexes first.
            let nh = o.conn[3].len() / 8;
            let rest = t.len() - nh;
            vals[nh..nh + rest]
                .iter()
                .chain(&vals[..nh])
                .copied()
                .collect()
        })
        .collect();
    let pf: Vec<&[f64]> = per_type.iter().map(|x| &x[..]).collect();
    a.set_field("c", Association::Cell, &pf).unwrap();
    assert_eq!(
        bits(&v.render(&view(&b, 0.0)).unwrap()),
        bits(&a.render(&view(&b, 0.0)).unwrap())
    );
}

#[test]
fn view_from_toml_equals_the_builder() {
    let (own, b) = solver();
    let mut s = session();
    s.set_mesh(&parts(&own, None)).unwrap();
    set(&mut s, &fields(&own, 1.0));
    let c = [
        0.5 * (b[0] + b[3]),
        0.5 * (b[1] + b[4]),
        0.5 * (b[2] + b[5]),
    ];
    let text = format!(
        "[camera]\neye = {:?}\ntarget = {c:?}\nwidth = 48\nheight = 40\n[transfer_function]\npreset = \"Cool to Warm\"\nrange = [-2.0, 6.0]\nunit_distance = 0.5\n",
        [c[0] + 9.0, c[1] - 12.0, c[2] + 6.0]
    );
    let t = View::from_toml(&text, "view.toml").unwrap();
    assert_eq!(
        bits(&s.render(&t).unwrap()),
        bits(&s.render(&view(&b, 0.0)).unwrap())
    );
    let e = View::from_toml("[render]\nmode = \"sideways\"\n", "bad.toml").unwrap_err();
    assert!(e.to_string().contains("bad.toml"), "{e}");
    assert!(View::builder().range(1.0, 0.0).build().is_err());
}

/// The session's host bytes by structure, against the shell triangles counted apart (the
/// topology of the solver's clusters): the shell holds 17 B per triangle (vertex ids and
/// element record, 16, and the face, 1); the shell BVH its tree only, no copy of the
/// triangles' vertices (that alone was 72 B per triangle). The tree is about 0.45 nodes of
/// 48 B per triangle plus a 4-byte index (25 B per triangle on the 1 M-element lander, 26 on
/// a 20 000-triangle sphere); 40 leaves room for small shells. A `set_positions` (a refit)
/// keeps no more.
#[test]
fn counted_bytes_hold_the_shell_once() {
    let m = lander(&LanderParams {
        elements: 3000,
        clusters: 3,
        partition: Partition::Graph,
        seed: 1,
    })
    .unwrap();
    let tris: u64 = m
        .clusters
        .iter()
        .map(|c| shellmarch_topology::build(c).unwrap().shell.tris.len() as u64)
        .sum();
    let (own, _) = solver();
    let mut s = session();
    s.set_mesh(&parts(&own, None)).unwrap();
    let b = s.bytes();
    println!("{tris} shell triangles: {b:?}");
    assert_eq!(b["shell"], 17 * tris);
    assert!(b["shell_bvh"] > 0 && b["shell_bvh"] <= 40 * tris, "{b:?}");
    let moved: Vec<Vec<f64>> = own
        .iter()
        .map(|o| o.xyz.iter().map(|x| 1.01 * x + 0.02).collect())
        .collect();
    s.set_positions(&parts(&own, Some(&moved))).unwrap();
    assert_eq!(s.counters().bvh_refits, own.len() as u64);
    assert_eq!(s.bytes(), b, "set_positions changed the bytes held");
}

#[test]
fn bad_input_names_the_array_and_leaves_the_session_usable() {
    let (own, b) = solver();
    let mut s = session();
    s.set_mesh(&parts(&own, None)).unwrap();
    set(&mut s, &fields(&own, 1.0));
    let good = bits(&s.render(&view(&b, 0.0)).unwrap());
    let msg = |e: Error| e.to_string();
    // A short position array, a NaN, an index out of range.
    let mut p = parts(&own, None);
    p[1].positions = Positions::F64(&own[1].xyz[..own[1].xyz.len() - 2]);
    assert!(msg(s.set_mesh(&p).unwrap_err()).contains("part 1: array `positions`"));
    let mut nan = own[0].xyz.clone();
    nan[7] = f64::NAN;
    let mut p = parts(&own, None);
    p[0].positions = Positions::F64(&nan);
    assert!(msg(s.set_mesh(&p).unwrap_err()).contains("`positions`, vertex 2: not a finite"));
    let mut tets = own[2].conn[0].clone();
    tets[5] = 1 << 30;
    let mut p = parts(&own, None);
    p[2].connectivity = Connectivity::ByType {
        tets: &tets,
        pyramids: &own[2].conn[1],
        wedges: &own[2].conn[2],
        hexes: &own[2].conn[3],
    };
    assert!(msg(s.set_mesh(&p).unwrap_err()).contains("part 2: array `tets`, element 1"));
    // VTK: an unknown cell type, inconsistent offsets, a ghost array of the wrong length.
    let xyz = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let cells = [0i64, 1, 2, 3];
    let one = |types: &'static [u8], offsets: &'static [i64], ghost: Option<&'static [u8]>| {
        vec![Part {
            ghost,
            ..Part::new(
                0,
                Positions::F64(&xyz),
                Connectivity::Vtk {
                    cells: &cells,
                    offsets,
                    types,
                },
            )
        }]
    };
    let mut t = session();
    assert!(msg(t.set_mesh(&one(&[42], &[0, 4], None)).unwrap_err()).contains("cell type 42"));
    assert!(msg(t.set_mesh(&one(&[10], &[0, 3], None)).unwrap_err()).contains("`offsets`"));
    assert!(msg(t.set_mesh(&one(&[10], &[0, 4], Some(&[0, 0]))).unwrap_err()).contains("`ghost`"));
    t.set_mesh(&one(&[10], &[0, 4], None)).unwrap();
    // A field of the wrong length, and the wrong number of parts.
    let f = fields(&own, 1.0);
    let mut v: Vec<&[f64]> = f.iter().map(|x| &x[..]).collect();
    v[0] = &v[0][1..];
    assert!(
        msg(s.set_field("f", Association::Point, &v).unwrap_err()).contains("field `f`: part 0")
    );
    assert!(matches!(
        s.set_field("f", Association::Point, &v[..1]).unwrap_err(),
        Error::PartCount { got: 1, want: 3 }
    ));
    // Still the same session: same mesh, same field, same image.
    assert_eq!(bits(&s.render(&view(&b, 0.0)).unwrap()), good);
    assert_eq!(s.counters().topology_builds, own.len() as u64);
}

/// On Vulkan, a new field goes to the device in place (every changed cluster in one upload
/// before the next frame): the frame after it equals, bit for bit, the frame of a fresh
/// session given that field from the start (the same backend and device), and differs from
/// the frame before it. Skips without a Vulkan device (a failure under
/// `SHELLMARCH_REQUIRE_GPU=1`).
#[test]
fn vulkan_field_update_equals_a_fresh_session() {
    let test = "vulkan_field_update_equals_a_fresh_session";
    if let Err(e) =
        shellmarch_render::gpu_frame::open_device(true, &shellmarch_testkit::device_options())
    {
        shellmarch_testkit::skip_no_device(test, &e.to_string());
        return;
    }
    let (own, b) = solver();
    let vk = || {
        let cfg = Config {
            backend: Backend::Vulkan,
            threads: Some(2),
            ..Config::default()
        };
        let mut s = Session::new(&LocalComm, cfg).unwrap();
        s.set_mesh(&parts(&own, None)).unwrap();
        s
    };
    let v = view(&b, 0.0);
    let (f1, f2) = (fields(&own, 1.0), fields(&own, 1.6));
    let mut a = vk();
    set(&mut a, &f1);
    let first = bits(&a.render(&v).unwrap());
    set(&mut a, &f2);
    let updated = bits(&a.render(&v).unwrap());
    let mut fresh = vk();
    set(&mut fresh, &f2);
    let want = bits(&fresh.render(&v).unwrap());
    assert_ne!(
        first, updated,
        "{test}: the field changed, the image did not"
    );
    assert!(
        updated == want,
        "{test}: the updated field's frame differs from a fresh session's"
    );
    let k = a.counters();
    let n = own.len() as u64;
    assert_eq!(k.device_uploads, 1, "{test}: mesh uploaded again: {k:?}");
    assert_eq!(k.device_scalar_uploads, n, "{test}: {k:?}");
}
