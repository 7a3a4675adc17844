//! What the traversal benchmark (`benches/traversal.rs`) and the mismatch diagnosis
//! (`examples/traversal_mismatches.rs`) share: the arguments, the lander prepared as the
//! renderer prepares it, the CPU reference traversal (`shellmarch_shell_bvh::traverse`, the
//! renderer's), the CPU variants and GPU traversals as rows of segments, and their comparison
//! with the reference.

// Each of the two users reads only part of what is here.
#![allow(dead_code)]

use std::time::Instant;

use rayon::prelude::*;
use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_gpu::traverse::{GpuShell, Rays, Traversal, TraverseParams, Traverser};
use shellmarch_gpu::walk_emu::{Fma, Walker};
use shellmarch_gpu::GpuSegment;
use shellmarch_mesh::{Cluster, GpuFrame};
use shellmarch_render::camera::{Camera, RayGen};
use shellmarch_shell_bvh::gpu::GpuBvhLayout;
use shellmarch_shell_bvh::traverse::{steps, ShellView, Step, TraversalRay, TraverseOptions};
use shellmarch_shell_bvh::ShellBvh;
use shellmarch_topology::Topology;
use shellmarch_vk::{Context, ContextOptions, DeviceRequest};

fn partition(s: &str) -> Result<Partition, String> {
    Partition::ALL
        .iter()
        .find(|p| p.name() == s)
        .copied()
        .ok_or_else(|| format!("unknown partition {s}"))
}

fn size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s.split_once('x').unwrap_or((s, s));
    let p = |x: &str| {
        x.parse::<u32>()
            .map_err(|_| format!("--size S or WxH, not {s}"))
    };
    Ok((p(w)?, p(h)?))
}

fn rect(s: &str) -> Result<[u32; 4], String> {
    let v: Vec<u32> = s
        .split(',')
        .map(|x| x.parse().map_err(|_| format!("--rect X,Y,W,H, not {s}")))
        .collect::<Result<_, _>>()?;
    v.try_into().map_err(|_| format!("--rect X,Y,W,H, not {s}"))
}

/// The lander, the image, the pixels and the traversals to run.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[arg(long, default_value_t = 8000)]
    pub elements: usize,
    #[arg(long, default_value_t = 4)]
    pub clusters: usize,
    /// graph | interleaved | sfc
    #[arg(long, default_value = "graph", value_parser = partition)]
    pub partition: Partition,
    /// S or WxH pixels.
    #[arg(long, default_value = "128", value_parser = size)]
    pub size: (u32, u32),
    /// Comma-separated: cpu, compute_bvh, rt_pipeline, ray_query.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "cpu,compute_bvh,rt_pipeline,ray_query"
    )]
    pub traversals: Vec<String>,
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..))]
    pub reps: u64,
    #[arg(long)]
    pub threads: Option<usize>,
    #[arg(long)]
    pub no_gpu: bool,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Pixel indices `y·width + x` (whitespace or comma separated, `#` comments).
    #[arg(long)]
    pub pixels: Option<String>,
    /// X,Y,W,H: only these pixels of the full-size camera.
    #[arg(long, value_parser = rect)]
    pub rect: Option<[u32; 4]>,
    /// Adds the (2R+1)² neighbourhood of each selected pixel.
    #[arg(long, default_value_t = 0)]
    pub around: u32,
    /// Comma-separated extra CPU rows: f32in, emu, emu_fma, emu_rcp.
    #[arg(long, value_delimiter = ',', value_parser = ["f32in", "emu", "emu_fma", "emu_rcp"])]
    pub cpu_variants: Vec<String>,
    /// `cargo bench` passes `--bench` to harness = false binaries.
    #[arg(long, hide = true)]
    pub bench: bool,
}

impl Args {
    pub fn width(&self) -> u32 {
        self.size.0
    }
    pub fn height(&self) -> u32 {
        self.size.1
    }
}

/// One cluster prepared as the renderer does.
pub struct Prep {
    pub cluster: Cluster,
    pub topo: Topology,
    pub bvh: ShellBvh,
    pub frame: GpuFrame,
    pub bounds: [f64; 6],
}

