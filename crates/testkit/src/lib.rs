//! GPU tests as data: what each test needs from the device, what a missing device or feature
//! does, and which results are known to be wrong on which driver.
//!
//! - [`gpu`]: the one shared [`Context`] of a test binary, if the device has every [`Feature`]
//!   the test declares. No device at all: `SKIP <test>: no Vulkan device ...`, a failure under
//!   `SHELLMARCH_REQUIRE_GPU=1` ("a GPU must be found"). A device without a declared feature:
//!   `SKIP <test>: <device> lacks <feature>`, a failure only where the feature is named in
//!   `SHELLMARCH_REQUIRE_FEATURES` (comma-separated names, `all` for every one; CI names what
//!   lavapipe has, so that no traversal goes untested there).
//! - [`expect`]: runs one check; where `tests/gpu-expected-failures.toml` lists it for this
//!   device and driver, a failure prints `XFAIL ...` with the listed gap and passes, and a pass
//!   prints `XPASS ...` and fails (so the list cannot rot: remove the entry).
//! - `SHELLMARCH_VALIDATION=1` (read by [`device_options`], with which the shared context
//!   enables the Khronos validation layer): [`gpu`] fails when the layer is not installed, and
//!   [`assert_no_validation_errors`] fails on any error the layer reported.
//!
//! This crate exists for tests only; unlike the libraries it reads environment variables.

use std::io::Write as _;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::OnceLock;

use serde::Deserialize;
use shellmarch_vk::{Context, ContextOptions, DeviceRequest, Features};

/// The expected-failure list, compiled in so that carried test binaries need no data file.
const EXPECTED_FAILURES: &str = include_str!("../../../tests/gpu-expected-failures.toml");
/// Where that list lives, for messages.
pub const EXPECTED_FAILURES_PATH: &str = "tests/gpu-expected-failures.toml";

/// A device capability a GPU test may need.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Feature {
    /// `VK_KHR_ray_query` (and its `rayQuery` feature) enabled.
    RayQuery,
    /// `VK_KHR_ray_tracing_pipeline` with acceleration structures enabled.
    RtPipeline,
    /// `VK_KHR_acceleration_structure`.
    AccelerationStructure,
    /// `shaderFloat64`.
    Float64,
    /// `shaderInt64`.
    Int64,
    /// `shaderBufferInt64Atomics`.
    AtomicInt64,
    /// Non-uniform indexing of storage-buffer arrays.
    NonUniformIndexing,
    /// Timestamps on the compute queue.
    Timestamps,
}

impl Feature {
    /// Every feature, for `SHELLMARCH_REQUIRE_FEATURES=all`.
    pub const ALL: [Feature; 8] = [
        Feature::RayQuery,
        Feature::RtPipeline,
        Feature::AccelerationStructure,
        Feature::Float64,
        Feature::Int64,
        Feature::AtomicInt64,
        Feature::NonUniformIndexing,
        Feature::Timestamps,
    ];

    /// The name used in SKIP lines and in `SHELLMARCH_REQUIRE_FEATURES`.
    pub fn name(self) -> &'static str {
        match self {
            Feature::RayQuery => "ray_query",
            Feature::RtPipeline => "rt_pipeline",
            Feature::AccelerationStructure => "acceleration_structure",
            Feature::Float64 => "float64",
            Feature::Int64 => "int64",
            Feature::AtomicInt64 => "atomic_int64",
            Feature::NonUniformIndexing => "non_uniform_indexing",
            Feature::Timestamps => "timestamps",
        }
    }

    /// Whether `ctx` has it (enabled, not only listed).
    pub fn on(self, ctx: &Context) -> bool {
        let f = ctx.features();
        match self {
            Feature::RayQuery => ctx.ray_query(),
            Feature::RtPipeline => ctx.ray_tracing() && f.ray_tracing_pipeline,
            Feature::AccelerationStructure => f.acceleration_structure,
            Feature::Float64 => f.float64,
            Feature::Int64 => f.int64,
            Feature::AtomicInt64 => f.atomic_int64,
            Feature::NonUniformIndexing => f.storage_buffer_array_non_uniform_indexing,
            Feature::Timestamps => f.timestamps,
        }
    }
}

/// A line on stderr, past libtest's capture, so that it shows in CI logs.
pub fn note(msg: &str) {
    let _ = writeln!(std::io::stderr(), "{msg}");
}

