//! Storage and staging buffers, uploads and downloads.

use std::sync::Arc;

use ash::vk;
use gpu_allocator::vulkan::{Allocation, AllocationCreateDesc, AllocationScheme};
use gpu_allocator::MemoryLocation;

use crate::device::{vkerr, Shared};
use crate::{Context, VkError};

/// A storage buffer on one device. Freed on drop.
pub struct Buffer {
    pub(crate) shared: Arc<Shared>,
    pub(crate) raw: vk::Buffer,
    pub(crate) allocation: Option<Allocation>,
    pub(crate) bytes: u64,
    /// What it is for, as its creator named it (in limit and allocation errors).
    pub(crate) name: String,
}

impl Context {
    /// A buffer of `bytes` bytes named `name`; one past the device's `maxMemoryAllocationSize`
    /// is [`VkError::BufferTooLarge`] before anything is created.
    pub(crate) fn buffer(
        &self,
        bytes: u64,
        location: MemoryLocation,
        usage: vk::BufferUsageFlags,
        name: &str,
    ) -> Result<Buffer, VkError> {
        let sh = &self.shared;
        // Zero-sized buffers are not allowed; round up to whole words.
        let size = bytes.max(4).next_multiple_of(4);
        let max_alloc = sh.features.max_memory_allocation_size;
        if max_alloc > 0 && size > max_alloc {
            return Err(VkError::BufferTooLarge {
                name: name.to_owned(),
                bytes,
                limit_name: "maxMemoryAllocationSize",
                limit: max_alloc,
            });
        }
        let info = vk::BufferCreateInfo::default()
            .size(size)
            .usage(usage)
            .sharing_mode(vk::SharingMode::EXCLUSIVE);
        // SAFETY: the buffer is owned by the returned `Buffer`, freed in its drop.
        unsafe {
            let raw = sh
                .device
                .create_buffer(&info, None)
                .map_err(vkerr("vkCreateBuffer"))?;
            let requirements = sh.device.get_buffer_memory_requirements(raw);
            let allocation = sh
                .allocator
                .lock()
                .unwrap()
                .allocate(&AllocationCreateDesc {
                    name,
                    requirements,
                    location,
                    linear: true,
                    allocation_scheme: AllocationScheme::GpuAllocatorManaged,
                });
            let allocation = match allocation {
                Ok(a) => a,
                Err(e) => {
                    sh.device.destroy_buffer(raw, None);
                    return Err(VkError::OutOfMemory {
                        what: name.to_owned(),
                        bytes,
                        reason: e.to_string(),
                    });
                }
            };
            let buffer = Buffer {
                shared: sh.clone(),
                raw,
                allocation: Some(allocation),
                bytes,
                name: name.to_owned(),
            };
            let a = buffer.allocation.as_ref().unwrap();
            sh.device
                .bind_buffer_memory(raw, a.memory(), a.offset())
                .map_err(vkerr("vkBindBufferMemory"))?;
            Ok(buffer)
        }
    }

    fn storage(&self, bytes: u64, name: &str) -> Result<Buffer, VkError> {
        let usage = vk::BufferUsageFlags::STORAGE_BUFFER
            | vk::BufferUsageFlags::TRANSFER_SRC
            | vk::BufferUsageFlags::TRANSFER_DST
            | vk::BufferUsageFlags::INDIRECT_BUFFER;
        self.buffer(bytes, MemoryLocation::GpuOnly, usage, name)
    }

    /// A device-local storage buffer of `bytes` bytes named `name` (in allocation errors),
    /// not initialised: for buffers a [`crate::Recording`] fills before use.
    pub fn alloc_uninit(&self, bytes: u64, name: &str) -> Result<Buffer, VkError> {
        self.storage(bytes, name)
    }