/// A segment (pixel, cluster index, t_in, t_exit, entry / exit shell triangles).
#[derive(Clone, Copy, Debug)]
pub struct Seg {
    pub pixel: u32,
    pub cluster: u32,
    pub t_in: f64,
    pub t_exit: f64,
    /// Shell index of the entry triangle (`u32::MAX`: unknown (GPU rows) or the eye inside).
    pub tri_in: u32,
    /// Shell index of the exit triangle (`u32::MAX`: unknown).
    pub tri_exit: u32,
}

/// The lander prepared, its camera and the selected pixels.
pub struct Setup {
    pub preps: Vec<Prep>,
    pub cam: Camera,
    pub g: RayGen,
    pub sel: Vec<u32>,
    pub diam: f64,
    pub elements: usize,
    pub shell_tris: usize,
    pub threads: usize,
}

impl Setup {
    /// Generates and prepares the lander (rayon pool sized by `--threads`) and prints a line
    /// about it.
    pub fn new(a: &Args) -> Setup {
        if let Some(t) = a.threads {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build_global()
                .expect("rayon pool");
        }
        let threads = rayon::current_num_threads();
        let t0 = Instant::now();
        let mesh = lander(&LanderParams {
            elements: a.elements,
            clusters: a.clusters,
            partition: a.partition,
            seed: a.seed,
        })
        .expect("lander");
        let gen_s = t0.elapsed().as_secs_f64();
        let bounds = mesh.bounds().expect("non-empty mesh");
        let diam = ((bounds[3] - bounds[0]).powi(2)
            + (bounds[4] - bounds[1]).powi(2)
            + (bounds[5] - bounds[2]).powi(2))
        .sqrt();
        let qe = GpuFrame::quantum_exp_for_extent(
            (bounds[3] - bounds[0])
                .max(bounds[4] - bounds[1])
                .max(bounds[5] - bounds[2]),
        );
        let elements = mesh.elements();
        let t0 = Instant::now();
        let preps: Vec<Prep> = mesh
            .clusters
            .into_par_iter()
            .map(|cluster| {
                let topo = shellmarch_topology::build(&cluster).expect("topology");
                let tris: Vec<[u32; 3]> = topo.shell.tris.iter().map(|t| t.v).collect();
                let bvh = ShellBvh::build(&cluster.positions, &tris);
                let bounds = cluster.bounds().expect("non-empty cluster");
                let frame = GpuFrame::for_cluster(&bounds, qe);
                Prep {
                    cluster,
                    topo,
                    bvh,
                    frame,
                    bounds,
                }
            })
            .collect();
        let prep_s = t0.elapsed().as_secs_f64();
        let shell_tris: usize = preps.iter().map(|p| p.topo.shell.tris.len()).sum();
        let cam = Camera::framing(&bounds, a.width(), a.height());
        let sel = selection(a);
        let rays_n = sel.len() as u64;
        println!(
            "lander {elements} elements ({} requested), {} clusters ({}), {shell_tris} shell \
             triangles, diameter {diam:.4}; {}x{} image, {rays_n} rays{}; generate {gen_s:.2} s, \
             topology+BVH {prep_s:.2} s; CPU threads {threads}",
            a.elements,
            preps.len(),
            a.partition.name(),
            a.width(),
            a.height(),
            if rays_n == a.width() as u64 * a.height() as u64 {
                ""
            } else {
                " (selected pixels)"
            },
        );
        let g = cam.basis();
        Setup {
            preps,
            cam,
            g,
            sel,
            diam,
            elements,
            shell_tris,
            threads,
        }
    }

    /// Every selected pixel is traced (the full image).
    pub fn full(&self) -> bool {
        self.sel.len() as u64 == self.cam.width as u64 * self.cam.height as u64
    }
}

/// The CPU traversal of one ray through one cluster (the renderer's, without marching) over
/// `bvh` (that cluster's shell over `positions`, world coordinates, bounds `bounds`): pushes its segments,
/// returns the holes (exits with no entry, not the first, not a touch).
#[allow(clippy::too_many_arguments)]
fn cpu_ray(
    pc: &Prep,
    bvh: &ShellBvh,
    positions: &[[f64; 3]],
    bounds: &[f64; 6],
    c: u32,
    pixel: u32,
    eye: [f64; 3],
    d: [f64; 3],
    out: &mut Vec<Seg>,
) -> u64 {
    let shell = ShellView {
        bvh,
        positions,
        tris: &pc.topo.shell.tris,
        global_ids: &pc.cluster.global_ids,
        bounds,
    };
    let mut holes = 0;
    let ray = TraversalRay::new(eye, d);
    for s in steps(&shell, &ray, TraverseOptions::default()) {
        let (t_in, tri_in, exit) = match s {
            Step::Segment { t_in, entry, exit } => (t_in, entry, exit),
            Step::EyeInside { exit } => (0.0, u32::MAX, exit),
            Step::Touch { .. } => continue,
            Step::Hole { .. } => {
                holes += 1;
                continue;
            }
        };
        out.push(Seg {
            pixel,
            cluster: c,
            t_in,
            t_exit: exit.t,
            tri_in,
            tri_exit: exit.tri,
        });
    }
    holes
}

