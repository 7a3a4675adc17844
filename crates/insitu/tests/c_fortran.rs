//! The C test program (`tests/c/render_cube.c`) and the Fortran one
//! (`tests/fortran/render_cube.F90`, through `fortran/shellmarch_insitu.F90`), compiled against
//! this build's `libshellmarch_insitu.so` and run. Each prints SKIP only when its compiler is
//! missing, and fails then too under `CI=true`.

use std::path::{Path, PathBuf};
use std::process::Command;

fn crate_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The directory holding this build's cdylib: the test binary's own `deps/`, where the same
/// build (profile and features) put it.
fn lib_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap().to_path_buf();
    assert!(
        dir.join("libshellmarch_insitu.so").exists(),
        "{}: no libshellmarch_insitu.so (the cdylib of this build)",
        dir.display()
    );
    dir
}

fn on_path(name: &str) -> Option<PathBuf> {
    std::env::var_os("PATH").and_then(|p| {
        std::env::split_paths(&p)
            .map(|d| d.join(name))
            .find(|p| p.exists())
    })
}

/// The compiler, or `None` after a SKIP line (a failure under `CI=true`).
fn compiler(test: &str, name: &str) -> Option<PathBuf> {
    let found = on_path(name);
    if found.is_none() {
        let why = format!("{name} not found");
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "{test}: {why} and CI=true"
        );
        println!("SKIP {test}: {why}");
    }
    found
}

fn run(test: &str, exe: &Path) {
    let mut cmd = if cfg!(feature = "mpi") {
        let mpirun = on_path("mpirun").expect("mpirun (this build has MPI)");
        let mut c = Command::new(mpirun);
        c.args(["--oversubscribe", "-np", "1"]).arg(exe);
        c.env("OMPI_ALLOW_RUN_AS_ROOT", "1")
            .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1");
        c
    } else {
        Command::new(exe)
    };
    // cargo's LD_LIBRARY_PATH names target/<profile>/, where another build's cdylib (other
    // features) may lie: this build's comes first.
    cmd.env("LD_LIBRARY_PATH", lib_dir());
    let o = cmd.output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{test}: {exe:?} failed\n{out}\n{err}");
    assert!(out.contains(": ok"), "{test}: no ok line\n{out}\n{err}");
}

fn compile(cc: &Path, args: &[&str], out: &Path, what: &str) {
    let lib = lib_dir();
    let mut c = Command::new(cc);
    c.args(args);
    if cfg!(feature = "mpi") {
        c.arg("-DSHELLMARCH_INSITU_MPI");
    }
    c.arg("-o").arg(out).arg(format!("-L{}", lib.display()));
    c.arg("-lshellmarch_insitu")
        .arg(format!("-Wl,-rpath,{}", lib.display()));
    c.arg("-lm");
    let o = c.output().unwrap();
    assert!(
        o.status.success(),
        "{what}: compiling failed\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn c_program_renders_a_cube() {
    let test = "c_program_renders_a_cube";
    let name = if cfg!(feature = "mpi") { "mpicc" } else { "cc" };
    let Some(cc) = compiler(test, name) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let exe = dir.path().join("render_cube");
    let src = crate_dir().join("tests/c/render_cube.c");
    let inc = format!("-I{}", crate_dir().join("include").display());
    compile(
        &cc,
        &["-std=c99", "-Wall", "-Werror", &inc, src.to_str().unwrap()],
        &exe,
        test,
    );
    run(test, &exe);
}

#[test]
fn fortran_program_renders_a_cube() {
    let test = "fortran_program_renders_a_cube";
    let name = if cfg!(feature = "mpi") {
        "mpifort"
    } else {
        "gfortran"
    };
    let Some(fc) = compiler(test, name) else {
        return;
    };
    // mpifort is only a wrapper: it needs gfortran behind it.
    if cfg!(feature = "mpi") && compiler(test, "gfortran").is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let exe = dir.path().join("render_cube_f");
    let module = crate_dir().join("fortran/shellmarch_insitu.F90");
    let src = crate_dir().join("tests/fortran/render_cube.F90");
    let jdir = format!("-J{}", dir.path().display());
    compile(
        &fc,
        &[
            "-cpp",
            "-Wall",
            &jdir,
            module.to_str().unwrap(),
            src.to_str().unwrap(),
        ],
        &exe,
        test,
    );
    run(test, &exe);
}
