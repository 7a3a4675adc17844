//! Many commands, one submission: a [`Recording`] records dispatches (direct and indirect),
//! barriers, fills, copies and timestamps into one command buffer and submits it with one
//! fence. A frame that lives on the device is one `Recording`; nothing waits in between.
//!
//! ```no_run
//! # use shellmarch_vk::{Bind, Context, DeviceRequest};
//! # fn f(ctx: &Context, p: &shellmarch_vk::Pipeline, a: &shellmarch_vk::Buffer) -> Result<(), shellmarch_vk::VkError> {
//! let mut rec = ctx.recording("frame")?;
//! rec.fill(a, 0);
//! rec.barrier();
//! rec.dispatch(p, &[Bind::from(a)], &[], [1, 1, 1], "kernel")?;
//! rec.mark("kernel");
//! let times = rec.submit()?;
//! # Ok(()) }
//! ```

use ash::vk;

use crate::device::vkerr;
use crate::submit::Submission;
use crate::{Buffer, Context, Pipeline, VkError};
use std::sync::Arc;
use std::time::Instant;

/// One binding of a dispatch: a buffer, or a range of one (`bytes = 0`: to its end).
#[derive(Clone, Copy)]
pub struct Bind<'a> {
    /// The buffer.
    pub buffer: &'a Buffer,
    /// Byte offset of the range (a multiple of `minStorageBufferOffsetAlignment`).
    pub offset: u64,
    /// Bytes of the range; 0 = from `offset` to the end of the buffer.
    pub bytes: u64,
}

impl<'a> From<&'a Buffer> for Bind<'a> {
    fn from(buffer: &'a Buffer) -> Self {
        Bind {
            buffer,
            offset: 0,
            bytes: 0,
        }
    }
}

impl<'a> Bind<'a> {
    /// `bytes` bytes of `buffer` from `offset` on.
    pub fn range(buffer: &'a Buffer, offset: u64, bytes: u64) -> Self {
        Bind {
            buffer,
            offset,
            bytes,
        }
    }

    fn len(&self) -> u64 {
        if self.bytes == 0 {
            self.buffer.size().saturating_sub(self.offset)
        } else {
            self.bytes
        }
    }
}

/// Descriptor sets and storage-buffer descriptors per descriptor pool of a recording (a new
/// pool is made when one runs out).
const POOL_SETS: u32 = 256;
const POOL_DESCRIPTORS: u32 = 4096;
/// Timestamps a recording may write ([`Recording::mark`]).
pub const MAX_MARKS: u32 = 64;

/// What a submitted [`Recording`] measured.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RecordingTimes {
    /// Host wall time from submission to the fence, in ms.
    pub wall_ms: f64,
    /// Per [`Recording::mark`], in order: its name and the GPU time since the previous mark
    /// (or the start of the command buffer), in ms; `None` where the queue has no timestamps.
    pub stages: Vec<(String, Option<f64>)>,
}

impl RecordingTimes {
    /// Sum of the stages' GPU times in ms (0 without timestamps).
    pub fn gpu_ms(&self) -> f64 {
        self.stages.iter().filter_map(|(_, t)| *t).sum()
    }
}

/// Commands recorded into one command buffer, submitted once with [`Recording::submit`].
///
/// Commands run in recording order only where a [`Recording::barrier`] separates them:
/// dispatches between two barriers may overlap on the device. Every buffer and pipeline used
/// must outlive the recording (the borrow checker sees to it: they are borrowed until
/// `submit` returns or the recording is dropped).
pub struct Recording<'a> {
    ctx: &'a Context,
    sub: Submission<'a>,
    cmd: vk::CommandBuffer,
    /// Descriptor pools beyond the first (the first lives in `sub`).
    extra_pools: Vec<vk::DescriptorPool>,
    sets_left: u32,
    descriptors_left: u32,
    marks: Vec<String>,
    labels: Vec<String>,
}

