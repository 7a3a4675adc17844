//! GPU element marching: the twin of `shellmarch_march::MarchCluster::march` as a compute shader
//! (`shaders/march.wgsl`), one invocation per ray segment.
//!
//! ```text
//! GpuCluster::upload(ctx, cluster_id, &march_cluster, frame)           // once per cluster
//! GpuMarchParams::new(&march_params)?                                  // any Mode
//! Rays::pinhole(eye, w, h, forward, right, up)                        // the camera's pixel rule
//! Marcher::new(ctx)?.march(ctx, &gpu_cluster, &segments, &camera, &params)?  // -> MarchOutput
//! ```
//!
//! Precision: positions go to the device as f32 relative to the cluster's [`GpuFrame`] origin
//! (snapped, so seam vertices agree between clusters); the ray origin `eye − origin` is computed
//! in f64 here and then cast; directions come from the camera's pixel rule evaluated in f32 in
//! the shader (`pixel_dir`, [`crate::rays`]), the traversal's own. The tie
//! rules are the CPU's and exact in f32 (see the shader's header), so the GPU march is
//! watertight on its own; against the f64 CPU march it differs only where f32 rounding moves a
//! ray across an edge or a sample across an element boundary (see `tests/march.rs`).
//!
//! Elements: only the XOR-compacted records of `shellmarch-compact` and their one-byte order
//! tags are uploaded, never the full element vertex arrays ([`GpuCluster::upload`] takes the
//! CPU marcher's [`MarchCluster`] view, which has none). The shader reconstructs each element
//! from its record and the entry face's vertex ids: for a shell entry from the uploaded
//! shell-face table (`ShellFaces`, looked up by the segment's `(rec, face)`), for a step from
//! the current element's ids.
//!
//! Segments: `GpuSegment { pixel, cluster, rec, face, t_in, .. }`; `face = u32::MAX` marks a
//! segment that starts at the eye inside element `rec` (`MarchCluster::march_from_origin`); its
//! element's vertex ids (the CPU's `ElemState::ids`, from `MarchCluster::locate_origin`) are
//! `origins[pad[0]]` of [`Marcher::march_with_origins`].
//! When the f32 ray misses the element it was handed by rounding only (an entry found with
//! other arithmetic than the shader's projection, e.g. the f64 CPU traversal, for a ray through a
//! shell edge), the least-missed face within ~64 ulps is taken as the exit and counted in
//! [`MarchOutput::nudges`]; the GPU traversal should use the shader's projection so this stays 0.
//!
//! `Mode::Exact`: the CPU's method in f32 (`shellmarch_march::exact_linear`): per element one
//! linear piece of s (tets with a point field, any element with a cell field) or four
//! (pyramids, wedges, hexes: isoparametric values at the piece ends), each cut at the transfer
//! function's break points; closed-form optical depth and 5-point Gauss–Legendre emission per
//! sub-piece, with series forms where the closed form would cancel (see the shader).
//!
//! Robustness on f32 rays in planes of mesh edges (the configuration that lost a segment on an
//! NVIDIA H100 with CPU-made f64 entries; reproduced on lavapipe by rays moved by 1 ulp and by
//! a ray along the cube diagonal, see `tests/march.rs`): projected coordinates are flushed
//! when subnormal (so the exact edge test is one consistent perturbation on every device,
//! whatever its denormal mode); an exit's t comes from barycentric weights clamped at 0 and
//! lies in the face's z range, and a face that nearly contains the ray (weights' sum below
//! 1e-4 of its squared edge lengths: t is rounding over rounding there) gives its earliest z,
//! so the march never jumps past where the ray really is; an exit by the exact test whose t is
//! behind t_in is taken (as a nudge) rather than dropped. When an element still has no exit,
//! the segment is *recovered*: among the element's face neighbours and theirs (two rings) the
//! one the f32 ray crosses at t is found and the march goes on there ([`MarchOutput::recovered`]);
//! only if none is found is the segment lost ([`lost::NO_EXIT`]).
//!
//! Global ids: the shader gets each vertex's *gid rank* (the rank of its global id among the
//! cluster's vertices), a u32 that orders vertices exactly as their u64 global ids do, so the
//! smallest-gid quad diagonal and the last edge tie-break are the CPU's.
//!
//! Not done yet (each a later step): arrays beyond `maxStorageBufferRange` (128 MiB on lavapipe) — [`GpuCluster::upload`] refuses
//! them, they are to be split with [`shellmarch_vk::BigBuffer`].
//!
//! (Over 800 lines: the cluster upload, the scalar updates, the marcher's pipeline and its
//! dispatch share `GpuCluster`'s private buffers.)

