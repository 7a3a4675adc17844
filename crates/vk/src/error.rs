//! The crate's one error type.

use ash::vk;

/// Everything that can go wrong talking to Vulkan. Misuse of the API (wrong number of buffers,
/// a buffer from another context, a malformed CSR input) is reported as `InvalidDispatch` or
/// panics where documented; driver failures carry the call that failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum VkError {
    /// The Vulkan loader (`libvulkan.so.1`) could not be loaded at run time.
    #[error(
        "Vulkan loader not found ({reason}); install the loader (Debian: libvulkan1) or put it \
         on LD_LIBRARY_PATH"
    )]
    LoaderMissing {
        /// What the dynamic loader said.
        reason: String,
    },
    /// The loader works but reports no usable physical device (no driver/ICD, or none with a
    /// compute queue and Vulkan 1.2).
    #[error("no usable Vulkan device found ({detail})")]
    NoDevice {
        /// Which devices were seen and why they were rejected.
        detail: String,
    },
    /// Devices exist, but none matches the request or the `SHELLMARCH_DEVICE` override.
    #[error("no Vulkan device matches {request}; available: {available}")]
    NoMatchingDevice {
        /// The request, in words.
        request: String,
        /// The devices that exist.
        available: String,
    },
    /// A Vulkan call returned an error.
    #[error("{call} failed: {result}")]
    Call {
        /// The Vulkan entry point.
        call: &'static str,
        /// The `VkResult`, as its name.
        result: String,
    },
    /// The device was lost (driver reset, hang, fault).
    #[error("Vulkan device lost; last dispatch submitted: {last_dispatch:?}")]
    DeviceLost {
        /// Label(s) of the last submission, as passed to `dispatch`.
        last_dispatch: String,
    },
    /// Submitted work did not finish within the context's GPU timeout (`SHELLMARCH_GPU_TIMEOUT_S`,
    /// [`crate::Context::set_gpu_timeout`]): a hung device or driver. The context is left
    /// unusable; its objects are leaked rather than waited for.
    #[error(
        "GPU work {label:?} did not finish within {seconds} s (SHELLMARCH_GPU_TIMEOUT_S); the \
         device or driver may be hung"
    )]
    Timeout {
        /// The submission's label(s).
        label: String,
        /// The timeout that passed.
        seconds: f64,
    },
    /// Out of host or device memory.
    #[error("out of memory allocating {bytes} bytes for {what}: {reason}")]
    OutOfMemory {
        /// What the memory was for.
        what: String,
        /// Requested size.
        bytes: u64,
        /// Allocator or driver message.
        reason: String,
    },
    /// A dispatch was rejected on the host before anything was submitted.
    #[error("dispatch {label:?} rejected: {reason}")]
    InvalidDispatch {
        /// The dispatch's label.
        label: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A buffer is larger than one storage-buffer binding may be (`maxStorageBufferRange`).
    #[error(
        "dispatch {label:?}: binding {binding} (buffer {buffer:?}) is {bytes} bytes, more than \
         maxStorageBufferRange ({limit}); split it with BigBuffer or bind it in ranges"
    )]
    BindingTooLarge {
        /// The dispatch's label.
        label: String,
        /// Position of the buffer in the dispatch's buffer list.
        binding: usize,
        /// The buffer's name.
        buffer: String,
        /// The buffer's size.
        bytes: u64,
        /// The device limit.
        limit: u64,
    },
    /// A buffer larger than the device allows one allocation to be.
    #[error(
        "buffer {name:?} of {bytes} bytes is larger than the device's {limit_name} ({limit} \
         bytes); split it (BigBuffer) or use smaller pieces"
    )]
    BufferTooLarge {
        /// The buffer's name.
        name: String,
        /// Requested size.
        bytes: u64,
        /// The Vulkan limit exceeded.
        limit_name: &'static str,
        /// Its value.
        limit: u64,
    },
    /// The driver rejected a shader module or pipeline.
    #[error("creating pipeline {entry:?}: {reason}")]
    Pipeline {
        /// Entry point name.
        entry: String,
        /// Driver message or result.
        reason: String,
    },
    /// A device option (an environment variable, see [`crate::ContextOptions::from_env`]) has a
    /// value that does not parse.
    #[error("{name}={value:?}: {reason}")]
    BadOption {
        /// The variable.
        name: &'static str,
        /// Its value.
        value: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The validation layer was asked for ([`crate::ContextOptions::validation`],
    /// `SHELLMARCH_VALIDATION=1`) but is not installed.
    #[error(
        "SHELLMARCH_VALIDATION=1 but VK_LAYER_KHRONOS_validation is not installed (Debian: \
         vulkan-validationlayers)"
    )]
    ValidationLayerMissing,
    /// The device (or this context) lacks what the call needs, e.g. ray tracing.
    #[error("unsupported: {what}")]
    Unsupported {
        /// What is missing.
        what: String,
    },
}

impl VkError {
    /// Maps a failed Vulkan call, naming the last dispatch if the device was lost.
    pub(crate) fn from_vk(call: &'static str, result: vk::Result, last_dispatch: &str) -> Self {
        match result {
            vk::Result::ERROR_DEVICE_LOST => VkError::DeviceLost {
                last_dispatch: last_dispatch.to_owned(),
            },
            vk::Result::ERROR_OUT_OF_DEVICE_MEMORY | vk::Result::ERROR_OUT_OF_HOST_MEMORY => {
                VkError::OutOfMemory {
                    what: call.to_owned(),
                    bytes: 0,
                    reason: format!("{result:?}"),
                }
            }
            _ => VkError::Call {
                call,
                result: format!("{result:?}"),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_lost_names_last_dispatch() {
        let e = VkError::from_vk("vkWaitForFences", vk::Result::ERROR_DEVICE_LOST, "march");
        assert!(matches!(&e, VkError::DeviceLost { last_dispatch } if last_dispatch == "march"));
        assert!(e.to_string().contains("\"march\""));
        let e = VkError::from_vk(
            "vkQueueSubmit",
            vk::Result::ERROR_INITIALIZATION_FAILED,
            "x",
        );
        assert!(e.to_string().contains("vkQueueSubmit"));
    }
}
