//! [`PreparedScene`]: a rank's clusters prepared once, rendered by a [`Backend`] any number of
//! times; scalars and positions replaced in place.

use super::{
    agree, choose_backend, Backend, Counters, CpuBackend, FrameImage, FrameSpec, Globals, Plan,
    VulkanBackend,
};
use crate::camera::Camera;
use crate::frame::{FrameFragments, RankImage};
use crate::gpu_frame;
use crate::prepare::{PreparedCluster, Reorder};
use crate::scene::{
    BackendKey, CompositorKey, FragmentsKey, ModeKey, OverflowKey, Scene, TraversalKey, Validation,
};
use crate::{CompositeReport, RankReport, RenderError, ValidationSummary};
use shellmarch_composite::{Comm, FragmentPolicy, Mode as CMode, Overflow};
use shellmarch_march::{MarchParams, Mode};
use shellmarch_mesh::{Association, Cluster, ElemType};
use shellmarch_shell_bvh::ShellBvh;
use std::path::PathBuf;
use std::time::Instant;
use tracing::info;
/// What preparation takes from a scene: the mesh section's policies and the backend choice.
#[derive(Clone, Debug)]
pub struct PrepareSpec {
    /// The mesh (used in messages only).
    pub path: PathBuf,
    /// The field to render (moved out of each cluster).
    pub field: String,
    pub reorder: Reorder,
    pub repair: bool,
    pub validation: Validation,
    pub backend: BackendKey,
    pub traversal: TraversalKey,
    /// How the GPU traversal is chosen and run (the CLI reads them from the environment).
    pub traversal_options: crate::TraversalOptions,
    /// How to open the Vulkan device (the program reads them: `ContextOptions::from_env`).
    pub device_options: shellmarch_vk::ContextOptions,
    /// The CPU frame's options (the CLI reads them from the environment).
    pub cpu_options: crate::frame::CpuOptions,
    /// The thread pool that runs this rank's work (`None`: the current one). Collectives
    /// stay on the calling thread.
    pub pool: Option<std::sync::Arc<rayon::ThreadPool>>,
}

/// Runs `f` in `pool`, or here.
fn run<R: Send>(
    pool: &Option<std::sync::Arc<rayon::ThreadPool>>,
    f: impl FnOnce() -> R + Send,
) -> R {
    match pool {
        Some(p) => p.install(f),
        None => f(),
    }
}

impl PrepareSpec {
    /// The scene's mesh section and backend, with `reorder` (the scene's or an override).
    pub fn from_scene(scene: &Scene, reorder: Reorder) -> PrepareSpec {
        PrepareSpec {
            path: scene.mesh.path.clone(),
            field: scene.mesh.field.clone(),
            reorder,
            repair: scene.mesh.repair,
            validation: scene.mesh.validation,
            backend: scene.render.backend,
            traversal: scene.render.traversal,
            traversal_options: Default::default(),
            device_options: Default::default(),
            cpu_options: Default::default(),
            pool: None,
        }
    }
}

/// A rank's clusters ready to render any number of frames.
pub struct PreparedScene {
    /// This rank's clusters: those the current transfer function can show first (the backend's
    /// uploaded set is `clusters[..shown]`), each group in the order given.
    clusters: Vec<PreparedCluster>,
    /// `order[k]`: the position cluster `k` had in the list given to [`PreparedScene::new`].
    order: Vec<usize>,
    shown: usize,
    uploaded: bool,
    /// Positions in `clusters[..shown]` whose new scalar the backend has not yet: uploaded
    /// together before the next frame.
    stale_scalars: Vec<usize>,
    backend: Box<dyn Backend>,
    /// Facts of preparation and of the last frame, for the report.
    pub report: RankReport,
    pub counters: Counters,
    globals: Option<Globals>,
    spec: PrepareSpec,
    /// Seconds of the last [`PreparedScene::set_positions`], by stage.
    pub positions_s: std::collections::BTreeMap<String, f64>,
}

fn examples(ex: &[(u32, ElemType, usize)]) -> Vec<String> {
    ex.iter()
        .take(4)
        .map(|(cl, t, i)| format!("cluster {cl} {} {i}", t.name()))
        .collect()
}

