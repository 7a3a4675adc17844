//! One frame on the CPU path: shell traversal per cluster, marching per segment, fragments.

use crate::camera::Camera;
use crate::prepare::PreparedCluster;
use rayon::prelude::*;
use shellmarch_composite::{Fragment, FragmentPolicy, FragmentStore, PixelLists};
use shellmarch_march::{crossing, Crossing, MarchCluster, MarchParams, RayFrame};
use std::sync::atomic::{AtomicU64, Ordering};

/// Counters of one frame on one rank.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct FrameStats {
    pub segments: u64,
    pub element_steps: u64,
    /// Segments where the march lost its way (no exit face, step limit) or no entry face was found.
    pub lost_segments: u64,
    /// Segments whose entry was found by tracing back from the exit but whose march ended early
    /// and was resumed from the shell exit.
    pub recovered_segments: u64,
    pub traversal_s: f64,
    pub marching_s: f64,
}

/// Per-pixel diagnostics of one rank.
pub struct FrameDiag {
    pub steps: Vec<u32>,
}

/// Segments per ray and cluster are bounded: a corrupt shell can never hang a frame.
const MAX_SEGMENTS_PER_CLUSTER: usize = 100_000;

/// Side of the square pixel tiles the CPU frame walks (rays of a tile share elements in cache).
const TILE: usize = 8;

