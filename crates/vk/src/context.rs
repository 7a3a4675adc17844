//! Instance, device, memory, pipelines and submission.

use std::collections::BTreeMap;
use std::ffi::{CStr, CString};
use std::mem::ManuallyDrop;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use ash::vk;
use gpu_allocator::vulkan::{
    Allocation, AllocationCreateDesc, AllocationScheme, Allocator, AllocatorCreateDesc,
};
use gpu_allocator::MemoryLocation;
use serde::{Deserialize, Serialize};
use tracing::{info, warn};

use crate::select::{select_device, AdapterInfo, DeviceKind, DeviceRequest, DeviceSelection};
use crate::VkError;

/// Oldest Vulkan version accepted (descriptor indexing, driver properties, 64-bit atomics).
const MIN_API: u32 = vk::API_VERSION_1_2;

/// What the chosen device can do; logged at start-up and serialisable into reports.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Features {
    /// `VK_KHR_ray_query` is exposed (lavapipe yes; H100 no).
    pub ray_query: bool,
    /// `VK_KHR_ray_tracing_pipeline` is exposed.
    pub ray_tracing_pipeline: bool,
    /// `VK_KHR_acceleration_structure` is exposed.
    pub acceleration_structure: bool,
    /// `shaderInt64` (enabled when present).
    pub int64: bool,
    /// `shaderFloat64` (enabled when present).
    pub float64: bool,
    /// `shaderBufferInt64Atomics` (enabled when present).
    pub atomic_int64: bool,
    /// Non-uniform indexing of storage-buffer arrays (needed by [`crate::BigBuffer`] gathers).
    pub storage_buffer_array_non_uniform_indexing: bool,
    /// Default subgroup size.
    pub subgroup_size: u32,
    /// `maxStorageBufferRange`: the largest buffer one binding may cover.
    pub max_storage_buffer_range: u64,
    /// `maxMemoryAllocationSize`.
    pub max_memory_allocation_size: u64,
    /// `minStorageBufferOffsetAlignment`: a binding's offset into a buffer is a multiple of it.
    #[serde(default)]
    pub min_storage_buffer_offset_alignment: u64,
    /// `maxComputeWorkGroupInvocations`.
    pub max_compute_workgroup_invocations: u32,
    /// `maxComputeWorkGroupCount`.
    pub max_compute_workgroup_count: [u32; 3],
    /// `maxPushConstantsSize`.
    pub max_push_constants_size: u32,
    /// Nanoseconds per timestamp tick.
    pub timestamp_period: f32,
    /// The compute queue supports timestamps (`timestampValidBits > 0`).
    pub timestamps: bool,
    /// `deviceName`.
    pub device_name: String,
    /// `driverName`.
    pub driver_name: String,
    /// `driverInfo` (e.g. the Mesa version).
    pub driver_info: String,
    /// Device API version, "major.minor.patch".
    pub api_version: String,
    /// Device type.
    pub kind: DeviceKind,
    /// A CPU implementation (lavapipe): timings mean nothing for a GPU.
    pub is_software: bool,
}

/// GPU time of one dispatch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// The dispatch's label.
    pub label: String,
    /// Time between timestamps before and after the dispatch, in ms; `None` when the queue
    /// has no timestamps.
    pub gpu_ms: Option<f64>,
    /// Host time from submission to fence, in ms, for the whole submission this dispatch was in.
    pub submit_ms: f64,
}

impl Timing {
    /// GPU time if measured, else the host-side submission time.
    pub fn ms(&self) -> f64 {
        self.gpu_ms.unwrap_or(self.submit_ms)
    }
}

/// Per-stage timings, name → ms (summed when a name repeats), for a renderer's report.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Timings(pub BTreeMap<String, f64>);

impl Timings {
    /// Adds one dispatch's time under its label.
    pub fn add(&mut self, t: &Timing) {
        *self.0.entry(t.label.clone()).or_insert(0.0) += t.ms();
    }
    /// Sum of all stages.
    pub fn total_ms(&self) -> f64 {
        self.0.values().sum()
    }
}

impl<'a> FromIterator<&'a Timing> for Timings {
    fn from_iter<I: IntoIterator<Item = &'a Timing>>(iter: I) -> Self {
        let mut t = Timings::default();
        iter.into_iter().for_each(|x| t.add(x));
        t
    }
}

