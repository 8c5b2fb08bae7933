//! With the `python` feature, gives the `wmrun` binary (and the package's tests) an rpath to
//! the libpython that the `gym:` bridge links, which wm-env-gym's build script passes on as
//! `DEP_WMRUN_PYTHON_LIBDIR`: without it the loader may pick another libpython at run time.

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_WMRUN_PYTHON_LIBDIR");
    if let Ok(dir) = std::env::var("DEP_WMRUN_PYTHON_LIBDIR") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