/// Applies `mesh.repair` and `mesh.validation` to one cluster before it is prepared: the
/// explicit repair reorients inverted elements; `strict` refuses inverted, mirrored or tangled
/// elements; `render` reorients elements mirrored as a whole and keeps tangled ones.
/// Adds one cluster's validation counts and examples (at most 4 of each kind in all).
fn merge_validation(into: &mut ValidationSummary, s: ValidationSummary) {
    into.mirrored += s.mirrored;
    into.tangled += s.tangled;
    for e in s.mirrored_examples {
        if into.mirrored_examples.len() < 4 {
            into.mirrored_examples.push(e);
        }
    }
    for e in s.tangled_examples {
        if into.tangled_examples.len() < 4 {
            into.tangled_examples.push(e);
        }
    }
}

fn check_orientation(
    c: &mut Cluster,
    spec: &PrepareSpec,
    sum: &mut ValidationSummary,
    repaired: &mut usize,
) -> Result<(), RenderError> {
    // Elements whose volume is ≤ 0 only by round-off count as degenerate (not inverted) and are
    // kept.
    let mut v = c.validate();
    if v.inverted_total() > 0 && spec.repair {
        *repaired += c.reorient_inverted();
        v = c.validate();
    }
    let strict = spec.validation == Validation::Strict;
    if strict && v.inverted_total() > 0 {
        return Err(RenderError::Inverted {
            path: spec.path.clone(),
            count: v.inverted_total(),
            examples: examples(&v.inverted_examples).join(", "),
        });
    }
    if strict && v.mirrored_total() + v.tangled_total() > 0 {
        return Err(RenderError::MirroredOrTangled {
            path: spec.path.clone(),
            mirrored: v.mirrored_total(),
            tangled: v.tangled_total(),
            examples: examples(&[v.mirrored_examples.clone(), v.tangled_examples.clone()].concat())
                .join(", "),
        });
    }
    if v.mirrored_total() > 0 {
        let n = c.reorient_mirrored();
        sum.mirrored += n as u64;
        for e in examples(&v.mirrored_examples) {
            if sum.mirrored_examples.len() < 4 {
                sum.mirrored_examples.push(e);
            }
        }
    }
    sum.tangled += v.tangled_total() as u64;
    for e in examples(&v.tangled_examples) {
        if sum.tangled_examples.len() < 4 {
            sum.tangled_examples.push(e);
        }
    }
    Ok(())
}

impl PreparedScene {
    /// Validates and prepares this rank's clusters (topology, compaction, shell BVH, the
    /// scalar `spec.field`) and opens the backend; collective (every rank calls it, and an
    /// error on one rank is returned on all). The device upload happens with the first frame.
    pub fn new(
        clusters: Vec<Cluster>,
        spec: PrepareSpec,
        comm: &dyn Comm,
    ) -> Result<PreparedScene, RenderError> {
        let rank = comm.rank();
        let plan = agree(comm, choose_backend(spec.backend, spec.traversal))?;
        let local = run(&spec.pool, || Self::prepare_local(clusters, &spec, rank));
        let (prepared, report) = agree(comm, local)?;
        let n = prepared.len() as u64;
        // The device: opened after preparation, so a rank that has no GPU still knows its
        // clusters.
        let backend: Result<Box<dyn Backend>, RenderError> = match plan {
            Plan::Cpu => {
                let b = run(&spec.pool, || CpuBackend::with_options(spec.cpu_options));
                if rank == 0 {
                    info!(
                        "backend cpu: obvhs shell traversal and the CPU marcher on {}",
                        b.device()
                    );
                }
                Ok(Box::new(b))
            }
            Plan::Gpu {
                required,
                allow_software,
            } => match gpu_frame::open_device(allow_software, &spec.device_options) {
                Ok(ctx) => VulkanBackend::with_context(
                    ctx,
                    spec.traversal,
                    spec.traversal_options.clone(),
                    rank,
                )
                .map(|b| Box::new(b) as Box<dyn Backend>),
                Err(e) if required => Err(RenderError::Unsupported(format!(
                    "rank {rank}: render.backend = \"vulkan\": no usable Vulkan device: {e}"
                ))),
                Err(e) => {
                    let b = run(&spec.pool, || CpuBackend::with_options(spec.cpu_options));
                    info!("rank {rank}: backend auto: no hardware GPU ({e}); using the CPU shell traversal and marcher on {}", b.device());
                    Ok(Box::new(b))
                }
            },
        };
        let backend = agree(comm, backend)?;
        let mut report = report;
        report.device = backend.device().to_string();
        let mut ps = PreparedScene {
            order: (0..prepared.len()).collect(),
            shown: prepared.len(),
            clusters: prepared,
            uploaded: false,
            stale_scalars: Vec::new(),
            backend,
            report,
            counters: Counters {
                topology_builds: n,
                bvh_builds: n,
                ..Default::default()
            },
            globals: None,
            spec,
            positions_s: Default::default(),
        };
        ps.globals = Some(ps.agree_globals(comm)?);
        Ok(ps)
    }