use crate::{shaders, GpuFragment, GpuSegment};
use bytemuck::{Pod, Zeroable};
use shellmarch_march::{MarchCluster, MarchParams, Mode, ShellFaces, TransferFunction};
use shellmarch_mesh::{Association, ElemType, GpuFrame};
use shellmarch_vk::{spirv_words, Buffer, Context, Pipeline, Timing, VkError};

/// Errors of the GPU marcher.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MarchError {
    /// The Vulkan layer failed.
    #[error(transparent)]
    Vk(#[from] VkError),
    /// The mode has no GPU implementation yet.
    #[error("march mode {0:?} is not implemented on the GPU")]
    UnsupportedMode(Mode),
    /// An input array has the wrong length.
    #[error("{what}: {got} values, expected {want}")]
    Size {
        what: &'static str,
        got: usize,
        want: usize,
    },
    /// One array is larger than one storage-buffer binding may be.
    #[error(
        "{what} needs {bytes} bytes, over the device's maxStorageBufferRange of {limit} \
         (split it with BigBuffer: not implemented for marching yet)"
    )]
    TooLarge {
        what: &'static str,
        bytes: u64,
        limit: u64,
    },
    /// Too many transfer-function points or a bad parameter.
    #[error("bad march parameters: {0}")]
    Params(String),
    /// A segment names a pixel the camera does not have.
    #[error("segment {segment} has pixel {pixel}, the camera has {pixels}")]
    Pixel {
        segment: usize,
        pixel: u32,
        pixels: usize,
    },
}

/// Largest transfer function the shader takes (its search loop is bounded by the count).
pub const MAX_TF_POINTS: usize = 4096;

/// Default bound on samples per segment in `Volume` mode.
pub const DEFAULT_MAX_SAMPLES: u32 = 1 << 20;

/// Why a segment was lost (the `lost` output; 0 = not lost).
pub use crate::consts::lost;

const MARCH_WORKGROUP: u32 = 64;
/// Slots of the march shader's per-cluster descriptor arrays (`MAX_MARCH_CLUSTERS` in
/// `shaders/march.wgsl`): one dispatch marches the segments of at most this many clusters.
pub const MAX_MARCH_CLUSTERS: usize = 64;
/// Descriptors per binding of the march pipeline: bindings 2-6, 10 and 11 are the per-cluster
/// descriptor arrays.
const BINDING_COUNTS: [u32; 15] = {
    let m = MAX_MARCH_CLUSTERS as u32;
    [1, 1, m, m, m, m, m, 1, 1, 1, m, m, 1, 1, 1]
};
/// `MarchPush::fixed_slot` for a dispatch whose segments choose their slot by their cluster.
pub const SLOT_BY_SEGMENT: u32 = u32::MAX;

/// Push constants of `shaders/march.wgsl` (WGSL `MarchPush`, 48 bytes): the parameters every
/// cluster of a dispatch shares.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct MarchPush {
    pub segment_count: u32,
    pub mode: u32,
    pub max_steps: u32,
    pub dt: f32,
    pub alpha_exp: f32,
    pub early_termination: f32,
    pub tf_w: f32,
    pub tf_count: u32,
    pub pixel_count: u32,
    pub max_samples: u32,
    /// [`SLOT_BY_SEGMENT`] (the segments of `cluster_count` clusters), or the one
    /// descriptor-array slot every segment uses.
    pub fixed_slot: u32,
    /// Clusters of a [`SLOT_BY_SEGMENT`] dispatch.
    pub cluster_count: u32,
}
const _: () = assert!(size_of::<MarchPush>() == 48);

