//! `cfg(shellmarch_avx512)` — the AVX-512 tet walk (`src/simd.rs`) — where rustc has the
//! AVX-512 intrinsics (1.89 and later); older compilers down to the MSRV build the scalar walk
//! only.

fn main() {
    println!("cargo::rustc-check-cfg=cfg(shellmarch_avx512)");
    println!("cargo::rerun-if-changed=build.rs");
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into());
    let minor = std::process::Command::new(rustc)
        .arg("--version")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .and_then(|v| {
            v.split_whitespace()
                .nth(1)?
                .split('.')
                .nth(1)?
                .parse::<u32>()
                .ok()
        });
    if minor.is_some_and(|m| m >= 89) {
        println!("cargo::rustc-cfg=shellmarch_avx512");
    }
}
