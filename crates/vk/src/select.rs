//! Device selection: pure logic over [`AdapterInfo`], so it is tested without a GPU.

use serde::{Deserialize, Serialize};

use crate::{VkError, DEVICE_ENV};

/// PCI vendor id of NVIDIA.
pub const VENDOR_NVIDIA: u32 = 0x10de;

/// What the caller wants. A device override ([`crate::ContextOptions::device`],
/// `SHELLMARCH_DEVICE`) beats it.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct DeviceRequest {
    /// Accept a software rasteriser (lavapipe, SwiftShader) when no hardware GPU exists.
    /// A software device is never chosen over a hardware one unless named explicitly.
    pub allow_software: bool,
    /// Pick the best device whose device or driver name contains this (case-insensitive);
    /// naming a software device selects it even when a GPU exists.
    pub name_contains: Option<String>,
}

impl DeviceRequest {
    /// A hardware GPU if there is one, else a software device (tests, CI).
    pub const ANY: DeviceRequest = DeviceRequest {
        allow_software: true,
        name_contains: None,
    };
    /// A hardware GPU or an error (benchmarks).
    pub const HARDWARE_ONLY: DeviceRequest = DeviceRequest {
        allow_software: false,
        name_contains: None,
    };

    /// The best device whose name contains `name`.
    pub fn named(name: &str) -> DeviceRequest {
        DeviceRequest {
            allow_software: true,
            name_contains: Some(name.to_owned()),
        }
    }
}

/// Vulkan's physical device type, ordered from least to most preferred.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum DeviceKind {
    /// A CPU implementation (lavapipe, SwiftShader).
    Cpu,
    /// Anything else the driver reports.
    Other,
    /// A virtualised GPU.
    Virtual,
    /// A GPU sharing memory with the CPU.
    Integrated,
    /// A discrete GPU.
    Discrete,
}

/// One physical device as enumerated.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdapterInfo {
    /// Position in `vkEnumeratePhysicalDevices` order.
    pub index: usize,
    /// `deviceName`.
    pub name: String,
    /// `driverName` (Vulkan 1.2 driver properties).
    pub driver_name: String,
    /// Device type.
    pub kind: DeviceKind,
    /// PCI vendor id.
    pub vendor_id: u32,
    /// Supported Vulkan version, "major.minor.patch".
    pub api_version: String,
    /// Software rasteriser: CPU device type or a known software driver.
    pub is_software: bool,
    /// Has a queue family with compute and reports Vulkan 1.2 or newer.
    pub usable: bool,
}

impl AdapterInfo {
    fn rank(&self) -> (bool, DeviceKind, bool, std::cmp::Reverse<usize>) {
        (
            !self.is_software,
            self.kind,
            self.vendor_id == VENDOR_NVIDIA,
            std::cmp::Reverse(self.index),
        )
    }

    fn matches(&self, needle: &str) -> bool {
        let n = needle.to_lowercase();
        self.name.to_lowercase().contains(&n) || self.driver_name.to_lowercase().contains(&n)
    }
}

/// The device chosen, why, and what else was there.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DeviceSelection {
    /// Index of the chosen device in `adapters`.
    pub chosen: usize,
    /// Why it was chosen, in words (logged).
    pub reason: String,
    /// Every device enumerated.
    pub adapters: Vec<AdapterInfo>,
}