/// How a CPU row traverses.
pub enum How<'a> {
    /// The reference: f64 rays, f64 positions.
    F64,
    /// f64 arithmetic on the GPU's inputs: per cluster the snapped shell (and its bounds).
    F32In(&'a [(ShellBvh, [f64; 6], Vec<[f64; 3]>)]),
    /// `traverse_bvh.wgsl` emulated in f32, one walker per cluster.
    Emu(&'a [Walker<'a>]),
}

/// A CPU traversal of the selected pixels: segments sorted by (pixel, cluster, t_in), and
/// holes.
pub fn cpu_traverse(s: &Setup, how: &How<'_>) -> (Vec<Seg>, u64) {
    let (g, width) = (&s.g, s.cam.width);
    let chunks: Vec<(Vec<Seg>, u64)> = s
        .sel
        .par_chunks(256)
        .map(|ps| {
            let mut out = Vec::new();
            let mut holes = 0;
            for &p in ps {
                let d = g.dir(p % width, p / width);
                for (c, pc) in s.preps.iter().enumerate() {
                    let c32 = c as u32;
                    match how {
                        How::F64 => {
                            let (bvh, pos, b) = (&pc.bvh, &pc.cluster.positions, &pc.bounds);
                            holes += cpu_ray(pc, bvh, pos, b, c32, p, g.eye, d, &mut out)
                        }
                        How::F32In(sn) => {
                            let o = pc.frame.origin;
                            let e = [0, 1, 2].map(|k| o[k] + ((g.eye[k] - o[k]) as f32) as f64);
                            // The f32 direction, renormalised in f64 (same direction; the bounds
                            // slab and the crossings then measure t alike).
                            let d32 = d.map(|x| (x as f32) as f64);
                            let l = (d32[0] * d32[0] + d32[1] * d32[1] + d32[2] * d32[2]).sqrt();
                            let d32 = d32.map(|x| x / l);
                            let (bvh, b, pos) = &sn[c];
                            holes += cpu_ray(pc, bvh, pos, b, c32, p, e, d32, &mut out);
                        }
                        How::Emu(w) => {
                            let (segs, st) = w[c].trace_stats(d.map(|x| x as f32));
                            if st.holes > 0 || st.max_below_ratio > 0.25 || st.flips > 0 {
                                println!(
                                    "EMU pixel {p} cluster {c}: holes {} (closed by a slack window: {}), entries below the previous exit {}, max (t_prev − t_entry)/eps {:.3}, flips {}",
                                    st.holes, st.holes_closed_by_slack, st.below_prev, st.max_below_ratio, st.flips
                                );
                            }
                            for s in segs {
                                out.push(Seg {
                                    pixel: p,
                                    cluster: c32,
                                    t_in: s.t_in as f64,
                                    t_exit: s.t_exit as f64,
                                    tri_in: s.tri_in,
                                    tri_exit: s.tri_exit,
                                });
                            }
                        }
                    }
                }
            }
            (out, holes)
        })
        .collect();
    let holes = chunks.iter().map(|r| r.1).sum();
    (chunks.into_iter().flat_map(|r| r.0).collect(), holes)
}

/// The error of `got` against the CPU reference `want` (both sorted by pixel, cluster, t).
#[derive(Default, Debug)]
pub struct Error {
    pub lost: u64,
    pub extra: u64,
    pub max_dt: f64,
    /// Over the (pixel, cluster) pairs whose segment counts differ: the largest path-length
    /// difference (Σ reference lengths − Σ lengths); ≲ 1e-5 means the f32 traversals' designed
    /// drop of segments shorter than 2.5e-7·t (zero-length touches) or two touching segments
    /// merged.
    pub lost_len: f64,
}

