//! What a physical device offers: the probe run on every device before one is chosen.

use std::ffi::CStr;

use ash::vk;
use serde::{Deserialize, Serialize};

use crate::select::{AdapterInfo, DeviceKind};

/// Oldest Vulkan version accepted (descriptor indexing, driver properties, 64-bit atomics).
pub(crate) const MIN_API: u32 = vk::API_VERSION_1_2;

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
pub(crate) struct Probe {
    pub(crate) info: AdapterInfo,
    pub(crate) features: Features,
    pub(crate) queue_family: Option<(u32, u32)>, // (family, timestampValidBits)
    pub(crate) f10: vk::PhysicalDeviceFeatures,
    pub(crate) non_uniform: bool,
    pub(crate) runtime_array: bool,
    /// Acceleration structures, ray-tracing pipelines, deferred host operations and buffer
    /// device address are all there (extensions and features): ray tracing can be enabled.
    pub(crate) ray_tracing: bool,
    /// `VK_KHR_ray_query` and its `rayQuery` feature are there too (on top of `ray_tracing`).
    pub(crate) ray_query: bool,
}

/// # Safety
/// `pd` comes from `instance`.
pub(crate) unsafe fn probe(
    instance: &ash::Instance,
    pd: vk::PhysicalDevice,
    index: usize,
) -> Probe {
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