/// One cluster's march parameters (WGSL `ClusterParams`, 96 bytes), in the march shader's
/// `cluster_params` at the cluster's slot.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct ClusterParams {
    /// The eye relative to the cluster's origin (f64 on the host, then f32).
    pub eye: [f32; 3],
    /// Rows of the shell-face table.
    pub shell_count: u32,
    /// Word offset of each type's compact records.
    pub rec_base: [u32; 4],
    pub nb_base: [u32; 4],
    pub cell_base: [u32; 4],
    pub elem_count: [u32; 4],
    /// Low end of the transfer-function range relative to the cluster's scalar reference.
    pub tf_lo: f32,
    /// 0 point, 1 cell.
    pub association: u32,
    /// Vertices of the cluster.
    pub vertex_count: u32,
    pub pad0: u32,
}
const _: () = assert!(size_of::<ClusterParams>() == 96);
const _: () = assert!(core::mem::offset_of!(ClusterParams, rec_base) == 16);
const _: () = assert!(core::mem::offset_of!(ClusterParams, tf_lo) == 80);

/// Per-segment diagnostics written by the shader (WGSL `MarchResult`, 32 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct MarchResult {
    /// Elements visited.
    pub steps: u32,
    /// 0, or one of [`lost`].
    pub lost: u32,
    /// Ray parameter where the march left the cluster (or stopped).
    pub t_out: f32,
    /// Exits taken within rounding of a face the f32 ray missed (the entry was found with
    /// other arithmetic than the marcher's, e.g. the f64 CPU traversal, for a ray through a
    /// shell edge or vertex); the walk goes on around the edge.
    pub nudges: u32,
    /// Elements where no exit was found (not even within rounding) and the march went on in a
    /// neighbour the ray does cross (see the shader's `recover`).
    pub recovered: u32,
    pub pad: [u32; 3],
}
const _: () = assert!(size_of::<MarchResult>() == 32);

/// One cluster's marching data on the device.
///
/// Buffer layouts (all storage buffers, little-endian):
/// - `positions`: 3 × f32 per vertex, `frame.to_gpu(p)` (relative to `frame.origin`);
/// - `gid_rank`: u32 per vertex, dense rank of its global id (equal ids, equal ranks);
/// - `records`: the XOR-compacted elements (`shellmarch_compact`), tets then pyramids, wedges,
///   hexes, each type at word `rec_base[t]` with 1/4/4/8 u32 per element — no full vertex
///   arrays;
/// - `tags`: the order tags, one byte per tet, pyramid and wedge in element order (byte
///   `cell_base[t] + i`), packed four to a u32;
/// - `neighbors`: `Connectivity::neighbors` as is (packed records, `FACE_NONE`), `nb_base[t]`;
/// - `shell`: [`ShellFaces::rows`] (6 u32 per shell face), the entry faces' vertex ids;
/// - `scalar`: f32 per vertex (`Point`) or per element in element order (`Cell`, `cell_base`),
///   relative to the midpoint of the cluster's scalar range (the push constants' `tf_lo` is
///   made relative to the same point).
pub struct GpuCluster {
    /// The cluster's id (for reports; segments carry their own cluster index).
    pub id: u32,
    /// The frame the positions are relative to.
    pub frame: GpuFrame,
    pub association: Association,
    positions: Buffer,
    gid_rank: Buffer,
    records: Buffer,
    tags: Buffer,
    neighbors: Buffer,
    shell: Buffer,
    scalar: Buffer,
    rec_base: [u32; 4],
    nb_base: [u32; 4],
    cell_base: [u32; 4],
    elem_count: [u32; 4],
    shell_count: u32,
    /// The uploaded scalars are `s − scalar_ref` (f64 midpoint of the cluster's range).
    scalar_ref: f64,
    vertices: usize,
    shell_faces: ShellFaces,
}

/// Dense ranks of `gids`: `rank[a] < rank[b]` iff `gids[a] < gids[b]`.
pub fn gid_ranks(gids: &[u64]) -> Vec<u32> {
    let mut order: Vec<u32> = (0..gids.len() as u32).collect();
    order.sort_unstable_by_key(|&i| gids[i as usize]);
    let mut rank = vec![0u32; gids.len()];
    let mut r = 0u32;
    for (k, &i) in order.iter().enumerate() {
        if k > 0 && gids[i as usize] != gids[order[k - 1] as usize] {
            r += 1;
        }
        rank[i as usize] = r;
    }
    rank
}

