//! `cargo xtask <task>`: project automation.
//!
//! - `bench speed-error [ELEMENTS SIZE]`: speed against error on the demo lander (CPU path).
//! - `bench generate [SIZES...]`: lander generation time.
//! - `bench topology`: connectivity, shell, compaction and total rates (tets, hexes, lander), bytes
//!   per element, 16-bit connectivity estimates (env SIZES, REPS, MESHES, SORTS, SHRINK).
//! - `bench composite`: deep compositing over virtual ranks.
//! - `bench traversal [--elements N --size S ...]`: rays/s of every shell traversal.
//! - `scaling [--bin B] [--elements N] [--ranks 1,2,4,8] [--size 1024] [--backend auto] [--weak] [--out DIR]`:
//!   strong (or weak) scaling under mpirun, see `scaling.rs`.
//! - `test`: the README's test command.
//! - `gpu-tests [--no-run] [--debug] [--out DIR]`: builds the GPU test binaries to carry to a GPU
//!   machine with no Rust toolchain, with `.ci/gpu-tests.sh` to run them (see `gpu_tests.rs`).

mod gpu_tests;
mod scaling;

use anyhow::{bail, Result};
use std::process::Command;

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
    let args: Vec<String> = std::env::args().skip(1).collect();
    let rest: Vec<&str> = args.iter().skip(2).map(|s| s.as_str()).collect();
    match (args.first().map(|s| s.as_str()), args.get(1).map(|s| s.as_str())) {
        (Some("bench"), Some(name)) => {
            let (pkg, bench) = match name {
                "speed-error" => ("shellmarch-render", "speed_error"),
                "generate" => ("shellmarch-generate", "lander"),
                "topology" => ("shellmarch-topology", "connectivity"),
                "composite" => ("shellmarch-composite", "composite"),
                "traversal" => ("shellmarch-gpu", "traversal"),
                "read" => ("shellmarch-ingest", "read"),
                other => bail!("unknown benchmark `{other}`: speed-error, generate, topology, composite, traversal, read"),
            };
            let mut a = vec!["bench", "-p", pkg, "--bench", bench, "--"];
            a.extend(rest);
            cargo(&a)
        }
        (Some("scaling"), _) => scaling::run(&scaling::parse(&args[1..])?),
        (Some("gpu-tests"), _) => gpu_tests::run(&args[1..]),
        (Some("test"), _) => cargo(&["test", "--workspace", "--features", "shellmarch/mpi"]),
        _ => bail!("usage: cargo xtask bench <speed-error|generate|topology|composite|traversal|read> [args] | cargo xtask scaling [..] | cargo xtask gpu-tests [--no-run] [--debug] [--out DIR] | cargo xtask test"),
    }
}
