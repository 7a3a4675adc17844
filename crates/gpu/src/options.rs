//! Options of the GPU stages, read from the environment in one place ([`TraversalOptions::from_env`],
//! called by the CLI) and passed down: the library itself reads no environment variables.

/// Environment variable naming a traversal (`ray_query`, `rt_pipeline`, `compute_bvh`) to use
/// instead of the probe-based choice, if the device and this build can run it.
pub const TRAVERSAL_ENV: &str = "SHELLMARCH_TRAVERSAL";
/// Set (to 1) to run the traversals' count and write passes through their two separate entry
/// points (`count_segments` / `write_segments`, `count_rg` / `write_rg`) instead of the one
/// entry point both share by default, for A/B runs on a device whose compiler may round the
/// two differently.
pub const TRAVERSE_SPLIT_ENV: &str = "SHELLMARCH_TRAVERSE_SPLIT";
/// Set (to 1) for the traversals' write pass to walk every ray again instead of copying the
/// segments the count pass kept (the traversal before the hit list; A/B runs).
pub const TRAVERSE_REWALK_ENV: &str = "SHELLMARCH_TRAVERSE_REWALK";
/// Set (to 1) for the ray-tracing pipeline's experimental traces without
/// `RAY_FLAG_CULL_FRONT_FACING` (the exact test decides the kind), for A/B runs.
pub const RT_UNCULL_ENV: &str = "SHELLMARCH_RT_UNCULL";

/// How the GPU shell traversal is chosen and run.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct TraversalOptions {
    /// A traversal asked for by name ([`TRAVERSAL_ENV`]) over the probe's choice, honoured when
    /// the device and this build can run it (`crate::traverse::choose` says why not otherwise).
    pub traversal: Option<String>,
    /// Count and write passes through their own entry points ([`TRAVERSE_SPLIT_ENV`]).
    pub split_passes: bool,
    /// Ray-tracing pipeline traces without front-face culling ([`RT_UNCULL_ENV`]).
    pub rt_uncull: bool,
    /// The write pass walks every ray again ([`TRAVERSE_REWALK_ENV`],
    /// `crate::traverse::TraverseParams::rewalk`).
    pub rewalk: bool,
}

impl TraversalOptions {
    /// The options from [`TRAVERSAL_ENV`], [`TRAVERSE_SPLIT_ENV`], [`RT_UNCULL_ENV`] and
    /// [`TRAVERSE_REWALK_ENV`] (the flags are on only for the value `1`).
    pub fn from_env() -> TraversalOptions {
        TraversalOptions::from_lookup(|k| std::env::var(k).ok())
    }

    /// [`TraversalOptions::from_env`] over any lookup of variables.
    pub fn from_lookup(var: impl Fn(&str) -> Option<String>) -> TraversalOptions {
        let on = |k: &str| var(k).is_some_and(|v| v == "1");
        TraversalOptions {
            traversal: var(TRAVERSAL_ENV).filter(|v| !v.is_empty()),
            split_passes: on(TRAVERSE_SPLIT_ENV),
            rt_uncull: on(RT_UNCULL_ENV),
            rewalk: on(TRAVERSE_REWALK_ENV),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_are_on_only_for_one_and_the_name_is_kept() {
        let o = TraversalOptions::from_lookup(|k| match k {
            "SHELLMARCH_TRAVERSAL" => Some("compute_bvh".into()),
            "SHELLMARCH_TRAVERSE_SPLIT" => Some("1".into()),
            "SHELLMARCH_RT_UNCULL" => Some("yes".into()),
            "SHELLMARCH_TRAVERSE_REWALK" => Some("1".into()),
            _ => None,
        });
        assert_eq!(o.traversal.as_deref(), Some("compute_bvh"));
        assert!(o.split_passes);
        assert!(!o.rt_uncull, "only 1 turns a flag on");
        assert!(o.rewalk);
        assert_eq!(
            TraversalOptions::from_lookup(|_| None),
            TraversalOptions::default()
        );
    }
}