impl GpuCluster {
    /// Uploads the cluster `mc` describes (the CPU marcher's view: compacted records, order
    /// tags, connectivity, shell, positions, global ids, scalar — no element arrays).
    pub fn upload(
        ctx: &Context,
        id: u32,
        mc: &MarchCluster<'_>,
        frame: &GpuFrame,
    ) -> Result<GpuCluster, MarchError> {
        let nv = mc.positions.len();
        if mc.global_ids.len() != nv {
            return Err(MarchError::Size {
                what: "global_ids",
                got: mc.global_ids.len(),
                want: nv,
            });
        }
        let total: usize = ElemType::ALL.iter().map(|&t| mc.count(t)).sum();
        let want = match mc.association {
            Association::Point => nv,
            Association::Cell => total,
        };
        if mc.scalar.len() != want {
            return Err(MarchError::Size {
                what: "scalar",
                got: mc.scalar.len(),
                want,
            });
        }
        let nfaces: usize = ElemType::ALL
            .iter()
            .map(|&t| mc.count(t) * t.num_faces())
            .sum();
        if mc.conn.neighbors.len() != nfaces {
            return Err(MarchError::Size {
                what: "neighbors",
                got: mc.conn.neighbors.len(),
                want: nfaces,
            });
        }
        let c = mc.compact;
        for t in [ElemType::Tet, ElemType::Pyramid, ElemType::Wedge] {
            if c.order[t as usize].len() != mc.count(t) {
                return Err(MarchError::Size {
                    what: "order tags",
                    got: c.order[t as usize].len(),
                    want: mc.count(t),
                });
            }
        }
        let limit = ctx.features().max_storage_buffer_range;
        let check = |what: &'static str, bytes: u64| {
            if bytes > limit {
                Err(MarchError::TooLarge { what, bytes, limit })
            } else {
                Ok(())
            }
        };
        let positions: Vec<f32> = mc.positions.iter().flat_map(|&p| frame.to_gpu(p)).collect();
        check("positions", positions.len() as u64 * 4)?;
        let ranks = gid_ranks(mc.global_ids);
        let mut records: Vec<u32> = Vec::new();
        let mut rec_base = [0u32; 4];
        let mut elem_count = [0u32; 4];
        let mut cell_base = [0u32; 4];
        for t in ElemType::ALL {
            rec_base[t as usize] = records.len() as u32;
            elem_count[t as usize] = mc.count(t) as u32;
            cell_base[t as usize] = mc.type_offset[t as usize] as u32;
            match t {
                ElemType::Tet => records.extend_from_slice(bytemuck::cast_slice(&c.tets)),
                ElemType::Pyramid => records.extend_from_slice(bytemuck::cast_slice(&c.pyramids)),
                ElemType::Wedge => records.extend_from_slice(bytemuck::cast_slice(&c.wedges)),
                ElemType::Hex => records.extend_from_slice(bytemuck::cast_slice(&c.hexes)),
            }
        }
        check("compact records", records.len() as u64 * 4)?;
        // Tags of tets, pyramids, wedges in element order (they come first), four to a word.
        let tag_bytes: Vec<u8> = c.order[..3].iter().flatten().copied().collect();
        let mut tags = vec![0u32; tag_bytes.len().div_ceil(4)];
        for (k, &b) in tag_bytes.iter().enumerate() {
            tags[k / 4] |= (b as u32) << (8 * (k % 4));
        }
        check("order tags", tags.len() as u64 * 4)?;
        check("neighbors", mc.conn.neighbors.len() as u64 * 4)?;
        let mut nb_base = [0u32; 4];
        for (dst, &src) in nb_base.iter_mut().zip(&mc.conn.base) {
            *dst = u32::try_from(src).map_err(|_| MarchError::TooLarge {
                what: "neighbors",
                bytes: mc.conn.neighbors.len() as u64 * 4,
                limit,
            })?;
        }
        let shell_faces = ShellFaces::new(mc.shell);
        let shell: Vec<u32> = shell_faces.rows.iter().flatten().copied().collect();
        check("shell faces", shell.len() as u64 * 4)?;
        let (scalar32, scalar_ref) = device_scalar(mc.scalar);
        // Empty arrays still need a buffer to bind.
        let nonempty = |v: Vec<u32>| if v.is_empty() { vec![0] } else { v };
        let positions = if positions.is_empty() {
            vec![0.0f32; 3]
        } else {
            positions
        };
        Ok(GpuCluster {
            id,
            frame: *frame,
            association: mc.association,
            positions: ctx.upload(&positions)?,
            gid_rank: ctx.upload(&nonempty(ranks))?,
            records: ctx.upload(&nonempty(records))?,
            tags: ctx.upload(&nonempty(tags))?,
            neighbors: ctx.upload(&nonempty(mc.conn.neighbors.clone()))?,
            shell: ctx.upload(&nonempty(shell))?,
            scalar: ctx.upload(&scalar32)?,
            rec_base,
            nb_base,
            cell_base,
            elem_count,
            shell_count: shell_faces.rows.len() as u32,
            scalar_ref,
            vertices: nv,
            shell_faces,
        })
    }

    /// Device bytes held.
    pub fn bytes(&self) -> u64 {
        self.bytes_by_structure().iter().map(|(_, b)| b).sum()
    }

    /// Device bytes per structure: positions, gid ranks, compact records, order tags,
    /// neighbours (connectivity), shell faces, scalar.
    pub fn bytes_by_structure(&self) -> [(&'static str, u64); 7] {
        [
            ("positions", self.positions.len_bytes()),
            ("gid_rank", self.gid_rank.len_bytes()),
            ("records", self.records.len_bytes()),
            ("tags", self.tags.len_bytes()),
            ("neighbors", self.neighbors.len_bytes()),
            ("shell_faces", self.shell.len_bytes()),
            ("scalar", self.scalar.len_bytes()),
        ]
    }

    /// Number of vertices.
    pub fn vertices(&self) -> usize {
        self.vertices
    }

    /// The host copy of the uploaded shell-face table (entry faces by record and face).
    pub fn shell_faces(&self) -> &ShellFaces {
        &self.shell_faces
    }

    /// [`device_scalar`] of a new scalar, its length checked against the cluster's vertices or
    /// elements.
    fn scalar_values(&self, scalar: &[f64]) -> Result<(Vec<f32>, f64), MarchError> {
        let want = match self.association {
            Association::Point => self.vertices,
            Association::Cell => self.elem_count.iter().map(|&n| n as usize).sum(),
        };
        if scalar.len() != want {
            return Err(MarchError::Size {
                what: "scalar",
                got: scalar.len(),
                want,
            });
        }
        Ok(device_scalar(scalar))
    }
}

