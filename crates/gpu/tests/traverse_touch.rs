//! A cluster whose shell touches itself along a face, crossed at grazing angles: the
//! f32 t's of the exit face and of the coincident entry face behind it come out in either order,
//! by far more than the traversal's touch epsilon (2.5e-7·t) when the ray is nearly parallel to
//! the face, so before the fix the entry behind the exit was taken by the *previous* segment's
//! backward search (shortening it to a sliver) and the next exit had no entry (a hole: the
//! segment dropped) — whole segments lost. `shellmarch_gpu::walk_emu` reproduces it on the CPU
//! (no GPU needed); the GPU tests print `SKIP` without a device (a failure with `SHELLMARCH_REQUIRE_GPU=1`) or
//! without the traversal's feature.

use shellmarch_gpu::traverse::{GpuShell, Rays, Traversal, TraverseParams, Traverser};
use shellmarch_gpu::walk_emu::{Fma, Walker};
use shellmarch_mesh::{Association, Cluster, Field, GlobalIdSource, GpuFrame, Mesh};
use shellmarch_shell_bvh::traverse::{steps, ShellView, Step, TraversalRay, TraverseOptions};
use shellmarch_shell_bvh::ShellBvh;
use shellmarch_testkit::{expect, Feature};
use shellmarch_topology::Topology;

/// The unit cube as ONE cluster of hexes (2×4×4 cells per half) whose halves x < ½ and x > ½
/// share positions but not vertices at x = ½: the shell has two coincident, opposite sheets
/// there (an exit face and, at the same point, an entry face). The x > ½ half numbers its
/// x = ½ vertices with y reversed, so the quad split rule (diagonal through the smallest
/// global id) cuts its sheet along the other diagonal: at a crossing the exit and the entry t
/// come from different triangles.
fn touching_cube() -> Mesh {
    let (nx, ny, nz) = (2usize, 4usize, 4usize);
    let mut c = Cluster::new(0);
    c.global_id_source = GlobalIdSource::File;
    // Half h (0: x in [0, ½], 1: [½, 1]), lattice (i, j, k) -> local vertex.
    let mut index = std::collections::HashMap::new();
    for h in 0..2usize {
        for k in 0..=nz {
            for j in 0..=ny {
                for i in 0..=nx {
                    let x = 0.5 * h as f64 + 0.5 * i as f64 / nx as f64;
                    let gid = if h == 1 && i == 0 {
                        // The second sheet: new ids, y reversed.
                        1_000_000 + ((ny - j) + (ny + 1) * k) as u64
                    } else if h == 1 {
                        2_000_000 + (i + (nx + 1) * (j + (ny + 1) * k)) as u64
                    } else {
                        (i + (nx + 1) * (j + (ny + 1) * k)) as u64
                    };
                    index.insert((h, i, j, k), c.positions.len() as u32);
                    c.positions
                        .push([x, j as f64 / ny as f64, k as f64 / nz as f64]);
                    c.global_ids.push(gid);
                }
            }
        }
    }
    for h in 0..2usize {
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let v = |a: usize, b: usize, cc: usize| index[&(h, i + a, j + b, k + cc)];
                    c.elements.hexes.push([
                        v(0, 0, 0),
                        v(1, 0, 0),
                        v(1, 1, 0),
                        v(0, 1, 0),
                        v(0, 0, 1),
                        v(1, 0, 1),
                        v(1, 1, 1),
                        v(0, 1, 1),
                    ]);
                }
            }
        }
    }
    let lin: Vec<f64> = c
        .positions
        .iter()
        .map(|p| p[0] + 2.0 * p[1] + 3.0 * p[2])
        .collect();
    c.fields.push(Field {
        name: "linear".into(),
        association: Association::Point,
        components: 1,
        values: lin,
    });
    Mesh { clusters: vec![c] }
}

struct Prep {
    cluster: Cluster,
    topo: Topology,
    bvh: ShellBvh,
    bounds: [f64; 6],
    frame: GpuFrame,
}

fn prepare(m: &Mesh) -> Prep {
    let cluster = m.clusters[0].clone();
    let topo = shellmarch_topology::build(&cluster).unwrap();
    let tris: Vec<[u32; 3]> = topo.shell.tris.iter().map(|t| t.v).collect();
    let bvh = ShellBvh::build(&cluster.positions, &tris);
    let bounds = cluster.bounds().unwrap();
    let frame = GpuFrame::for_cluster(&bounds, GpuFrame::quantum_exp_for_extent(1.0));
    Prep {
        cluster,
        topo,
        bvh,
        bounds,
        frame,
    }
}

const EYE: [f64; 3] = [0.497, -3.0, 0.5];
const W: u32 = 32;
const H: u32 = 32;

/// The image plane of the rays: forward, right and up of the pinhole rule (x = 2 (i + ½) / W − 1,
/// y = 1 − 2 (j + ½) / H, direction ∝ forward + x · right + y · up).
const FORWARD: [f64; 3] = [0.000868, 1.0, 0.0];
const RIGHT: [f64; 3] = [0.0000991, 0.0, 0.0];
const UP: [f64; 3] = [0.0, 0.0, -0.08];

