//! The device state every object holds (`Shared`): instance and device creation, the
//! validation layer, the process-wide lifecycle lock, and the ray-tracing entry points.

use std::mem::ManuallyDrop;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;

use ash::vk;
use gpu_allocator::vulkan::{Allocator, AllocatorCreateDesc};
use tracing::{info, warn};

use crate::features::{probe, Features, Probe, MIN_API};
use crate::select::{select_device, AdapterInfo, DeviceRequest, DeviceSelection};
use crate::{ContextOptions, VkError};

/// Ray-tracing properties read at device creation.
#[derive(Clone, Copy, Debug)]
pub(crate) struct RtProps {
    pub handle_size: u32,
    pub handle_alignment: u32,
    pub base_alignment: u32,
    #[allow(dead_code)] // read for reports; the pipeline needs depth 1 only
    pub max_recursion: u32,
    pub scratch_alignment: u32,
    pub max_dispatch: u32,
}

/// Extension entry points plus properties.
pub(crate) struct RtFns {
    pub props: RtProps,
    /// `VK_KHR_ray_query` enabled too (compute pipelines may bind the TLAS).
    pub ray_query: bool,
    pub accel: ash::khr::acceleration_structure::Device,
    pub pipeline: ash::khr::ray_tracing_pipeline::Device,
}

/// State shared by the context and every object made from it; destroyed last.
pub(crate) struct Shared {
    pub(crate) _entry: ash::Entry,
    /// Validation-layer message sink, when validation was asked for.
    pub(crate) messenger: Option<Messenger>,
    pub(crate) instance: ash::Instance,
    pub(crate) physical: vk::PhysicalDevice,
    pub(crate) device: ash::Device,
    pub(crate) queue_family: u32,
    /// The queue; the mutex also serialises submissions.
    pub(crate) queue: Mutex<vk::Queue>,
    pub(crate) allocator: ManuallyDrop<Mutex<Allocator>>,
    pub(crate) last_dispatch: Mutex<String>,
    /// How long a submission may run before it is reported as hung, in ns
    /// ([`crate::Context::set_gpu_timeout`]).
    pub(crate) gpu_timeout_ns: AtomicU64,
    /// A submission timed out: the device may still be executing it, so nothing may be
    /// destroyed or waited for any more (objects are leaked instead of hanging the process).
    pub(crate) hung: AtomicBool,
    pub(crate) timestamp_mask: u64,
    /// Queue submissions made so far (every one-shot call and every [`crate::Recording`]).
    pub(crate) submissions: AtomicU64,
    pub(crate) features: Features,
    pub(crate) selection: DeviceSelection,
    /// Ray-tracing entry points and properties, when enabled.
    pub(crate) rt: Option<RtFns>,
}

impl Drop for Shared {
    fn drop(&mut self) {
        // SAFETY: every Buffer/Pipeline holds an Arc<Shared>, so none is alive any more; after
        // wait-idle nothing is executing. The allocator must go before the device.
        if self.is_hung() {
            tracing::error!(
                "Vulkan device {:?} timed out earlier; leaking the device instead of waiting on it",
                self.features.device_name
            );
            return;
        }
        let _serial = LIFECYCLE.lock().unwrap_or_else(|e| e.into_inner());
        unsafe {
            let _ = self.device.device_wait_idle();
            ManuallyDrop::drop(&mut self.allocator);
            self.device.destroy_device(None);
            if let Some((du, m)) = self.messenger.take() {
                du.destroy_debug_utils_messenger(m, None);
            }
            self.instance.destroy_instance(None);
        }
    }
}

pub(crate) fn vkerr(call: &'static str) -> impl Fn(vk::Result) -> VkError {
    move |r| VkError::from_vk(call, r, "")
}

/// A pipeline-construction error for entry point `entry`.
pub(crate) fn pipeline_error(entry: &str, reason: String) -> VkError {
    VkError::Pipeline {
        entry: entry.to_owned(),
        reason,
    }
}

/// One descriptor binding of `count` descriptors of type `ty`, visible to `stages`.
pub(crate) fn binding(
    i: u32,
    ty: vk::DescriptorType,
    count: u32,
    stages: vk::ShaderStageFlags,
) -> vk::DescriptorSetLayoutBinding<'static> {
    vk::DescriptorSetLayoutBinding::default()
        .binding(i)
        .descriptor_type(ty)
        .descriptor_count(count)
        .stage_flags(stages)
}