    fn prepare_local(
        clusters: Vec<Cluster>,
        spec: &PrepareSpec,
        rank: usize,
    ) -> Result<(Vec<PreparedCluster>, RankReport), RenderError> {
        let mut rr = RankReport {
            rank,
            ..Default::default()
        };
        let mut prepared = Vec::with_capacity(clusters.len());
        let mut repaired = 0usize;
        let bar = crate::progress::prepare_bar(rank, &clusters);
        let mut checked = ValidationSummary::default();
        // Clusters are validated, given their topology and compacted `threads` at a time, in
        // parallel (each one's topology is parallel inside too): one after another, 64 clusters
        // of the 100 M lander took 7.7 s on 16 cores against 1.4 s side by side. Groups bound
        // the topology buffers alive at once (the memory estimate's prepare phase). Results
        // are merged in cluster order, so counts, examples and the first error are those of a
        // sequential pass.
        let group = rayon::current_num_threads().max(1);
        let t_prep = std::time::Instant::now();
        let mut rest = clusters.into_iter();
        loop {
            let batch: Vec<Cluster> = rest.by_ref().take(group).collect();
            if batch.is_empty() {
                break;
            }
            let done: Vec<Result<(PreparedCluster, ValidationSummary, usize), RenderError>> = {
                use rayon::prelude::*;
                batch
                    .into_par_iter()
                    .map(|mut c| {
                        let n = c.elements.total() as u64;
                        let (mut sum, mut rep) = (ValidationSummary::default(), 0usize);
                        check_orientation(&mut c, spec, &mut sum, &mut rep)?;
                        let p = PreparedCluster::without_bvh(c, &spec.field, spec.reorder)
                            .map_err(|source| RenderError::Prepare {
                                path: spec.path.clone(),
                                source,
                            })?;
                        if let Some(b) = &bar {
                            b.inc(n);
                        }
                        Ok((p, sum, rep))
                    })
                    .collect()
            };
            for r in done {
                let (p, sum, rep) = r?;
                merge_validation(&mut checked, sum);
                repaired += rep;
                prepared.push(p);
            }
        }
        let prepare_wall_s = t_prep.elapsed().as_secs_f64();
        if let Some(b) = bar {
            b.finish_and_clear();
        }
        // The shell BVHs, clusters in parallel (each build parallel inside too): at 64 clusters
        // one after another the builds scaled only 2.2x on 16 cores. Each tree is the same
        // whatever the threads do.
        let t_bvh = std::time::Instant::now();
        run(&spec.pool, || {
            use rayon::prelude::*;
            prepared.par_iter_mut().for_each(PreparedCluster::build_bvh)
        });
        let bvh_wall_s = t_bvh.elapsed().as_secs_f64();
        if repaired > 0 {
            info!("rank {rank}: mesh.repair: reoriented {repaired} inverted elements");
        }
        if checked.mirrored > 0 {
            info!(
                "rank {rank}: mesh.validation = \"render\": reoriented {} elements mirrored as a whole (e.g. {})",
                checked.mirrored,
                checked.mirrored_examples.join(", ")
            );
        }
        if checked.tangled > 0 {
            info!(
                "rank {rank}: mesh.validation = \"render\": {} tangled elements rendered as they are (e.g. {})",
                checked.tangled,
                checked.tangled_examples.join(", ")
            );
        }
        rr.repaired_elements = repaired as u64;
        rr.validation = checked;
        for p in &prepared {
            rr.clusters.push(p.cluster.id);
            rr.elements += p.elements() as u64;
            rr.points += p.cluster.positions.len() as u64;
            rr.shell_triangles += p.topo.shell.tris.len() as u64;
        }
        rr.bytes = bytes_of(&prepared);
        // Wall seconds of the clusters' preparation (validation, topology, compaction).
        rr.stages_s.insert("topology".into(), prepare_wall_s);
        rr.stages_s.insert("bvh_build".into(), bvh_wall_s);
        Ok((prepared, rr))
    }

