//! `cargo xtask gpu-tests [--no-run] [--debug] [--out DIR]`: the GPU test binaries, built so that
//! they run on a GPU machine with no Rust toolchain.
//!
//! Builds every test binary that opens a Vulkan device ([`GPU_TESTS`]; release profile, or the
//! test profile with `--debug`), copies each to `DIR` (default `target/gpu-tests`) under the name
//! `<crate>-<test>`, strips it where `strip` exists, writes `DIR/MANIFEST` (one binary a line)
//! and copies `.ci/gpu-tests.sh` beside them. `--no-run` stops there and prints what to carry;
//! without it the script runs them here. On the GPU machine: `bash gpu-tests.sh` in that folder
//! (see docs/testing.md).

use anyhow::{bail, Context as _, Result};
use std::path::{Path, PathBuf};
use std::process::Command;

/// (package, test target) of every GPU test binary.
pub const GPU_TESTS: &[(&str, &str)] = &[
    ("shellmarch-vk", "gpu"),
    ("shellmarch-gpu", "stages"),
    ("shellmarch-gpu", "march"),
    ("shellmarch-gpu", "traverse"),
    ("shellmarch-gpu", "traverse_touch"),
    ("shellmarch-gpu", "traverse_10m"),
    ("shellmarch-gpu", "walk_emu"),
    ("shellmarch-gpu", "rt_pipeline_nvidia"),
    ("shellmarch-render", "gpu_vs_cpu"),
    ("shellmarch-render", "path_length_offset"),
    ("shellmarch-render", "device_frame"),
    ("shellmarch-render", "boundary_layer"),
];

struct Opts {
    no_run: bool,
    debug: bool,
    out: PathBuf,
}

fn parse(args: &[String]) -> Result<Opts> {
    let mut o = Opts {
        no_run: false,
        debug: false,
        out: PathBuf::from("target/gpu-tests"),
    };
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--no-run" => o.no_run = true,
            "--debug" => o.debug = true,
            "--out" => o.out = PathBuf::from(it.next().context("--out needs a folder")?),
            other => bail!("gpu-tests: unknown argument `{other}` (--no-run, --debug, --out DIR)"),
        }
    }
    Ok(o)
}

/// The test executables cargo reports for one package's `tests`.
fn build(pkg: &str, tests: &[&str], debug: bool) -> Result<Vec<(String, PathBuf)>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.args([
        "test",
        "--no-run",
        "--message-format=json-render-diagnostics",
        "-p",
        pkg,
    ]);
    if !debug {
        cmd.arg("--release");
    }
    for t in tests {
        cmd.args(["--test", t]);
    }
    let out = cmd
        .stderr(std::process::Stdio::inherit())
        .output()
        .context("running cargo")?;
    if !out.status.success() {
        bail!("cargo test --no-run -p {pkg} failed");
    }
    let mut found = Vec::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        if v["reason"] != "compiler-artifact" || v["profile"]["test"] != true {
            continue;
        }
        let (Some(name), Some(exe)) = (v["target"]["name"].as_str(), v["executable"].as_str())
        else {
            continue;
        };
        if tests.contains(&name) {
            found.push((name.to_string(), PathBuf::from(exe)));
        }
    }
    for t in tests {
        if !found.iter().any(|(n, _)| n == t) {
            bail!("cargo reported no executable for {pkg} --test {t}");
        }
    }
    Ok(found)
}

pub fn run(args: &[String]) -> Result<()> {
    let o = parse(args)?;
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    let mut manifest = String::new();
    let mut pkgs: Vec<&str> = GPU_TESTS.iter().map(|(p, _)| *p).collect();
    pkgs.dedup();
    for pkg in pkgs {
        let tests: Vec<&str> = GPU_TESTS
            .iter()
            .filter(|(p, _)| *p == pkg)
            .map(|(_, t)| *t)
            .collect();
        for (test, exe) in build(pkg, &tests, o.debug)? {
            let name = format!("{}-{test}", pkg.trim_start_matches("shellmarch-"));
            let dst = o.out.join(&name);
            // Copy to a temporary name and rename: a half-copied binary is never left behind.
            let tmp = o.out.join(format!(".{name}.part"));
            std::fs::copy(&exe, &tmp)
                .with_context(|| format!("copying {} to {}", exe.display(), tmp.display()))?;
            let stripped = Command::new("strip")
                .arg(&tmp)
                .status()
                .is_ok_and(|s| s.success());
            std::fs::rename(&tmp, &dst)?;
            let size = std::fs::metadata(&dst)?.len();
            println!(
                "{} ({:.1} MB{})",
                dst.display(),
                size as f64 / 1e6,
                if stripped { ", stripped" } else { "" }
            );
            manifest.push_str(&name);
            manifest.push('\n');
        }
    }
    std::fs::write(o.out.join("MANIFEST"), &manifest)?;
    let script = o.out.join("gpu-tests.sh");
    std::fs::copy(Path::new(".ci/gpu-tests.sh"), &script)
        .context("copying .ci/gpu-tests.sh (run from the repository root)")?;
    println!("{}", script.display());
    if o.no_run {
        println!(
            "carry {} (all of it) to the GPU machine and run `bash gpu-tests.sh` there",
            o.out.display()
        );
        return Ok(());
    }
    let status = Command::new("bash")
        .arg("gpu-tests.sh")
        .current_dir(&o.out)
        .status()?;
    if !status.success() {
        bail!("GPU tests failed");
    }
    Ok(())
}
