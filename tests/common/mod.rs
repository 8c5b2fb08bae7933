//! Helpers shared by the integration tests: locating the plugin libraries that
//! `cargo build --workspace` produced, and compiling the C plugins of the corpus.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// `target/<profile>`, the directory holding the binaries and cdylibs of this build.
pub fn artifact_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps/<test>")
        .to_path_buf()
}

/// The path of a workspace cdylib, e.g. `cdylib("wm_env_reach_cdylib")`.
pub fn cdylib(name: &str) -> PathBuf {
    let p = artifact_dir().join(format!("lib{name}.so"));
    assert!(
        p.exists(),
        "{} is missing: the plugin libraries are built by `cargo build --workspace`, which the test command (.ci/test) runs before `cargo test`",
        p.display()
    );
    p
}

/// The repository root.
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Compiles a C source of the repo into a shared library in `out_dir`.
pub fn compile_c_plugin(src: &str, out_dir: &Path) -> PathBuf {
    let src = repo().join(src);
    let out = out_dir.join(format!("lib{}.so", src.file_stem().unwrap().to_string_lossy()));
    let status = Command::new(std::env::var("CC").unwrap_or_else(|_| "cc".into()))
        .args(["-shared", "-fPIC", "-O1", "-Wall", "-Wextra", "-Werror", "-I"])
        .arg(repo().join("core/abi/include"))
        .arg(&src)
        .arg("-o")
        .arg(&out)
        .status()
        .expect("a C compiler (cc) is needed for the C plugin tests");
    assert!(status.success(), "compiling {} failed", src.display());
    out
}

/// Compiles and runs a C program of the repo, returning its stdout.
pub fn run_c_program(src: &str, out_dir: &Path) -> String {
    let src = repo().join(src);
    let exe = out_dir.join(src.file_stem().unwrap());
    let status = Command::new(std::env::var("CC").unwrap_or_else(|_| "cc".into()))
        .args(["-O0", "-Wall", "-Werror", "-I"])
        .arg(repo().join("core/abi/include"))
        .arg(&src)
        .arg("-o")
        .arg(&exe)
        .status()
        .expect("a C compiler (cc) is needed");
    assert!(status.success(), "compiling {} failed", src.display());
    let out = Command::new(&exe).output().expect("run the C program");
    String::from_utf8(out.stdout).unwrap()
}

/// The `wmrun` binary.
pub fn wmrun() -> Command {
    Command::new(env!("CARGO_BIN_EXE_wmrun"))
}

/// Runs `wmrun` with `args`, asserting success (the output is shown on failure); returns stdout.
pub fn run_ok<S: AsRef<std::ffi::OsStr> + std::fmt::Debug>(args: &[S]) -> String {
    let out = wmrun().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "wmrun {args:?} failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// Runs `wmrun` with `args`, asserting that it fails (the output is shown if it does not);
/// returns stderr, where the error is.
pub fn run_err<S: AsRef<std::ffi::OsStr> + std::fmt::Debug>(args: &[S]) -> String {
    let out = wmrun().args(args).output().unwrap();
    assert!(
        !out.status.success(),
        "wmrun {args:?} succeeded but should have failed:\n{}",
        String::from_utf8_lossy(&out.stdout)
    );
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The `eval.json` that `wmrun eval` wrote into a run directory.
pub fn eval_report(run: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(run.join("eval.json")).expect("wmrun eval writes eval.json");
    serde_json::from_str(&text).expect("eval.json is JSON")
}
