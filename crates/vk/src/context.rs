//! The context (one device, one compute queue): compute pipelines and one-shot dispatches.

use std::ffi::CString;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use ash::vk;

use crate::device::{binding, pipeline_error, vkerr, PipelineBase, Shared, LIFECYCLE};
use crate::submit::Submission;
use crate::{Buffer, ContextOptions, DeviceRequest, DeviceSelection, Features, Timing, VkError};

/// A Vulkan device with one compute queue. Cheap to share: `Context` is `Send + Sync`;
/// submissions are serialised internally; a clone is another handle on the same device.
#[derive(Clone)]
pub struct Context {
    pub(crate) shared: Arc<Shared>,
}

/// A compute pipeline: one entry point, one descriptor set of storage buffers (binding `i`
/// holds `binding_counts[i]` buffers), and a push-constant block.
pub struct Pipeline {
    pub(crate) shared: Arc<Shared>,
    pub(crate) raw: vk::Pipeline,
    pub(crate) layout: vk::PipelineLayout,
    pub(crate) set_layout: vk::DescriptorSetLayout,
    pub(crate) binding_counts: Vec<u32>,
    pub(crate) push_constant_bytes: u32,
    pub(crate) entry: String,
}

/// One dispatch of a batch submitted with [`Context::dispatch_many`].
#[derive(Clone, Copy)]
pub struct Dispatch<'a> {
    /// The pipeline.
    pub pipeline: &'a Pipeline,
    /// Buffers in binding order; a binding of count `n` takes `n` consecutive entries.
    pub buffers: &'a [&'a Buffer],
    /// Push constants, exactly the pipeline's push-constant size.
    pub push_constants: &'a [u8],
    /// Workgroup counts.
    pub groups: [u32; 3],
    /// Name for timings and device-lost reports.
    pub label: &'a str,
}

/// Raw handles for code that must talk to Vulkan directly (see [`Context::raw`]).
pub struct RawHandles<'a> {
    /// The instance.
    pub instance: &'a ash::Instance,
    /// The logical device.
    pub device: &'a ash::Device,
    /// The physical device.
    pub physical_device: vk::PhysicalDevice,
    /// Family of the compute queue.
    pub queue_family: u32,
}

impl Context {
    /// Loads Vulkan, picks a device (see [`crate::select_device`]) and creates it with one
    /// compute queue, with the default [`ContextOptions`] (no override, no validation layer,
    /// [`crate::DEFAULT_GPU_TIMEOUT_S`]). Reads no environment variable: a program passes
    /// [`ContextOptions::from_env`] to [`Context::with_options`].
    pub fn new(request: &DeviceRequest) -> Result<Context, VkError> {
        Self::with_options(request, &ContextOptions::default())
    }

    /// As [`Context::new`] with explicit options: a device override, the validation layer, the
    /// GPU timeout.
    pub fn with_options(
        request: &DeviceRequest,
        options: &ContextOptions,
    ) -> Result<Context, VkError> {
        Ok(Context {
            shared: Arc::new(Shared::open(request, options)?),
        })
    }

    /// The chosen device's capabilities.
    pub fn features(&self) -> &Features {
        &self.shared.features
    }

    /// Which device was chosen, why, and which others exist.
    pub fn selection(&self) -> &DeviceSelection {
        &self.shared.selection
    }

    /// How long one submission may run before [`VkError::Timeout`]
    /// ([`ContextOptions::gpu_timeout_s`] at context creation, or [`Context::set_gpu_timeout`]).
    pub fn gpu_timeout(&self) -> std::time::Duration {
        std::time::Duration::from_nanos(self.shared.gpu_timeout_ns.load(Ordering::Relaxed))
    }

    /// Sets the timeout of later submissions on this context.
    pub fn set_gpu_timeout(&self, t: std::time::Duration) {
        let ns = t.as_nanos().clamp(1, u64::MAX as u128) as u64;
        self.shared.gpu_timeout_ns.store(ns, Ordering::Relaxed);
    }