/// What every pipeline (compute, ray query, ray tracing) is built from: a descriptor-set layout,
/// a pipeline layout with the push-constant range, and the shader module. Made by
/// [`Shared::pipeline_base`]; the caller creates the pipeline, then destroys the module and, on
/// its own error paths, the layouts ([`PipelineBase::destroy_layouts`]); on success the layouts
/// move into the pipeline object.
pub(crate) struct PipelineBase {
    pub set_layout: vk::DescriptorSetLayout,
    pub layout: vk::PipelineLayout,
    pub module: vk::ShaderModule,
}

impl PipelineBase {
    /// # Safety
    /// `d` is the device that made `self`; no pipeline built on the layouts outlives this.
    pub unsafe fn destroy_layouts(&self, d: &ash::Device) {
        d.destroy_pipeline_layout(self.layout, None);
        d.destroy_descriptor_set_layout(self.set_layout, None);
    }
}

impl Shared {
    /// A submission timed out (see `hung`): objects are leaked from now on.
    pub(crate) fn is_hung(&self) -> bool {
        self.hung.load(Ordering::SeqCst)
    }

    /// Checks the push-constant size against the device's limit (a multiple of 4 is required).
    pub(crate) fn check_push_constants(&self, entry: &str, bytes: u32) -> Result<(), VkError> {
        let max = self.features.max_push_constants_size;
        if bytes % 4 != 0 || bytes > max {
            return Err(pipeline_error(
                entry,
                format!("push-constant size {bytes} is not a multiple of 4 of at most {max}"),
            ));
        }
        Ok(())
    }

    /// Creates the set layout over `bindings`, the pipeline layout (push constants visible to
    /// `stages`) and the shader module from `spirv`; on any failure destroys what it made.
    ///
    /// # Safety
    /// The returned objects belong to `self.device`; see [`PipelineBase`] for who destroys them.
    pub(crate) unsafe fn pipeline_base(
        &self,
        entry: &str,
        bindings: &[vk::DescriptorSetLayoutBinding],
        stages: vk::ShaderStageFlags,
        push_constant_bytes: u32,
        spirv: &[u32],
    ) -> Result<PipelineBase, VkError> {
        let d = &self.device;
        let set_layout = d
            .create_descriptor_set_layout(
                &vk::DescriptorSetLayoutCreateInfo::default().bindings(bindings),
                None,
            )
            .map_err(vkerr("vkCreateDescriptorSetLayout"))?;
        let ranges = [vk::PushConstantRange::default()
            .stage_flags(stages)
            .size(push_constant_bytes)];
        let set_layouts = [set_layout];
        let mut lci = vk::PipelineLayoutCreateInfo::default().set_layouts(&set_layouts);
        if push_constant_bytes > 0 {
            lci = lci.push_constant_ranges(&ranges);
        }
        let layout = match d.create_pipeline_layout(&lci, None) {
            Ok(l) => l,
            Err(r) => {
                d.destroy_descriptor_set_layout(set_layout, None);
                return Err(VkError::from_vk("vkCreatePipelineLayout", r, ""));
            }
        };
        match d.create_shader_module(&vk::ShaderModuleCreateInfo::default().code(spirv), None) {
            Ok(module) => Ok(PipelineBase {
                set_layout,
                layout,
                module,
            }),
            Err(r) => {
                d.destroy_pipeline_layout(layout, None);
                d.destroy_descriptor_set_layout(set_layout, None);
                Err(pipeline_error(
                    entry,
                    format!("vkCreateShaderModule: {r:?}"),
                ))
            }
        }
    }
}

type Messenger = (ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT);

static VALIDATION_ERRORS: AtomicU64 = AtomicU64::new(0);

/// Validation-layer errors reported in this process so far (0 unless a context was made with
/// [`ContextOptions::validation`]). Tests assert it stays 0.
pub fn validation_error_count() -> u64 {
    VALIDATION_ERRORS.load(Ordering::Relaxed)
}