    /// Bounds, field range, the default step's statistics and largest cluster over all ranks
    /// (collective).
    fn agree_globals(&self, comm: &dyn Comm) -> Result<Globals, RenderError> {
        let mut mins = [f64::INFINITY; 7];
        let mut maxs = [f64::NEG_INFINITY; 7];
        for p in &self.clusters {
            // The largest cluster's element count (for the default step limit).
            maxs[5] = maxs[5].max(p.elements() as f64);
            for k in 0..3 {
                mins[k] = mins[k].min(p.bounds[k]);
                maxs[k] = maxs[k].max(p.bounds[k + 3]);
            }
            if let Some((lo, hi)) = p.scalar_range {
                mins[3] = mins[3].min(lo);
                maxs[3] = maxs[3].max(hi);
            }
            let st = p.step_stats();
            if let Some(m) = st.size {
                // Smallest cluster size (as −max of −x).
                maxs[4] = maxs[4].max(-m);
            }
            if let Some(g) = st.gradient {
                // Largest cluster gradient.
                maxs[6] = maxs[6].max(g);
            }
        }
        crate::all_reduce_minmax(comm, &mut mins, &mut maxs);
        if mins[0].partial_cmp(&maxs[0]).is_none_or(|o| o.is_gt()) {
            return Err(RenderError::NoVolume {
                path: self.spec.path.clone(),
            });
        }
        Ok(Globals {
            bounds: [mins[0], mins[1], mins[2], maxs[0], maxs[1], maxs[2]],
            field_range: if mins[3] <= maxs[3] {
                (mins[3], maxs[3])
            } else {
                (0.0, 1.0)
            },
            step_size: -maxs[4],
            step_gradient: maxs[6].max(0.0),
            max_cluster_elements: maxs[5].max(0.0) as usize,
        })
    }

    /// What every rank agreed on (collective; recomputed after a scalar or position change).
    pub fn globals(&mut self, comm: &dyn Comm) -> Result<Globals, RenderError> {
        if let Some(g) = self.globals {
            return Ok(g);
        }
        let g = self.agree_globals(comm)?;
        self.globals = Some(g);
        Ok(g)
    }

    /// The backend that renders.
    pub fn backend(&self) -> &dyn Backend {
        self.backend.as_ref()
    }

    /// This rank's prepared clusters, in the order given to [`PreparedScene::new`].
    pub fn clusters(&self) -> Vec<&PreparedCluster> {
        let mut v: Vec<(usize, &PreparedCluster)> =
            self.order.iter().copied().zip(&self.clusters).collect();
        v.sort_by_key(|&(k, _)| k);
        v.into_iter().map(|(_, p)| p).collect()
    }

    fn position_of(&self, k: usize) -> Option<usize> {
        self.order.iter().position(|&o| o == k)
    }

    /// Replaces the scalar of cluster `k` (its position in the list given to
    /// [`PreparedScene::new`]): `values` per vertex or per element (in the numbering the
    /// cluster was given in), with `association`. Recomputes the cluster's scalar range; before
    /// the next frame, only the changed scalars go to the device (all in one upload). Local (no
    /// collective).
    pub fn set_scalar(
        &mut self,
        k: usize,
        association: Association,
        values: &[f64],
    ) -> Result<(), RenderError> {
        let i = self.position_of(k).ok_or(RenderError::NoSuchCluster {
            index: k,
            count: self.clusters.len(),
        })?;
        let p = &mut self.clusters[i];
        let want = match association {
            Association::Point => p.cluster.positions.len(),
            Association::Cell => p.elements(),
        };
        if values.len() != want {
            return Err(RenderError::Prepare {
                path: self.spec.path.clone(),
                source: crate::prepare::PrepareError::FieldSize {
                    cluster: p.cluster.id,
                    field: self.spec.field.clone(),
                    got: values.len(),
                    want,
                },
            });
        }
        p.scalar.clear();
        match (&p.reordering, association) {
            (None, _) => p.scalar.extend_from_slice(values),
            (Some(r), Association::Point) => p
                .scalar
                .extend(r.vertices.iter().map(|&old| values[old as usize])),
            (Some(r), Association::Cell) => {
                // Cell values come per type in order; renumbered within each type.
                let mut base = 0usize;
                for t in ElemType::ALL {
                    let n = p.element_counts[t as usize];
                    p.scalar.extend(
                        r.elements[t as usize]
                            .iter()
                            .map(|&old| values[base + old as usize]),
                    );
                    base += n;
                }
            }
        }
        // A change between point and cell values changes the device layout: uploaded again.
        let relayout = p.association != association;
        p.association = association;
        p.scalar_range = shellmarch_mesh::finite_range(&p.scalar);
        p.refresh_step_stats(false);
        if relayout {
            self.uploaded = false;
        }
        self.counters.scalar_updates += 1;
        self.globals = None;
        if self.uploaded && i < self.shown && !self.stale_scalars.contains(&i) {
            self.stale_scalars.push(i);
        }
        Ok(())
    }

