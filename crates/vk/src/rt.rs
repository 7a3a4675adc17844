//! Ray tracing: acceleration structures (BLAS over triangles, TLAS over instances), ray-tracing
//! pipelines with their shader binding table, and timed `vkCmdTraceRaysKHR` dispatches.
//!
//! Enabled by [`Context`] only where the device has `VK_KHR_acceleration_structure`,
//! `VK_KHR_ray_tracing_pipeline`, `VK_KHR_deferred_host_operations` and `bufferDeviceAddress`
//! ([`Context::ray_tracing`]); every call here returns [`VkError::Unsupported`] elsewhere.
//!
//! - **Builds** are one-shot submissions on the compute queue (device builds, no deferred host
//!   operations), `PREFER_FAST_TRACE`, opaque geometry (no any-hit invocations). Build inputs
//!   live in host-visible memory; the structures and their scratch in device-local memory.
//!   Scratch addresses are rounded up to `minAccelerationStructureScratchOffsetAlignment`.
//! - **Pipelines**: one module, one ray-generation shader, any number of miss shaders and
//!   triangle hit groups (closest hit and/or any hit). Descriptor set 0: binding 0 is the TLAS,
//!   bindings `1..=n` storage buffers; one push-constant block visible to every RT stage.
//! - **Shader binding table**: stride = handle size rounded up to `shaderGroupHandleAlignment`,
//!   every region starts on `shaderGroupBaseAlignment` (the buffer *address* is rounded up, not
//!   trusted), the raygen region's size equals its stride.
//! - Group create infos set all four shader indices (`SHADER_UNUSED_KHR` where unused; ash's
//!   `default()` sets 0).
//! - **Ray queries**: where the device also has `VK_KHR_ray_query` (lavapipe; not an H100),
//!   [`Context::ray_query_pipeline`] makes a compute pipeline with the same descriptor layout
//!   (TLAS at binding 0, storage buffers after it), dispatched by the same
//!   [`Context::trace_many`] (`Trace::size` is then workgroup counts).
//!
//! (Over 800 lines: acceleration structures, pipelines and the shader binding table share the
//! extension loaders and the handle and address layout, kept in one place.)

use std::ffi::CString;
use std::sync::Arc;
use std::time::Instant;

use ash::vk;
use gpu_allocator::MemoryLocation;

use crate::device::{binding, pipeline_error, vkerr, PipelineBase, RtFns, Shared};
use crate::submit::Submission;
use crate::{Buffer, Context, Timing, VkError};

/// A bottom- or top-level acceleration structure. Freed on drop.
pub struct AccelerationStructure {
    shared: Arc<Shared>,
    raw: vk::AccelerationStructureKHR,
    _storage: Buffer,
    address: u64,
    primitives: u32,
}

impl AccelerationStructure {
    /// Triangles (BLAS) or instances (TLAS) it was built from.
    pub fn primitives(&self) -> u32 {
        self.primitives
    }
}

impl Drop for AccelerationStructure {
    fn drop(&mut self) {
        if self.shared.is_hung() {
            return; // a timed-out submission may still use it: leaked
        }
        // SAFETY: every submission that used it waited for its fence before returning.
        if let Some(rt) = &self.shared.rt {
            unsafe { rt.accel.destroy_acceleration_structure(self.raw, None) };
        }
    }
}

/// One instance of a TLAS.
#[derive(Clone, Copy)]
pub struct TlasInstance<'a> {
    /// The bottom-level structure.
    pub blas: &'a AccelerationStructure,
    /// `instance_custom_data` in shaders (24 bits).
    pub custom_index: u32,
    /// Instance mask, ANDed with `traceRay`'s cull mask.
    pub mask: u8,
    /// Row-major 3×4 object-to-world transform.
    pub transform: [f32; 12],
}

/// The identity 3×4 transform.
pub const IDENTITY_3X4: [f32; 12] = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];

/// Entry points of a ray-tracing pipeline.
#[derive(Clone, Copy, Debug)]
pub struct RtShaders<'a> {
    /// The ray-generation entry point.
    pub raygen: &'a str,
    /// Miss entry points (miss index `i` in `traceRay` selects `miss[i]`).
    pub miss: &'a [&'a str],
    /// Triangle hit groups: (closest hit, any hit) entry points.
    pub hit_groups: &'a [(Option<&'a str>, Option<&'a str>)],
}