fn env_is(name: &str, value: &str) -> bool {
    std::env::var(name).is_ok_and(|v| v == value)
}

/// `SHELLMARCH_REQUIRE_GPU=1`: a Vulkan device must be found.
pub fn require_gpu() -> bool {
    env_is("SHELLMARCH_REQUIRE_GPU", "1")
}

/// Whether `SHELLMARCH_REQUIRE_FEATURES` names `feature` (or is `all`).
pub fn feature_required(feature: Feature) -> bool {
    std::env::var("SHELLMARCH_REQUIRE_FEATURES").is_ok_and(|v| {
        v.split(',')
            .map(str::trim)
            .any(|w| w == "all" || w == feature.name())
    })
}

/// A test that cannot run for want of any Vulkan device: a `SKIP` line, or a failure under
/// `SHELLMARCH_REQUIRE_GPU=1`.
pub fn skip_no_device(test: &str, reason: &str) {
    let msg = format!("SKIP {test}: no Vulkan device ({reason})");
    assert!(!require_gpu(), "{msg}, and SHELLMARCH_REQUIRE_GPU=1");
    note(&msg);
}

/// A test (or one case of it) that cannot run because the device lacks `feature`: a `SKIP`
/// line (`why` adds the detail), or a failure where `SHELLMARCH_REQUIRE_FEATURES` names it.
pub fn skip_lacking(test: &str, device: &str, feature: Feature, why: &str) {
    let mut msg = format!("SKIP {test}: {device} lacks {}", feature.name());
    if !why.is_empty() {
        msg.push_str(&format!(" ({why})"));
    }
    assert!(
        !feature_required(feature),
        "{msg}, and SHELLMARCH_REQUIRE_FEATURES names it"
    );
    note(&msg);
}

/// A test that does not apply to this device (e.g. it compares with lavapipe's own arithmetic):
/// a `SKIP` line, never a failure.
pub fn skip_not_applicable(test: &str, device: &str, why: &str) {
    note(&format!("SKIP {test}: {device}: {why}"));
}

/// Whether the Khronos validation layer is installed (the loader lists it).
pub fn validation_layer_installed() -> bool {
    // SAFETY: loading the Vulkan loader library; the entry is dropped at the end of the call.
    let Ok(entry) = (unsafe { ash::Entry::load() }) else {
        return false;
    };
    // SAFETY: a plain query of the loader.
    unsafe { entry.enumerate_instance_layer_properties() }
        .unwrap_or_default()
        .iter()
        .any(|l| l.layer_name_as_c_str() == Ok(c"VK_LAYER_KHRONOS_validation"))
}

/// The device options of this process's environment (`SHELLMARCH_DEVICE`,
/// `SHELLMARCH_VALIDATION`, `SHELLMARCH_GPU_TIMEOUT_S`, `OMPI_COMM_WORLD_LOCAL_RANK`), read by
/// [`ContextOptions::from_env`] as the CLI reads them.
///
/// # Panics
/// If a variable's value does not parse (the message names it).
pub fn device_options() -> ContextOptions {
    ContextOptions::from_env().unwrap_or_else(|e| panic!("{e}"))
}

/// The shared context of this test binary (one device per process: device creation costs, and
/// several devices at once have crashed drivers), or why there is none. Opened with
/// [`device_options`].
pub fn context() -> Result<&'static Context, &'static str> {
    static CTX: OnceLock<Result<Context, String>> = OnceLock::new();
    CTX.get_or_init(|| {
        if env_is("SHELLMARCH_VALIDATION", "1") {
            assert!(
                validation_layer_installed(),
                "SHELLMARCH_VALIDATION=1 but VK_LAYER_KHRONOS_validation is not installed \
                 (Debian: vulkan-validationlayers)"
            );
        }
        Context::with_options(&DeviceRequest::ANY, &device_options()).map_err(|e| e.to_string())
    })
    .as_ref()
    .map_err(String::as_str)
}

/// The shared context, if there is one and it has every feature in `needs`; otherwise prints
/// the `SKIP` line (see the crate docs for when that is a failure) and gives `None`.
pub fn gpu(test: &str, needs: &[Feature]) -> Option<&'static Context> {
    let ctx = match context() {
        Ok(c) => c,
        Err(e) => {
            skip_no_device(test, e);
            return None;
        }
    };
    for &f in needs {
        if !f.on(ctx) {
            skip_lacking(test, &ctx.features().device_name, f, "");
            return None;
        }
    }
    Some(ctx)
}