impl Context {
    /// Starts recording commands for one submission named `label` (in errors and device-lost
    /// reports, with the labels of its dispatches).
    pub fn recording(&self, label: &str) -> Result<Recording<'_>, VkError> {
        let sh = &*self.shared;
        // SAFETY: the submission's objects are destroyed only after its fence (Submission's
        // and Recording's drops).
        unsafe {
            let mut sub = Submission::new(sh)?;
            sub.descriptor_pool = new_pool(&sh.device)?;
            if sh.timestamp_mask != 0 {
                sub.query_pool = sh
                    .device
                    .create_query_pool(
                        &vk::QueryPoolCreateInfo::default()
                            .query_type(vk::QueryType::TIMESTAMP)
                            .query_count(MAX_MARKS + 1),
                        None,
                    )
                    .map_err(vkerr("vkCreateQueryPool"))?;
            }
            let cmd = sub.begin()?;
            if sub.query_pool != vk::QueryPool::null() {
                sh.device
                    .cmd_reset_query_pool(cmd, sub.query_pool, 0, MAX_MARKS + 1);
                sh.device.cmd_write_timestamp(
                    cmd,
                    vk::PipelineStageFlags::TOP_OF_PIPE,
                    sub.query_pool,
                    0,
                );
            }
            Ok(Recording {
                ctx: self,
                sub,
                cmd,
                extra_pools: Vec::new(),
                sets_left: POOL_SETS,
                descriptors_left: POOL_DESCRIPTORS,
                marks: Vec::new(),
                labels: vec![label.to_owned()],
            })
        }
    }
}

unsafe fn new_pool(d: &ash::Device) -> Result<vk::DescriptorPool, VkError> {
    let sizes = [vk::DescriptorPoolSize::default()
        .ty(vk::DescriptorType::STORAGE_BUFFER)
        .descriptor_count(POOL_DESCRIPTORS)];
    d.create_descriptor_pool(
        &vk::DescriptorPoolCreateInfo::default()
            .max_sets(POOL_SETS)
            .pool_sizes(&sizes),
        None,
    )
    .map_err(vkerr("vkCreateDescriptorPool"))
}

impl<'a> Recording<'a> {
    fn device(&self) -> &ash::Device {
        &self.sub.shared().device
    }

    fn check(&self, p: &Pipeline, binds: &[Bind], push: &[u8], label: &str) -> Result<(), VkError> {
        let sh = self.sub.shared();
        let bad = |reason: String| VkError::InvalidDispatch {
            label: label.to_owned(),
            reason,
        };
        if !std::ptr::eq(Arc::as_ptr(&p.shared), sh) {
            return Err(bad("pipeline belongs to another Context".into()));
        }
        let want: u32 = p.binding_counts.iter().sum();
        if binds.len() != want as usize {
            return Err(bad(format!(
                "pipeline {:?} takes {want} buffer(s), got {}",
                p.entry,
                binds.len()
            )));
        }
        if push.len() != p.push_constant_bytes as usize {
            return Err(bad(format!(
                "pipeline {:?} takes {} bytes of push constants, got {}",
                p.entry,
                p.push_constant_bytes,
                push.len()
            )));
        }
        let f = &sh.features;
        let align = f.min_storage_buffer_offset_alignment.max(1);
        for (i, b) in binds.iter().enumerate() {
            if !std::ptr::eq(Arc::as_ptr(&b.buffer.shared), sh) {
                return Err(bad(format!("buffer {i} belongs to another Context")));
            }
            if b.offset % align != 0 || b.offset + b.len() > b.buffer.size() {
                return Err(bad(format!(
                    "binding {i}: range {}+{} of a {}-byte buffer (offsets must be multiples of {align})",
                    b.offset,
                    b.len(),
                    b.buffer.size()
                )));
            }
            if b.len() > f.max_storage_buffer_range {
                return Err(VkError::BindingTooLarge {
                    label: label.to_owned(),
                    binding: i,
                    buffer: b.buffer.name.clone(),
                    bytes: b.len(),
                    limit: f.max_storage_buffer_range,
                });
            }
        }
        Ok(())
    }