/// A ray-tracing pipeline with its shader binding table, or (from
/// [`Context::ray_query_pipeline`]) a compute pipeline whose shader uses ray queries; both bind
/// the TLAS at binding 0 and are run by [`Context::trace_many`].
pub struct RtPipeline {
    shared: Arc<Shared>,
    raw: vk::Pipeline,
    layout: vk::PipelineLayout,
    set_layout: vk::DescriptorSetLayout,
    n_buffers: usize,
    push_constant_bytes: u32,
    /// `RAY_TRACING_KHR`, or `COMPUTE` for a ray-query pipeline.
    bind_point: vk::PipelineBindPoint,
    stages: vk::ShaderStageFlags,
    _sbt: Option<Buffer>,
    regions: [vk::StridedDeviceAddressRegionKHR; 4],
    entry: String,
}

impl Drop for RtPipeline {
    fn drop(&mut self) {
        if self.shared.is_hung() {
            return; // may still be executing: leaked
        }
        let d = &self.shared.device;
        // SAFETY: no submission is in flight (all wait before returning).
        unsafe {
            d.destroy_pipeline(self.raw, None);
            d.destroy_pipeline_layout(self.layout, None);
            d.destroy_descriptor_set_layout(self.set_layout, None);
        }
    }
}

/// One `vkCmdTraceRaysKHR` of a batch ([`Context::trace_many`]).
#[derive(Clone, Copy)]
pub struct Trace<'a> {
    /// The pipeline.
    pub pipeline: &'a RtPipeline,
    /// The TLAS bound at binding 0.
    pub tlas: &'a AccelerationStructure,
    /// Storage buffers at bindings `1..=n`.
    pub buffers: &'a [&'a Buffer],
    /// Push constants, exactly the pipeline's size.
    pub push_constants: &'a [u8],
    /// Launch size (`num_ray_invocations`); workgroup counts for a ray-query pipeline.
    pub size: [u32; 3],
    /// Name for timings and device-lost reports.
    pub label: &'a str,
}

const RT_STAGES: vk::ShaderStageFlags = vk::ShaderStageFlags::from_raw(
    vk::ShaderStageFlags::RAYGEN_KHR.as_raw()
        | vk::ShaderStageFlags::MISS_KHR.as_raw()
        | vk::ShaderStageFlags::CLOSEST_HIT_KHR.as_raw()
        | vk::ShaderStageFlags::ANY_HIT_KHR.as_raw(),
);

fn align_up(x: u64, a: u64) -> u64 {
    x.div_ceil(a.max(1)) * a.max(1)
}

/// A TLAS at binding 0, then `n_buffers` storage buffers, all visible to `stages`.
fn tlas_and_buffers(
    n_buffers: usize,
    stages: vk::ShaderStageFlags,
) -> Vec<vk::DescriptorSetLayoutBinding<'static>> {
    let mut b = vec![binding(
        0,
        vk::DescriptorType::ACCELERATION_STRUCTURE_KHR,
        1,
        stages,
    )];
    b.extend(
        (0..n_buffers)
            .map(|i| binding(i as u32 + 1, vk::DescriptorType::STORAGE_BUFFER, 1, stages)),
    );
    b
}

impl Context {
    /// Whether acceleration structures and ray-tracing pipelines are enabled on this device.
    pub fn ray_tracing(&self) -> bool {
        self.shared.rt.is_some()
    }

    /// Whether ray queries (`VK_KHR_ray_query`, `rayQuery`) are enabled too, so that
    /// [`Context::ray_query_pipeline`] works.
    pub fn ray_query(&self) -> bool {
        self.shared.rt.as_ref().is_some_and(|r| r.ray_query)
    }

