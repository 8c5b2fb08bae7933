//! The real TensorBoard reads the event files wm-tensorboard writes: the scalars and a PNG
//! image come back from TensorBoard's own loaders (which also verify every record's checksums).
//!
//! It runs the project venv's Python (`<repo>/.venv/bin/python`, made by `bash .ci/test` from
//! requirements.txt, which pins `tensorboard`). Without tensorboard there the test fails, unless
//! `WMRUN_NO_PYTHON=1` is set, which turns that failure into a skip.

use std::path::{Path, PathBuf};
use std::process::Command;
use wm_tensorboard::EventWriter;

/// `<repo>/.venv/bin/python` (this crate is `<repo>/core/tensorboard`).
fn venv_python() -> PathBuf {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    let repo = manifest
        .parent()
        .and_then(Path::parent)
        .expect("core/tensorboard is two levels down");
    repo.join(".venv/bin/python")
}

/// A `width` x `height` RGB PNG of a colour ramp.
fn tiny_png(width: u32, height: u32) -> Vec<u8> {
    let pixels: Vec<u8> = (0..width * height)
        .flat_map(|i| [(i * 40) as u8, 255 - (i * 20) as u8, 128])
        .collect();
    let mut bytes = Vec::new();
    let mut enc = png::Encoder::new(&mut bytes, width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().unwrap();
    w.write_image_data(&pixels).unwrap();
    w.finish().unwrap();
    bytes
}

/// Loads a logdir as `tensorboard --logdir` does and prints what it found as JSON: the legacy
/// loader (`event_accumulator`, values as written) and the one the TensorBoard server's Python
/// path uses (`plugin_event_accumulator`, values converted to the scalars and images plugins).
const SCRIPT: &str = r#"
import json, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.backend.event_processing import plugin_event_accumulator

acc = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0, "images": 0})
acc.Reload()
tags = acc.Tags()
plugins = plugin_event_accumulator.EventAccumulator(sys.argv[1])
plugins.Reload()
print(json.dumps({
    "scalars": {t: [[e.step, e.value] for e in acc.Scalars(t)] for t in tags["scalars"]},
    "images": {t: [[e.step, e.height, e.width, e.encoded_image_string.hex()] for e in acc.Images(t)]
               for t in tags["images"]},
    "plugin_scalars": sorted(plugins.PluginTagToContent("scalars")),
    "plugin_images": sorted(plugins.PluginTagToContent("images")),
}))
"#;

#[test]
fn tensorboard_reads_our_scalars_and_images() {
    let python = venv_python();
    let import = Command::new(&python).args(["-c", "import tensorboard"]).output();
    if !import.as_ref().is_ok_and(|o| o.status.success()) {
        let why = match &import {
            Ok(o) => String::from_utf8_lossy(&o.stderr).trim().to_string(),
            Err(e) => e.to_string(),
        };
        if std::env::var("WMRUN_NO_PYTHON").is_ok_and(|v| v == "1") {
            eprintln!(
                "notice: skipping the TensorBoard check (WMRUN_NO_PYTHON=1): {} cannot import tensorboard",
                python.display()
            );
            return;
        }
        panic!(
            "{} cannot import tensorboard ({why}): run `bash .ci/test`, which rebuilds .venv from \
             requirements.txt (or set WMRUN_NO_PYTHON=1 to skip this test)",
            python.display()
        );
    }

    let dir = tempfile::tempdir().unwrap();
    let logdir = dir.path().join("runs").join("wm");
    let png = tiny_png(5, 3);
    {
        let mut w = EventWriter::create(&logdir).unwrap();
        w.scalar("loss/total", 7, 0.375).unwrap();
        w.scalars(9, &[("loss/total", 0.25), ("return/mean", -12.5)]).unwrap();
        w.image_png("reconstructions", 9, &png, 3, 5, 3).unwrap();
        // Dropped without an explicit flush: the drop flushes.
    }

    let out = Command::new(&python)
        .arg("-c")
        .arg(SCRIPT)
        .arg(&logdir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "tensorboard failed to load {}:\n{}",
        logdir.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("crc32") && !stderr.contains("DataLoss"),
        "tensorboard complained about the records:\n{stderr}"
    );
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        got["scalars"],
        serde_json::json!({"loss/total": [[7, 0.375], [9, 0.25]], "return/mean": [[9, -12.5]]}),
        "{got}"
    );
    let hex: String = png.iter().map(|b| format!("{b:02x}")).collect();
    assert_eq!(
        got["images"],
        serde_json::json!({"reconstructions": [[9, 3, 5, hex]]}),
        "{got}"
    );
    assert_eq!(
        got["plugin_scalars"],
        serde_json::json!(["loss/total", "return/mean"]),
        "{got}"
    );
    assert_eq!(got["plugin_images"], serde_json::json!(["reconstructions"]), "{got}");
}
