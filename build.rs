//! Builds the fused CUDA kernels (src/model/kernels.cu) to PTX when the `cuda` feature is
//! on (docs/device.md, "Fused kernels and the warm-up"); a CPU build compiles nothing.
//! Env: CUDA_ROOT (nvcc is CUDA_ROOT/bin/nvcc, else the one on PATH) and CUDA_COMPUTE_CAP
//! (90 for the H100/H200 when unset; 87 for a Jetson Orin).
use std::path::PathBuf;
use std::process::Command;

fn main() {
    println!("cargo::rerun-if-changed=src/model/kernels.cu");
    println!("cargo::rerun-if-env-changed=CUDA_ROOT");
    println!("cargo::rerun-if-env-changed=CUDA_COMPUTE_CAP");
    if std::env::var_os("CARGO_FEATURE_CUDA").is_none() {
        return;
    }
    let nvcc = match std::env::var_os("CUDA_ROOT") {
        Some(root) => PathBuf::from(root).join("bin/nvcc"),
        None => PathBuf::from("nvcc"),
    };
    let cap = std::env::var("CUDA_COMPUTE_CAP").unwrap_or_else(|_| "90".into());
    let out = PathBuf::from(std::env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    let status = Command::new(&nvcc)
        .args([
            "--ptx",
            "-O3",
            "-std=c++17",
            &format!("-arch=compute_{cap}"),
        ])
        .arg("src/model/kernels.cu")
        .arg("-o")
        .arg(out.join("kernels.ptx"))
        .status();
    match status {
        Ok(s) if s.success() => {}
        Ok(s) => panic!("{} failed on src/model/kernels.cu ({s})", nvcc.display()),
        Err(e) => panic!(
            "cannot run {} ({e}): set CUDA_ROOT or put nvcc on PATH (docs/device.md, \"Building\")",
            nvcc.display()
        ),
    }
}