/// A scalar as the device holds it: f32 values relative to the f64 midpoint of their finite
/// range (at least one value: empty arrays still need a buffer to bind), and that midpoint.
/// Relative values keep the precision of the range, not of the magnitude: a field like
/// x + 2y + 3z on a mesh offset by 1e5 has values ~6e5 (f32 spacing 0.06) and a range of a few
/// units.
fn device_scalar(scalar: &[f64]) -> (Vec<f32>, f64) {
    let scalar_ref = shellmarch_mesh::finite_range(scalar).map_or(0.0, |(lo, hi)| 0.5 * (lo + hi));
    let mut v: Vec<f32> = scalar.iter().map(|&s| (s - scalar_ref) as f32).collect();
    if v.is_empty() {
        v.push(0.0);
    }
    (v, scalar_ref)
}

/// Replaces the scalars of several clusters (same lengths and associations as uploaded, each
/// relative to the midpoint of its new range as [`GpuCluster::upload`] makes it), written in
/// place into their device buffers through one staging buffer and one submission. Nothing else is uploaded; the
/// buffers keep their identity, so descriptor sets that name them stay valid.
pub fn update_scalars(
    ctx: &Context,
    updates: &mut [(&mut GpuCluster, &[f64])],
) -> Result<(), MarchError> {
    // Each length is checked against the cluster's, so each fits the buffer it was uploaded to.
    let mut values = Vec::with_capacity(updates.len());
    for (c, s) in updates.iter() {
        values.push(c.scalar_values(s)?);
    }
    let total: usize = values.iter().map(|(v, _)| v.len()).sum();
    if total == 0 {
        return Ok(());
    }
    let mut staging = ctx.staging_buffer(total as u64 * 4, true, "scalar update (staging)")?;
    staging.write_with(total, |dst: &mut [f32]| {
        let mut at = 0;
        for (v, _) in &values {
            dst[at..at + v.len()].copy_from_slice(v);
            at += v.len();
        }
    });
    let mut rec = ctx.recording("scalar update")?;
    let mut at = 0u64;
    for ((c, _), (v, _)) in updates.iter().zip(&values) {
        let bytes = v.len() as u64 * 4;
        rec.copy(&staging, at, &c.scalar, 0, bytes);
        at += bytes;
    }
    rec.submit()?;
    for ((c, _), (_, scalar_ref)) in updates.iter_mut().zip(values) {
        c.scalar_ref = scalar_ref;
    }
    Ok(())
}