fn describe(adapters: &[AdapterInfo]) -> String {
    if adapters.is_empty() {
        return "none".into();
    }
    adapters
        .iter()
        .map(|a| {
            format!(
                "#{} {} ({:?}{}{})",
                a.index,
                a.name,
                a.kind,
                if a.is_software { ", software" } else { "" },
                if a.usable { "" } else { ", unusable" }
            )
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// Chooses a device. Order of preference: hardware before software, then discrete >
/// integrated > virtual > other, then NVIDIA, then enumeration order — so an installed Mesa
/// never takes an NVIDIA GPU's place by enumerating first. `env_override` is the value of
/// `SHELLMARCH_DEVICE` (index or name substring) and beats `request`.
pub fn select_device(
    adapters: &[AdapterInfo],
    request: &DeviceRequest,
    env_override: Option<&str>,
) -> Result<DeviceSelection, VkError> {
    let usable: Vec<&AdapterInfo> = adapters.iter().filter(|a| a.usable).collect();
    if usable.is_empty() {
        return Err(VkError::NoDevice {
            detail: format!("devices: {}", describe(adapters)),
        });
    }
    fn best(c: Vec<&AdapterInfo>) -> Option<&AdapterInfo> {
        c.into_iter().max_by_key(|a| a.rank())
    }
    let no_match = |request: String| VkError::NoMatchingDevice {
        request,
        available: describe(adapters),
    };
    let position = |a: &AdapterInfo| adapters.iter().position(|b| b == a).unwrap();
    let software = usable.iter().filter(|a| a.is_software).count();

    let (chosen, reason) = if let Some(o) = env_override.map(str::trim).filter(|s| !s.is_empty()) {
        if let Ok(i) = o.parse::<usize>() {
            let a = usable
                .iter()
                .find(|a| a.index == i)
                .ok_or_else(|| no_match(format!("{DEVICE_ENV}={o} (device index)")))?;
            (*a, format!("{DEVICE_ENV}={o} selects device index {i}"))
        } else {
            let a = best(usable.iter().copied().filter(|a| a.matches(o)).collect())
                .ok_or_else(|| no_match(format!("{DEVICE_ENV}={o:?} (name substring)")))?;
            (a, format!("{DEVICE_ENV}={o:?} matches its name"))
        }
    } else if let Some(n) = &request.name_contains {
        let a = best(usable.iter().copied().filter(|a| a.matches(n)).collect())
            .ok_or_else(|| no_match(format!("name containing {n:?}")))?;
        (a, format!("requested name contains {n:?}"))
    } else if let Some(a) = best(usable.iter().copied().filter(|a| !a.is_software).collect()) {
        let others = usable.len() - 1;
        (
            a,
            format!(
                "best hardware GPU ({:?}{}) of {} usable device(s); {software} software \
                 device(s) passed over",
                a.kind,
                if a.vendor_id == VENDOR_NVIDIA {
                    ", NVIDIA"
                } else {
                    ""
                },
                others + 1
            ),
        )
    } else if request.allow_software {
        let a = best(usable.clone()).unwrap();
        (
            a,
            "no hardware GPU exists, only software device(s); allow_software is set".to_owned(),
        )
    } else {
        return Err(no_match(
            "a hardware GPU (allow_software = false, only software devices exist)".into(),
        ));
    };
    Ok(DeviceSelection {
        chosen: position(chosen),
        reason,
        adapters: adapters.to_vec(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lavapipe(index: usize) -> AdapterInfo {
        AdapterInfo {
            index,
            name: "llvmpipe (LLVM 15.0.6, 256 bits)".into(),
            driver_name: "llvmpipe".into(),
            kind: DeviceKind::Cpu,
            vendor_id: 0x10005,
            api_version: "1.4.305".into(),
            is_software: true,
            usable: true,
        }
    }
    fn gpu(index: usize, name: &str, kind: DeviceKind, vendor_id: u32) -> AdapterInfo {
        AdapterInfo {
            index,
            name: name.into(),
            driver_name: "driver".into(),
            kind,
            vendor_id,
            api_version: "1.4.312".into(),
            is_software: false,
            usable: true,
        }
    }
    fn h100(index: usize) -> AdapterInfo {
        gpu(
            index,
            "NVIDIA H100 80GB HBM3",
            DeviceKind::Discrete,
            VENDOR_NVIDIA,
        )
    }
    fn pick(a: &[AdapterInfo], r: &DeviceRequest, env: Option<&str>) -> String {
        let s = select_device(a, r, env).unwrap();
        a[s.chosen].name.clone()
    }

    #[test]
    fn nvidia_beats_lavapipe_in_any_order() {
        for list in [vec![lavapipe(0), h100(1)], vec![h100(0), lavapipe(1)]] {
            assert!(pick(&list, &DeviceRequest::ANY, None).starts_with("NVIDIA"));
            assert!(pick(&list, &DeviceRequest::HARDWARE_ONLY, None).starts_with("NVIDIA"));
        }
    }

    #[test]
    fn discrete_then_integrated_then_virtual() {
        let list = vec![
            lavapipe(0),
            gpu(1, "virt", DeviceKind::Virtual, 1),
            gpu(2, "igpu", DeviceKind::Integrated, 0x8086),
            gpu(3, "dgpu", DeviceKind::Discrete, 0x1002),
        ];
        assert_eq!(pick(&list, &DeviceRequest::ANY, None), "dgpu");
        assert_eq!(pick(&list[..3], &DeviceRequest::ANY, None), "igpu");
        assert_eq!(pick(&list[..2], &DeviceRequest::ANY, None), "virt");
        // Among equals NVIDIA first, then enumeration order.
        let two = vec![gpu(0, "amd", DeviceKind::Discrete, 0x1002), h100(1)];
        assert!(pick(&two, &DeviceRequest::ANY, None).starts_with("NVIDIA"));
    }

    #[test]
    fn software_only_when_nothing_else_or_asked() {
        let only = vec![lavapipe(0)];
        let s = select_device(&only, &DeviceRequest::ANY, None).unwrap();
        assert!(s.reason.contains("no hardware GPU"));
        assert!(matches!(
            select_device(&only, &DeviceRequest::HARDWARE_ONLY, None),
            Err(VkError::NoMatchingDevice { .. })
        ));
        let both = vec![h100(0), lavapipe(1)];
        assert!(pick(&both, &DeviceRequest::named("LLVMPIPE"), None).starts_with("llvmpipe"));
    }

    #[test]
    fn env_override_by_name_and_index() {
        let both = vec![h100(0), lavapipe(1)];
        assert!(pick(&both, &DeviceRequest::ANY, Some("llvmpipe")).starts_with("llvmpipe"));
        assert!(pick(&both, &DeviceRequest::ANY, Some("1")).starts_with("llvmpipe"));
        assert!(pick(&both, &DeviceRequest::named("llvm"), Some("0")).starts_with("NVIDIA"));
        assert!(pick(&both, &DeviceRequest::ANY, Some("  ")).starts_with("NVIDIA"));
        for bad in ["7", "radeon"] {
            let e = select_device(&both, &DeviceRequest::ANY, Some(bad)).unwrap_err();
            assert!(e.to_string().contains(DEVICE_ENV), "{e}");
        }
    }

    #[test]
    fn unusable_devices_are_skipped() {
        let mut old = h100(0);
        old.usable = false;
        let list = vec![old, lavapipe(1)];
        assert!(pick(&list, &DeviceRequest::ANY, None).starts_with("llvmpipe"));
        let none = vec![AdapterInfo {
            usable: false,
            ..lavapipe(0)
        }];
        assert!(matches!(
            select_device(&none, &DeviceRequest::ANY, None),
            Err(VkError::NoDevice { .. })
        ));
        assert!(matches!(
            select_device(&[], &DeviceRequest::ANY, None),
            Err(VkError::NoDevice { .. })
        ));
    }
}