/// A (pixel, cluster) slot where a traversal disagrees with the reference.
#[derive(Clone, Debug)]
pub struct Mismatch {
    pub pixel: u32,
    pub cluster: u32,
    /// Reference and traversal segments (t_in, t_exit, tri_in, tri_exit).
    pub want: Vec<Seg>,
    pub got: Vec<Seg>,
}

pub fn compare(want: &[Seg], got: &[Seg]) -> (Error, Vec<Mismatch>) {
    let mut e = Error::default();
    let mut mism = Vec::new();
    let key = |s: &Seg| (s.pixel, s.cluster);
    let (mut i, mut j) = (0, 0);
    while i < want.len() || j < got.len() {
        let k = match (want.get(i), got.get(j)) {
            (Some(a), Some(b)) => key(a).min(key(b)),
            (Some(a), None) => key(a),
            (None, Some(b)) => key(b),
            (None, None) => unreachable!(),
        };
        let i0 = i;
        while i < want.len() && key(&want[i]) == k {
            i += 1;
        }
        let j0 = j;
        while j < got.len() && key(&got[j]) == k {
            j += 1;
        }
        let (w, g) = (&want[i0..i], &got[j0..j]);
        let pair_dt = if w.len() == g.len() {
            w.iter()
                .zip(g)
                .map(|(a, b)| (a.t_in - b.t_in).abs().max((a.t_exit - b.t_exit).abs()))
                .fold(0.0, f64::max)
        } else {
            0.0
        };
        if w.len() != g.len() || pair_dt > 1e-3 {
            mism.push(Mismatch {
                pixel: k.0,
                cluster: k.1,
                want: w.to_vec(),
                got: g.to_vec(),
            });
        }
        if w.len() == g.len() {
            e.max_dt = e.max_dt.max(pair_dt);
        } else {
            let len = |v: &[Seg]| v.iter().map(|s| s.t_exit - s.t_in).sum::<f64>();
            e.lost_len = e.lost_len.max((len(w) - len(g)).abs());
            if w.len() > g.len() {
                e.lost += (w.len() - g.len()) as u64;
            } else {
                e.extra += (g.len() - w.len()) as u64;
            }
        }
    }
    (e, mism)
}

pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// The selected pixels (sorted, unique): all, or `--pixels` / `--rect`, grown by `--around`.
fn selection(a: &Args) -> Vec<u32> {
    let (w, h) = (a.width(), a.height());
    let mut sel: Vec<u32> = Vec::new();
    if let Some(file) = &a.pixels {
        let text = std::fs::read_to_string(file).unwrap_or_else(|e| panic!("{file}: {e}"));
        for line in text.lines() {
            let line = line.split('#').next().unwrap_or("");
            for tok in line.split(|c: char| c.is_whitespace() || c == ',') {
                if !tok.is_empty() {
                    sel.push(
                        tok.parse()
                            .unwrap_or_else(|_| panic!("{file}: bad pixel {tok}")),
                    );
                }
            }
        }
    }
    if let Some([x0, y0, rw, rh]) = a.rect {
        for y in y0..(y0 + rh).min(h) {
            for x in x0..(x0 + rw).min(w) {
                sel.push(y * w + x);
            }
        }
    }
    if a.pixels.is_none() && a.rect.is_none() {
        return (0..w * h).collect();
    }
    let r = a.around as i64;
    if r > 0 {
        let base = sel.clone();
        for p in base {
            let (x, y) = ((p % w) as i64, (p / w) as i64);
            for dy in -r..=r {
                for dx in -r..=r {
                    let (xx, yy) = (x + dx, y + dy);
                    if xx >= 0 && yy >= 0 && xx < w as i64 && yy < h as i64 {
                        sel.push(yy as u32 * w + xx as u32);
                    }
                }
            }
        }
    }
    sel.retain(|&p| p < w * h);
    sel.sort_unstable();
    sel.dedup();
    sel
}

/// One traversal's run: its segments and timings.
pub struct Row {
    pub name: String,
    pub device: String,
    pub wall_s: f64,
    pub kernel_s: Option<f64>,
    pub build_s: Option<f64>,
    pub segs: Vec<Seg>,
}