    /// Moves the vertices of cluster `k` (topology unchanged): recomputes its bounds, the
    /// default step's statistics and refits the shell triangles' BVH (no topology or tree rebuild), and re-uploads the
    /// rank's clusters to the device before the next frame. `positions` are in the numbering
    /// the cluster was given in. Orientation checks are the caller's (they need the element
    /// arrays, which the prepared cluster no longer holds). Local (no collective).
    pub fn set_positions(&mut self, k: usize, positions: &[[f64; 3]]) -> Result<(), RenderError> {
        let i = self.position_of(k).ok_or(RenderError::NoSuchCluster {
            index: k,
            count: self.clusters.len(),
        })?;
        let p = &mut self.clusters[i];
        if positions.len() != p.cluster.positions.len() {
            return Err(RenderError::PositionCount {
                cluster: p.cluster.id,
                got: positions.len(),
                want: p.cluster.positions.len(),
            });
        }
        let t0 = Instant::now();
        match &p.reordering {
            None => p.cluster.positions.copy_from_slice(positions),
            Some(r) => {
                for (dst, &old) in p.cluster.positions.iter_mut().zip(&r.vertices) {
                    *dst = positions[old as usize];
                }
            }
        }
        p.bounds = p.cluster.bounds().unwrap_or([0.0; 6]);
        let copy_s = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        p.refresh_step_stats(true);
        let median_s = t1.elapsed().as_secs_f64();
        let t2 = Instant::now();
        let tris: Vec<[u32; 3]> = p.topo.shell.tris.iter().map(|t| t.v).collect();
        let positions = &p.cluster.positions;
        // The shell is unchanged, so the tree is refitted; a rebuild only if it is refused.
        if p.bvh.refit(positions, &tris).is_ok() {
            self.counters.bvh_refits += 1;
        } else {
            p.bvh = run(&self.spec.pool, || ShellBvh::build(positions, &tris));
            self.counters.bvh_builds += 1;
        }
        let bvh_s = t2.elapsed().as_secs_f64();
        self.counters.position_updates += 1;
        self.positions_s
            .insert("positions_and_bounds".into(), copy_s);
        // The key keeps its name: the default step's statistics measured again.
        self.positions_s.insert("median_edge".into(), median_s);
        self.positions_s.insert("bvh_refit".into(), bvh_s);
        self.globals = None;
        self.uploaded = false;
        Ok(())
    }

