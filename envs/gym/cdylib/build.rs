//! Gives the plugin library an rpath to the `libpython` that wm-env-gym was built against
//! (its build script passes the directory on as `DEP_WMRUN_PYTHON_LIBDIR`).

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_WMRUN_PYTHON_LIBDIR");
    if let Ok(dir) = std::env::var("DEP_WMRUN_PYTHON_LIBDIR") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
