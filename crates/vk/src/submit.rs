//! One queue submission: its command buffer, fence and pools, waited for with a timeout.

use std::sync::atomic::Ordering;
use std::time::Instant;

use ash::vk;

use crate::device::{vkerr, Shared};
use crate::VkError;

/// The per-submission objects: a command pool with one buffer, a fence, and optional
/// descriptor and query pools. Dropped after the fence has signalled (or on an error path,
/// after the device is idle), so nothing in use is destroyed.
pub(crate) struct Submission<'a> {
    sh: &'a Shared,
    pool: vk::CommandPool,
    cmd: vk::CommandBuffer,
    fence: vk::Fence,
    pub(crate) descriptor_pool: vk::DescriptorPool,
    pub(crate) query_pool: vk::QueryPool,
    pub(crate) submitted: bool,
    pub(crate) completed: bool,
}

impl<'a> Submission<'a> {
    pub(crate) unsafe fn new(sh: &'a Shared) -> Result<Self, VkError> {
        let d = &sh.device;
        let pool = d
            .create_command_pool(
                &vk::CommandPoolCreateInfo::default()
                    .queue_family_index(sh.queue_family)
                    .flags(vk::CommandPoolCreateFlags::TRANSIENT),
                None,
            )
            .map_err(vkerr("vkCreateCommandPool"))?;
        let mut s = Submission {
            sh,
            pool,
            cmd: vk::CommandBuffer::null(),
            fence: vk::Fence::null(),
            descriptor_pool: vk::DescriptorPool::null(),
            query_pool: vk::QueryPool::null(),
            submitted: false,
            completed: false,
        };
        s.cmd = d
            .allocate_command_buffers(
                &vk::CommandBufferAllocateInfo::default()
                    .command_pool(pool)
                    .level(vk::CommandBufferLevel::PRIMARY)
                    .command_buffer_count(1),
            )
            .map_err(vkerr("vkAllocateCommandBuffers"))?[0];
        s.fence = d
            .create_fence(&vk::FenceCreateInfo::default(), None)
            .map_err(vkerr("vkCreateFence"))?;
        Ok(s)
    }

    pub(crate) unsafe fn begin(&mut self) -> Result<vk::CommandBuffer, VkError> {
        let d = &self.sh.device;
        d.begin_command_buffer(
            self.cmd,
            &vk::CommandBufferBeginInfo::default()
                .flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT),
        )
        .map_err(vkerr("vkBeginCommandBuffer"))?;
        // Earlier submissions' writes (shader or transfer) become visible to this one.
        let barrier = [vk::MemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::MEMORY_WRITE)
            .dst_access_mask(vk::AccessFlags::MEMORY_READ | vk::AccessFlags::MEMORY_WRITE)];
        d.cmd_pipeline_barrier(
            self.cmd,
            vk::PipelineStageFlags::ALL_COMMANDS,
            vk::PipelineStageFlags::ALL_COMMANDS,
            vk::DependencyFlags::empty(),
            &barrier,
            &[],
            &[],
        );
        Ok(self.cmd)
    }

    /// Submits, waits, and reads `n` pairs of timestamps (queries 2k and 2k + 1 around command
    /// k) when `timestamps`: returns the wall time of the submission in ms and each command's
    /// GPU time in ms (None without timestamps).
    pub(crate) unsafe fn submit_and_time(
        &mut self,
        label: &str,
        n: usize,
        timestamps: bool,
    ) -> Result<(f64, Vec<Option<f64>>), VkError> {
        let start = Instant::now();
        self.submit_and_wait(label)?;
        let submit_ms = start.elapsed().as_secs_f64() * 1e3;
        let mut ticks = vec![0u64; 2 * n];
        if timestamps {
            self.sh
                .device
                .get_query_pool_results(
                    self.query_pool,
                    0,
                    &mut ticks,
                    vk::QueryResultFlags::TYPE_64 | vk::QueryResultFlags::WAIT,
                )
                .map_err(|r| VkError::from_vk("vkGetQueryPoolResults", r, label))?;
        }
        let period = self.sh.features.timestamp_period as f64;
        let mask = self.sh.timestamp_mask;
        let gpu_ms = (0..n)
            .map(|k| {
                timestamps.then(|| {
                    let (t0, t1) = (ticks[2 * k] & mask, ticks[2 * k + 1] & mask);
                    t1.wrapping_sub(t0) as f64 * period * 1e-6
                })
            })
            .collect();
        Ok((submit_ms, gpu_ms))
    }

    pub(crate) fn shared(&self) -> &'a Shared {
        self.sh
    }

    pub(crate) unsafe fn submit_and_wait(&mut self, label: &str) -> Result<(), VkError> {
        let d = &self.sh.device;
        d.end_command_buffer(self.cmd)
            .map_err(|r| VkError::from_vk("vkEndCommandBuffer", r, label))?;
        let cmds = [self.cmd];
        let submit = [vk::SubmitInfo::default().command_buffers(&cmds)];
        let timeout_ns = self.sh.gpu_timeout_ns.load(Ordering::Relaxed);
        {
            let queue = self.sh.queue.lock().unwrap();
            if self.sh.is_hung() {
                return Err(VkError::Timeout {
                    label: format!("{label} (refused: an earlier submission timed out)"),
                    seconds: timeout_ns as f64 * 1e-9,
                });
            }
            *self.sh.last_dispatch.lock().unwrap() = label.to_owned();
            self.sh.submissions.fetch_add(1, Ordering::Relaxed);
            d.queue_submit(*queue, &submit, self.fence)
                .map_err(|r| VkError::from_vk("vkQueueSubmit", r, label))?;
            self.submitted = true;
        }
        // Bounded: a hung device or driver becomes an error naming the work, never a process
        // that waits forever at 0 % CPU.
        match d.wait_for_fences(&[self.fence], true, timeout_ns) {
            Ok(()) => {}
            Err(vk::Result::TIMEOUT) => {
                self.sh.hung.store(true, Ordering::SeqCst);
                tracing::error!(
                    "GPU work {label:?} did not finish within {:.3} s; the context is now unusable",
                    timeout_ns as f64 * 1e-9
                );
                return Err(VkError::Timeout {
                    label: label.to_owned(),
                    seconds: timeout_ns as f64 * 1e-9,
                });
            }
            Err(r) => return Err(VkError::from_vk("vkWaitForFences", r, label)),
        }
        self.completed = true;
        Ok(())
    }
}

impl Drop for Submission<'_> {
    fn drop(&mut self) {
        let d = &self.sh.device;
        if self.submitted && !self.completed && self.sh.is_hung() {
            // The device may still run this work: leak its pool and fence rather than wait
            // (forever) or free what it uses.
            return;
        }
        // SAFETY: if the work was submitted but not seen complete, wait for the device (it
        // returns at once when lost) before destroying what it may still use.
        unsafe {
            if self.submitted && !self.completed {
                let _ = d.device_wait_idle();
            }
            d.destroy_fence(self.fence, None);
            d.destroy_command_pool(self.pool, None);
            if self.descriptor_pool != vk::DescriptorPool::null() {
                d.destroy_descriptor_pool(self.descriptor_pool, None);
            }
            if self.query_pool != vk::QueryPool::null() {
                d.destroy_query_pool(self.query_pool, None);
            }
        }
    }
}