/// Frame parameters for the GPU march, built from the CPU's [`MarchParams`].
#[derive(Clone, Debug)]
pub struct GpuMarchParams {
    /// `Volume`, `Exact`, `PathLength` or `ElementCount`.
    pub mode: Mode,
    pub tf: TransferFunction,
    pub early_termination: f64,
    pub max_steps: u32,
    /// Bound on samples per segment (`Volume`); a segment that needs more is lost.
    pub max_samples: u32,
}

impl GpuMarchParams {
    /// The GPU twin of `p` (every mode).
    pub fn new(p: &MarchParams) -> Result<GpuMarchParams, MarchError> {
        match p.mode {
            Mode::Volume { dt } if !(dt > 0.0 && (dt as f32) > 0.0) => {
                return Err(MarchError::Params(format!("dt must be > 0, got {dt}")))
            }
            _ => {}
        }
        if p.tf.points.len() > MAX_TF_POINTS {
            return Err(MarchError::Params(format!(
                "{} transfer-function points, at most {MAX_TF_POINTS}",
                p.tf.points.len()
            )));
        }
        if p.tf.unit_distance.is_nan() || p.tf.unit_distance <= 0.0 {
            return Err(MarchError::Params(format!(
                "unit_distance must be > 0, got {}",
                p.tf.unit_distance
            )));
        }
        Ok(GpuMarchParams {
            mode: p.mode,
            tf: p.tf.clone(),
            early_termination: p.early_termination,
            max_steps: p.max_steps,
            max_samples: DEFAULT_MAX_SAMPLES,
        })
    }
}

/// The frame's rays as the marcher sees them: [`crate::rays::Rays`] (eye, f64, world, and the
/// pixel rule the shader evaluates), the traversal's.
pub type GpuCamera = crate::rays::Rays;

/// The march shader's mode code and its `dt` / `alpha_exp` push constants for `prm`.
fn mode_codes(prm: &GpuMarchParams) -> (u32, f64, f64) {
    use crate::consts::mode;
    match prm.mode {
        Mode::Volume { dt } => (mode::VOLUME, dt, dt / prm.tf.unit_distance),
        Mode::PathLength => (mode::PATH_LENGTH, 1.0, 1.0),
        Mode::ElementCount => (mode::ELEMENT_COUNT, 1.0, 1.0),
        // The shader's exact mode reads unit_distance from `dt` and its inverse from
        // `alpha_exp`.
        Mode::Exact => (
            mode::EXACT,
            prm.tf.unit_distance,
            1.0 / prm.tf.unit_distance,
        ),
    }
}

/// The transfer function's points as the shader reads them (5 f32 each; one 0 if empty).
pub(crate) fn tf_words(prm: &GpuMarchParams) -> Vec<f32> {
    let mut tf: Vec<f32> = prm
        .tf
        .points
        .iter()
        .flat_map(|p| p.map(|x| x as f32))
        .collect();
    if tf.is_empty() {
        tf.push(0.0);
    }
    tf
}

impl GpuCluster {
    /// The march push constants of this cluster for eye `eye` (world, f64), `segment_count`
    /// segments at most and `pixels` pixels.
    /// The push constants every cluster of a dispatch shares (`fixed_slot`: see
    /// [`MarchPush::fixed_slot`]).
    pub(crate) fn push(
        segment_count: u32,
        pixels: u32,
        prm: &GpuMarchParams,
        fixed_slot: u32,
        cluster_count: u32,
    ) -> MarchPush {
        let (mode, dt, alpha_exp) = mode_codes(prm);
        MarchPush {
            segment_count,
            mode,
            max_steps: prm.max_steps,
            dt: dt as f32,
            alpha_exp: alpha_exp as f32,
            early_termination: prm.early_termination as f32,
            tf_w: (prm.tf.range[1] - prm.tf.range[0]) as f32,
            tf_count: prm.tf.points.len() as u32,
            pixel_count: pixels,
            max_samples: prm.max_samples,
            fixed_slot,
            cluster_count,
        }
    }