    /// A host-visible, persistently mapped buffer of `bytes` bytes for transfers recorded in a
    /// [`crate::Recording`]: `to_device` for staging uploads (write it with
    /// [`Buffer::write`]), else for downloads (read it with [`Buffer::read`] after the
    /// recording's submission returned).
    pub fn staging_buffer(
        &self,
        bytes: u64,
        to_device: bool,
        name: &str,
    ) -> Result<Buffer, VkError> {
        let (loc, usage) = if to_device {
            (MemoryLocation::CpuToGpu, vk::BufferUsageFlags::TRANSFER_SRC)
        } else {
            (MemoryLocation::GpuToCpu, vk::BufferUsageFlags::TRANSFER_DST)
        };
        self.buffer(bytes, loc, usage, name)
    }

    /// A zero-filled device-local storage buffer of `bytes` bytes.
    pub fn alloc(&self, bytes: u64) -> Result<Buffer, VkError> {
        let b = self.storage(bytes, "alloc")?;
        self.one_shot("alloc (zero fill)", |d, cmd| unsafe {
            d.cmd_fill_buffer(cmd, b.raw, 0, vk::WHOLE_SIZE, 0);
        })?;
        Ok(b)
    }

    /// A device-local storage buffer holding `data`, uploaded through a staging buffer.
    pub fn upload<T: bytemuck::Pod>(&self, data: &[T]) -> Result<Buffer, VkError> {
        self.upload_named(data, "upload")
    }

    /// As [`Context::upload`], the buffer named `name` (in limit and allocation errors).
    pub fn upload_named<T: bytemuck::Pod>(
        &self,
        data: &[T],
        name: &str,
    ) -> Result<Buffer, VkError> {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        let len = bytes.len() as u64;
        let mut staging = self.buffer(
            len,
            MemoryLocation::CpuToGpu,
            vk::BufferUsageFlags::TRANSFER_SRC,
            "upload staging",
        )?;
        let mapped = staging.mapped_mut().expect("CpuToGpu memory is mapped");
        mapped[..bytes.len()].copy_from_slice(bytes);
        mapped[bytes.len()..].fill(0);
        let dst = self.storage(len, name)?;
        let size = dst.size();
        self.one_shot("upload", |d, cmd| unsafe {
            let region = [vk::BufferCopy::default().size(size)];
            d.cmd_copy_buffer(cmd, staging.raw, dst.raw, &region);
        })?;
        Ok(dst)
    }

    /// Copies a buffer back into host memory (`len_bytes / size_of::<T>()` elements).
    pub fn download<T: bytemuck::Pod>(&self, buffer: &Buffer) -> Result<Vec<T>, VkError> {
        self.check_owner(buffer, "download");
        let staging = self.buffer(
            buffer.bytes,
            MemoryLocation::GpuToCpu,
            vk::BufferUsageFlags::TRANSFER_DST,
            "download staging",
        )?;
        let size = buffer.size();
        self.one_shot("download", |d, cmd| unsafe {
            let region = [vk::BufferCopy::default().size(size)];
            d.cmd_copy_buffer(cmd, buffer.raw, staging.raw, &region);
            let to_host = [vk::MemoryBarrier::default()
                .src_access_mask(vk::AccessFlags::TRANSFER_WRITE)
                .dst_access_mask(vk::AccessFlags::HOST_READ)];
            d.cmd_pipeline_barrier(
                cmd,
                vk::PipelineStageFlags::TRANSFER,
                vk::PipelineStageFlags::HOST,
                vk::DependencyFlags::empty(),
                &to_host,
                &[],
                &[],
            );
        })?;
        let n = buffer.bytes as usize / size_of::<T>();
        let mapped = staging.mapped().expect("GpuToCpu memory is mapped");
        let mut out = vec![T::zeroed(); n];
        bytemuck::cast_slice_mut::<T, u8>(&mut out).copy_from_slice(&mapped[..n * size_of::<T>()]);
        Ok(out)
    }

    pub(crate) fn check_owner(&self, buffer: &Buffer, what: &str) {
        assert!(
            Arc::ptr_eq(&buffer.shared, &self.shared),
            "{what}: buffer belongs to another Context"
        );
    }
}

