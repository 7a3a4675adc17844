//! The heat example under `mpirun -np 2` (CPU backend, and Vulkan on lavapipe): frames change
//! as the field evolves, topology and BVH are built once per cluster whatever the number of
//! frames (the session's counters), and on the CPU backend one frame is the same bits as the
//! state written to a PVTU and rendered by `shellmarch_render::render` (what `shellmarch render`
//! runs) with `fragments = "all"`.

use std::path::PathBuf;
use std::process::Command;

fn require_mpi() -> bool {
    std::env::var("SHELLMARCH_REQUIRE_MPI").as_deref() == Ok("1")
}

/// `mpirun`, or `None` after a SKIP line (a failure under SHELLMARCH_REQUIRE_MPI=1).
fn mpirun(test: &str) -> Option<PathBuf> {
    let why = if !cfg!(feature = "mpi") {
        "this build has no `mpi` feature (the workspace's `--features shellmarch/mpi` enables it)"
    } else if let Some(p) = std::env::var_os("PATH").and_then(|p| {
        std::env::split_paths(&p)
            .map(|d| d.join("mpirun"))
            .find(|p| p.exists())
    }) {
        return Some(p);
    } else {
        "mpirun not found"
    };
    assert!(!require_mpi(), "{test}: {why} and SHELLMARCH_REQUIRE_MPI=1");
    println!("SKIP {test}: {why}");
    None
}

fn heat_exe() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let p = exe
        .parent()
        .unwrap()
        .parent()
        .unwrap()
        .join("examples/heat");
    assert!(
        p.exists(),
        "{}: the heat example is not built (cargo test builds examples; with --test, run \
         cargo build --example heat with the same profile and features first)",
        p.display()
    );
    p
}

/// Runs the example on 2 ranks; its `heat:` lines.
fn run(test: &str, backend: &str, dump: bool) -> Option<(Vec<String>, tempfile::TempDir)> {
    let mpirun = mpirun(test)?;
    let dir = tempfile::tempdir().unwrap();
    let mut c = Command::new(mpirun);
    c.args(["--oversubscribe", "-np", "2"]).arg(heat_exe());
    c.args([
        "--steps",
        "20",
        "--every",
        "10",
        "--elements",
        "6000",
        "--size",
        "64",
    ]);
    c.args(["--threads", "1", "--backend", backend, "--out"])
        .arg(dir.path());
    if dump {
        c.args(["--dump-step", "10", "--bad-input-rank", "1"]);
    }
    c.env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .env("OMPI_MCA_mpi_yield_when_idle", "1");
    let o = c.output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "{test}: heat failed\n{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let lines = out
        .lines()
        .filter(|l| l.starts_with("heat:"))
        .map(String::from)
        .collect();
    Some((lines, dir))
}

fn check_frames_and_counters(test: &str, lines: &[String]) {
    let sums: Vec<&str> = lines
        .iter()
        .filter(|l| l.starts_with("heat: frame"))
        .map(|l| l.split_whitespace().nth(5).unwrap())
        .collect();
    assert!(sums.len() >= 3, "{test}: frames\n{lines:?}");
    // The hot spot spreads: each frame differs from the one before.
    for w in sums.windows(2) {
        assert_ne!(w[0], w[1], "{test}: a frame did not change\n{lines:?}");
    }
    let ranks: Vec<&String> = lines.iter().filter(|l| l.contains(" clusters ")).collect();
    assert_eq!(
        ranks.len(),
        2,
        "{test}: one counter line per rank\n{lines:?}"
    );
    for l in ranks {
        let w: Vec<&str> = l.split_whitespace().collect();
        let get = |k: &str| -> u64 {
            let i = w.iter().position(|&x| x == k).unwrap();
            w[i + 1].parse().unwrap()
        };
        // 4 clusters over 2 ranks: 2 each; built once although 3+ frames were rendered.
        assert_eq!(get("clusters"), 2, "{l}");
        assert_eq!(get("topology_builds"), 2, "{test}: topology rebuilt: {l}");
        assert_eq!(get("bvh_builds"), 2, "{test}: BVH rebuilt: {l}");
        assert!(get("frames") >= 3, "{l}");
        assert_eq!(get("scalar_updates"), 2 * get("frames"), "{l}");
    }
}

#[test]
fn heat_on_two_ranks_cpu_matches_the_file_path() {
    let test = "heat_on_two_ranks_cpu_matches_the_file_path";
    let Some((lines, dir)) = run(test, "cpu", true) else {
        return;
    };
    check_frames_and_counters(test, &lines);
    assert!(
        lines.iter().any(|l| l == "heat: dumped step 10"),
        "{lines:?}"
    );
    let read = |name: &str| {
        shellmarch_render::output::read_exr_channels(&dir.path().join(name))
            .unwrap_or_else(|e| panic!("{name}: {e}"))
            .channels
    };
    let (a, b) = (read("session_10.exr"), read("file_10.exr"));
    for ch in ["R", "G", "B", "A", "Z"] {
        let bits = |m: &std::collections::BTreeMap<String, Vec<f32>>| -> Vec<u32> {
            m[ch].iter().map(|x| x.to_bits()).collect()
        };
        assert_eq!(bits(&a), bits(&b), "{test}: channel {ch} differs");
    }
    assert!(a["A"].iter().any(|&x| x > 0.0), "{test}: empty image");

    // Bad input on rank 1 only: an error naming the array on both ranks, and the session
    // goes on (the frames above came after it).
    for (what, needle) in [
        ("nan", "array `positions`, vertex 3: not a finite number"),
        ("index", "array `tets`, element 0: vertex index"),
        ("short field", "field `T`: part 0:"),
    ] {
        for rank in 0..2 {
            let l = lines
                .iter()
                .find(|l| l.starts_with(&format!("heat: bad input ({what}) rank {rank}:")))
                .unwrap_or_else(|| panic!("{test}: no {what} error on rank {rank}\n{lines:?}"));
            assert!(l.contains(needle), "{test}: {l}");
            if rank == 0 {
                assert!(l.contains("rank 1 failed"), "{test}: {l}");
            }
        }
    }
}

#[test]
fn heat_on_two_ranks_vulkan() {
    let test = "heat_on_two_ranks_vulkan";
    if let Err(e) =
        shellmarch_render::gpu_frame::open_device(true, &shellmarch_testkit::device_options())
    {
        shellmarch_testkit::skip_no_device(test, &e.to_string());
        return;
    }
    let Some((lines, _dir)) = run(test, "vulkan", false) else {
        return;
    };
    assert!(
        lines.iter().any(|l| l.contains("backend vulkan")),
        "{test}: not on Vulkan\n{lines:?}"
    );
    check_frames_and_counters(test, &lines);
}