    /// This cluster's parameters for an eye at `eye` (f64, world coordinates).
    pub(crate) fn params(&self, eye: [f64; 3], prm: &GpuMarchParams) -> ClusterParams {
        let fr = &self.frame;
        ClusterParams {
            eye: [
                (eye[0] - fr.origin[0]) as f32,
                (eye[1] - fr.origin[1]) as f32,
                (eye[2] - fr.origin[2]) as f32,
            ],
            shell_count: self.shell_count,
            rec_base: self.rec_base,
            nb_base: self.nb_base,
            cell_base: self.cell_base,
            elem_count: self.elem_count,
            tf_lo: (prm.tf.range[0] - self.scalar_ref) as f32,
            association: match self.association {
                Association::Point => 0,
                Association::Cell => 1,
            },
            vertex_count: self.vertices as u32,
            pad0: 0,
        }
    }
}

/// What [`Marcher::march`] returns, one entry per segment in segment order.
#[derive(Clone, Debug, Default)]
pub struct MarchOutput {
    /// Premultiplied RGBA (`PathLength`/`ElementCount`: the value in RGB, A = 0); depth =
    /// the segment's `t_in`, cluster = the segment's cluster.
    pub fragments: Vec<GpuFragment>,
    /// Elements visited.
    pub steps: Vec<u32>,
    /// 0, or why the segment was lost ([`lost`]).
    pub lost: Vec<u32>,
    /// Ray parameter where the march left the cluster or stopped.
    pub t_out: Vec<f32>,
    /// Per segment, exits taken within rounding of a missed face (see [`MarchResult::nudges`]).
    pub nudges: Vec<u32>,
    /// Per segment, lost-ray recoveries among the neighbours (see [`MarchResult::recovered`]).
    pub recovered: Vec<u32>,
    /// The march dispatch (without uploads and downloads).
    pub timing: Option<Timing>,
}

/// The march pipeline, built once and reused.
pub struct Marcher {
    pipeline: std::sync::Arc<Pipeline>,
}

impl Marcher {
    /// Builds the pipeline of `shaders/march.wgsl`.
    pub fn new(ctx: &Context) -> Result<Marcher, MarchError> {
        let pipeline = ctx.compute_pipeline_with_arrays(
            &spirv_words(shaders::MARCH),
            "main",
            &BINDING_COUNTS,
            size_of::<MarchPush>() as u32,
        )?;
        Ok(Marcher {
            pipeline: std::sync::Arc::new(pipeline),
        })
    }

    /// The march pipeline (shared with [`crate::frame::DeviceFrame`]: built once).
    pub fn pipeline(&self) -> std::sync::Arc<Pipeline> {
        self.pipeline.clone()
    }

    /// Marches `segments` (all of `cluster`: entering through shell faces, or flagged
    /// `SEGMENT_EYE_INSIDE` with the shell face the ray leaves by, whose start the marcher finds
    /// by walking back to the eye) and integrates them into fragments. A segment that names its
    /// eye element itself (`face = u32::MAX`) needs [`Marcher::march_with_origins`]; here it is
    /// lost as [`lost::BAD_INPUT`].
    pub fn march(
        &self,
        ctx: &Context,
        cluster: &GpuCluster,
        segments: &[GpuSegment],
        cam: &GpuCamera,
        prm: &GpuMarchParams,
    ) -> Result<MarchOutput, MarchError> {
        self.march_with_origins(ctx, cluster, segments, &[], cam, prm)
    }

