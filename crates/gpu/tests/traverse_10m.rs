//! Issue 5 at scale: pixels of the 10 M-element graph lander (32 clusters, the traversal bench's
//! `--elements 10000000 --clusters 32 --partition graph --size 1024` camera) where the
//! ray-tracing pipeline used to lose whole segments (0.8–2.5 long) or cut one short by 0.8,
//! on lavapipe as on the H100: hardware hits re-decided only on their edge neighbours and
//! vertex fans and otherwise taken at their plane t. Now every hit is confirmed by the compute
//! walk's exact BVH walk, and the RT pipeline must give the compute walk's path length on every
//! pixel. Only a few rays are traced (lavapipe is slow); generating the mesh takes ~1 GB and a
//! few seconds in release. GPU tests print `SKIP` without a device (a failure
//! with `SHELLMARCH_REQUIRE_GPU=1`) or without the RT pipeline.

use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_gpu::traverse::{GpuShell, Rays, Traversal, TraverseParams, Traverser};
use shellmarch_gpu::traverse_rt::{run_with_diag, RT_MAX_SKIPS};
use shellmarch_mesh::GpuFrame;
use shellmarch_render::camera::Camera;
use shellmarch_shell_bvh::ShellBvh;
use shellmarch_testkit::Feature;

/// (pixel, what the RT pipeline did there before the fix, measured on lavapipe).
const PIXELS: [(u32, &str); 6] = [
    (609_697, "lost a 2.50 segment of cluster 14"),
    (493_909, "lost a 1.09 segment of cluster 3"),
    (573_115, "lost a 1.08 segment of cluster 9"),
    (738_962, "lost a 0.83 segment of cluster 17"),
    (543_578, "cut a cluster-28 segment short by 0.80"),
    (284_318, "lost a 0.51 segment of cluster 6"),
];

#[test]
fn rt_pipeline_equals_compute_walk_on_the_10m_lander() {
    let test = "rt_pipeline_equals_compute_walk_on_the_10m_lander";
    let Some(ctx) = shellmarch_testkit::gpu(test, &[Feature::RtPipeline]) else {
        return;
    };
    let mesh = lander(&LanderParams {
        elements: 10_000_000,
        clusters: 32,
        partition: Partition::Graph,
        seed: 1,
    })
    .unwrap();
    let b = mesh.bounds().unwrap();
    let qe = GpuFrame::quantum_exp_for_extent((b[3] - b[0]).max(b[4] - b[1]).max(b[5] - b[2]));
    let shells: Vec<GpuShell> = mesh
        .clusters
        .iter()
        .map(|c| {
            let topo = shellmarch_topology::build(c).unwrap();
            let tris: Vec<[u32; 3]> = topo.shell.tris.iter().map(|t| t.v).collect();
            let bvh = ShellBvh::build(&c.positions, &tris);
            let frame = GpuFrame::for_cluster(&c.bounds().unwrap(), qe);
            GpuShell::upload(ctx, &bvh, c, &topo, &frame).unwrap()
        })
        .collect();
    drop(mesh);
    let cam = Camera::framing(&b, 1024, 1024);
    let g = cam.basis();
    // One 1 × 1 frame per pixel, looking along that pixel's f64 direction (rounded to f32):
    // the rays the fix was measured on, not the f32 pinhole rule's (a few ulps away).
    let rays: Vec<Rays> = PIXELS
        .iter()
        .map(|&(p, _)| Rays::single(g.eye, g.dir(p % 1024, p / 1024)))
        .collect();
    let path = |t: Traversal| {
        let tr = Traverser::with(ctx, t).unwrap();
        let (mut len, mut lost) = (vec![0.0f64; PIXELS.len()], 0);
        for (k, r) in rays.iter().enumerate() {
            let (segs, _, stats) = tr
                .run_stats(ctx, &shells, r, &TraverseParams::default())
                .unwrap();
            for s in &segs {
                len[k] += (s.t_exit - s.t_in) as f64;
            }
            // Both passes run one entry point: they must agree on every slot.
            assert_eq!(
                stats.pass_mismatches,
                0,
                "{}: count/write passes disagree",
                t.name()
            );
            lost += stats.lost;
        }
        (len, lost)
    };
    let (walk, _) = path(Traversal::ComputeBvh);
    let (rt, rt_lost) = path(Traversal::RtPipeline);
    // The lost count the renderer reports is the shader's own (RtDiag::lost).
    let mut diag_lost = 0;
    for r in &rays {
        let (_, _, diag) = run_with_diag(
            ctx,
            &shells,
            r,
            &TraverseParams::default(),
            RT_MAX_SKIPS,
            None,
            false,
        )
        .unwrap();
        diag_lost += diag.lost();
    }
    assert_eq!(rt_lost, diag_lost, "RtDiag::lost over the pixels");
    for (k, (p, before)) in PIXELS.iter().enumerate() {
        assert!(
            walk[k] > 1.0,
            "pixel {p}: the walk's path {} is implausible",
            walk[k]
        );
        assert!(
            (rt[k] - walk[k]).abs() <= 1e-4,
            "pixel {p}: rt_pipeline path length {} vs compute walk {} (before the fix it {before})",
            rt[k],
            walk[k]
        );
    }
}
