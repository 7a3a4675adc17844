//! What the GPU traversal tests (`traverse.rs`, `rt_pipeline_nvidia.rs`) share: clusters
//! prepared as the renderer prepares them, and the segments of the renderer's CPU traversal
//! (`shellmarch_shell_bvh::traverse::steps`, the spec the GPU traversals are compared with).

// Each test binary uses part of this.
#![allow(dead_code)]

use shellmarch_gpu::traverse::SEGMENT_EYE_INSIDE;
use shellmarch_mesh::{Cluster, GpuFrame, Mesh};
use shellmarch_shell_bvh::traverse::{steps, ShellView, Step, TraversalRay, TraverseOptions};
use shellmarch_shell_bvh::ShellBvh;
use shellmarch_topology::Topology;

/// One cluster prepared as the renderer does (topology, shell BVH over f64 positions) plus its
/// GPU frame.
pub struct Prep {
    pub cluster: Cluster,
    pub topo: Topology,
    pub bvh: ShellBvh,
    pub frame: GpuFrame,
    pub bounds: [f64; 6],
}

/// Every cluster of `mesh`, prepared; the GPU frames share the mesh's quantum.
pub fn prepare(mesh: Mesh) -> Vec<Prep> {
    let b = mesh.bounds().unwrap();
    let qe = GpuFrame::quantum_exp_for_extent((b[3] - b[0]).max(b[4] - b[1]).max(b[5] - b[2]));
    mesh.clusters
        .into_iter()
        .map(|cluster| {
            let topo = shellmarch_topology::build(&cluster).unwrap();
            let tris: Vec<[u32; 3]> = topo.shell.tris.iter().map(|t| t.v).collect();
            let bvh = ShellBvh::build(&cluster.positions, &tris);
            let bounds = cluster.bounds().unwrap();
            let frame = GpuFrame::for_cluster(&bounds, qe);
            Prep {
                cluster,
                topo,
                bvh,
                frame,
                bounds,
            }
        })
        .collect()
}

/// A segment of the CPU traversal.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CpuSeg {
    pub rec: u32,
    pub face: u32,
    pub t_in: f64,
    pub t_exit: f64,
}

/// The renderer's CPU traversal without marching (`shellmarch_shell_bvh::traverse::steps`,
/// continuing past each exit): the segments of one ray through one cluster.
pub fn cpu_segments(pc: &Prep, eye: [f64; 3], d: [f64; 3]) -> Vec<CpuSeg> {
    let shell = ShellView {
        bvh: &pc.bvh,
        positions: &pc.cluster.positions,
        tris: &pc.topo.shell.tris,
        global_ids: &pc.cluster.global_ids,
        bounds: &pc.bounds,
    };
    let ray = TraversalRay::new(eye, d);
    let sh = &pc.topo.shell;
    steps(&shell, &ray, TraverseOptions::default())
        .into_iter()
        .filter_map(|s| match s {
            Step::Segment { t_in, entry, exit } => Some(CpuSeg {
                rec: sh.tris[entry as usize].rec,
                face: sh.face[entry as usize] as u32,
                t_in,
                t_exit: exit.t,
            }),
            // The eye is inside: the segment starts at the eye, flagged, with the exit's
            // element and face (the renderer locates the eye's element from there).
            Step::EyeInside { exit } => Some(CpuSeg {
                rec: sh.tris[exit.tri as usize].rec,
                face: SEGMENT_EYE_INSIDE | sh.face[exit.tri as usize] as u32,
                t_in: 0.0,
                t_exit: exit.t,
            }),
            Step::Touch { .. } | Step::Hole { .. } => None,
        })
        .collect()
}