    /// A submission timed out on this context (it is unusable: later work is refused).
    pub fn is_hung(&self) -> bool {
        self.shared.is_hung()
    }

    /// Label of the last submitted dispatch (what a device-lost error would name).
    pub fn last_dispatch(&self) -> String {
        self.shared.last_dispatch.lock().unwrap().clone()
    }

    /// Raw ash handles.
    ///
    /// # Safety
    /// The caller must not destroy them, must keep every object it creates from them alive no
    /// longer than this context, and must not use the queue (submissions go through the
    /// context's lock).
    pub unsafe fn raw(&self) -> RawHandles<'_> {
        RawHandles {
            instance: &self.shared.instance,
            device: &self.shared.device,
            physical_device: self.shared.physical,
            queue_family: self.shared.queue_family,
        }
    }

    /// Workgroup counts covering `items` invocations in workgroups of `workgroup_size`;
    /// two-dimensional when one dimension would exceed the device limit (shaders rebuild the
    /// linear index with `linear_workgroup`).
    pub fn groups_for(&self, items: u64, workgroup_size: u32) -> [u32; 3] {
        let groups = items.div_ceil(workgroup_size as u64);
        let max_x = self.shared.features.max_compute_workgroup_count[0].min(65_535) as u64;
        if groups <= max_x {
            [groups as u32, 1, 1]
        } else {
            [max_x as u32, groups.div_ceil(max_x) as u32, 1]
        }
    }

    /// Queue submissions this context has made so far (one per one-shot call, one per
    /// [`crate::Recording`]).
    pub fn submissions(&self) -> u64 {
        self.shared.submissions.load(Ordering::Relaxed)
    }

    /// A compute pipeline whose bindings `0..n_buffers` are single storage buffers.
    /// `spirv` is SPIR-V words (see [`crate::spirv_words`]).
    pub fn compute_pipeline(
        &self,
        spirv: &[u32],
        entry: &str,
        n_buffers: usize,
        push_constant_bytes: u32,
    ) -> Result<Pipeline, VkError> {
        self.compute_pipeline_with_arrays(spirv, entry, &vec![1; n_buffers], push_constant_bytes)
    }

    /// A compute pipeline whose binding `i` is an array of `binding_counts[i]` storage buffers.
    pub fn compute_pipeline_with_arrays(
        &self,
        spirv: &[u32],
        entry: &str,
        binding_counts: &[u32],
        push_constant_bytes: u32,
    ) -> Result<Pipeline, VkError> {
        let sh = &self.shared;
        let perr = |reason: String| pipeline_error(entry, reason);
        sh.check_push_constants(entry, push_constant_bytes)?;
        let entry_c = CString::new(entry).map_err(|e| perr(e.to_string()))?;
        let bindings: Vec<vk::DescriptorSetLayoutBinding> = binding_counts
            .iter()
            .enumerate()
            .map(|(i, &n)| {
                binding(
                    i as u32,
                    vk::DescriptorType::STORAGE_BUFFER,
                    n,
                    vk::ShaderStageFlags::COMPUTE,
                )
            })
            .collect();
        // SAFETY: objects are destroyed on every error path or owned by the returned Pipeline.
        unsafe {
            let d = &sh.device;
            let base = sh.pipeline_base(
                entry,
                &bindings,
                vk::ShaderStageFlags::COMPUTE,
                push_constant_bytes,
                spirv,
            )?;
            let PipelineBase {
                set_layout,
                layout,
                module,
            } = base;
            let cleanup = || base.destroy_layouts(d);
            let stage = vk::PipelineShaderStageCreateInfo::default()
                .stage(vk::ShaderStageFlags::COMPUTE)
                .module(module)
                .name(&entry_c);
            let info = [vk::ComputePipelineCreateInfo::default()
                .stage(stage)
                .layout(layout)];
            let created = {
                let _serial = LIFECYCLE.lock().unwrap_or_else(|e| e.into_inner());
                d.create_compute_pipelines(vk::PipelineCache::null(), &info, None)
            };
            d.destroy_shader_module(module, None);
            match created {
                Ok(p) => Ok(Pipeline {
                    shared: sh.clone(),
                    raw: p[0],
                    layout,
                    set_layout,
                    binding_counts: binding_counts.to_vec(),
                    push_constant_bytes,
                    entry: entry.to_owned(),
                }),
                Err((_, r)) => {
                    cleanup();
                    Err(perr(format!("vkCreateComputePipelines: {r:?}")))
                }
            }
        }
    }

    /// Runs one dispatch and waits for it. Returns its GPU time.
    pub fn dispatch(
        &self,
        pipeline: &Pipeline,
        buffers: &[&Buffer],
        push_constants: &[u8],
        groups: [u32; 3],
        label: &str,
    ) -> Result<Timing, VkError> {
        let d = Dispatch {
            pipeline,
            buffers,
            push_constants,
            groups,
            label,
        };
        Ok(self.dispatch_many(&[d])?.pop().unwrap())
    }

    fn validate(&self, d: &Dispatch) -> Result<(), VkError> {
        let bad = |reason: String| VkError::InvalidDispatch {
            label: d.label.to_owned(),
            reason,
        };
        let f = &self.shared.features;
        if !Arc::ptr_eq(&d.pipeline.shared, &self.shared) {
            return Err(bad("pipeline belongs to another Context".into()));
        }
        let want: u32 = d.pipeline.binding_counts.iter().sum();
        if d.buffers.len() != want as usize {
            return Err(bad(format!(
                "pipeline {:?} takes {want} buffer(s), got {}",
                d.pipeline.entry,
                d.buffers.len()
            )));
        }
        if d.push_constants.len() != d.pipeline.push_constant_bytes as usize {
            return Err(bad(format!(
                "pipeline {:?} takes {} bytes of push constants, got {}",
                d.pipeline.entry,
                d.pipeline.push_constant_bytes,
                d.push_constants.len()
            )));
        }
        for (i, (&g, &max)) in d
            .groups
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
        for (i, b) in d.buffers.iter().enumerate() {
            if !Arc::ptr_eq(&b.shared, &self.shared) {
                return Err(bad(format!("buffer {i} belongs to another Context")));
            }
            if b.size() > f.max_storage_buffer_range {
                return Err(VkError::BindingTooLarge {
                    label: d.label.to_owned(),
                    binding: i,
                    buffer: b.name.clone(),
                    bytes: b.bytes,
                    limit: f.max_storage_buffer_range,
                });
            }
        }
        Ok(())
    }

    /// Runs dispatches in order in one submission, with a compute→compute memory barrier
    /// between consecutive ones, and waits. Returns one [`Timing`] per dispatch.
    pub fn dispatch_many(&self, dispatches: &[Dispatch]) -> Result<Vec<Timing>, VkError> {
        for d in dispatches {
            self.validate(d)?;
        }
        let sh = &self.shared;
        let dev = &sh.device;
        let label: String = dispatches
            .iter()
            .map(|d| d.label)
            .collect::<Vec<_>>()
            .join(", ");
        let n = dispatches.len() as u32;
        let total: u32 = dispatches.iter().map(|d| d.buffers.len() as u32).sum();
        // SAFETY: the pools made here outlive the submission (destroyed after the fence in
        // `Submission::drop`); buffers and pipelines are borrowed for the whole call.
        unsafe {
            let mut sub = Submission::new(sh)?;
            if total > 0 && n > 0 {
                let sizes = [vk::DescriptorPoolSize::default()
                    .ty(vk::DescriptorType::STORAGE_BUFFER)
                    .descriptor_count(total)];
                sub.descriptor_pool = dev
                    .create_descriptor_pool(
                        &vk::DescriptorPoolCreateInfo::default()
                            .max_sets(n)
                            .pool_sizes(&sizes),
                        None,
                    )
                    .map_err(vkerr("vkCreateDescriptorPool"))?;
            }
            let timestamps = sh.timestamp_mask != 0 && n > 0;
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
            for (k, d) in dispatches.iter().enumerate() {
                let p = d.pipeline;
                let mut set = vk::DescriptorSet::null();
                if !d.buffers.is_empty() {
                    let layouts = [p.set_layout];
                    set = dev
                        .allocate_descriptor_sets(
                            &vk::DescriptorSetAllocateInfo::default()
                                .descriptor_pool(sub.descriptor_pool)
                                .set_layouts(&layouts),
                        )
                        .map_err(vkerr("vkAllocateDescriptorSets"))?[0];
                    let infos: Vec<vk::DescriptorBufferInfo> = d
                        .buffers
                        .iter()
                        .map(|b| {
                            vk::DescriptorBufferInfo::default()
                                .buffer(b.raw)
                                .range(vk::WHOLE_SIZE)
                        })
                        .collect();
                    let mut writes = Vec::new();
                    let mut at = 0usize;
                    for (binding, &count) in p.binding_counts.iter().enumerate() {
                        let c = count as usize;
                        writes.push(
                            vk::WriteDescriptorSet::default()
                                .dst_set(set)
                                .dst_binding(binding as u32)
                                .descriptor_type(vk::DescriptorType::STORAGE_BUFFER)
                                .buffer_info(&infos[at..at + c]),
                        );
                        at += c;
                    }
                    dev.update_descriptor_sets(&writes, &[]);
                }
                if k > 0 {
                    let barrier = [vk::MemoryBarrier::default()
                        .src_access_mask(vk::AccessFlags::SHADER_WRITE)
                        .dst_access_mask(
                            vk::AccessFlags::SHADER_READ | vk::AccessFlags::SHADER_WRITE,
                        )];
                    dev.cmd_pipeline_barrier(
                        cmd,
                        vk::PipelineStageFlags::COMPUTE_SHADER,
                        vk::PipelineStageFlags::COMPUTE_SHADER,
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
                dev.cmd_bind_pipeline(cmd, vk::PipelineBindPoint::COMPUTE, p.raw);
                if set != vk::DescriptorSet::null() {
                    dev.cmd_bind_descriptor_sets(
                        cmd,
                        vk::PipelineBindPoint::COMPUTE,
                        p.layout,
                        0,
                        &[set],
                        &[],
                    );
                }
                if !d.push_constants.is_empty() {
                    dev.cmd_push_constants(
                        cmd,
                        p.layout,
                        vk::ShaderStageFlags::COMPUTE,
                        0,
                        d.push_constants,
                    );
                }
                dev.cmd_dispatch(cmd, d.groups[0], d.groups[1], d.groups[2]);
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
            Ok(dispatches
                .iter()
                .zip(gpu_ms)
                .map(|(d, gpu_ms)| Timing {
                    label: d.label.to_owned(),
                    gpu_ms,
                    submit_ms,
                })
                .collect())
        }
    }

    /// Records `record` into a fresh command buffer, submits it and waits.
    pub(crate) fn one_shot(
        &self,
        label: &str,
        record: impl FnOnce(&ash::Device, vk::CommandBuffer),
    ) -> Result<(), VkError> {
        // SAFETY: `record` only records commands on resources the caller keeps alive until we
        // return, which is after the fence.
        unsafe {
            let mut sub = Submission::new(&self.shared)?;
            let cmd = sub.begin()?;
            record(&self.shared.device, cmd);
            sub.submit_and_wait(label)
        }
    }
}

impl Pipeline {
    /// Entry point name.
    pub fn entry(&self) -> &str {
        &self.entry
    }
}

impl Drop for Pipeline {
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

impl std::fmt::Debug for Context {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Context")
            .field("device", &self.shared.features.device_name)
            .finish()
    }
}