unsafe extern "system" fn debug_callback(
    severity: vk::DebugUtilsMessageSeverityFlagsEXT,
    _types: vk::DebugUtilsMessageTypeFlagsEXT,
    data: *const vk::DebugUtilsMessengerCallbackDataEXT<'_>,
    _user: *mut std::ffi::c_void,
) -> vk::Bool32 {
    // SAFETY: the layer passes a valid callback-data struct for the duration of the call.
    let msg = unsafe { data.as_ref() }
        .and_then(|d| unsafe { d.message_as_c_str() })
        .map(|c| c.to_string_lossy().into_owned())
        .unwrap_or_default();
    if severity.contains(vk::DebugUtilsMessageSeverityFlagsEXT::ERROR) {
        VALIDATION_ERRORS.fetch_add(1, Ordering::Relaxed);
        tracing::error!("vulkan validation: {msg}");
        eprintln!("vulkan validation error: {msg}");
    } else {
        warn!("vulkan validation: {msg}");
    }
    vk::FALSE
}

/// Serialises instance/device creation and destruction and pipeline compilation (compute and
/// ray tracing) process-wide. With one context per thread created and dropped concurrently
/// (the render tests with `--test-threads=4`), the NVIDIA 580 driver on an H100 segfaulted;
/// and with device creation serialised alone, one thread's `vkCreateDevice` and another's
/// `vkCreateRayTracingPipelinesKHR` deadlocked inside the driver (eu-stack, session 5: both
/// blocked on driver mutexes, 0 % CPU and GPU). lavapipe did neither. A process renders with
/// one context and builds its pipelines once, so this costs nothing measurable; work on
/// existing contexts (submissions) is not serialised.
pub(crate) static LIFECYCLE: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The system loader, opened once and kept for the life of the process (no `dlclose` of
/// `libvulkan` — and with it the driver's libraries — while another thread may use them).
static SYSTEM_ENTRY: std::sync::OnceLock<ash::Entry> = std::sync::OnceLock::new();

/// Opens the Vulkan loader: the system's `libvulkan.so.1` (once per process), or `path` (tests).
fn load_entry(path: Option<&std::path::Path>) -> Result<ash::Entry, VkError> {
    if path.is_none() {
        if let Some(e) = SYSTEM_ENTRY.get() {
            return Ok(e.clone());
        }
        let _serial = LIFECYCLE.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(e) = SYSTEM_ENTRY.get() {
            return Ok(e.clone());
        }
        let e = load_entry_uncached(None)?;
        return Ok(SYSTEM_ENTRY.get_or_init(|| e).clone());
    }
    load_entry_uncached(path)
}

fn load_entry_uncached(path: Option<&std::path::Path>) -> Result<ash::Entry, VkError> {
    // SAFETY: loading the loader runs its initialisers; libvulkan is designed for that.
    let entry = unsafe {
        match path {
            None => ash::Entry::load(),
            Some(p) => ash::Entry::load_from(p),
        }
    };
    entry.map_err(|e| VkError::LoaderMissing {
        reason: e.to_string(),
    })
}

impl Shared {
    /// Loads Vulkan, creates the instance (with the validation layer if `options` asks for it),
    /// picks a device ([`select_device`]; `options.device` overrides `request`) and creates it
    /// with one compute queue.
    pub(crate) fn open(
        request: &DeviceRequest,
        options: &ContextOptions,
    ) -> Result<Shared, VkError> {
        let entry = load_entry(None)?;
        let _serial = LIFECYCLE.lock().unwrap_or_else(|e| e.into_inner());
        // SAFETY: all handles below are created here and destroyed in `Shared::drop` (or on the
        // error paths) in reverse order; no handle escapes before `Shared` owns it.
        unsafe { Self::create(entry, request, options) }
    }

    unsafe fn create(
        entry: ash::Entry,
        request: &DeviceRequest,
        options: &ContextOptions,
    ) -> Result<Shared, VkError> {
        let app = vk::ApplicationInfo::default()
            .application_name(c"shellmarch")
            .engine_name(c"shellmarch-vk")
            .api_version(MIN_API);
        let mut layers: Vec<*const std::ffi::c_char> = Vec::new();
        let validation = c"VK_LAYER_KHRONOS_validation";
        if options.validation {
            let available = entry
                .enumerate_instance_layer_properties()
                .unwrap_or_default();
            if available
                .iter()
                .any(|l| l.layer_name_as_c_str() == Ok(validation))
            {
                layers.push(validation.as_ptr());
                info!("shellmarch-vk: VK_LAYER_KHRONOS_validation enabled");
            } else {
                return Err(VkError::ValidationLayerMissing);
            }
        }
        let extensions = [ash::ext::debug_utils::NAME.as_ptr()];
        let ext_count = if layers.is_empty() { 0 } else { 1 };
        let ici = vk::InstanceCreateInfo::default()
            .application_info(&app)
            .enabled_layer_names(&layers)
            .enabled_extension_names(&extensions[..ext_count]);
        let instance = entry.create_instance(&ici, None).map_err(|r| match r {
            vk::Result::ERROR_INCOMPATIBLE_DRIVER => VkError::NoDevice {
                detail: "the loader found no driver (VK_ERROR_INCOMPATIBLE_DRIVER)".into(),
            },
            r => VkError::from_vk("vkCreateInstance", r, ""),
        })?;
        let mut messenger = None;
        if ext_count == 1 {
            let du = ash::ext::debug_utils::Instance::new(&entry, &instance);
            let info = vk::DebugUtilsMessengerCreateInfoEXT::default()
                .message_severity(
                    vk::DebugUtilsMessageSeverityFlagsEXT::ERROR
                        | vk::DebugUtilsMessageSeverityFlagsEXT::WARNING,
                )
                .message_type(
                    vk::DebugUtilsMessageTypeFlagsEXT::VALIDATION
                        | vk::DebugUtilsMessageTypeFlagsEXT::PERFORMANCE,
                )
                .pfn_user_callback(Some(debug_callback));
            match du.create_debug_utils_messenger(&info, None) {
                Ok(m) => messenger = Some((du, m)),
                Err(r) => warn!("vkCreateDebugUtilsMessengerEXT failed: {r:?}"),
            }
        }
        // `entry` stays alive past the destroy below: dropping it unloads libvulkan.
        let result = Self::create_device(
            entry.clone(),
            instance.clone(),
            request,
            options,
            &mut messenger,
        );
        if result.is_err() {
            if let Some((du, m)) = messenger {
                du.destroy_debug_utils_messenger(m, None);
            }
            instance.destroy_instance(None);
        }
        result
    }

    unsafe fn create_device(
        entry: ash::Entry,
        instance: ash::Instance,
        request: &DeviceRequest,
        options: &ContextOptions,
        messenger: &mut Option<Messenger>,
    ) -> Result<Shared, VkError> {
        let pds = instance
            .enumerate_physical_devices()
            .map_err(vkerr("vkEnumeratePhysicalDevices"))?;
        let probes: Vec<Probe> = pds
            .iter()
            .enumerate()
            .map(|(i, &pd)| probe(&instance, pd, i))
            .collect();
        let adapters: Vec<AdapterInfo> = probes.iter().map(|p| p.info.clone()).collect();
        let selection = select_device(&adapters, request, options.device.as_deref())?;
        let p = &probes[selection.chosen];
        let pd = pds[selection.chosen];
        info!(
            device = %p.info.name,
            driver = %p.features.driver_info,
            reason = %selection.reason,
            "shellmarch-vk: chose Vulkan device #{} of {}",
            p.info.index,
            adapters.len()
        );
        info!(features = ?p.features, "shellmarch-vk: feature probe");
        let (queue_family, ts_bits) = p.queue_family.expect("usable implies a compute queue");

        let priorities = [1.0f32];
        let qci = [vk::DeviceQueueCreateInfo::default()
            .queue_family_index(queue_family)
            .queue_priorities(&priorities)];
        // Ray tracing (acceleration structures + RT pipelines) only where the device has all of
        // it; `geometryShader` because naga declares `Geometry` with `primitive_index`.
        let rt = p.ray_tracing;
        let f10 = vk::PhysicalDeviceFeatures::default()
            .geometry_shader(rt && p.f10.geometry_shader == vk::TRUE)
            .shader_int64(p.f10.shader_int64 == vk::TRUE)
            .shader_float64(p.f10.shader_float64 == vk::TRUE)
            .shader_storage_buffer_array_dynamic_indexing(
                p.f10.shader_storage_buffer_array_dynamic_indexing == vk::TRUE,
            );
        let mut f12 = vk::PhysicalDeviceVulkan12Features::default()
            .shader_buffer_int64_atomics(p.features.atomic_int64)
            .shader_storage_buffer_array_non_uniform_indexing(p.non_uniform)
            .runtime_descriptor_array(p.runtime_array)
            .buffer_device_address(rt);
        let mut f_as = vk::PhysicalDeviceAccelerationStructureFeaturesKHR::default()
            .acceleration_structure(true);
        let mut f_rt =
            vk::PhysicalDeviceRayTracingPipelineFeaturesKHR::default().ray_tracing_pipeline(true);
        // Ray queries (compute shaders over the same acceleration structures) where the device
        // also has `VK_KHR_ray_query` with its `rayQuery` feature (lavapipe yes, H100 no).
        let rq = rt && p.ray_query;
        let mut f_rq = vk::PhysicalDeviceRayQueryFeaturesKHR::default().ray_query(true);
        let mut rt_exts = vec![
            ash::khr::acceleration_structure::NAME.as_ptr(),
            ash::khr::ray_tracing_pipeline::NAME.as_ptr(),
            ash::khr::deferred_host_operations::NAME.as_ptr(),
        ];
        if rq {
            rt_exts.push(ash::khr::ray_query::NAME.as_ptr());
        }
        let mut dci = vk::DeviceCreateInfo::default()
            .queue_create_infos(&qci)
            .enabled_features(&f10)
            .push_next(&mut f12);
        if rt {
            dci = dci
                .enabled_extension_names(&rt_exts)
                .push_next(&mut f_as)
                .push_next(&mut f_rt);
            if rq {
                dci = dci.push_next(&mut f_rq);
            }
            info!(
                ray_query = rq,
                "shellmarch-vk: ray tracing enabled (acceleration structures, RT pipelines, buffer device address)"
            );
        }
        let device = instance
            .create_device(pd, &dci, None)
            .map_err(vkerr("vkCreateDevice"))?;
        let allocator = Allocator::new(&AllocatorCreateDesc {
            instance: instance.clone(),
            device: device.clone(),
            physical_device: pd,
            debug_settings: Default::default(),
            buffer_device_address: rt,
            allocation_sizes: Default::default(),
        });
        let allocator = match allocator {
            Ok(a) => a,
            Err(e) => {
                device.destroy_device(None);
                return Err(VkError::OutOfMemory {
                    what: "allocator".into(),
                    bytes: 0,
                    reason: e.to_string(),
                });
            }
        };
        let queue = device.get_device_queue(queue_family, 0);
        let timestamp_mask = match ts_bits {
            0 => 0,
            64.. => u64::MAX,
            b => (1u64 << b) - 1,
        };
        let rt_props = if rt {
            let mut rtp = vk::PhysicalDeviceRayTracingPipelinePropertiesKHR::default();
            let mut asp = vk::PhysicalDeviceAccelerationStructurePropertiesKHR::default();
            let mut p2 = vk::PhysicalDeviceProperties2::default()
                .push_next(&mut rtp)
                .push_next(&mut asp);
            instance.get_physical_device_properties2(pd, &mut p2);
            Some(RtProps {
                handle_size: rtp.shader_group_handle_size,
                handle_alignment: rtp.shader_group_handle_alignment,
                base_alignment: rtp.shader_group_base_alignment,
                max_recursion: rtp.max_ray_recursion_depth,
                scratch_alignment: asp.min_acceleration_structure_scratch_offset_alignment,
                max_dispatch: rtp.max_ray_dispatch_invocation_count,
            })
        } else {
            None
        };
        Ok(Shared {
            rt: rt_props.map(|props| RtFns {
                props,
                ray_query: rq,
                accel: ash::khr::acceleration_structure::Device::new(&instance, &device),
                pipeline: ash::khr::ray_tracing_pipeline::Device::new(&instance, &device),
            }),
            _entry: entry,
            messenger: messenger.take(),
            instance,
            physical: pd,
            device,
            queue_family,
            queue: Mutex::new(queue),
            allocator: ManuallyDrop::new(Mutex::new(allocator)),
            last_dispatch: Mutex::new(String::new()),
            gpu_timeout_ns: AtomicU64::new(options.gpu_timeout_ns()),
            hung: AtomicBool::new(false),
            timestamp_mask,
            submissions: AtomicU64::new(0),
            features: p.features.clone(),
            selection,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_loader_is_a_typed_error() {
        let e = load_entry(Some(std::path::Path::new("/nonexistent/libvulkan.so.1")))
            .err()
            .unwrap();
        assert!(matches!(e, VkError::LoaderMissing { .. }));
        assert!(e.to_string().contains("Vulkan loader not found"), "{e}");
    }
}