/// Rays from [`EYE`] crossing x = ½ inside the cube at |cos| 0.00077 … 0.00096 to its normal
/// (the f64 rule; the GPU evaluates it in f32, [`rays`]).
fn dir(i: u32, j: u32) -> [f64; 3] {
    let x = 2.0 * (i as f64 + 0.5) / W as f64 - 1.0;
    let y = 1.0 - 2.0 * (j as f64 + 0.5) / H as f64;
    let d: [f64; 3] = std::array::from_fn(|k| FORWARD[k] + x * RIGHT[k] + y * UP[k]);
    let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    d.map(|c| c / l)
}

/// The GPU's rays: the same pinhole.
fn rays() -> Rays {
    Rays::pinhole(EYE, W, H, FORWARD, RIGHT, UP)
}

/// Path length and segment count of the library's f64 CPU traversal
/// (`shellmarch_shell_bvh::traverse`, the renderer's).
fn cpu_path(p: &Prep, d: [f64; 3]) -> CpuPath {
    let shell = ShellView {
        bvh: &p.bvh,
        positions: &p.cluster.positions,
        tris: &p.topo.shell.tris,
        global_ids: &p.cluster.global_ids,
        bounds: &p.bounds,
    };
    let ray = TraversalRay::new(EYE, d);
    let mut path = CpuPath {
        length: 0.0,
        segments: 0,
    };
    for s in steps(&shell, &ray, TraverseOptions::default()) {
        let t_in = match s {
            Step::Segment { t_in, .. } => t_in,
            Step::EyeInside { .. } => 0.0,
            Step::Touch { .. } | Step::Hole { .. } => continue,
        };
        path.length += s.exit().t - t_in;
        path.segments += 1;
    }
    path
}

/// What [`cpu_path`] finds along one ray.
struct CpuPath {
    /// Sum of the segments' lengths.
    length: f64,
    /// Segments found.
    segments: usize,
}

/// The largest |path length − CPU path length| over the image, at which pixel.
struct Worst {
    error: f64,
    i: u32,
    j: u32,
}

/// Largest |path length − CPU path length| over the image, and the pixel.
fn worst(p: &Prep, got: impl Fn(u32, u32) -> f64) -> Worst {
    let mut w = Worst {
        error: 0.0,
        i: 0,
        j: 0,
    };
    for j in 0..H {
        for i in 0..W {
            let want = cpu_path(p, dir(i, j));
            assert_eq!(
                want.segments, 2,
                "pixel ({i}, {j}): the CPU sees both halves"
            );
            let error = (got(i, j) - want.length).abs();
            if error > w.error {
                w = Worst { error, i, j };
            }
        }
    }
    w
}

// Chords are ≈ 1.0: 1e-6·diameter + 1e-5·chord ≈ 1.2e-5.
const TOL: f64 = 1.2e-5;

#[test]
fn emulated_walk_keeps_both_halves_of_a_self_touching_cluster() {
    let p = prepare(&touching_cube());
    let layout = GpuShell::layout(&p.bvh, &p.cluster, &p.topo, &p.frame);
    for fma in [Fma::None, Fma::Contract] {
        let w = Walker::new(&layout, EYE, fma);
        let Worst { error: e, i, j } = worst(&p, |i, j| {
            w.trace(rays().dir(i, j))
                .iter()
                .map(|s| (s.t_exit - s.t_in) as f64)
                .sum()
        });
        assert!(
            e <= TOL,
            "{fma:?}: path length off by {e:.3e} at pixel ({i}, {j}): {:?}",
            w.trace(rays().dir(i, j))
        );
    }
}

fn gpu_case(test: &str, t: Traversal) {
    let needs: &[Feature] = match t {
        Traversal::RtPipeline => &[Feature::RtPipeline],
        Traversal::RayQuery => &[Feature::RayQuery],
        Traversal::ComputeBvh => &[],
    };
    let Some(ctx) = shellmarch_testkit::gpu(test, needs) else {
        return;
    };
    // A known failure on a listed driver (tests/gpu-expected-failures.toml) is an XFAIL.
    expect(test, t.name(), ctx.features(), || touch_case(ctx, t));
    shellmarch_testkit::assert_no_validation_errors();
}

fn touch_case(ctx: &shellmarch_vk::Context, t: Traversal) {
    let p = prepare(&touching_cube());
    let shells = vec![GpuShell::upload(ctx, &p.bvh, &p.cluster, &p.topo, &p.frame).unwrap()];
    let rays = rays();
    let (segs, _) = Traverser::with(ctx, t)
        .unwrap()
        .run(ctx, &shells, &rays, &TraverseParams::default())
        .unwrap();
    let mut len = vec![0.0f64; (W * H) as usize];
    for s in &segs {
        len[s.pixel as usize] += (s.t_exit - s.t_in) as f64;
    }
    let Worst { error: e, i, j } = worst(&p, |i, j| len[(j * W + i) as usize]);
    let px: Vec<_> = segs
        .iter()
        .filter(|s| s.pixel == j * W + i)
        .map(|s| (s.t_in, s.t_exit))
        .collect();
    assert!(
        e <= TOL,
        "{}: path length off by {e:.3e} at pixel ({i}, {j}): {px:?}",
        t.name()
    );
}

#[test]
fn compute_walk_keeps_both_halves_of_a_self_touching_cluster() {
    gpu_case(
        "compute_walk_keeps_both_halves_of_a_self_touching_cluster",
        Traversal::ComputeBvh,
    );
}

#[test]
fn rt_pipeline_keeps_both_halves_of_a_self_touching_cluster() {
    gpu_case(
        "rt_pipeline_keeps_both_halves_of_a_self_touching_cluster",
        Traversal::RtPipeline,
    );
}