    /// A compute pipeline (one entry point of `spirv`, which uses ray queries) with the TLAS at
    /// binding 0 and `n_buffers` storage buffers at bindings `1..=n`, plus a push-constant block;
    /// run by [`Context::trace_many`] with [`Trace::size`] = workgroup counts.
    pub fn ray_query_pipeline(
        &self,
        spirv: &[u32],
        entry: &str,
        n_buffers: usize,
        push_constant_bytes: u32,
    ) -> Result<RtPipeline, VkError> {
        if !self.ray_query() {
            return Err(VkError::Unsupported {
                what: format!(
                    "ray-query pipeline on {}: VK_KHR_ray_query (rayQuery) is not enabled on this device",
                    self.shared.features.device_name
                ),
            });
        }
        let sh = &self.shared;
        let perr = |reason: String| pipeline_error(entry, reason);
        sh.check_push_constants(entry, push_constant_bytes)?;
        let stages = vk::ShaderStageFlags::COMPUTE;
        let bindings = tlas_and_buffers(n_buffers, stages);
        let entry_c = CString::new(entry).map_err(|e| perr(e.to_string()))?;
        // SAFETY: objects are destroyed on every error path or owned by the returned pipeline.
        unsafe {
            let d = &sh.device;
            let base = sh.pipeline_base(entry, &bindings, stages, push_constant_bytes, spirv)?;
            let PipelineBase {
                set_layout,
                layout,
                module,
            } = base;
            let cleanup = || base.destroy_layouts(d);
            let stage = vk::PipelineShaderStageCreateInfo::default()
                .stage(stages)
                .module(module)
                .name(&entry_c);
            let info = [vk::ComputePipelineCreateInfo::default()
                .stage(stage)
                .layout(layout)];
            let created = {
                let _serial = crate::device::LIFECYCLE
                    .lock()
                    .unwrap_or_else(|e| e.into_inner());
                d.create_compute_pipelines(vk::PipelineCache::null(), &info, None)
            };
            d.destroy_shader_module(module, None);
            match created {
                Ok(p) => Ok(RtPipeline {
                    shared: sh.clone(),
                    raw: p[0],
                    layout,
                    set_layout,
                    n_buffers,
                    push_constant_bytes,
                    bind_point: vk::PipelineBindPoint::COMPUTE,
                    stages,
                    _sbt: None,
                    regions: [vk::StridedDeviceAddressRegionKHR::default(); 4],
                    entry: entry.to_owned(),
                }),
                Err((_, r)) => {
                    cleanup();
                    Err(perr(format!("vkCreateComputePipelines: {r:?}")))
                }
            }
        }
    }

    fn rt(&self, what: &str) -> Result<&RtFns, VkError> {
        self.shared.rt.as_ref().ok_or_else(|| VkError::Unsupported {
            what: format!("{what}: ray tracing is not enabled on this device"),
        })
    }

    fn address(&self, b: &Buffer) -> u64 {
        // SAFETY: the buffer was created with SHADER_DEVICE_ADDRESS usage by this module.
        unsafe {
            self.shared
                .device
                .get_buffer_device_address(&vk::BufferDeviceAddressInfo::default().buffer(b.raw))
        }
    }

    /// A host-visible buffer holding `bytes`, with `usage` plus device address.
    fn host_buffer(
        &self,
        bytes: &[u8],
        usage: vk::BufferUsageFlags,
        name: &str,
    ) -> Result<Buffer, VkError> {
        let mut b = self.buffer(
            bytes.len() as u64,
            MemoryLocation::CpuToGpu,
            usage | vk::BufferUsageFlags::SHADER_DEVICE_ADDRESS,
            name,
        )?;
        let m = b.mapped_mut().expect("CpuToGpu memory is mapped");
        m[..bytes.len()].copy_from_slice(bytes);
        m[bytes.len()..].fill(0);
        Ok(b)
    }

