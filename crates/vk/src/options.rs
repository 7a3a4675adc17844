//! What a process may set about its Vulkan device, read once from the environment by the
//! program (the CLI, a benchmark, a test harness) and passed down: the library itself reads
//! no environment variable.

use crate::VkError;

/// Environment variable that overrides device selection: a device index (enumeration order)
/// or a case-insensitive substring of the device or driver name.
pub const DEVICE_ENV: &str = "SHELLMARCH_DEVICE";
/// Environment variable that enables the Khronos validation layer when set to `1`.
pub const VALIDATION_ENV: &str = "SHELLMARCH_VALIDATION";
/// Environment variable: seconds one submission may run before [`VkError::Timeout`].
pub const GPU_TIMEOUT_ENV: &str = "SHELLMARCH_GPU_TIMEOUT_S";
/// Open MPI's node-local rank: ranks on one host take GPUs by it.
pub const LOCAL_RANK_ENV: &str = "OMPI_COMM_WORLD_LOCAL_RANK";

/// Seconds one submission may run before it is reported as hung ([`VkError::Timeout`]):
/// generous, since a big frame on lavapipe runs for minutes on two cores.
pub const DEFAULT_GPU_TIMEOUT_S: f64 = 900.0;

/// How to open a device ([`crate::Context::with_options`]). `Default` is what a program gets
/// with none of the variables set.
#[derive(Clone, Debug, PartialEq)]
pub struct ContextOptions {
    /// Device override (`SHELLMARCH_DEVICE`): an index in enumeration order or a name
    /// substring; it beats the [`crate::DeviceRequest`] (see [`crate::select_device`]).
    pub device: Option<String>,
    /// Enable `VK_LAYER_KHRONOS_validation` (`SHELLMARCH_VALIDATION=1`); a missing layer is then
    /// an error ([`VkError::ValidationLayerMissing`]), not a warning.
    pub validation: bool,
    /// Seconds one submission may run (`SHELLMARCH_GPU_TIMEOUT_S`, default
    /// [`DEFAULT_GPU_TIMEOUT_S`]).
    pub gpu_timeout_s: f64,
    /// The process's rank among the MPI ranks of its host (`OMPI_COMM_WORLD_LOCAL_RANK`), for
    /// a caller that spreads ranks over GPUs; the context itself does not use it.
    pub local_rank: Option<u32>,
}

impl Default for ContextOptions {
    fn default() -> Self {
        ContextOptions {
            device: None,
            validation: false,
            gpu_timeout_s: DEFAULT_GPU_TIMEOUT_S,
            local_rank: None,
        }
    }
}

impl ContextOptions {
    /// The options from this process's environment ([`DEVICE_ENV`], [`VALIDATION_ENV`],
    /// [`GPU_TIMEOUT_ENV`], [`LOCAL_RANK_ENV`]). Called once, by the program.
    ///
    /// # Errors
    /// [`VkError::BadOption`] naming the variable whose value does not parse.
    pub fn from_env() -> Result<ContextOptions, VkError> {
        Self::from_vars(|k| std::env::var(k).ok())
    }

    /// As [`ContextOptions::from_env`], with `var` looking the variables up (tests).
    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> Result<ContextOptions, VkError> {
        let bad = |name: &'static str, value: &str, reason: &str| VkError::BadOption {
            name,
            value: value.to_owned(),
            reason: reason.to_owned(),
        };
        let mut o = ContextOptions {
            device: var(DEVICE_ENV)
                .map(|v| v.trim().to_owned())
                .filter(|v| !v.is_empty()),
            ..Default::default()
        };
        if let Some(v) = var(VALIDATION_ENV) {
            o.validation = match v.trim() {
                "1" => true,
                "" | "0" => false,
                _ => {
                    return Err(bad(
                        VALIDATION_ENV,
                        &v,
                        "use 1 to enable, 0 or unset to not",
                    ))
                }
            };
        }
        if let Some(v) = var(GPU_TIMEOUT_ENV) {
            o.gpu_timeout_s = match v.trim().parse::<f64>() {
                Ok(s) if s > 0.0 && s.is_finite() => s,
                _ => return Err(bad(GPU_TIMEOUT_ENV, &v, "not a positive number of seconds")),
            };
        }
        if let Some(v) = var(LOCAL_RANK_ENV) {
            o.local_rank = Some(
                v.trim()
                    .parse::<u32>()
                    .map_err(|_| bad(LOCAL_RANK_ENV, &v, "not a non-negative integer"))?,
            );
        }
        Ok(o)
    }

    /// The timeout in ns, as the context stores it (at least 1 ns).
    pub(crate) fn gpu_timeout_ns(&self) -> u64 {
        (self.gpu_timeout_s * 1e9).clamp(1.0, u64::MAX as f64) as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn parse(vars: &[(&str, &str)]) -> Result<ContextOptions, VkError> {
        let m: HashMap<String, String> = vars
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        ContextOptions::from_vars(|k| m.get(k).cloned())
    }

    #[test]
    fn unset_variables_give_the_defaults() {
        let o = parse(&[]).unwrap();
        assert_eq!(o, ContextOptions::default());
        assert_eq!(o.gpu_timeout_s, 900.0);
        assert_eq!(o.gpu_timeout_ns(), 900_000_000_000);
    }

    #[test]
    fn every_variable_is_read() {
        let o = parse(&[
            (DEVICE_ENV, " H100 "),
            (VALIDATION_ENV, "1"),
            (GPU_TIMEOUT_ENV, "2.5"),
            (LOCAL_RANK_ENV, "3"),
        ])
        .unwrap();
        assert_eq!(o.device.as_deref(), Some("H100"));
        assert!(o.validation);
        assert_eq!(o.gpu_timeout_s, 2.5);
        assert_eq!(o.local_rank, Some(3));
        assert_eq!(parse(&[(DEVICE_ENV, "  ")]).unwrap().device, None);
        assert!(!parse(&[(VALIDATION_ENV, "0")]).unwrap().validation);
    }

    #[test]
    fn bad_values_are_errors_naming_the_variable() {
        for (k, v) in [
            (GPU_TIMEOUT_ENV, "soon"),
            (GPU_TIMEOUT_ENV, "0"),
            (GPU_TIMEOUT_ENV, "-1"),
            (GPU_TIMEOUT_ENV, "inf"),
            (VALIDATION_ENV, "yes"),
            (LOCAL_RANK_ENV, "-1"),
            (LOCAL_RANK_ENV, "x"),
        ] {
            let e = parse(&[(k, v)]).unwrap_err();
            let msg = e.to_string();
            assert!(
                matches!(e, VkError::BadOption { name, .. } if name == k),
                "{msg}"
            );
            assert!(msg.contains(k) && msg.contains(v), "{msg}");
        }
    }
}
