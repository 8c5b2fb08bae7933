//! What a run writes as it goes (phase 6 of the training loop): one line of `metrics.jsonl`
//! per iteration, the same scalars in TensorBoard event files, and the learning curve.

use crate::plot;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use wm_core::plugin::Json;
use wm_core::{Error, Result};

/// One iteration's metrics, in the order they are written.
#[derive(Default)]
pub(crate) struct MetricsLine {
    line: serde_json::Map<String, Json>,
    scalars: Vec<(String, f64)>,
}

impl MetricsLine {
    /// A line starting with the counters every line has.
    pub(crate) fn new(iteration: u64, env_steps: u64, episodes: u64) -> Self {
        let mut line = serde_json::Map::new();
        line.insert("iteration".into(), Json::from(iteration));
        line.insert("env_steps".into(), Json::from(env_steps));
        line.insert("episodes".into(), Json::from(episodes));
        MetricsLine {
            line,
            scalars: Vec::new(),
        }
    }

    /// Adds a scalar (also written to TensorBoard).
    pub(crate) fn put(&mut self, key: impl Into<String>, v: f64) {
        let key = key.into();
        self.line.insert(key.clone(), Json::from(v));
        self.scalars.push((key, v));
    }

    /// Adds every metric of `m`, each key prefixed with `prefix`.
    pub(crate) fn put_all(&mut self, prefix: &str, m: &wm_core::Metrics) {
        for (k, v) in m {
            self.put(format!("{prefix}{k}"), *v);
        }
    }
}

/// The run's metrics file, TensorBoard writer and curve files.
pub(crate) struct RunLog {
    dir: PathBuf,
    metrics: File,
    tb: Option<wm_tensorboard::EventWriter>,
}

impl RunLog {
    /// Opens `dir/metrics.jsonl` for appending and, with `tensorboard`, the event files.
    pub(crate) fn open(dir: &Path, tensorboard: bool) -> Result<Self> {
        let metrics = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(dir.join("metrics.jsonl"))
            .map_err(|e| Error::Io(format!("cannot open metrics file: {e}")))?;
        let tb = if tensorboard {
            Some(
                wm_tensorboard::EventWriter::create(&dir.join("tensorboard"))
                    .map_err(|e| Error::Io(format!("cannot write TensorBoard events in {}: {e}", dir.display())))?,
            )
        } else {
            None
        };
        Ok(RunLog {
            dir: dir.to_path_buf(),
            metrics,
            tb,
        })
    }

    /// Puts the pretrained world model's reconstructions (if there are any) into TensorBoard.
    pub(crate) fn pretraining_pictures(&mut self) -> Result<()> {
        let Some(w) = &mut self.tb else { return Ok(()) };
        let png = self.dir.join("pretrain").join("reconstructions.png");
        if let Ok(bytes) = std::fs::read(&png)
            && bytes.len() > 24
            && bytes.starts_with(b"\x89PNG")
        {
            let be = |i: usize| u32::from_be_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
            w.image_png("world_model/reconstructions", 0, &bytes, be(20), be(16), 3)
                .map_err(tb_err)?;
        }
        Ok(())
    }

    /// Writes one iteration's line, at `env_steps` in TensorBoard, with the evaluation's
    /// recorded episode `eval_gif` (which TensorBoard's image dashboard plays) if there is one.
    pub(crate) fn write(&mut self, m: MetricsLine, env_steps: u64, eval_gif: Option<&Path>) -> Result<()> {
        // JSON has no NaN: such values are written as null.
        writeln!(self.metrics, "{}", Json::Object(m.line))
            .map_err(|e| Error::Io(format!("cannot write metrics: {e}")))?;
        let Some(w) = &mut self.tb else { return Ok(()) };
        let v: Vec<(&str, f64)> = m
            .scalars
            .iter()
            .filter(|(_, v)| v.is_finite())
            .map(|(k, v)| (k.as_str(), *v))
            .collect();
        w.scalars(env_steps as i64, &v).map_err(tb_err)?;
        if let Some(gif) = eval_gif {
            let bytes = std::fs::read(gif).map_err(|e| Error::Io(format!("cannot read {}: {e}", gif.display())))?;
            if bytes.len() >= 10 {
                let (width, height) = (
                    u16::from_le_bytes([bytes[6], bytes[7]]),
                    u16::from_le_bytes([bytes[8], bytes[9]]),
                );
                w.image_gif("eval/episode", env_steps as i64, &bytes, height.into(), width.into())
                    .map_err(tb_err)?;
            }
        }
        w.flush().map_err(tb_err)
    }

    /// Redraws `curve.svg` and `curve.png`. A chart that cannot be drawn (no font for its
    /// labels) is reported once and training goes on: the curve is a view of metrics.jsonl.
    pub(crate) fn draw_curves(&self, title: &str, history: &[(u64, f64)], smooth: usize) {
        static WARNED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
        let drawn = plot::curve(&self.dir.join("curve.svg"), title, history, smooth)
            .and_then(|_| plot::curve(&self.dir.join("curve.png"), title, history, smooth));
        if let Err(e) = drawn
            && !WARNED.swap(true, std::sync::atomic::Ordering::Relaxed)
        {
            eprintln!("warning: no learning curve drawn ({e}); metrics.jsonl has every number");
        }
    }
}

fn tb_err(e: impl std::fmt::Display) -> Error {
    Error::Io(format!("cannot write TensorBoard events: {e}"))
}