    /// Binds `p`, a fresh descriptor set over `binds` and the push constants.
    unsafe fn bind(&mut self, p: &Pipeline, binds: &[Bind], push: &[u8]) -> Result<(), VkError> {
        let n = binds.len() as u32;
        if n > 0 {
            if self.sets_left == 0 || self.descriptors_left < n {
                let pool = new_pool(self.device())?;
                self.extra_pools.push(pool);
                self.sets_left = POOL_SETS;
                self.descriptors_left = POOL_DESCRIPTORS;
            }
            self.sets_left -= 1;
            self.descriptors_left -= n;
            let pool = *self.extra_pools.last().unwrap_or(&self.sub.descriptor_pool);
            let layouts = [p.set_layout];
            let d = self.device();
            let set = d
                .allocate_descriptor_sets(
                    &vk::DescriptorSetAllocateInfo::default()
                        .descriptor_pool(pool)
                        .set_layouts(&layouts),
                )
                .map_err(vkerr("vkAllocateDescriptorSets"))?[0];
            let infos: Vec<vk::DescriptorBufferInfo> = binds
                .iter()
                .map(|b| {
                    vk::DescriptorBufferInfo::default()
                        .buffer(b.buffer.raw)
                        .offset(b.offset)
                        .range(if b.bytes == 0 {
                            vk::WHOLE_SIZE
                        } else {
                            b.bytes
                        })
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
            d.update_descriptor_sets(&writes, &[]);
            d.cmd_bind_pipeline(self.cmd, vk::PipelineBindPoint::COMPUTE, p.raw);
            d.cmd_bind_descriptor_sets(
                self.cmd,
                vk::PipelineBindPoint::COMPUTE,
                p.layout,
                0,
                &[set],
                &[],
            );
        } else {
            self.device()
                .cmd_bind_pipeline(self.cmd, vk::PipelineBindPoint::COMPUTE, p.raw);
        }
        if !push.is_empty() {
            self.device().cmd_push_constants(
                self.cmd,
                p.layout,
                vk::ShaderStageFlags::COMPUTE,
                0,
                push,
            );
        }
        Ok(())
    }

    /// Records a dispatch of `groups` workgroups.
    pub fn dispatch(
        &mut self,
        p: &Pipeline,
        binds: &[Bind],
        push: &[u8],
        groups: [u32; 3],
        label: &str,
    ) -> Result<(), VkError> {
        self.check(p, binds, push, label)?;
        let max = self.sub.shared().features.max_compute_workgroup_count;
        if groups.iter().zip(&max).any(|(g, m)| g > m) {
            return Err(VkError::InvalidDispatch {
                label: label.to_owned(),
                reason: format!("{groups:?} workgroups, the device allows {max:?}"),
            });
        }
        if groups.contains(&0) {
            return Ok(());
        }
        self.labels.push(label.to_owned());
        // SAFETY: handles are checked to belong to this device; they outlive the recording.
        unsafe {
            self.bind(p, binds, push)?;
            self.device()
                .cmd_dispatch(self.cmd, groups[0], groups[1], groups[2]);
        }
        Ok(())
    }

    /// Records a dispatch whose workgroup counts (three u32) are read on the device from
    /// `args` at byte `offset` when the command runs (a barrier must separate the command that
    /// writes them). The writer keeps them within `maxComputeWorkGroupCount`.
    pub fn dispatch_indirect(
        &mut self,
        p: &Pipeline,
        binds: &[Bind],
        push: &[u8],
        args: &Buffer,
        offset: u64,
        label: &str,
    ) -> Result<(), VkError> {
        self.check(p, binds, push, label)?;
        if offset % 4 != 0 || offset + 12 > args.size() {
            return Err(VkError::InvalidDispatch {
                label: label.to_owned(),
                reason: format!(
                    "indirect arguments at byte {offset} of a {}-byte buffer",
                    args.size()
                ),
            });
        }
        self.labels.push(label.to_owned());
        // SAFETY: as `dispatch`; `args` was made with INDIRECT_BUFFER usage (every storage
        // buffer is).
        unsafe {
            self.bind(p, binds, push)?;
            self.device()
                .cmd_dispatch_indirect(self.cmd, args.raw, offset);
        }
        Ok(())
    }

    /// Makes every earlier shader or transfer write visible to every later shader read or
    /// write, indirect-argument read and transfer.
    pub fn barrier(&mut self) {
        let b = [vk::MemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::SHADER_WRITE | vk::AccessFlags::TRANSFER_WRITE)
            .dst_access_mask(
                vk::AccessFlags::SHADER_READ
                    | vk::AccessFlags::SHADER_WRITE
                    | vk::AccessFlags::INDIRECT_COMMAND_READ
                    | vk::AccessFlags::TRANSFER_READ
                    | vk::AccessFlags::TRANSFER_WRITE,
            )];
        // SAFETY: a barrier on our own command buffer.
        unsafe {
            self.device().cmd_pipeline_barrier(
                self.cmd,
                vk::PipelineStageFlags::COMPUTE_SHADER | vk::PipelineStageFlags::TRANSFER,
                vk::PipelineStageFlags::COMPUTE_SHADER
                    | vk::PipelineStageFlags::DRAW_INDIRECT
                    | vk::PipelineStageFlags::TRANSFER,
                vk::DependencyFlags::empty(),
                &b,
                &[],
                &[],
            );
        }
    }

    /// Fills the whole of `b` with the word `value`.
    pub fn fill(&mut self, b: &Buffer, value: u32) {
        self.check_owner(b);
        // SAFETY: a transfer on a live buffer of this device.
        unsafe {
            self.device()
                .cmd_fill_buffer(self.cmd, b.raw, 0, vk::WHOLE_SIZE, value);
        }
    }

    /// Copies `bytes` bytes from `src` at `src_offset` to `dst` at `dst_offset`.
    ///
    /// # Panics
    /// If a range lies outside its buffer.
    pub fn copy(
        &mut self,
        src: &Buffer,
        src_offset: u64,
        dst: &Buffer,
        dst_offset: u64,
        bytes: u64,
    ) {
        self.check_owner(src);
        self.check_owner(dst);
        assert!(
            src_offset + bytes <= src.size() && dst_offset + bytes <= dst.size(),
            "copy of {bytes} bytes outside a buffer"
        );
        if bytes == 0 {
            return;
        }
        let region = [vk::BufferCopy::default()
            .src_offset(src_offset)
            .dst_offset(dst_offset)
            .size(bytes)];
        // SAFETY: ranges checked above.
        unsafe {
            self.device()
                .cmd_copy_buffer(self.cmd, src.raw, dst.raw, &region);
        }
    }

    fn check_owner(&self, b: &Buffer) {
        assert!(
            std::ptr::eq(Arc::as_ptr(&b.shared), self.sub.shared()),
            "buffer belongs to another Context"
        );
    }

    /// Writes a timestamp once all earlier commands are done: the stage `name` is the time
    /// since the previous mark. At most [`MAX_MARKS`]; later marks are ignored.
    pub fn mark(&mut self, name: &str) {
        if self.marks.len() as u32 >= MAX_MARKS {
            return;
        }
        self.marks.push(name.to_owned());
        if self.sub.query_pool != vk::QueryPool::null() {
            // SAFETY: the query index is below the pool's size.
            unsafe {
                self.device().cmd_write_timestamp(
                    self.cmd,
                    vk::PipelineStageFlags::BOTTOM_OF_PIPE,
                    self.sub.query_pool,
                    self.marks.len() as u32,
                );
            }
        }
    }

    /// Makes the transfers' writes visible to the host, submits, and waits (bounded by the
    /// context's GPU timeout). Returns the wall time and the marks' GPU times.
    pub fn submit(mut self) -> Result<RecordingTimes, VkError> {
        let label = self.labels.join(", ");
        let to_host = [vk::MemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::MEMORY_WRITE)
            .dst_access_mask(vk::AccessFlags::HOST_READ)];
        let start = Instant::now();
        let n = self.marks.len();
        // SAFETY: our command buffer; the fence wait in submit_and_wait bounds the GPU's use of
        // everything recorded.
        let ticks = unsafe {
            self.device().cmd_pipeline_barrier(
                self.cmd,
                vk::PipelineStageFlags::ALL_COMMANDS,
                vk::PipelineStageFlags::HOST,
                vk::DependencyFlags::empty(),
                &to_host,
                &[],
                &[],
            );
            self.sub.submit_and_wait(&label)?;
            let mut ticks = vec![0u64; n + 1];
            if self.sub.query_pool != vk::QueryPool::null() && n > 0 {
                self.device()
                    .get_query_pool_results(
                        self.sub.query_pool,
                        0,
                        &mut ticks,
                        vk::QueryResultFlags::TYPE_64 | vk::QueryResultFlags::WAIT,
                    )
                    .map_err(|r| VkError::from_vk("vkGetQueryPoolResults", r, &label))?;
            }
            ticks
        };
        let wall_ms = start.elapsed().as_secs_f64() * 1e3;
        let sh = self.sub.shared();
        let timed = sh.timestamp_mask != 0;
        let period = sh.features.timestamp_period as f64;
        let mask = sh.timestamp_mask;
        let stages = self
            .marks
            .iter()
            .enumerate()
            .map(|(k, name)| {
                let ms = timed.then(|| {
                    let (a, b) = (ticks[k] & mask, ticks[k + 1] & mask);
                    b.wrapping_sub(a) as f64 * period * 1e-6
                });
                (name.clone(), ms)
            })
            .collect();
        let _ = self.ctx;
        Ok(RecordingTimes { wall_ms, stages })
    }
}

impl Drop for Recording<'_> {
    fn drop(&mut self) {
        let sh = self.sub.shared();
        if self.sub.submitted && !self.sub.completed && sh.is_hung() {
            // The device may still run this work: leak the pools (Submission leaks the rest).
            self.extra_pools.clear();
            return;
        }
        // SAFETY: after the fence (or an idle device on an error path) nothing uses the pools.
        unsafe {
            if self.sub.submitted && !self.sub.completed {
                let _ = sh.device.device_wait_idle();
            }
            for p in self.extra_pools.drain(..) {
                sh.device.destroy_descriptor_pool(p, None);
            }
        }
    }
}
