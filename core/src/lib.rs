//! # wm-core
//!
//! The interfaces every part of wmrun speaks, and nothing heavy: no tensor library, physics,
//! networking or Python. Plugins depend on this crate; the C ABI in `wm-abi` carries these
//! same interfaces across shared-library boundaries.
//!
//! - [`space`]: gymnasium-style spaces (`Box`, `Discrete`, `MultiDiscrete`).
//! - [`tensor`]: shape + typed contiguous data, batch-first.
//! - [`env`]: the [`Env`] contract (host-owned buffers) and the [`EnvGuard`] every host uses.
//! - [`vec_env`]: N envs on threads with `SAME_STEP` autoreset and episode statistics.
//! - [`policy`], [`world_model`]: the learner and model interfaces.
//! - [`plugin`]: plugin descriptors and config parsing with key-naming errors.
//! - [`check`]: the conformance suite behind `wmrun check`.
//! - [`dataset`]: rollout datasets on disk (atomic, appendable chunk files).

#![warn(missing_docs)]

pub mod batch;
pub mod check;
pub mod dataset;
pub mod env;
pub mod error;
pub mod plugin;
pub mod policy;
pub mod space;
pub mod tensor;
pub mod vec_env;
pub mod world_model;

pub use batch::{Metrics, TensorDict};
pub use env::{Env, EnvExt, EnvGuard, EnvSpec, Info, Transition};
pub use error::{Error, Result, status};
pub use plugin::{Factory, Json, PluginKind, StaticPlugin};
pub use policy::{ActMode, ActOutput, Policy, PolicyContext, PolicySpec};
pub use space::{BoxSpace, Space};
pub use tensor::{DType, Tensor, TensorView, TensorViewMut};
pub use vec_env::{EpisodeStats, VecEnv, VecStep};
pub use world_model::{Mixture, Prediction, WorldModel, WorldModelContext, WorldModelSpec};

/// Writes `bytes` to `path` atomically: a temporary file in the same directory, flushed to
/// disk, then renamed over `path`. A crash leaves either the old file or the new one.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| Error::Io(format!("cannot create {}: {e}", dir.display())))?;
    let name = path
        .file_name()
        .ok_or_else(|| Error::Io(format!("{} is not a file path", path.display())))?;
    let tmp = dir.join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::Io(format!("cannot write {}: {e}", path.display()))
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn write_atomic_replaces_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a/b.bin");
        super::write_atomic(&p, b"one").unwrap();
        super::write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        let names: Vec<_> = std::fs::read_dir(p.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }
}
