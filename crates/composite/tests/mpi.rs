//! 1 rank = N ranks over real MPI: runs `examples/mpi_replay` under
//! `mpirun --oversubscribe -np N` for N = 1..4 (and 7, more ranks than cores), where rank 0
//! compares the MPI composite bitwise with `composite_virtual` over all ranks' lists and with
//! one rank holding every cluster. Also checks the agreed error path and dump replay.
//!
//! Needs the `mpi` feature. Without `mpirun` the test prints why and passes, unless
//! `SHELLMARCH_REQUIRE_MPI=1`.
#![cfg(feature = "mpi")]

use std::path::PathBuf;
use std::process::Command;

fn example() -> PathBuf {
    // target/<profile>/deps/mpi-<hash> → target/<profile>/examples/mpi_replay
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap().parent().unwrap();
    dir.join("examples")
        .join(format!("mpi_replay{}", std::env::consts::EXE_SUFFIX))
}

fn mpirun_available() -> bool {
    match Command::new("mpirun").arg("--version").output() {
        Ok(o) if o.status.success() => true,
        other => {
            let why = format!("mpirun not usable ({other:?})");
            if std::env::var("SHELLMARCH_REQUIRE_MPI").as_deref() == Ok("1") {
                panic!("{why} and SHELLMARCH_REQUIRE_MPI=1");
            }
            eprintln!("skipping MPI tests: {why}; set SHELLMARCH_REQUIRE_MPI=1 to fail instead");
            false
        }
    }
}

fn run(np: usize, args: &[&str]) -> String {
    let exe = example();
    assert!(
        exe.exists(),
        "{} missing: build it with `cargo build -p shellmarch-composite --features mpi --example mpi_replay` (cargo test builds it)",
        exe.display()
    );
    let out = Command::new("mpirun")
        .args(["--oversubscribe", "-np", &np.to_string()])
        .arg(&exe)
        .args(args)
        .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .env("OMPI_MCA_mpi_yield_when_idle", "1")
        .output()
        .expect("mpirun starts");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "np={np} {args:?}: {}\n{stdout}\n{stderr}",
        out.status
    );
    stdout
}

#[test]
fn mpi_composite_equals_virtual_and_one_rank() {
    if !mpirun_available() {
        return;
    }
    for np in [1, 2, 3, 4, 7] {
        let out = run(np, &[]);
        assert!(out.contains(&format!("ALL OK np={np}")), "np={np}:\n{out}");
        // 2 modes × 2 encodings × 2 merges, all checked on rank 0.
        assert_eq!(
            out.lines().filter(|l| l.starts_with("ok np=")).count(),
            8,
            "{out}"
        );
        // Fixed lists with merging (per-rank truncation), a longer list → 8-bit counters.
        let out = run(
            np,
            &[
                "--max",
                "3",
                "--frags",
                "40",
                "--clusters",
                "9",
                "--seed",
                "5",
            ],
        );
        assert!(
            out.contains(&format!("ALL OK np={np}")),
            "np={np} --max 3:\n{out}"
        );
        let out = run(
            np,
            &[
                "--frags",
                "40",
                "--clusters",
                "2",
                "--width",
                "33",
                "--height",
                "7",
            ],
        );
        assert!(
            out.contains("bits 8"),
            "np={np}: expected 8-bit counters:\n{out}"
        );
    }
}

#[test]
fn mpi_ranks_agree_on_a_bad_rank() {
    if !mpirun_available() {
        return;
    }
    for (np, bad) in [(2, 1), (3, 0), (4, 2)] {
        let out = run(np, &["--bad-rank", &bad.to_string()]);
        assert_eq!(out.matches("agreed error").count(), np, "{out}");
        assert!(out.contains(&format!("ALL OK np={np}")), "{out}");
    }
}

#[test]
fn mpi_replays_dumps() {
    if !mpirun_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    let out = run(3, &["--write-dumps", d, "--seed", "9"]);
    assert!(out.contains("ALL OK np=3"), "{out}");
    for r in 0..3 {
        assert!(dir.path().join(format!("rank{r}.smfrags")).exists());
    }
    let out = run(3, &["--dumps", d]);
    assert!(out.contains("ALL OK np=3"), "{out}");
}