/// State shared by the context and every object made from it; destroyed last.
pub(crate) struct Shared {
    _entry: ash::Entry,
    /// Validation-layer message sink, when `SHELLMARCH_VALIDATION=1`.
    messenger: Option<Messenger>,
    instance: ash::Instance,
    physical: vk::PhysicalDevice,
    pub(crate) device: ash::Device,
    queue_family: u32,
    /// The queue; the mutex also serialises submissions.
    queue: Mutex<vk::Queue>,
    pub(crate) allocator: ManuallyDrop<Mutex<Allocator>>,
    last_dispatch: Mutex<String>,
    /// How long a submission may run before it is reported as hung, in ns
    /// ([`Context::set_gpu_timeout`]).
    gpu_timeout_ns: AtomicU64,
    /// A submission timed out: the device may still be executing it, so nothing may be
    /// destroyed or waited for any more (objects are leaked instead of hanging the process).
    hung: AtomicBool,
    pub(crate) timestamp_mask: u64,
    /// Queue submissions made so far (every one-shot call and every [`crate::Recording`]).
    pub(crate) submissions: AtomicU64,
    pub(crate) features: Features,
    selection: DeviceSelection,
    /// Ray-tracing entry points and properties, when enabled.
    pub(crate) rt: Option<crate::rt::RtFns>,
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

/// A Vulkan device with one compute queue. Cheap to share: `Context` is `Send + Sync`;
/// submissions are serialised internally; a clone is another handle on the same device.
#[derive(Clone)]
pub struct Context {
    pub(crate) shared: Arc<Shared>,
}

/// A storage buffer on one device. Freed on drop.
pub struct Buffer {
    pub(crate) shared: Arc<Shared>,
    pub(crate) raw: vk::Buffer,
    allocation: Option<Allocation>,
    bytes: u64,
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

fn version(v: u32) -> String {
    format!(
        "{}.{}.{}",
        vk::api_version_major(v),
        vk::api_version_minor(v),
        vk::api_version_patch(v)
    )
}

fn cstr(bytes: Result<&CStr, std::ffi::FromBytesUntilNulError>) -> String {
    bytes
        .map(|c| c.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn kind_of(t: vk::PhysicalDeviceType) -> DeviceKind {
    match t {
        vk::PhysicalDeviceType::DISCRETE_GPU => DeviceKind::Discrete,
        vk::PhysicalDeviceType::INTEGRATED_GPU => DeviceKind::Integrated,
        vk::PhysicalDeviceType::VIRTUAL_GPU => DeviceKind::Virtual,
        vk::PhysicalDeviceType::CPU => DeviceKind::Cpu,
        _ => DeviceKind::Other,
    }
}

/// Everything read off one physical device.
struct Probe {
    info: AdapterInfo,
    features: Features,
    queue_family: Option<(u32, u32)>, // (family, timestampValidBits)
    f10: vk::PhysicalDeviceFeatures,
    non_uniform: bool,
    runtime_array: bool,
    /// Acceleration structures, ray-tracing pipelines, deferred host operations and buffer
    /// device address are all there (extensions and features): ray tracing can be enabled.
    ray_tracing: bool,
    /// `VK_KHR_ray_query` and its `rayQuery` feature are there too (on top of `ray_tracing`).
    ray_query: bool,
}

/// # Safety
/// `pd` comes from `instance`.
unsafe fn probe(instance: &ash::Instance, pd: vk::PhysicalDevice, index: usize) -> Probe {
    let props = instance.get_physical_device_properties(pd);
    let mut driver = vk::PhysicalDeviceDriverProperties::default();
    let mut subgroup = vk::PhysicalDeviceSubgroupProperties::default();
    let mut maint3 = vk::PhysicalDeviceMaintenance3Properties::default();
    let new_enough = props.api_version >= MIN_API;
    if new_enough {
        let mut p2 = vk::PhysicalDeviceProperties2::default()
            .push_next(&mut driver)
            .push_next(&mut subgroup)
            .push_next(&mut maint3);
        instance.get_physical_device_properties2(pd, &mut p2);
    }
    let exts: Vec<String> = instance
        .enumerate_device_extension_properties(pd)
        .unwrap_or_default()
        .iter()
        .map(|e| cstr(e.extension_name_as_c_str()))
        .collect();
    let has = |n: &CStr| exts.iter().any(|e| e.as_bytes() == n.to_bytes());
    let rt_exts = has(ash::khr::acceleration_structure::NAME)
        && has(ash::khr::ray_tracing_pipeline::NAME)
        && has(ash::khr::deferred_host_operations::NAME);
    let mut f12 = vk::PhysicalDeviceVulkan12Features::default();
    let mut f_as = vk::PhysicalDeviceAccelerationStructureFeaturesKHR::default();
    let mut f_rt = vk::PhysicalDeviceRayTracingPipelineFeaturesKHR::default();
    let mut f_rq = vk::PhysicalDeviceRayQueryFeaturesKHR::default();
    let rq_ext = has(ash::khr::ray_query::NAME);
    let mut f2 = vk::PhysicalDeviceFeatures2::default();
    if new_enough {
        f2 = f2.push_next(&mut f12);
        if rt_exts {
            f2 = f2.push_next(&mut f_as).push_next(&mut f_rt);
            if rq_ext {
                f2 = f2.push_next(&mut f_rq);
            }
        }
        instance.get_physical_device_features2(pd, &mut f2);
    }
    let f10 = f2.features;
    let ray_tracing = rt_exts
        && f_as.acceleration_structure == vk::TRUE
        && f_rt.ray_tracing_pipeline == vk::TRUE
        && f12.buffer_device_address == vk::TRUE;
    let ray_query = ray_tracing && rq_ext && f_rq.ray_query == vk::TRUE;
    let families = instance.get_physical_device_queue_family_properties(pd);
    // A compute family with timestamps first, any compute family otherwise.
    let compute: Vec<(u32, u32)> = families
        .iter()
        .enumerate()
        .filter(|(_, f)| f.queue_flags.contains(vk::QueueFlags::COMPUTE))
        .map(|(i, f)| (i as u32, f.timestamp_valid_bits))
        .collect();
    let queue_family = compute
        .iter()
        .copied()
        .find(|&(_, bits)| bits > 0)
        .or(compute.first().copied());

    let name = cstr(props.device_name_as_c_str());
    let driver_name = cstr(driver.driver_name_as_c_str());
    let kind = kind_of(props.device_type);
    let is_software = kind == DeviceKind::Cpu
        || matches!(
            driver.driver_id,
            vk::DriverId::MESA_LLVMPIPE | vk::DriverId::GOOGLE_SWIFTSHADER
        )
        || name.contains("llvmpipe")
        || name.contains("SwiftShader");
    let l = &props.limits;
    let features = Features {
        ray_query: has(ash::khr::ray_query::NAME),
        ray_tracing_pipeline: has(ash::khr::ray_tracing_pipeline::NAME),
        acceleration_structure: has(ash::khr::acceleration_structure::NAME),
        int64: f10.shader_int64 == vk::TRUE,
        float64: f10.shader_float64 == vk::TRUE,
        atomic_int64: f12.shader_buffer_int64_atomics == vk::TRUE,
        storage_buffer_array_non_uniform_indexing: f12
            .shader_storage_buffer_array_non_uniform_indexing
            == vk::TRUE,
        subgroup_size: subgroup.subgroup_size,
        max_storage_buffer_range: l.max_storage_buffer_range as u64,
        max_memory_allocation_size: maint3.max_memory_allocation_size,
        min_storage_buffer_offset_alignment: l.min_storage_buffer_offset_alignment,
        max_compute_workgroup_invocations: l.max_compute_work_group_invocations,
        max_compute_workgroup_count: l.max_compute_work_group_count,
        max_push_constants_size: l.max_push_constants_size,
        timestamp_period: l.timestamp_period,
        timestamps: queue_family.is_some_and(|(_, b)| b > 0),
        device_name: name.clone(),
        driver_name: driver_name.clone(),
        driver_info: cstr(driver.driver_info_as_c_str()),
        api_version: version(props.api_version),
        kind,
        is_software,
    };
    Probe {
        info: AdapterInfo {
            index,
            name,
            driver_name,
            kind,
            vendor_id: props.vendor_id,
            api_version: version(props.api_version),
            is_software,
            usable: new_enough && queue_family.is_some(),
        },
        features,
        queue_family,
        f10,
        non_uniform: f12.shader_storage_buffer_array_non_uniform_indexing == vk::TRUE,
        runtime_array: f12.runtime_descriptor_array == vk::TRUE,
        ray_tracing,
        ray_query,
    }
}

type Messenger = (ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT);

static VALIDATION_ERRORS: AtomicU64 = AtomicU64::new(0);

/// Validation-layer errors reported in this process so far (0 unless `SHELLMARCH_VALIDATION=1`
/// and the Khronos layer is installed). Tests assert it stays 0.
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

/// Seconds one submission may run before it is reported as hung ([`VkError::Timeout`]):
/// generous, since a big frame on lavapipe runs for minutes on two cores.
pub const DEFAULT_GPU_TIMEOUT_S: f64 = 900.0;

/// `SHELLMARCH_GPU_TIMEOUT_S` (seconds, > 0) or [`DEFAULT_GPU_TIMEOUT_S`], in ns.
fn gpu_timeout_from_env() -> u64 {
    let secs = match std::env::var("SHELLMARCH_GPU_TIMEOUT_S") {
        Ok(v) => match v.trim().parse::<f64>() {
            Ok(s) if s > 0.0 && s.is_finite() => s,
            _ => {
                tracing::warn!(
                    "SHELLMARCH_GPU_TIMEOUT_S={v:?} is not a positive number of seconds; using \
                     {DEFAULT_GPU_TIMEOUT_S}"
                );
                DEFAULT_GPU_TIMEOUT_S
            }
        },
        Err(_) => DEFAULT_GPU_TIMEOUT_S,
    };
    (secs * 1e9).min(u64::MAX as f64) as u64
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

impl Context {
    /// Loads Vulkan, picks a device (see [`crate::select_device`]; `SHELLMARCH_DEVICE`
    /// overrides `request`) and creates it with one compute queue. Set `SHELLMARCH_VALIDATION=1`
    /// to enable the Khronos validation layer when it is installed.
    pub fn new(request: &DeviceRequest) -> Result<Context, VkError> {
        let env = std::env::var(crate::select::DEVICE_ENV).ok();
        Self::with_override(request, env.as_deref())
    }

    /// As [`Context::new`] with an explicit override value instead of the environment's.
    pub fn with_override(
        request: &DeviceRequest,
        device_override: Option<&str>,
    ) -> Result<Context, VkError> {
        let entry = load_entry(None)?;
        let _serial = LIFECYCLE.lock().unwrap_or_else(|e| e.into_inner());
        // SAFETY: all handles below are created here and destroyed in `Shared::drop` (or on the
        // error paths) in reverse order; no handle escapes before `Shared` owns it.
        unsafe { Self::create(entry, request, device_override) }
    }

    unsafe fn create(
        entry: ash::Entry,
        request: &DeviceRequest,
        device_override: Option<&str>,
    ) -> Result<Context, VkError> {
        let app = vk::ApplicationInfo::default()
            .application_name(c"shellmarch")
            .engine_name(c"shellmarch-vk")
            .api_version(MIN_API);
        let mut layers: Vec<*const std::ffi::c_char> = Vec::new();
        let validation = c"VK_LAYER_KHRONOS_validation";
        if std::env::var("SHELLMARCH_VALIDATION").is_ok_and(|v| v == "1") {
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
                warn!("SHELLMARCH_VALIDATION=1 but VK_LAYER_KHRONOS_validation is not installed");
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
            device_override,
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
        device_override: Option<&str>,
        messenger: &mut Option<Messenger>,
    ) -> Result<Context, VkError> {
        let pds = instance
            .enumerate_physical_devices()
            .map_err(vkerr("vkEnumeratePhysicalDevices"))?;
        let probes: Vec<Probe> = pds
            .iter()
            .enumerate()
            .map(|(i, &pd)| probe(&instance, pd, i))
            .collect();
        let adapters: Vec<AdapterInfo> = probes.iter().map(|p| p.info.clone()).collect();
        let selection = select_device(&adapters, request, device_override)?;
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
            Some(crate::rt::RtProps {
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
        Ok(Context {
            shared: Arc::new(Shared {
                rt: rt_props.map(|props| crate::rt::RtFns {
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
                gpu_timeout_ns: AtomicU64::new(gpu_timeout_from_env()),
                hung: AtomicBool::new(false),
                timestamp_mask,
                submissions: AtomicU64::new(0),
                features: p.features.clone(),
                selection,
            }),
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

    /// How long one submission may run before [`VkError::Timeout`] (default
    /// [`DEFAULT_GPU_TIMEOUT_S`], or `SHELLMARCH_GPU_TIMEOUT_S` at context creation).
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

    /// Queue submissions this context has made so far (one per one-shot call, one per
    /// [`crate::Recording`]).
    pub fn submissions(&self) -> u64 {
        self.shared.submissions.load(Ordering::Relaxed)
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
        let dst = self.storage(len, "upload")?;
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

    fn check_owner(&self, buffer: &Buffer, what: &str) {
        assert!(
            Arc::ptr_eq(&buffer.shared, &self.shared),
            "{what}: buffer belongs to another Context"
        );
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

impl Buffer {
    /// Size in bytes as requested.
    pub fn len_bytes(&self) -> u64 {
        self.bytes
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

impl std::fmt::Debug for Buffer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Buffer")
            .field("bytes", &self.bytes)
            .finish()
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