    /// Builds one acceleration structure from `geometry` (one geometry, `count` primitives).
    fn build_as(
        &self,
        ty: vk::AccelerationStructureTypeKHR,
        geometry: vk::AccelerationStructureGeometryKHR,
        count: u32,
        label: &str,
    ) -> Result<(AccelerationStructure, Timing), VkError> {
        let rt = self.rt(label)?;
        let start = Instant::now();
        let geoms = [geometry];
        let mut info = vk::AccelerationStructureBuildGeometryInfoKHR::default()
            .ty(ty)
            .flags(vk::BuildAccelerationStructureFlagsKHR::PREFER_FAST_TRACE)
            .mode(vk::BuildAccelerationStructureModeKHR::BUILD)
            .geometries(&geoms);
        let mut sizes = vk::AccelerationStructureBuildSizesInfoKHR::default();
        // SAFETY: `info` and its geometry are valid for the call; handles made here are owned by
        // the returned structure (or freed on the error paths by their owners' drops).
        unsafe {
            rt.accel.get_acceleration_structure_build_sizes(
                vk::AccelerationStructureBuildTypeKHR::DEVICE,
                &info,
                &[count],
                &mut sizes,
            );
            let storage = self.buffer(
                sizes.acceleration_structure_size,
                MemoryLocation::GpuOnly,
                vk::BufferUsageFlags::ACCELERATION_STRUCTURE_STORAGE_KHR
                    | vk::BufferUsageFlags::SHADER_DEVICE_ADDRESS,
                label,
            )?;
            let raw = rt
                .accel
                .create_acceleration_structure(
                    &vk::AccelerationStructureCreateInfoKHR::default()
                        .buffer(storage.raw)
                        .size(sizes.acceleration_structure_size)
                        .ty(ty),
                    None,
                )
                .map_err(vkerr("vkCreateAccelerationStructureKHR"))?;
            let align = rt.props.scratch_alignment.max(1) as u64;
            let scratch = self.buffer(
                sizes.build_scratch_size + align,
                MemoryLocation::GpuOnly,
                vk::BufferUsageFlags::STORAGE_BUFFER | vk::BufferUsageFlags::SHADER_DEVICE_ADDRESS,
                "acceleration structure scratch",
            );
            let scratch = match scratch {
                Ok(s) => s,
                Err(e) => {
                    rt.accel.destroy_acceleration_structure(raw, None);
                    return Err(e);
                }
            };
            let mut out = AccelerationStructure {
                shared: self.shared.clone(),
                raw,
                _storage: storage,
                address: 0,
                primitives: count,
            };
            info = info
                .dst_acceleration_structure(raw)
                .scratch_data(vk::DeviceOrHostAddressKHR {
                    device_address: align_up(self.address(&scratch), align),
                });
            let range =
                [vk::AccelerationStructureBuildRangeInfoKHR::default().primitive_count(count)];
            self.one_shot(label, |_, cmd| {
                rt.accel
                    .cmd_build_acceleration_structures(cmd, &[info], &[&range]);
            })?;
            drop(scratch);
            out.address = rt.accel.get_acceleration_structure_device_address(
                &vk::AccelerationStructureDeviceAddressInfoKHR::default()
                    .acceleration_structure(raw),
            );
            Ok((
                out,
                Timing {
                    label: label.to_owned(),
                    gpu_ms: None,
                    submit_ms: start.elapsed().as_secs_f64() * 1e3,
                },
            ))
        }
    }

    /// A bottom-level structure over opaque triangles `indices` into `positions` (f32, in the
    /// frame the rays use). `primitive_index` in hit shaders is the index into `indices`.
    pub fn build_blas(
        &self,
        positions: &[[f32; 3]],
        indices: &[[u32; 3]],
    ) -> Result<(AccelerationStructure, Timing), VkError> {
        self.rt("BLAS")?;
        if positions.is_empty() || indices.is_empty() {
            return Err(VkError::Unsupported {
                what: "an empty BLAS".into(),
            });
        }
        let usage = vk::BufferUsageFlags::ACCELERATION_STRUCTURE_BUILD_INPUT_READ_ONLY_KHR;
        let v = self.host_buffer(bytemuck::cast_slice(positions), usage, "blas vertices")?;
        let i = self.host_buffer(bytemuck::cast_slice(indices), usage, "blas indices")?;
        let tri = vk::AccelerationStructureGeometryTrianglesDataKHR::default()
            .vertex_format(vk::Format::R32G32B32_SFLOAT)
            .vertex_data(vk::DeviceOrHostAddressConstKHR {
                device_address: self.address(&v),
            })
            .vertex_stride(12)
            .max_vertex(positions.len() as u32 - 1)
            .index_type(vk::IndexType::UINT32)
            .index_data(vk::DeviceOrHostAddressConstKHR {
                device_address: self.address(&i),
            });
        let geometry = vk::AccelerationStructureGeometryKHR::default()
            .geometry_type(vk::GeometryTypeKHR::TRIANGLES)
            .geometry(vk::AccelerationStructureGeometryDataKHR { triangles: tri })
            .flags(vk::GeometryFlagsKHR::OPAQUE);
        let r = self.build_as(
            vk::AccelerationStructureTypeKHR::BOTTOM_LEVEL,
            geometry,
            indices.len() as u32,
            "rt.build_blas",
        );
        drop((v, i));
        r
    }

