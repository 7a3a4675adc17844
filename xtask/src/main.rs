//! `cargo xtask <task>`: project automation. `cargo xtask --help` and `cargo xtask <task>
//! --help` describe every task and option; an unknown task or option is an error naming it.
//!
//! - `bench <name> [args]`: a benchmark (`cargo bench` of the crate that holds it); the args go
//!   to the benchmark (each lists its own in `cargo xtask bench <name> --help`).
//! - `scaling [...]`: strong (or weak) scaling under mpirun, see `scaling.rs`.
//! - `test`: the README's test command.
//! - `gpu-tests [--no-run] [--debug] [--out DIR]`: builds the GPU test binaries to carry to a GPU
//!   machine with no Rust toolchain, with `.ci/gpu-tests.sh` to run them (see `gpu_tests.rs`).

mod gpu_tests;
mod scaling;

use anyhow::{bail, Result};
use clap::{Parser, Subcommand};
use std::process::Command;

#[derive(Parser)]
#[command(name = "cargo xtask", about = "shellmarch project automation")]
struct Cli {
    #[command(subcommand)]
    task: Task,
}

/// Arguments handed to a benchmark unchanged.
#[derive(clap::Args, Debug)]
struct Pass {
    /// Options of the benchmark (see above).
    #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
    args: Vec<String>,
}

#[derive(Subcommand)]
enum Bench {
    /// Speed against error on the demo lander (CPU path). Args: [ELEMENTS SIZE].
    SpeedError(Pass),
    /// Lander generation time. Args: [SIZES...].
    Generate(Pass),
    /// Connectivity, shell, compaction and total rates (tets, hexes, lander), bytes per
    /// element. Environment: SIZES, REPS, MESHES, SORTS, SHRINK.
    Topology(Pass),
    /// Deep compositing over virtual ranks.
    Composite(Pass),
    /// Rays/s of every shell traversal. Args: [--elements N --size S ...].
    Traversal(Pass),
    /// UGRID and Fun3D dump reading speed. Args: [--elements N].
    Read(Pass),
    /// Loading rate, one thread against all (interleaved), of PVTU appended raw / inline
    /// base64 / zlib and UGRID, with topology and BVH rates. Args: [--elements N]
    /// [--clusters K] [--reps R] [--dir D] [--only raw,base64,zlib,ugrid] [--threads 1,16].
    Load(Pass),
    /// Shell-BVH build of the lander's clusters, one thread against all (interleaved), with
    /// SAH cost and tests per ray. Args: [--elements N] [--clusters K] [--reps R]
    /// [--threads 1,2] [--dir D].
    Bvh(Pass),
    /// Whole GPU frames against their kernels and the CPU backend on the lander (`--help` of
    /// the benchmark: `cargo xtask bench gpu-frame -- --help`). Args: [--elements N,..]
    /// [--size S] [--frames F] [--baseline-cli PATH] [--csv FILE].
    GpuFrame(Pass),
    /// In-situ session costs on the lander: first set_mesh, set_field + frame against a plain
    /// frame, set_positions, host bytes per element. Args: [--elements N,..] [--size S]
    /// [--frames F] [--backend cpu|vulkan|auto] [--csv FILE].
    Insitu(Pass),
}

impl Bench {
    fn target(&self) -> (&'static str, &'static str, &Pass) {
        match self {
            Bench::SpeedError(p) => ("shellmarch-render", "speed_error", p),
            Bench::Generate(p) => ("shellmarch-generate", "lander", p),
            Bench::Topology(p) => ("shellmarch-topology", "connectivity", p),
            Bench::Composite(p) => ("shellmarch-composite", "composite", p),
            Bench::Traversal(p) => ("shellmarch-gpu", "traversal", p),
            Bench::Read(p) => ("shellmarch-ingest", "read", p),
            Bench::Load(p) => ("shellmarch-ingest", "load", p),
            Bench::Bvh(p) => ("shellmarch-shell-bvh", "build", p),
            Bench::GpuFrame(p) => ("shellmarch-render", "gpu_frame", p),
            Bench::Insitu(p) => ("shellmarch-insitu", "insitu", p),
        }
    }
}

#[derive(Subcommand)]
enum Task {
    /// Run a benchmark (release build).
    Bench {
        #[command(subcommand)]
        bench: Bench,
    },
    /// Strong or weak scaling of `mpirun -np N shellmarch render`.
    Scaling(scaling::Args),
    /// Build the GPU test binaries to carry to a GPU machine with no Rust toolchain, with
    /// `.ci/gpu-tests.sh` to run them. Args: [--no-run] [--debug] [--out DIR].
    GpuTests(Pass),
    /// The README's test command (`cargo test --workspace --features shellmarch/mpi`).
    Test,
}

fn cargo(args: &[&str]) -> Result<()> {
    let status = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
        .args(args)
        .status()?;
    if !status.success() {
        bail!("cargo {} failed", args.join(" "));
    }
    Ok(())
}

fn main() -> Result<()> {
    match Cli::parse().task {
        Task::Bench { bench } => {
            let (pkg, name, pass) = bench.target();
            let mut a = vec!["bench", "-p", pkg, "--bench", name, "--"];
            a.extend(pass.args.iter().map(|s| s.as_str()));
            cargo(&a)
        }
        Task::Scaling(a) => scaling::run(&a),
        Task::GpuTests(p) => gpu_tests::run(&p.args),
        Task::Test => cargo(&["test", "--workspace", "--features", "shellmarch/mpi"]),
    }
}