/// The reference (the f64 CPU traversal, run `reps` times): its row and holes.
pub fn reference(s: &Setup, reps: u64) -> (Row, u64) {
    let mut times = Vec::new();
    let mut last = None;
    for _ in 0..reps {
        let t = Instant::now();
        let r = cpu_traverse(s, &How::F64);
        times.push(t.elapsed().as_secs_f64());
        last = Some(r);
    }
    let (segs, holes) = last.expect("one run");
    let row = Row {
        name: "cpu".into(),
        device: format!("CPU, {} threads (obvhs)", s.threads),
        wall_s: median(times),
        kernel_s: None,
        build_s: None,
        segs,
    };
    (row, holes)
}

/// The CPU variants (`--cpu-variants`): the reference's arithmetic on the GPU's inputs, and
/// the walk emulated in f32.
pub fn cpu_variant_rows(s: &Setup, a: &Args) -> Vec<Row> {
    let mut rows = Vec::new();
    for v in &a.cpu_variants {
        let t = Instant::now();
        let (got, _) = match v.as_str() {
            "f32in" => {
                let snapped: Vec<(ShellBvh, [f64; 6], Vec<[f64; 3]>)> = s
                    .preps
                    .par_iter()
                    .map(|p| {
                        let o = p.frame.origin;
                        let pos: Vec<[f64; 3]> = p
                            .cluster
                            .positions
                            .iter()
                            .map(|&x| {
                                let q = p.frame.to_gpu(x);
                                [0, 1, 2].map(|k| o[k] + q[k] as f64)
                            })
                            .collect();
                        let tris: Vec<[u32; 3]> = p.topo.shell.tris.iter().map(|t| t.v).collect();
                        let mut b = [
                            f64::INFINITY,
                            f64::INFINITY,
                            f64::INFINITY,
                            f64::NEG_INFINITY,
                            f64::NEG_INFINITY,
                            f64::NEG_INFINITY,
                        ];
                        for q in &pos {
                            for k in 0..3 {
                                b[k] = b[k].min(q[k]);
                                b[k + 3] = b[k + 3].max(q[k]);
                            }
                        }
                        (ShellBvh::build(&pos, &tris), b, pos)
                    })
                    .collect();
                cpu_traverse(s, &How::F32In(&snapped))
            }
            emu => {
                let fma = match emu {
                    "emu_fma" => Fma::Contract,
                    "emu_rcp" => Fma::Reciprocal,
                    _ => Fma::None,
                };
                let layouts: Vec<GpuBvhLayout> = s
                    .preps
                    .par_iter()
                    .map(|p| GpuShell::layout(&p.bvh, &p.cluster, &p.topo, &p.frame))
                    .collect();
                let walkers: Vec<Walker> = layouts
                    .iter()
                    .map(|l| Walker::new(l, s.g.eye, fma))
                    .collect();
                cpu_traverse(s, &How::Emu(&walkers))
            }
        };
        rows.push(Row {
            name: format!("cpu_{v}"),
            device: format!("CPU, {} threads ({v})", s.threads),
            wall_s: t.elapsed().as_secs_f64(),
            kernel_s: None,
            build_s: None,
            segs: got,
        });
    }
    rows
}

