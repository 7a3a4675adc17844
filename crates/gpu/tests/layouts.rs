//! Every struct the shaders share with the host has one Rust twin with the same layout: for each,
//! the WGSL struct's member offsets and size (as naga lays them out, parsing the shaders the way
//! `crates/gpu/build.rs` assembles them) equal the Rust `offset_of!` and `size_of`. No device needed.

use naga::TypeInner;
use shellmarch_gpu::frame::{CompositePush, FrameArgsPush, PixelOut};
use shellmarch_gpu::march::{ClusterParams, MarchPush, MarchResult};
use shellmarch_gpu::rays::RayCamera;
use shellmarch_gpu::traverse::TravParams;
use shellmarch_gpu::{BigParams, GpuFragment, GpuSegment, ScanParams};
use shellmarch_shell_bvh::gpu::{BvhNode, BvhTri};
use std::mem::{offset_of, size_of};
use std::path::Path;

/// The shader `file` as build.rs compiles it: the generated prelude and `shared.wgsl` (and
/// `traverse_common.wgsl` for the traversal shaders) in front, `enable` lines first.
fn module(file: &str) -> naga::Module {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shaders");
    let read = |f: &str| std::fs::read_to_string(dir.join(f)).unwrap();
    let mut prefix = format!(
        "{}\n{}",
        shellmarch_gpu::shaders::PRELUDE,
        read("shared.wgsl")
    );
    if file.starts_with("traverse_") {
        prefix = format!("{prefix}\n{}", read("traverse_common.wgsl"));
    }
    let own = read(file);
    let (enables, body): (Vec<&str>, Vec<&str>) = own
        .lines()
        .partition(|l| l.trim_start().starts_with("enable "));
    let src = format!("{}\n{prefix}\n{}", enables.join("\n"), body.join("\n"));
    naga::front::wgsl::parse_str(&src)
        .unwrap_or_else(|e| panic!("{file}: {}", e.emit_to_string(&src)))
}

/// Structs the twins below cover (by WGSL name).
const TWINS: &[&str] = &[
    "RayCamera",
    "Fragment",
    "Segment",
    "MarchResult",
    "ScanParams",
    "BigParams",
    "FrameArgsPush",
    "TravParams",
    "BvhNode",
    "BvhTri",
    "MarchPush",
    "ClusterParams",
    "CompositePush",
    "PixelOut",
];

fn check(m: &naga::Module, name: &str, size: usize, fields: &[(&str, usize)]) {
    let (members, span) = m
        .types
        .iter()
        .find_map(|(_, t)| match (&t.name, &t.inner) {
            (Some(n), TypeInner::Struct { members, span }) if n == name => Some((members, *span)),
            _ => None,
        })
        .unwrap_or_else(|| panic!("no WGSL struct {name}"));
    assert_eq!(span as usize, size, "{name}: WGSL size {span}, Rust {size}");
    for &(f, off) in fields {
        let mem = members
            .iter()
            .find(|x| x.name.as_deref() == Some(f))
            .unwrap_or_else(|| panic!("{name} has no member {f}"));
        assert_eq!(
            mem.offset as usize, off,
            "{name}.{f}: WGSL offset {}, Rust {off}",
            mem.offset
        );
    }
    // Every WGSL member but padding is checked (none added on one side only; padding is
    // covered by the sizes).
    for mem in members {
        let n = mem.name.as_deref().unwrap_or("");
        assert!(
            n.starts_with("pad") || fields.iter().any(|(f, _)| *f == n),
            "{name}.{n} has no Rust twin in this test"
        );
    }
}

macro_rules! twin {
    ($m:expr, $wgsl:literal, $ty:ty, [$($f:literal => $rf:tt),* $(,)?]) => {
        check(&$m, $wgsl, size_of::<$ty>(), &[$(($f, offset_of!($ty, $rf))),*])
    };
}