    /// A top-level structure over `instances` (facing culling stays enabled).
    pub fn build_tlas(
        &self,
        instances: &[TlasInstance],
    ) -> Result<(AccelerationStructure, Timing), VkError> {
        self.rt("TLAS")?;
        let raw: Vec<vk::AccelerationStructureInstanceKHR> = instances
            .iter()
            .map(|i| {
                assert!(
                    Arc::ptr_eq(&i.blas.shared, &self.shared),
                    "BLAS of another Context"
                );
                vk::AccelerationStructureInstanceKHR {
                    transform: vk::TransformMatrixKHR {
                        matrix: i.transform,
                    },
                    instance_custom_index_and_mask: vk::Packed24_8::new(
                        i.custom_index & 0xff_ffff,
                        i.mask,
                    ),
                    instance_shader_binding_table_record_offset_and_flags: vk::Packed24_8::new(
                        0, 0,
                    ),
                    acceleration_structure_reference: vk::AccelerationStructureReferenceKHR {
                        device_handle: i.blas.address,
                    },
                }
            })
            .collect();
        // SAFETY: the instance struct is repr(C), 64 bytes, plain data.
        let bytes = unsafe {
            std::slice::from_raw_parts(
                raw.as_ptr() as *const u8,
                std::mem::size_of_val(raw.as_slice()),
            )
        };
        let buf = self.host_buffer(
            bytes,
            vk::BufferUsageFlags::ACCELERATION_STRUCTURE_BUILD_INPUT_READ_ONLY_KHR,
            "tlas instances",
        )?;
        let data = vk::AccelerationStructureGeometryInstancesDataKHR::default()
            .array_of_pointers(false)
            .data(vk::DeviceOrHostAddressConstKHR {
                device_address: self.address(&buf),
            });
        let geometry = vk::AccelerationStructureGeometryKHR::default()
            .geometry_type(vk::GeometryTypeKHR::INSTANCES)
            .geometry(vk::AccelerationStructureGeometryDataKHR { instances: data });
        let r = self.build_as(
            vk::AccelerationStructureTypeKHR::TOP_LEVEL,
            geometry,
            instances.len() as u32,
            "rt.build_tlas",
        );
        drop(buf);
        r
    }