    /// Puts the clusters `visible` says yes to first (each group in the given order) and makes
    /// the backend's state match them.
    fn show(
        &mut self,
        visible: impl Fn(&PreparedCluster) -> bool,
        bounds: &[f64; 6],
    ) -> Result<(), RenderError> {
        let mut keys: Vec<(bool, usize, usize)> = self
            .clusters
            .iter()
            .enumerate()
            .map(|(i, p)| (!visible(p), self.order[i], i))
            .collect();
        keys.sort_unstable();
        let shown = keys.iter().filter(|k| !k.0).count();
        let same = keys.iter().enumerate().all(|(j, k)| k.2 == j);
        if !same {
            let mut slots: Vec<Option<PreparedCluster>> =
                self.clusters.drain(..).map(Some).collect();
            self.clusters = keys
                .iter()
                .map(|k| slots[k.2].take().expect("each cluster once"))
                .collect();
            self.order = keys.iter().map(|k| k.1).collect();
        }
        if !same || shown != self.shown || !self.uploaded {
            self.shown = shown;
            self.report.clusters_skipped_empty = self.clusters[shown..]
                .iter()
                .map(|p| p.cluster.id)
                .collect();
            let t = Instant::now();
            let (b, c, rr) = (&mut self.backend, &self.clusters[..shown], &mut self.report);
            run(&self.spec.pool, || b.upload(c, bounds, rr))?;
            if self.backend.name() != "cpu" {
                self.counters.device_uploads += 1;
                self.report
                    .stages_s
                    .insert("upload".into(), t.elapsed().as_secs_f64());
            }
            self.uploaded = true;
            // The whole upload carried every cluster's current scalar.
            self.stale_scalars.clear();
        }
        if !self.stale_scalars.is_empty() {
            let mut changed = std::mem::take(&mut self.stale_scalars);
            changed.sort_unstable();
            let (b, c) = (&mut self.backend, &self.clusters[..shown]);
            run(&self.spec.pool, || b.set_scalars(c, &changed))?;
            if self.backend.name() != "cpu" {
                self.counters.device_scalar_uploads += changed.len() as u64;
            }
        }
        Ok(())
    }

    /// The march parameters, fragment policy and compositor of `scene` over these clusters'
    /// agreed bounds and range; `camera`: the scene's, or one framing the bounds at
    /// `default_size`.
    pub fn frame_spec(
        &mut self,
        scene: &Scene,
        default_size: (u32, u32),
        comm: &dyn Comm,
    ) -> Result<FrameSpec, RenderError> {
        // Always agreed here (one small exchange), so a rank whose scalars changed and one
        // whose did not make the same collective calls.
        let g = self.agree_globals(comm)?;
        self.globals = Some(g);
        let tf = crate::transfer_function(scene, g.field_range);
        let mode = match scene.render.mode {
            ModeKey::Volume => Mode::Volume {
                dt: scene.render.step.unwrap_or(crate::step::default_dt(
                    g.step_size,
                    g.step_gradient,
                    &tf,
                )),
            },
            ModeKey::Exact => Mode::Exact,
            ModeKey::PathLength => Mode::PathLength,
            ModeKey::ElementCount => Mode::ElementCount,
        };
        let camera = match &scene.camera {
            Some(c) => Camera::from_section(c),
            None => Camera::framing(&g.bounds, default_size.0, default_size.1),
        };
        Ok(FrameSpec {
            bounds: g.bounds,
            camera,
            params: MarchParams {
                mode,
                tf,
                early_termination: scene.render.early_termination,
                max_steps: scene
                    .render
                    .max_steps
                    .unwrap_or_else(|| crate::default_step_limit(g.max_cluster_elements)),
            },
            policy: match &scene.render.fragments {
                FragmentsKey::All(_) => FragmentPolicy::All,
                FragmentsKey::Fixed { max, overflow } => FragmentPolicy::Fixed {
                    max: *max,
                    overflow: match overflow {
                        OverflowKey::Merge => Overflow::Merge,
                        OverflowKey::Drop => Overflow::Drop,
                    },
                },
            },
            compositor: match scene.render.compositor {
                CompositorKey::Deep => CMode::Deep,
                CompositorKey::Icet => CMode::Icet,
            },
        })
    }

