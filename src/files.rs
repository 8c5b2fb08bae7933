//! The names of the weight files in a run directory (checkpoints, pretraining, `train-wm`).
//!
//! Both are safetensors files, and say so: [`POLICY`] and [`WORLD_MODEL`]. Runs written
//! before they were named so (`policy.ckpt`, `world_model.ckpt`, the same bytes) still load
//! and resume: [`existing`] finds a file under either name.

use std::path::{Path, PathBuf};

/// The policy's checkpoint file (its weights, optimiser and normalisers).
pub const POLICY: &str = "policy.safetensors";
/// The world model's checkpoint file.
pub const WORLD_MODEL: &str = "world_model.safetensors";

/// The name each file had before it was named for its format.
fn legacy(name: &str) -> Option<&'static str> {
    match name {
        POLICY => Some("policy.ckpt"),
        WORLD_MODEL => Some("world_model.ckpt"),
        _ => None,
    }
}

/// The path to read `name` from in `dir`: `dir/name`, or its old name where only that
/// exists (a run written by an earlier wmrun). New files are always written as `dir/name`.
pub fn existing(dir: &Path, name: &str) -> PathBuf {
    let path = dir.join(name);
    if !path.exists()
        && let Some(old) = legacy(name).map(|o| dir.join(o))
        && old.exists()
    {
        return old;
    }
    path
}

/// Every name `name` may have in a directory: its own and its old one.
pub fn names(name: &str) -> impl Iterator<Item = &str> {
    std::iter::once(name).chain(legacy(name))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn old_names_are_found_and_new_ones_win() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(existing(dir.path(), POLICY), dir.path().join(POLICY));
        std::fs::write(dir.path().join("policy.ckpt"), b"old").unwrap();
        assert_eq!(existing(dir.path(), POLICY), dir.path().join("policy.ckpt"));
        std::fs::write(dir.path().join(POLICY), b"new").unwrap();
        assert_eq!(existing(dir.path(), POLICY), dir.path().join(POLICY));
        assert_eq!(
            names(WORLD_MODEL).collect::<Vec<_>>(),
            [WORLD_MODEL, "world_model.ckpt"]
        );
    }
}
