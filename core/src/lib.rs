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
//! - [`mutate`]: bounded, seeded fuzzing of decoders of outside bytes.

#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod batch;
pub mod check;
pub mod dataset;
pub mod env;
pub mod error;
pub mod fence;
pub mod mutate;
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

/// Writes `bytes` to `path` atomically and durably: a temporary file in the same directory,
/// flushed to disk, renamed over `path`, then the directory flushed so the rename itself
/// survives a power cut. A crash leaves either the old file or the new one.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> Result<()> {
    let tmp = write_temp(path, bytes)?;
    persist(&tmp, path)
}

/// Writes `bytes` to `path` only if no file is there, atomically and durably; returns
/// `Ok(false)` (writing nothing) when `path` exists, so that two writers choosing the same
/// name never replace each other's file.
pub fn write_new(path: &std::path::Path, bytes: &[u8]) -> Result<bool> {
    let tmp = write_temp(path, bytes)?;
    let linked = std::fs::hard_link(&tmp, path);
    let _ = std::fs::remove_file(&tmp);
    match linked {
        Ok(()) => {
            sync_dir(path)?;
            Ok(true)
        }
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(false),
        Err(e) => Err(Error::Io(format!("cannot write {}: {e}", path.display()))),
    }
}

/// Renames the finished, already flushed file `tmp` over `path` and flushes the directory
/// (the last step of an atomic write whose temporary file another library wrote; call
/// [`sync_file`] on it first).
pub fn persist(tmp: &std::path::Path, path: &std::path::Path) -> Result<()> {
    std::fs::rename(tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(tmp);
        Error::Io(format!("cannot write {}: {e}", path.display()))
    })?;
    sync_dir(path)
}

/// Flushes a written file to disk.
pub fn sync_file(path: &std::path::Path) -> Result<()> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|e| Error::Io(format!("cannot flush {} to disk: {e}", path.display())))
}

/// Flushes the directory that holds `path` (its entries: creations, renames, removals).
pub fn sync_dir(path: &std::path::Path) -> Result<()> {
    let dir = parent_dir(path);
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| Error::Io(format!("cannot flush directory {} to disk: {e}", dir.display())))
}

fn parent_dir(path: &std::path::Path) -> &std::path::Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."))
}

/// A temporary file beside `path` holding `bytes`, flushed to disk.
fn write_temp(path: &std::path::Path, bytes: &[u8]) -> Result<std::path::PathBuf> {
    use std::io::Write;
    let dir = parent_dir(path);
    std::fs::create_dir_all(dir).map_err(|e| Error::Io(format!("cannot create {}: {e}", dir.display())))?;
    let name = path
        .file_name()
        .ok_or_else(|| Error::Io(format!("{} is not a file path", path.display())))?;
    let tmp = dir.join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::Io(format!("cannot write {}: {e}", path.display()))
    })?;
    Ok(tmp)
}

#[cfg(test)]
mod tests {
    #[test]
    fn write_new_never_replaces_a_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("chunk");
        assert!(super::write_new(&p, b"first").unwrap());
        assert!(!super::write_new(&p, b"second").unwrap());
        assert_eq!(std::fs::read(&p).unwrap(), b"first");
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            1,
            "a temporary file was left"
        );
    }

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