    /// [`Marcher::march`] where segments with `face = u32::MAX` start at the eye inside element
    /// `rec` whose vertex ids (VTK order, the march state `ElemState::ids` that
    /// `MarchCluster::locate_origin` returns) are `origins[seg.pad[0]]`.
    pub fn march_with_origins(
        &self,
        ctx: &Context,
        cluster: &GpuCluster,
        segments: &[GpuSegment],
        origins: &[[u32; 8]],
        cam: &GpuCamera,
        prm: &GpuMarchParams,
    ) -> Result<MarchOutput, MarchError> {
        let pixels = cam.width as usize * cam.height as usize;
        if let Some((k, s)) = segments
            .iter()
            .enumerate()
            .find(|(_, s)| s.pixel as usize >= pixels)
        {
            return Err(MarchError::Pixel {
                segment: k,
                pixel: s.pixel,
                pixels,
            });
        }
        if segments.is_empty() {
            return Ok(MarchOutput::default());
        }
        let n = segments.len() as u64;
        let limit = ctx.features().max_storage_buffer_range;
        for (what, bytes) in [("segments", n * 32), ("origins", origins.len() as u64 * 32)] {
            if bytes > limit {
                return Err(MarchError::TooLarge { what, bytes, limit });
            }
        }
        let tf = tf_words(prm);
        // This cluster's buffers fill every slot of the descriptor arrays; every segment uses
        // slot 0 of `cluster_params`.
        let push = GpuCluster::push(n as u32, pixels as u32, prm, 0, 1);
        let cparams = ctx.upload(&[cluster.params(cam.eye, prm)][..])?;
        let segs = ctx.upload(segments)?;
        // Empty: one row of NONE (never valid: the shader checks the count by arrayLength, and
        // the host uploads none unless asked).
        let origins_b = if origins.is_empty() {
            ctx.upload(&[u32::MAX][..])?
        } else {
            ctx.upload(origins)?
        };
        let camera = ctx.upload(&[cam.camera][..])?;
        let tfb = ctx.upload(&tf)?;
        let frags = ctx.alloc(n * size_of::<GpuFragment>() as u64)?;
        let results = ctx.alloc(n * size_of::<MarchResult>() as u64)?;
        let range = ctx.upload(&[0u32, n as u32, 0, 0][..])?;
        let timing = ctx.dispatch(
            &self.pipeline,
            &march_binds(
                [&segs, &camera],
                &[cluster],
                [&tfb, &frags, &results],
                [&origins_b, &range, &cparams],
            ),
            bytemuck::bytes_of(&push),
            ctx.groups_for(n, MARCH_WORKGROUP),
            "march",
        )?;
        let fragments: Vec<GpuFragment> = ctx.download(&frags)?;
        let res: Vec<MarchResult> = ctx.download(&results)?;
        Ok(MarchOutput {
            fragments,
            steps: res.iter().map(|r| r.steps).collect(),
            lost: res.iter().map(|r| r.lost).collect(),
            t_out: res.iter().map(|r| r.t_out).collect(),
            nudges: res.iter().map(|r| r.nudges).collect(),
            recovered: res.iter().map(|r| r.recovered).collect(),
            timing: Some(timing),
        })
    }
}

/// The march pipeline's buffers in binding order: `head` (segments, directions), each per-cluster
/// descriptor array filled from `clusters` (slot k = `clusters[k]`, the last one repeated into
/// the unused slots), `mid` (transfer function, fragments, results), and `tail` (origins,
/// segment range, cluster parameters).
pub(crate) fn march_binds<'a>(
    head: [&'a Buffer; 2],
    clusters: &[&'a GpuCluster],
    mid: [&'a Buffer; 3],
    tail: [&'a Buffer; 3],
) -> Vec<&'a Buffer> {
    let slot = |k: usize| clusters[k.min(clusters.len() - 1)];
    let array = |f: fn(&'a GpuCluster) -> &'a Buffer| -> Vec<&'a Buffer> {
        (0..MAX_MARCH_CLUSTERS).map(|k| f(slot(k))).collect()
    };
    let mut b: Vec<&Buffer> = head.to_vec();
    b.extend(array(|c| &c.positions));
    b.extend(array(|c| &c.gid_rank));
    b.extend(array(|c| &c.records));
    b.extend(array(|c| &c.neighbors));
    b.extend(array(|c| &c.scalar));
    b.extend(mid);
    b.extend(array(|c| &c.tags));
    b.extend(array(|c| &c.shell));
    b.extend(tail);
    b
}

/// One-shot [`Marcher::march`] (builds the pipeline each call; keep a [`Marcher`] for frames).
pub fn march_segments(
    ctx: &Context,
    cluster: &GpuCluster,
    segments: &[GpuSegment],
    cam: &GpuCamera,
    prm: &GpuMarchParams,
) -> Result<MarchOutput, MarchError> {
    Marcher::new(ctx)?.march(ctx, cluster, segments, cam, prm)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gid_ranks_preserve_order_and_ties() {
        let g = [50u64, 7, u64::MAX, 7, 1 << 40];
        assert_eq!(gid_ranks(&g), vec![1, 0, 3, 0, 2]);
    }
}