/// With `SHELLMARCH_VALIDATION=1` (and the layer) every validation error is counted
/// process-wide by shellmarch-vk; GPU tests end by checking there were none.
pub fn assert_no_validation_errors() {
    assert_eq!(
        shellmarch_vk::validation_error_count(),
        0,
        "Vulkan validation errors (printed above as `vulkan validation error: ...`)"
    );
}

/// One entry of `tests/gpu-expected-failures.toml`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpectedFailure {
    /// The test function's name.
    pub test: String,
    /// The case within it (e.g. a traversal), matched exactly; absent: every case.
    #[serde(default)]
    pub case: Option<String>,
    /// Substring of the device's `driverName` (case-insensitive), e.g. "NVIDIA".
    pub driver: String,
    /// Prefix of the device's `driverInfo` (the driver version), e.g. "580.".
    pub driver_version: String,
    /// Substrings of `deviceName`, any of which matches (e.g. ["H100", "H200"]).
    pub devices: Vec<String>,
    /// What was measured (the failure's size against the test's bound).
    pub gap: String,
    /// Why it fails, or the issue that tracks it.
    pub reason: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ExpectedFailures {
    #[serde(default)]
    expected_failure: Vec<ExpectedFailure>,
}

/// Every entry of the list (parsed once; a malformed list fails every test that asks).
pub fn expected_failures() -> &'static [ExpectedFailure] {
    static LIST: OnceLock<Vec<ExpectedFailure>> = OnceLock::new();
    LIST.get_or_init(|| {
        toml::from_str::<ExpectedFailures>(EXPECTED_FAILURES)
            .unwrap_or_else(|e| panic!("{EXPECTED_FAILURES_PATH}: {e}"))
            .expected_failure
    })
}

impl ExpectedFailure {
    /// Whether the entry names this test and case on this device and driver.
    pub fn matches(&self, test: &str, case: &str, f: &Features) -> bool {
        self.test == test
            && self.case.as_deref().is_none_or(|c| c == case)
            && f.driver_name
                .to_lowercase()
                .contains(&self.driver.to_lowercase())
            && f.driver_info.trim().starts_with(&self.driver_version)
            && self.devices.iter().any(|d| f.device_name.contains(d))
    }
}

/// The entry listing `test`/`case` as failing on the device `f` describes, if any.
pub fn expected_failure(test: &str, case: &str, f: &Features) -> Option<&'static ExpectedFailure> {
    expected_failures()
        .iter()
        .find(|e| e.matches(test, case, f))
}

fn panic_text(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<String>()
        .cloned()
        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "(no message)".into())
}

/// Runs `check`, one case of `test` on the device `f` describes. Not listed: as is (a panic
/// fails the test). Listed as an expected failure: a panic prints `XFAIL` with the entry's gap
/// and reason and returns; a pass panics with `XPASS` (the entry must go).
pub fn expect(test: &str, case: &str, f: &Features, check: impl FnOnce()) {
    let Some(e) = expected_failure(test, case, f) else {
        check();
        return;
    };
    match catch_unwind(AssertUnwindSafe(check)) {
        Err(p) => note(&format!(
            "XFAIL {test} [{case}] on {} ({} {}): listed in {EXPECTED_FAILURES_PATH} (measured \
             there: {}; {}); this run: {}",
            f.device_name,
            f.driver_name,
            f.driver_info,
            e.gap,
            e.reason,
            panic_text(p.as_ref())
        )),
        Ok(()) => panic!(
            "XPASS {test} [{case}] on {} ({} {}): listed as an expected failure in \
             {EXPECTED_FAILURES_PATH} ({}) but passed: remove the entry",
            f.device_name, f.driver_name, f.driver_info, e.gap
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_expected_failure_list_parses_and_every_entry_says_why() {
        let l = expected_failures();
        assert!(!l.is_empty());
        for e in l {
            assert!(!e.gap.is_empty() && !e.reason.is_empty(), "{e:?}");
            assert!(
                !e.devices.is_empty() && !e.driver_version.is_empty(),
                "{e:?}"
            );
        }
    }
}
