//! Records which Python wm-env-gym is built against, and makes binaries find that Python's
//! `libpython` at run time.
//!
//! pyo3 picks the interpreter from `PYO3_PYTHON` (else `python3` on `PATH`) and links its
//! `libpython`. Without an rpath the dynamic loader may pick another `libpython` of the same
//! version at run time (a system one), with another standard library, so this script adds an
//! rpath to the interpreter's `LIBDIR` to this crate's own tests and examples, and passes the
//! directory on (`links = "wmrun_python"`, metadata `libdir`) so that crates linking this one
//! into a binary or a `cdylib` add the same rpath from their build scripts.

use std::process::Command;

fn main() {
    let config = pyo3_build_config::get();
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
    let version = format!("{}.{}", config.version().major, config.version().minor);
    println!("cargo:rustc-env=WM_GYM_PYTHON_VERSION={version}");
    let executable = config.executable().unwrap_or_default().to_string();
    println!("cargo:rustc-env=WM_GYM_BUILD_PYTHON={executable}");
    let soname = (!executable.is_empty())
        .then(|| {
            Command::new(&executable)
                .args([
                    "-c",
                    "import sysconfig; print(sysconfig.get_config_var('INSTSONAME') or '')",
                ])
                .output()
                .ok()
                .filter(|o| o.status.success())
                .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        })
        .flatten()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| format!("libpython{version}.so.1.0"));
    println!("cargo:rustc-env=WM_GYM_LIBPYTHON={soname}");
    let lib_dir = config.lib_dir().unwrap_or_default().to_string();
    println!("cargo:rustc-env=WM_GYM_PYTHON_LIBDIR={lib_dir}");
    if !lib_dir.is_empty() {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib_dir}");
        println!("cargo:libdir={lib_dir}");
    }
}