impl Buffer {
    /// Size in bytes as requested.
    pub fn len_bytes(&self) -> u64 {
        self.bytes
    }

    /// The name it was created with.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Size of the Vulkan buffer (rounded up to whole words, at least 4 bytes).
    pub(crate) fn size(&self) -> u64 {
        self.bytes.max(4).next_multiple_of(4)
    }

    fn mapped(&self) -> Option<&[u8]> {
        self.allocation.as_ref()?.mapped_slice()
    }

    /// Writes `data` at the start of a host-visible buffer ([`Context::staging_buffer`]).
    ///
    /// # Panics
    /// If the buffer is not host-visible or smaller than `data`.
    pub fn write<T: bytemuck::Pod>(&mut self, data: &[T]) {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        let m = self
            .mapped_mut()
            .expect("Buffer::write needs a host-visible buffer (Context::staging_buffer)");
        m[..bytes.len()].copy_from_slice(bytes);
    }

    /// Lets `f` write the first `n` elements of a host-visible buffer in place
    /// ([`Context::staging_buffer`]), without an intermediate copy.
    ///
    /// # Panics
    /// If the buffer is not host-visible, smaller than `n` elements, or its mapping is not
    /// aligned for `T`.
    pub fn write_with<T: bytemuck::Pod>(&mut self, n: usize, f: impl FnOnce(&mut [T])) {
        let m = self
            .mapped_mut()
            .expect("Buffer::write_with needs a host-visible buffer (Context::staging_buffer)");
        f(bytemuck::cast_slice_mut(&mut m[..n * size_of::<T>()]));
    }

    /// The first `n` elements of a host-visible buffer ([`Context::staging_buffer`]) in place,
    /// without a copy (read them after the submission that wrote them returned).
    ///
    /// # Panics
    /// If the buffer is not host-visible, smaller than `n` elements, or its mapping is not
    /// aligned for `T`.
    pub fn mapped_as<T: bytemuck::Pod>(&self, n: usize) -> &[T] {
        let m = self
            .mapped()
            .expect("Buffer::mapped_as needs a host-visible buffer (Context::staging_buffer)");
        bytemuck::cast_slice(&m[..n * size_of::<T>()])
    }

    /// Reads the first `n` elements of a host-visible buffer ([`Context::staging_buffer`]).
    ///
    /// # Panics
    /// If the buffer is not host-visible or smaller than `n` elements.
    pub fn read<T: bytemuck::Pod>(&self, n: usize) -> Vec<T> {
        let m = self
            .mapped()
            .expect("Buffer::read needs a host-visible buffer (Context::staging_buffer)");
        let mut out = vec![T::zeroed(); n];
        bytemuck::cast_slice_mut::<T, u8>(&mut out).copy_from_slice(&m[..n * size_of::<T>()]);
        out
    }

    pub(crate) fn mapped_mut(&mut self) -> Option<&mut [u8]> {
        self.allocation.as_mut()?.mapped_slice_mut()
    }

    /// The raw `VkBuffer`.
    ///
    /// # Safety
    /// Do not destroy it or use it after this `Buffer` is dropped.
    pub unsafe fn raw(&self) -> vk::Buffer {
        self.raw
    }
}

impl Drop for Buffer {
    fn drop(&mut self) {
        if self.shared.is_hung() {
            // A timed-out submission may still read or write it: leak it.
            std::mem::forget(self.allocation.take());
            return;
        }
        // SAFETY: every submission that used this buffer waited for its fence before returning.
        unsafe {
            self.shared.device.destroy_buffer(self.raw, None);
        }
        if let Some(a) = self.allocation.take() {
            let _ = self.shared.allocator.lock().unwrap().free(a);
        }
    }
}

impl std::fmt::Debug for Buffer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Buffer")
            .field("name", &self.name)
            .field("bytes", &self.bytes)
            .finish()
    }
}