    /// Renders and composites one frame of `f` (from [`PreparedScene::frame_spec`] after the
    /// last scalar or position change; collective): the image on rank 0. Clusters the transfer
    /// function makes fully transparent are skipped in volume and exact modes.
    pub fn render(&mut self, f: &FrameSpec, comm: &dyn Comm) -> Result<FrameImage, RenderError> {
        let (rank, size) = (comm.rank(), comm.size());
        let skip = matches!(f.params.mode, Mode::Volume { .. } | Mode::Exact);
        let tf = &f.params.tf;
        let shown = self.show(|p| !skip || !p.invisible(tf), &f.bounds);
        agree(comm, shown)?;
        let clusters = &self.clusters[..self.shown];
        let rr = &mut self.report;
        let s0 = self.backend.submissions();
        let backend = &self.backend;
        let pool = &self.spec.pool;
        let local = run(pool, || backend.image(clusters, f, size, rr));
        if let Some(RankImage {
            image: img,
            diag,
            stats,
        }) = agree(comm, local)?
        {
            // A device frame happens only on one rank: nothing to composite.
            let counts = img.fragments.clone();
            rr.fragments_max_per_pixel = img.fragments.iter().copied().max().unwrap_or(0);
            rr.fragments_mean_per_pixel = img.fragments.iter().map(|&x| x as f64).sum::<f64>()
                / img.fragments.len().max(1) as f64;
            rr.fragments_overflowed = 0;
            rr.frame = stats;
            rr.composite = CompositeReport::default();
            rr.stages_s.insert("compositing".into(), 0.0);
            self.counters.frames += 1;
            return Ok(FrameImage {
                image: Some((img, diag)),
                composite_s: 0.0,
                counts,
            });
        }
        // A device frame ending in lists reports its own submissions (exact even while other
        // renders share the device); the per-stage path's are counted on the context.
        rr.submissions = 0;
        let local = run(pool, || backend.fragments(clusters, f, rr));
        let FrameFragments { lists, diag, stats } = agree(comm, local)?;
        let counts: Vec<u32> = lists.offsets.windows(2).map(|w| w[1] - w[0]).collect();
        rr.fragments_max_per_pixel = lists.max_list();
        rr.fragments_mean_per_pixel =
            lists.frags.len() as f64 / (lists.offsets.len().max(2) - 1) as f64;
        rr.fragments_overflowed = lists.overflowed;
        rr.frame = stats;
        if rr.submissions == 0 {
            rr.submissions = self.backend.submissions() - s0;
        }
        // icet ordering key: this rank's clusters' nearest bounding-box distance to the eye.
        let key = clusters
            .iter()
            .map(|p| box_distance(&p.bounds, f.camera.eye))
            .fold(f64::INFINITY, f64::min);
        let tc = Instant::now();
        let shellmarch_composite::Composited {
            image: img,
            stats: cstats,
        } = shellmarch_composite::composite(comm, &lists, f.compositor, key)
            .map_err(|source| RenderError::Composite { rank, source })?;
        let composite_s = tc.elapsed().as_secs_f64();
        rr.composite = CompositeReport {
            bytes_sent: cstats.bytes_sent,
            bytes_received: cstats.bytes_received,
            host_copies: cstats.host_copies,
            host_copy_bytes: cstats.host_copy_bytes,
            counter_bits: cstats.counter_bits,
            fragments_sent: cstats.fragments_sent,
            fragments_received: cstats.fragments_received,
            exchange_s: cstats.seconds_exchange,
            merge_s: cstats.seconds_merge,
        };
        rr.stages_s.insert("compositing".into(), composite_s);
        self.counters.frames += 1;
        Ok(FrameImage {
            image: img.map(|i| (i, diag)),
            composite_s,
            counts,
        })
    }

    /// Host bytes this rank's prepared clusters hold, by structure.
    pub fn bytes(&self) -> std::collections::BTreeMap<String, u64> {
        bytes_of(&self.clusters)
    }
}

fn bytes_of(prepared: &[PreparedCluster]) -> std::collections::BTreeMap<String, u64> {
    let mut b = std::collections::BTreeMap::<String, u64>::new();
    for p in prepared {
        // Positions, global ids and fields left in the cluster (element arrays are dropped).
        *b.entry("mesh".into()).or_default() += p.cluster.bytes().total() as u64;
        *b.entry("elements_compacted".into()).or_default() += p.compact.bytes() as u64;
        *b.entry("connectivity".into()).or_default() += p.topo.conn.neighbors.len() as u64 * 4;
        *b.entry("shell".into()).or_default() += p.topo.shell.tris.len() as u64 * 17;
        *b.entry("shell_bvh".into()).or_default() += p.bvh.bytes() as u64;
        *b.entry("scalar".into()).or_default() += p.scalar.len() as u64 * 8;
    }
    b
}

fn box_distance(b: &[f64; 6], p: [f64; 3]) -> f64 {
    let mut d2 = 0.0;
    for k in 0..3 {
        let e = (b[k] - p[k]).max(0.0).max(p[k] - b[k + 3]);
        d2 += e * e;
    }
    d2.sqrt()
}