/// The GPU traversals of `--traversals` the device has (`SKIP` lines for the others), each
/// run once to warm up and `--reps` times, with their `PASSES` line and, for the RT pipeline,
/// its diagnostic counters and the events of each slot that disagrees with `want` (`RTDIAG`).
pub fn gpu_rows(s: &Setup, a: &Args, want: &[Seg]) -> Vec<Row> {
    let mut rows = Vec::new();
    let gpu_names: Vec<&String> = a.traversals.iter().filter(|t| *t != "cpu").collect();
    if gpu_names.is_empty() || a.no_gpu {
        return rows;
    }
    let ctx = match Context::with_options(
        &DeviceRequest::ANY,
        &ContextOptions::from_env().unwrap_or_default(),
    ) {
        Err(e) => {
            println!("SKIP gpu traversals: no Vulkan device: {e}");
            return rows;
        }
        Ok(ctx) => ctx,
    };
    let dev = format!(
        "{} ({})",
        ctx.features().device_name,
        ctx.features().driver_info
    );
    let shells: Vec<GpuShell> = s
        .preps
        .iter()
        .map(|p| {
            GpuShell::upload(&ctx, &p.bvh, &p.cluster, &p.topo, &p.frame).expect("shell upload")
        })
        .collect();
    // The shaders generate the rays of the full image (the pinhole rule in f32); segments of
    // pixels not selected are dropped before the comparison.
    let (g, sel) = (&s.g, &s.sel);
    let rays: Rays = g.gpu_rays();
    for name in gpu_names {
        let t = match name.as_str() {
            "compute_bvh" => Traversal::ComputeBvh,
            "rt_pipeline" => Traversal::RtPipeline,
            "ray_query" => Traversal::RayQuery,
            other => panic!("unknown traversal {other}"),
        };
        if let Some(why) = Traverser::unavailable(&ctx, t) {
            println!("SKIP {name}: {why}");
            continue;
        }
        let tr = Traverser::with(&ctx, t).expect("traverser");
        let prm = TraverseParams::default();
        // Warm-up: builds the acceleration structures (timed apart).
        let (_, warm) = tr.run(&ctx, &shells, &rays, &prm).expect("traversal");
        let build_ms: f64 = warm
            .0
            .iter()
            .filter(|(k, _)| k.contains("build"))
            .map(|(_, v)| v)
            .sum();
        let mut walls = Vec::new();
        let mut kernels = Vec::new();
        let mut segs: Vec<GpuSegment> = Vec::new();
        let mut stats = Vec::new();
        for _ in 0..a.reps {
            let t = Instant::now();
            let (sg, tm, st) = tr.run_stats(&ctx, &shells, &rays, &prm).expect("traversal");
            stats.push(st);
            walls.push(t.elapsed().as_secs_f64());
            kernels.push(
                tm.0.iter()
                    .filter(|(k, _)| !k.contains("build"))
                    .map(|(_, v)| v)
                    .sum::<f64>()
                    * 1e-3,
            );
            segs = sg;
        }
        // Count/write pass disagreements (0 unless the two passes compute differently:
        // SHELLMARCH_TRAVERSE_SPLIT=1 on a contracting compiler).
        println!(
            "PASSES {name}: count/write pass disagreements per run {:?}, lost counted by the traversal {:?}",
            stats.iter().map(|s| s.pass_mismatches).collect::<Vec<_>>(),
            stats.iter().map(|s| s.lost).collect::<Vec<_>>(),
        );
        let got: Vec<Seg> = segs
            .iter()
            .filter(|s| sel.binary_search(&s.pixel).is_ok())
            .map(|s| Seg {
                pixel: s.pixel,
                cluster: s.cluster,
                t_in: s.t_in as f64,
                t_exit: s.t_exit as f64,
                tri_in: u32::MAX,
                tri_exit: u32::MAX,
            })
            .collect();
        if t == Traversal::RtPipeline {
            rt_diag(&ctx, &shells, &rays, &prm, want, &got, sel, true);
        }
        rows.push(Row {
            name: name.clone(),
            device: dev.clone(),
            wall_s: median(walls),
            kernel_s: Some(median(kernels)),
            build_s: (build_ms > 0.0).then_some(build_ms * 1e-3),
            segs: got,
        });
    }
    rows
}

/// The RT pipeline's diagnostic counters and, per slot of `got` that disagrees with `want`,
/// its events.
#[allow(clippy::too_many_arguments)]
fn rt_diag(
    ctx: &Context,
    shells: &[GpuShell],
    rays: &Rays,
    prm: &TraverseParams,
    want: &[Seg],
    got: &[Seg],
    sel: &[u32],
    full: bool,
) {
    let (_, _, diag) = shellmarch_gpu::traverse_rt::run_with_diag(
        ctx,
        shells,
        rays,
        prm,
        shellmarch_gpu::traverse_rt::RT_MAX_SKIPS,
        None,
        false,
    )
    .expect("rt diagnostics");
    println!("RTDIAG lost {}: {}", diag.lost(), diag.summary());
    let (_, mism) = compare(want, got);
    let nc = shells.len() as u32;
    for m in &mism {
        let ray = if full {
            Some(m.pixel)
        } else {
            sel.binary_search(&m.pixel).ok().map(|k| k as u32)
        };
        if let Some(f) = ray.and_then(|r| diag.flags.get((r * nc + m.cluster) as usize)) {
            println!(
                "RTDIAG pixel {} cluster {}: {}",
                m.pixel,
                m.cluster,
                shellmarch_gpu::traverse_rt::RtDiag::describe(*f)
            );
        }
    }
}