/// Renders this rank's clusters into per-pixel fragment lists.
pub fn render_fragments(
    clusters: &[PreparedCluster],
    cam: &Camera,
    prm: &MarchParams,
    policy: FragmentPolicy,
) -> (PixelLists, FrameDiag, FrameStats) {
    let w = cam.width as usize;
    let gen = cam.basis();
    let mut store = FragmentStore::new(cam.width, cam.height, policy);
    let mut steps = vec![0u32; w * cam.height as usize];
    let segs = AtomicU64::new(0);
    let lost = AtomicU64::new(0);
    let rec = AtomicU64::new(0);
    let marchers: Vec<MarchCluster> = clusters.iter().map(PreparedCluster::marcher).collect();
    let t0 = std::time::Instant::now();
    // Bands of TILE rows, walked in TILE × TILE tiles: neighbouring rays visit the same
    // elements, so a tile's rays find them in cache (whole rows reuse the row above only after
    // a full row of rays). Fragments go to their own pixel, so the order changes nothing.
    store.par_rows_mut().zip(steps.par_chunks_mut(w.max(1))).chunks(TILE).for_each(|mut band| {
        let (mut n_seg, mut n_lost, mut n_rec) = (0u64, 0u64, 0u64);
        for x0 in (0..cam.width).step_by(TILE) {
        for (row, steps_row) in band.iter_mut() {
        for i in x0..(x0 + TILE as u32).min(cam.width) {
            let d = gen.dir(i, row.y);
            let ray = RayFrame::new(gen.eye, d);
            let mut px_steps = 0u32;
            for (pc, mc) in clusters.iter().zip(&marchers) {
                let Some((_, tb1)) = slab(&pc.bounds, gen.eye, d) else { continue };
                let mut t = 0.0f64;
                for _ in 0..MAX_SEGMENTS_PER_CLUSTER {
                    // Exact crossings with the marcher's edge rule, so both agree on rays
                    // through shell edges and vertices.
                    let gid = &pc.cluster.global_ids;
                    let cross = |tri: u32| {
                        let st = pc.topo.shell.tris[tri as usize];
                        let g = [gid[st.v[0] as usize], gid[st.v[1] as usize], gid[st.v[2] as usize]];
                        crossing(&ray, *pc.bvh.triangle(tri), g)
                    };
                    let t_prev = t;
                    let exit = pc.bvh.trace_with(gen.eye, d, |tri| match cross(tri) {
                        Some((tt, Crossing::Exit)) if tt > t_prev && tt <= tb1 * (1.0 + 1e-9) + 1e-9 => Some(tt),
                        _ => None,
                    });
                    let Some(exit) = exit else { break };
                    let pe = ray.at(exit.t);
                    // Trace back from the exit: the nearest entry face in [t_prev, exit.t).
                    // Crossings at one point (a ray through a shell vertex or edge where the shell
                    // touches itself) get t values from different triangles' barycentrics that
                    // may differ by a few ulps, so both ends have a tolerance `eps`: an entry
                    // within `eps` of this exit is a zero-length touch and is never the segment's
                    // start, and an entry within `eps` before the previous exit still counts.
                    let eps = 1e-10 * exit.t.abs().max(1.0);
                    let back = pc.bvh.trace_with(pe, [-d[0], -d[1], -d[2]], |tri| match cross(tri) {
                        Some((tt, Crossing::Entry)) if tt >= t_prev - eps && tt < exit.t - eps => Some(exit.t - tt),
                        _ => None,
                    });
                    let Some(back) = back else {
                        let touch = pc.bvh.trace_with(pe, [-d[0], -d[1], -d[2]], |tri| match cross(tri) {
                            Some((tt, Crossing::Entry)) if (tt - exit.t).abs() <= eps => Some((exit.t - tt).abs()),
                            _ => None,
                        });
                        if touch.is_none() && t_prev == 0.0 {
                            // No entry face before the first exit: the eye is inside the cluster.
                            // Find its element by walking back from the exit, and march from the eye.
                            if let Some(st0) = mc.locate_origin(&ray, exit.tri as usize, exit.t, prm.max_steps) {
                                let r = mc.march_from_origin(&ray, &st0, prm);
                                n_seg += 1;
                                px_steps = px_steps.saturating_add(r.steps);
                                n_lost += r.lost as u64;
                                let rgba = [r.rgba[0] as f32, r.rgba[1] as f32, r.rgba[2] as f32, r.rgba[3] as f32];
                                row.push(i, Fragment::new(0.0, rgba, pc.cluster.id));
                                t = exit.t.max(r.t_out);
                                continue;
                            }
                        }
                        if touch.is_none() {
                            // No entry face between the previous exit and this one, and the eye is
                            // not inside this cluster: the shell has a hole.
                            n_lost += 1;
                            if std::env::var_os("SHELLMARCH_DEBUG_LOST").is_some() {
                                eprintln!("lost: no entry face, pixel ({i},{}), cluster {}, exit t {}", row.y, pc.cluster.id, exit.t);
                            }
                        }
                        t = exit.t;
                        continue;
                    };
                    // The entry's own t (not exit − distance) so segments abut exactly.
                    let t_in = cross(back.tri).map_or(exit.t - back.t, |c| c.0).max(t_prev).min(exit.t);
                    // The entry face's vertex ids come from the shell (the whole face).
                    let r = mc.march_shell(&ray, back.tri as usize, t_in, prm);
                    n_seg += 1;
                    px_steps = px_steps.saturating_add(r.steps);
                    if r.lost {
                        n_lost += 1;
                        if std::env::var_os("SHELLMARCH_DEBUG_LOST").is_some() {
                            eprintln!("lost: march, pixel ({i},{}), cluster {}, t_in {t_in}, t_out {}, exit t {}, steps {}", row.y, pc.cluster.id, r.t_out, exit.t, r.steps);
                        }
                    }
                    let rgba = [r.rgba[0] as f32, r.rgba[1] as f32, r.rgba[2] as f32, r.rgba[3] as f32];
                    // Additive modes (path length, element count) are carried as emission-only
                    // fragments (A = 0), which `over` sums.
                    row.push(i, Fragment::new(t_in as f32, rgba, pc.cluster.id));
                    // Continue past the exit; if the march went further (a shell face the
                    // traversal missed), continue from there so nothing is counted twice.
                    let stopped_early = r.rgba[3] >= prm.early_termination;
                    if !stopped_early && r.t_out > exit.t * (1.0 + 1e-12) {
                        n_rec += 1;
                        t = r.t_out;
                    } else {
                        t = exit.t;
                    }
                }
            }
            steps_row[i as usize] = px_steps;
        }
        }
        }
        segs.fetch_add(n_seg, Ordering::Relaxed);
        lost.fetch_add(n_lost, Ordering::Relaxed);
        rec.fetch_add(n_rec, Ordering::Relaxed);
    });
    let elapsed = t0.elapsed().as_secs_f64();
    let element_steps = steps.iter().map(|&s| s as u64).sum();
    let lists = store.finish();
    let stats = FrameStats {
        segments: segs.into_inner(),
        element_steps,
        lost_segments: lost.into_inner(),
        recovered_segments: rec.into_inner(),
        // Traversal and marching are interleaved per ray on the CPU path; reported together.
        traversal_s: elapsed,
        marching_s: elapsed,
    };
    (lists, FrameDiag { steps }, stats)
}

/// Ray/box slab test: the (t0, t1) interval inside bounds `b`, if any with t1 > 0.
fn slab(b: &[f64; 6], o: [f64; 3], d: [f64; 3]) -> Option<(f64, f64)> {
    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
    for k in 0..3 {
        let pad = 1e-9
            * (b[k + 3] - b[k])
                .abs()
                .max(b[k].abs().max(b[k + 3].abs()) * 1e-6);
        let (lo, hi) = (b[k] - pad, b[k + 3] + pad);
        if d[k] == 0.0 {
            if o[k] < lo || o[k] > hi {
                return None;
            }
            continue;
        }
        let a = (lo - o[k]) / d[k];
        let c = (hi - o[k]) / d[k];
        t0 = t0.max(a.min(c));
        t1 = t1.min(a.max(c));
    }
    (t1 >= t0).then_some((t0, t1))
}