    /// A ray-tracing pipeline from one SPIR-V module (max recursion 1: `traceRay` from the
    /// raygen only), `n_buffers` storage buffers after the TLAS, and a push-constant block.
    pub fn rt_pipeline(
        &self,
        spirv: &[u32],
        shaders: &RtShaders,
        n_buffers: usize,
        push_constant_bytes: u32,
    ) -> Result<RtPipeline, VkError> {
        let rt = self.rt("ray-tracing pipeline")?;
        let sh = &self.shared;
        let entry = shaders.raygen;
        let perr = |reason: String| pipeline_error(entry, reason);
        sh.check_push_constants(entry, push_constant_bytes)?;
        let bindings = tlas_and_buffers(n_buffers, RT_STAGES);
        // Stages: raygen, misses, then each group's closest hit and any hit.
        let mut names: Vec<(vk::ShaderStageFlags, CString)> = Vec::new();
        let c = |s: &str| CString::new(s).map_err(|e| perr(e.to_string()));
        names.push((vk::ShaderStageFlags::RAYGEN_KHR, c(shaders.raygen)?));
        for m in shaders.miss {
            names.push((vk::ShaderStageFlags::MISS_KHR, c(m)?));
        }
        let unused = vk::SHADER_UNUSED_KHR;
        let general = |i: u32| {
            vk::RayTracingShaderGroupCreateInfoKHR::default()
                .ty(vk::RayTracingShaderGroupTypeKHR::GENERAL)
                .general_shader(i)
                .closest_hit_shader(unused)
                .any_hit_shader(unused)
                .intersection_shader(unused)
        };
        let mut groups = vec![general(0)];
        for k in 0..shaders.miss.len() {
            groups.push(general(1 + k as u32));
        }
        for (ch, ah) in shaders.hit_groups {
            let mut g = vk::RayTracingShaderGroupCreateInfoKHR::default()
                .ty(vk::RayTracingShaderGroupTypeKHR::TRIANGLES_HIT_GROUP)
                .general_shader(unused)
                .closest_hit_shader(unused)
                .any_hit_shader(unused)
                .intersection_shader(unused);
            if let Some(ch) = ch {
                g = g.closest_hit_shader(names.len() as u32);
                names.push((vk::ShaderStageFlags::CLOSEST_HIT_KHR, c(ch)?));
            }
            if let Some(ah) = ah {
                g = g.any_hit_shader(names.len() as u32);
                names.push((vk::ShaderStageFlags::ANY_HIT_KHR, c(ah)?));
            }
            groups.push(g);
        }
        let n_miss = shaders.miss.len() as u64;
        let n_hit = shaders.hit_groups.len() as u64;
        // SAFETY: objects are destroyed on every error path or owned by the returned pipeline.
        unsafe {
            let d = &sh.device;
            let base = sh.pipeline_base(entry, &bindings, RT_STAGES, push_constant_bytes, spirv)?;
            let PipelineBase {
                set_layout,
                layout,
                module,
            } = base;
            let cleanup = || base.destroy_layouts(d);
            let stages: Vec<vk::PipelineShaderStageCreateInfo> = names
                .iter()
                .map(|(s, n)| {
                    vk::PipelineShaderStageCreateInfo::default()
                        .stage(*s)
                        .module(module)
                        .name(n)
                })
                .collect();
            let info = [vk::RayTracingPipelineCreateInfoKHR::default()
                .stages(&stages)
                .groups(&groups)
                .max_pipeline_ray_recursion_depth(1)
                .layout(layout)];
            let created = {
                let _serial = crate::device::LIFECYCLE
                    .lock()
                    .unwrap_or_else(|e| e.into_inner());
                rt.pipeline.create_ray_tracing_pipelines(
                    vk::DeferredOperationKHR::null(),
                    vk::PipelineCache::null(),
                    &info,
                    None,
                )
            };
            d.destroy_shader_module(module, None);
            let raw = match created {
                Ok(p) => p[0],
                Err((_, r)) => {
                    cleanup();
                    return Err(perr(format!("vkCreateRayTracingPipelinesKHR: {r:?}")));
                }
            };
            // Shader binding table.
            let p = rt.props;
            let hs = p.handle_size as usize;
            let stride = align_up(p.handle_size as u64, p.handle_alignment as u64);
            let base = p.base_alignment.max(1) as u64;
            let n_groups = groups.len();
            let handles = match rt.pipeline.get_ray_tracing_shader_group_handles(
                raw,
                0,
                n_groups as u32,
                n_groups * hs,
            ) {
                Ok(h) => h,
                Err(r) => {
                    d.destroy_pipeline(raw, None);
                    cleanup();
                    return Err(VkError::from_vk(
                        "vkGetRayTracingShaderGroupHandlesKHR",
                        r,
                        "",
                    ));
                }
            };
            let rg_size = align_up(stride, base);
            let miss_size = align_up(stride * n_miss, base);
            let hit_size = align_up(stride * n_hit, base);
            let total = rg_size + miss_size + hit_size + base;
            // Laid out relative to an aligned start inside the buffer; the offset is only known
            // once the buffer exists, so fill after creation.
            let mut sbt = match self.buffer(
                total,
                MemoryLocation::CpuToGpu,
                vk::BufferUsageFlags::SHADER_BINDING_TABLE_KHR
                    | vk::BufferUsageFlags::SHADER_DEVICE_ADDRESS,
                "shader binding table",
            ) {
                Ok(b) => b,
                Err(e) => {
                    d.destroy_pipeline(raw, None);
                    cleanup();
                    return Err(e);
                }
            };
            let addr = self.address(&sbt);
            let start = align_up(addr, base);
            let off = (start - addr) as usize;
            let m = sbt.mapped_mut().expect("CpuToGpu memory is mapped");
            m.fill(0);
            let mut put = |region_off: u64, k: usize, group: usize| {
                let at = off + region_off as usize + k * stride as usize;
                m[at..at + hs].copy_from_slice(&handles[group * hs..(group + 1) * hs]);
            };
            put(0, 0, 0);
            for k in 0..n_miss as usize {
                put(rg_size, k, 1 + k);
            }
            for k in 0..n_hit as usize {
                put(rg_size + miss_size, k, 1 + n_miss as usize + k);
            }
            let region = |o: u64, size: u64, n: u64| {
                if n == 0 {
                    vk::StridedDeviceAddressRegionKHR::default()
                } else {
                    vk::StridedDeviceAddressRegionKHR::default()
                        .device_address(start + o)
                        .stride(stride)
                        .size(size)
                }
            };
            let regions = [
                vk::StridedDeviceAddressRegionKHR::default()
                    .device_address(start)
                    .stride(stride)
                    .size(stride),
                region(rg_size, stride * n_miss, n_miss),
                region(rg_size + miss_size, stride * n_hit, n_hit),
                vk::StridedDeviceAddressRegionKHR::default(),
            ];
            Ok(RtPipeline {
                shared: sh.clone(),
                raw,
                layout,
                set_layout,
                n_buffers,
                push_constant_bytes,
                bind_point: vk::PipelineBindPoint::RAY_TRACING_KHR,
                stages: RT_STAGES,
                _sbt: Some(sbt),
                regions,
                entry: shaders.raygen.to_owned(),
            })
        }
    }