#[test]
fn every_shared_struct_has_the_layout_of_its_rust_twin() {
    let shared = module("frame_args.wgsl");
    twin!(shared, "Fragment", GpuFragment, ["rgba" => rgba, "depth" => depth, "cluster" => cluster, "pad0" => pad]);
    twin!(shared, "Segment", GpuSegment, ["pixel" => pixel, "cluster" => cluster, "rec" => rec, "face" => face, "t_in" => t_in, "t_exit" => t_exit, "pad0" => pad]);
    twin!(shared, "MarchResult", MarchResult, ["steps" => steps, "lost" => lost, "t_out" => t_out, "nudges" => nudges, "recovered" => recovered, "pad0" => pad]);
    twin!(shared, "ScanParams", ScanParams, ["count" => count, "pixels" => pixels, "pad0" => pad]);
    twin!(shared, "BigParams", BigParams, ["chunk_elems" => chunk_elems, "chunk_count" => chunk_count, "count" => count, "pad0" => pad]);
    twin!(shared, "FrameArgsPush", FrameArgsPush, ["pixel_count" => pixel_count, "n_clusters" => n_clusters, "capacity" => capacity, "max_groups_x" => max_groups_x, "march_workgroup" => march_workgroup, "pad0" => pad]);
    let trav = module("traverse_bvh.wgsl");
    twin!(trav, "TravParams", TravParams, ["width" => width, "height" => height, "pixel_count" => pixel_count, "cluster" => cluster, "n_clusters" => n_clusters, "max_segments" => max_segments, "max_iters" => max_iters, "capacity" => capacity, "eye" => eye, "ray_pad" => ray_pad, "node_count" => node_count, "tri_count" => tri_count, "pad0" => pad, "slot_layout" => slot_layout, "rect_x0y0" => rect_x0y0, "rect_width" => rect_width, "rect_height" => rect_height]);
    twin!(trav, "BvhNode", BvhNode, ["lo" => lo, "count" => count, "hi" => hi, "first" => first]);
    twin!(trav, "BvhTri", BvhTri, ["v0" => v0, "g0" => g0, "v1" => v1, "g1" => g1, "v2" => v2, "g2" => g2, "rec" => rec, "face" => face, "shell" => shell, "pad" => pad]);
    let march = module("march.wgsl");
    twin!(march, "MarchPush", MarchPush, ["segment_count" => segment_count, "mode" => mode, "max_steps" => max_steps, "dt" => dt, "alpha_exp" => alpha_exp, "early_termination" => early_termination, "tf_w" => tf_w, "tf_count" => tf_count, "pixel_count" => pixel_count, "max_samples" => max_samples, "fixed_slot" => fixed_slot, "cluster_count" => cluster_count]);
    twin!(march, "RayCamera", RayCamera, ["forward" => forward, "width" => width, "right_step" => right_step, "height" => height, "up_step" => up_step, "zero" => zero]);
    twin!(march, "ClusterParams", ClusterParams, ["eye" => eye, "shell_count" => shell_count, "rec_base" => rec_base, "nb_base" => nb_base, "cell_base" => cell_base, "elem_count" => elem_count, "tf_lo" => tf_lo, "association" => association, "vertex_count" => vertex_count, "pad0" => pad0]);
    let comp = module("composite_frame.wgsl");
    twin!(comp, "CompositePush", CompositePush, ["pixel_count" => pixel_count, "n_clusters" => n_clusters, "capacity" => capacity, "zero" => zero, "lists" => lists, "list_capacity" => list_capacity, "pad0" => pad]);
    twin!(comp, "PixelOut", PixelOut, ["rgba" => rgba, "depth" => depth, "fragments" => fragments, "steps" => steps, "pad0" => pad]);
}

/// The struct behind a type, through arrays, binding arrays and atomics.
fn struct_name(m: &naga::Module, ty: naga::Handle<naga::Type>) -> Option<String> {
    let t = &m.types[ty];
    match &t.inner {
        TypeInner::Struct { members, .. } => {
            // A wrapper around one runtime-sized array (a descriptor-array element) is only
            // the array: its element type is what the host writes.
            if let [only] = members.as_slice() {
                if let TypeInner::Array {
                    size: naga::ArraySize::Dynamic,
                    base,
                    ..
                } = m.types[only.ty].inner
                {
                    return struct_name(m, base);
                }
            }
            t.name.clone()
        }
        TypeInner::Array { base, .. } | TypeInner::BindingArray { base, .. } => {
            struct_name(m, *base)
        }
        _ => None,
    }
}

/// Every struct a shader exchanges with the host (in a storage or uniform buffer, or as push
/// constants) is one of the twins checked above: a new host-visible struct without a Rust
/// twin and a layout check fails here.
#[test]
fn every_host_visible_struct_is_a_checked_twin() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shaders");
    let mut files: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".wgsl") && n != "shared.wgsl" && n != "traverse_common.wgsl")
        .collect();
    files.sort();
    assert!(files.len() >= 8, "shaders found: {files:?}");
    let mut seen = Vec::new();
    for f in &files {
        let m = module(f);
        for (_, g) in m.global_variables.iter() {
            let host = matches!(
                g.space,
                naga::AddressSpace::Storage { .. }
                    | naga::AddressSpace::Uniform
                    | naga::AddressSpace::Immediate
            );
            if let (true, Some(name)) = (host, struct_name(&m, g.ty)) {
                assert!(
                    TWINS.contains(&name.as_str()),
                    "{f}: struct {name} reaches the host ({:?}) but has no checked Rust twin",
                    g.name
                );
                seen.push(name);
            }
        }
    }
    // The list names no struct that no shader exchanges (a stale entry).
    for t in TWINS {
        assert!(
            seen.iter().any(|s| s == t),
            "{t} is listed but no shader binds it"
        );
    }
}
