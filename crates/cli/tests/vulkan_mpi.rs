//! The Vulkan backend alone and under `mpirun`: one rank composites on the device
//! (`shellmarch_gpu::frame`), four ranks render on the device ending in fragment lists and
//! composite through the MPI deep compositor, and with
//! `fragments = "all"` the images are the same bits (same fragments, same merge order, the same
//! `over` arithmetic), on lavapipe in CI.

use std::path::{Path, PathBuf};
use std::process::Command;

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_shellmarch"))
}

fn shellmarch(args: &[&str], dir: &Path) {
    let o = Command::new(bin())
        .args(args)
        .current_dir(dir)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "shellmarch {args:?} failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn skip(why: &str, var: &str) {
    if std::env::var(var).as_deref() == Ok("1") {
        panic!("{why} and {var}=1");
    }
    eprintln!("SKIP vulkan_one_rank_on_the_device_equals_four_mpi_ranks: {why}");
}

fn report(dir: &Path, name: &str) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join(name)).unwrap()).unwrap()
}

#[test]
fn vulkan_one_rank_on_the_device_equals_four_mpi_ranks() {
    if !cfg!(feature = "mpi") {
        return skip(
            "the binary was built without the `mpi` feature",
            "SHELLMARCH_REQUIRE_MPI",
        );
    }
    let Some(mpirun) = std::env::var_os("PATH").and_then(|p| {
        std::env::split_paths(&p)
            .map(|d| d.join("mpirun"))
            .find(|p| p.exists())
    }) else {
        return skip("mpirun not found", "SHELLMARCH_REQUIRE_MPI");
    };
    if let Err(e) =
        shellmarch_render::gpu_frame::open_device(true, &shellmarch_testkit::device_options())
    {
        return skip(&format!("no Vulkan device: {e}"), "SHELLMARCH_REQUIRE_GPU");
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    shellmarch(
        &[
            "generate",
            "lander",
            "--elements",
            "8000",
            "--clusters",
            "4",
            "--partition",
            "interleaved",
            "--seed",
            "5",
            "-o",
            "m.pvtu",
        ],
        d,
    );
    std::fs::write(
        d.join("s.toml"),
        "[mesh]\npath = \"m.pvtu\"\nfield = \"pressure\"\n[camera]\neye = [18.0, -22.0, 9.0]\ntarget = [2.0, 0.0, 0.0]\nwidth = 64\nheight = 48\n[transfer_function]\npoints = [[0.0, 0.1, 0.2, 0.9, 0.05], [0.5, 0.9, 0.9, 0.9, 0.2], [1.0, 0.8, 0.05, 0.02, 0.9]]\nunit_distance = 2.0\n[render]\nbackend = \"vulkan\"\ntraversal = \"compute_bvh\"\nfragments = \"all\"\ncompositor = \"deep\"\n",
    )
    .unwrap();
    shellmarch(
        &["render", "s.toml", "-o", "one.exr", "--report", "one.json"],
        d,
    );
    let one = report(d, "one.json");
    assert_eq!(one["per_rank"][0]["device_frame"], "yes");
    let o = Command::new(mpirun)
        .args(["--oversubscribe", "-np", "4"])
        .arg(bin())
        .args([
            "render",
            "s.toml",
            "-o",
            "four.exr",
            "--report",
            "four.json",
        ])
        .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .env("OMPI_MCA_mpi_yield_when_idle", "1")
        .env("OMPI_MCA_btl", "self,vader")
        .env("RAYON_NUM_THREADS", "1")
        .current_dir(d)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "mpirun -np 4 failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let four = report(d, "four.json");
    assert_eq!(four["ranks"], 4);
    // Four ranks: the frame on the device ending in fragment lists for the MPI compositor.
    let ranks = four["per_rank"].as_array().unwrap();
    assert_eq!(ranks.len(), 4);
    for r in ranks {
        assert_eq!(r["device_frame"], "yes: fragment lists");
    }
    assert_eq!(one["lost_segments"], 0);
    assert_eq!(four["lost_segments"], 0);
    let read = |n: &str| {
        shellmarch_render::output::read_exr_channels(&d.join(n))
            .unwrap()
            .channels
    };
    let (a, b) = (read("one.exr"), read("four.exr"));
    for c in ["R", "G", "B", "A", "Z", "fragments"] {
        let same = a[c]
            .iter()
            .zip(&b[c])
            .all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(
            same,
            "channel {c}: 1 rank on the device differs from 4 MPI ranks"
        );
    }
}