    /// Runs traces in order in one submission (ray-tracing → ray-tracing memory barriers in
    /// between) and waits; one [`Timing`] per trace, from timestamps where the queue has them.
    pub fn trace_many(&self, traces: &[Trace]) -> Result<Vec<Timing>, VkError> {
        let rt = self.rt("trace")?;
        let sh = &self.shared;
        let f = &sh.features;
        for t in traces {
            let bad = |reason: String| VkError::InvalidDispatch {
                label: t.label.to_owned(),
                reason,
            };
            if !Arc::ptr_eq(&t.pipeline.shared, sh) || !Arc::ptr_eq(&t.tlas.shared, sh) {
                return Err(bad("pipeline or TLAS of another Context".into()));
            }
            if t.buffers.len() != t.pipeline.n_buffers {
                return Err(bad(format!(
                    "pipeline {:?} takes {} buffer(s), got {}",
                    t.pipeline.entry,
                    t.pipeline.n_buffers,
                    t.buffers.len()
                )));
            }
            if t.push_constants.len() != t.pipeline.push_constant_bytes as usize {
                return Err(bad(format!(
                    "pipeline {:?} takes {} bytes of push constants, got {}",
                    t.pipeline.entry,
                    t.pipeline.push_constant_bytes,
                    t.push_constants.len()
                )));
            }
            let n = t.size.iter().map(|&x| x as u64).product::<u64>();
            if t.pipeline.bind_point == vk::PipelineBindPoint::COMPUTE {
                for (i, (&g, &max)) in t
                    .size
                    .iter()
                    .zip(&f.max_compute_workgroup_count)
                    .enumerate()
                {
                    if g > max {
                        return Err(bad(format!(
                            "{g} workgroups in dimension {i}, the device allows {max}"
                        )));
                    }
                }
            } else if n > rt.props.max_dispatch as u64 {
                return Err(bad(format!(
                    "{n} invocations, the device allows {}",
                    rt.props.max_dispatch
                )));
            }
            for (i, b) in t.buffers.iter().enumerate() {
                if !Arc::ptr_eq(&b.shared, sh) {
                    return Err(bad(format!("buffer {i} belongs to another Context")));
                }
                if b.size() > f.max_storage_buffer_range {
                    return Err(VkError::BindingTooLarge {
                        label: t.label.to_owned(),
                        binding: i + 1,
                        buffer: b.name.clone(),
                        bytes: b.len_bytes(),
                        limit: f.max_storage_buffer_range,
                    });
                }
            }
        }
        let dev = &sh.device;
        let label: String = traces
            .iter()
            .map(|t| t.label)
            .collect::<Vec<_>>()
            .join(", ");
        let n = traces.len() as u32;
        if n == 0 {
            return Ok(Vec::new());
        }
        let total: u32 = traces.iter().map(|t| t.buffers.len() as u32).sum();
        // SAFETY: pools made here outlive the submission (destroyed after the fence in
        // `Submission::drop`); buffers, TLAS and pipelines are borrowed for the whole call.
        unsafe {
            let mut sub = Submission::new(sh)?;
            let mut sizes = vec![vk::DescriptorPoolSize::default()
                .ty(vk::DescriptorType::ACCELERATION_STRUCTURE_KHR)
                .descriptor_count(n)];
            if total > 0 {
                sizes.push(
                    vk::DescriptorPoolSize::default()
                        .ty(vk::DescriptorType::STORAGE_BUFFER)
                        .descriptor_count(total),
                );
            }
            sub.descriptor_pool = dev
                .create_descriptor_pool(
                    &vk::DescriptorPoolCreateInfo::default()
                        .max_sets(n)
                        .pool_sizes(&sizes),
                    None,
                )
                .map_err(vkerr("vkCreateDescriptorPool"))?;
            let timestamps = sh.timestamp_mask != 0;
            if timestamps {
                sub.query_pool = dev
                    .create_query_pool(
                        &vk::QueryPoolCreateInfo::default()
                            .query_type(vk::QueryType::TIMESTAMP)
                            .query_count(2 * n),
                        None,
                    )
                    .map_err(vkerr("vkCreateQueryPool"))?;
            }
            let cmd = sub.begin()?;
            if timestamps {
                dev.cmd_reset_query_pool(cmd, sub.query_pool, 0, 2 * n);
            }
            for (k, t) in traces.iter().enumerate() {
                let p = t.pipeline;
                let layouts = [p.set_layout];
                let set = dev
                    .allocate_descriptor_sets(
                        &vk::DescriptorSetAllocateInfo::default()
                            .descriptor_pool(sub.descriptor_pool)
                            .set_layouts(&layouts),
                    )
                    .map_err(vkerr("vkAllocateDescriptorSets"))?[0];
                let ases = [t.tlas.raw];
                let mut as_write = vk::WriteDescriptorSetAccelerationStructureKHR::default()
                    .acceleration_structures(&ases);
                let infos: Vec<[vk::DescriptorBufferInfo; 1]> = t
                    .buffers
                    .iter()
                    .map(|b| {
                        [vk::DescriptorBufferInfo::default()
                            .buffer(b.raw)
                            .range(vk::WHOLE_SIZE)]
                    })
                    .collect();
                let mut writes = vec![vk::WriteDescriptorSet::default()
                    .dst_set(set)
                    .dst_binding(0)
                    .descriptor_type(vk::DescriptorType::ACCELERATION_STRUCTURE_KHR)
                    .descriptor_count(1)
                    .push_next(&mut as_write)];
                for (i, info) in infos.iter().enumerate() {
                    writes.push(
                        vk::WriteDescriptorSet::default()
                            .dst_set(set)
                            .dst_binding(i as u32 + 1)
                            .descriptor_type(vk::DescriptorType::STORAGE_BUFFER)
                            .buffer_info(info),
                    );
                }
                dev.update_descriptor_sets(&writes, &[]);
                if k > 0 {
                    let barrier = [vk::MemoryBarrier::default()
                        .src_access_mask(vk::AccessFlags::SHADER_WRITE)
                        .dst_access_mask(
                            vk::AccessFlags::SHADER_READ | vk::AccessFlags::SHADER_WRITE,
                        )];
                    let st = vk::PipelineStageFlags::RAY_TRACING_SHADER_KHR
                        | vk::PipelineStageFlags::COMPUTE_SHADER;
                    dev.cmd_pipeline_barrier(
                        cmd,
                        st,
                        st,
                        vk::DependencyFlags::empty(),
                        &barrier,
                        &[],
                        &[],
                    );
                }
                if timestamps {
                    dev.cmd_write_timestamp(
                        cmd,
                        vk::PipelineStageFlags::TOP_OF_PIPE,
                        sub.query_pool,
                        2 * k as u32,
                    );
                }
                dev.cmd_bind_pipeline(cmd, p.bind_point, p.raw);
                dev.cmd_bind_descriptor_sets(cmd, p.bind_point, p.layout, 0, &[set], &[]);
                if !t.push_constants.is_empty() {
                    dev.cmd_push_constants(cmd, p.layout, p.stages, 0, t.push_constants);
                }
                if p.bind_point == vk::PipelineBindPoint::COMPUTE {
                    dev.cmd_dispatch(cmd, t.size[0], t.size[1], t.size[2]);
                } else {
                    let r = &p.regions;
                    rt.pipeline.cmd_trace_rays(
                        cmd, &r[0], &r[1], &r[2], &r[3], t.size[0], t.size[1], t.size[2],
                    );
                }
                if timestamps {
                    dev.cmd_write_timestamp(
                        cmd,
                        vk::PipelineStageFlags::BOTTOM_OF_PIPE,
                        sub.query_pool,
                        2 * k as u32 + 1,
                    );
                }
            }
            let (submit_ms, gpu_ms) = sub.submit_and_time(&label, n as usize, timestamps)?;
            Ok(traces
                .iter()
                .zip(gpu_ms)
                .map(|(t, gpu_ms)| Timing {
                    label: t.label.to_owned(),
                    gpu_ms,
                    submit_ms,
                })
                .collect())
        }
    }
}
