//! Checkpoints and resume: `checkpoints/iter-N/` holds the agent and `trainer.json` (the
//! counters, the return window and curve, the trainer's generator, and every env's episode
//! with the actions taken in it, so a resumed run replays each env to where it was), and
//! `checkpoints/best/` the best-evaluated agent. Every file is written complete before it
//! replaces anything, and every number read back is checked before anything is sized by it.

use crate::agent::Agent;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use wm_core::plugin::Json;
use wm_core::vec_env::Replay;
use wm_core::{DType, Error, Result, Space, Tensor};

/// Statistics over the most recent finished episodes.
#[derive(Default, Clone, Serialize, Deserialize)]
pub struct ReturnWindow {
    window: VecDeque<(f64, u64)>,
    cap: usize,
    /// Episodes finished so far.
    pub total: u64,
}

impl ReturnWindow {
    /// A window over the last `cap` episodes.
    pub fn new(cap: usize) -> Self {
        ReturnWindow {
            window: VecDeque::new(),
            cap,
            total: 0,
        }
    }

    /// Adds an episode.
    pub fn push(&mut self, ret: f64, len: u64) {
        self.total += 1;
        self.window.push_back((ret, len));
        while self.window.len() > self.cap {
            self.window.pop_front();
        }
    }

    /// Mean, median and mean length, or `None` before the first episode.
    pub fn summary(&self) -> Option<(f64, f64, f64)> {
        if self.window.is_empty() {
            return None;
        }
        let n = self.window.len() as f64;
        let mean = self.window.iter().map(|x| x.0).sum::<f64>() / n;
        let mut r: Vec<f64> = self.window.iter().map(|x| x.0).collect();
        r.sort_by(|a, b| a.total_cmp(b));
        let median = if r.len() % 2 == 1 {
            r[r.len() / 2]
        } else {
            (r[r.len() / 2 - 1] + r[r.len() / 2]) / 2.0
        };
        let len = self.window.iter().map(|x| x.1 as f64).sum::<f64>() / n;
        Some((mean, median, len))
    }
}

/// A generator's exact position, for checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct RngState {
    pub(crate) seed: Vec<u8>,
    pub(crate) stream: u64,
    /// The 128-bit word position, as a decimal string.
    pub(crate) word_pos: String,
}

impl RngState {
    pub(crate) fn of(r: &ChaCha8Rng) -> Self {
        RngState {
            seed: r.get_seed().to_vec(),
            stream: r.get_stream(),
            word_pos: r.get_word_pos().to_string(),
        }
    }

    pub(crate) fn restore(&self) -> Result<ChaCha8Rng> {
        let seed: [u8; 32] = self
            .seed
            .clone()
            .try_into()
            .map_err(|_| Error::Shape("trainer.json: generator seed must be 32 bytes".into()))?;
        let pos: u128 = self
            .word_pos
            .parse()
            .map_err(|_| Error::Shape("trainer.json: bad generator position".into()))?;
        let mut r = ChaCha8Rng::from_seed(seed);
        r.set_stream(self.stream);
        r.set_word_pos(pos);
        Ok(r)
    }
}

/// One env's place at a checkpoint.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(crate) struct EnvState {
    pub(crate) episode: u64,
    /// The current episode's actions, flattened (f32 or i64 by the action space).
    pub(crate) actions_f32: Vec<f32>,
    pub(crate) actions_i64: Vec<i64>,
    pub(crate) steps: usize,
}

/// `checkpoints/trainer.json`: everything but the models.
#[derive(Clone, Serialize, Deserialize)]
pub(crate) struct TrainerState {
    pub(crate) format: String,
    pub(crate) iteration: u64,
    pub(crate) env_steps: u64,
    pub(crate) returns: ReturnWindow,
    pub(crate) history: Vec<(u64, f64)>,
    pub(crate) rng: RngState,
    pub(crate) envs: Vec<EnvState>,
    /// `[N, S]` world-model states, flattened (empty without a world model).
    pub(crate) wm_state: Vec<f32>,
    pub(crate) wall_time_s: f64,
    /// The best evaluation mean so far (`eval.every`), whose agent is `checkpoints/best`.
    #[serde(default)]
    pub(crate) best_eval: Option<f64>,
    /// Seconds spent in evaluations during training (not in `wall_time_s`).
    #[serde(default)]
    pub(crate) eval_time_s: f64,
}

pub(crate) const TRAINER_FORMAT: &str = "wmrun-trainer-v1";

impl TrainerState {
    /// Refuses state that JSON cannot hold: serde_json writes NaN and infinity as `null`,
    /// which would make the checkpoint unreadable later. Names the value.
    pub(crate) fn check_finite(&self) -> Result<()> {
        let bad = |what: String, v: f64| {
            Error::InvalidValue(format!(
                "the training state holds {v} in {what}: the checkpoint was not written (the last complete one stays)"
            ))
        };
        if let Some((i, (r, _))) = self
            .returns
            .window
            .iter()
            .enumerate()
            .find(|(_, (r, _))| !r.is_finite())
        {
            return Err(bad(format!("the return of recent episode {i}"), *r));
        }
        if let Some((at, r)) = self.history.iter().find(|(_, r)| !r.is_finite()) {
            return Err(bad(
                format!("the return of the episode that ended at env step {at}"),
                *r,
            ));
        }
        if let Some((i, v)) = self.wm_state.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(bad(
                format!("element {i} of the world model's recurrent state"),
                *v as f64,
            ));
        }
        for (what, v) in [("wall_time_s", self.wall_time_s), ("eval_time_s", self.eval_time_s)] {
            if !v.is_finite() {
                return Err(bad(what.into(), v));
            }
        }
        if let Some(b) = self.best_eval.filter(|b| !b.is_finite()) {
            return Err(bad("best_eval".into(), b));
        }
        Ok(())
    }
}

/// Tracks each env's current episode for checkpoints.
pub(crate) struct EpisodeLog {
    pub(crate) episode: Vec<u64>,
    pub(crate) actions: Vec<Vec<Tensor>>,
}

impl EpisodeLog {
    pub(crate) fn new(n: usize) -> Self {
        EpisodeLog {
            episode: vec![0; n],
            actions: vec![Vec::new(); n],
        }
    }

    pub(crate) fn record(&mut self, actions: &Tensor, dones: &[bool]) -> Result<()> {
        for (i, &d) in dones.iter().enumerate() {
            if d {
                self.episode[i] += 1;
                self.actions[i].clear();
            } else {
                self.actions[i].push(actions.view().row(i)?.to_tensor());
            }
        }
        Ok(())
    }

    pub(crate) fn states(&self) -> Vec<EnvState> {
        self.episode
            .iter()
            .zip(&self.actions)
            .map(|(&episode, acts)| {
                let mut s = EnvState {
                    episode,
                    actions_f32: vec![],
                    actions_i64: vec![],
                    steps: acts.len(),
                };
                for a in acts {
                    match (a.as_f32(), a.as_i64()) {
                        (Some(f), _) => s.actions_f32.extend_from_slice(f),
                        (_, Some(i)) => s.actions_i64.extend_from_slice(i),
                        _ => {}
                    }
                }
                s
            })
            .collect()
    }

    pub(crate) fn from_states(states: &[EnvState], action_space: &Space) -> Result<(Self, Vec<Replay>)> {
        let shape = action_space.shape();
        let width = action_space.numel();
        let mut log = EpisodeLog::new(states.len());
        let mut replays = Vec::new();
        for (i, s) in states.iter().enumerate() {
            // The step count comes from the file: it must describe the actions the file holds
            // before anything is sized by it.
            let held = match action_space.dtype() {
                DType::I64 => s.actions_i64.len(),
                _ => s.actions_f32.len(),
            };
            if s.steps.checked_mul(width) != Some(held) {
                return Err(Error::Shape(format!(
                    "trainer.json: env {i} records {} steps but holds {held} action values ({width} per step)",
                    s.steps
                )));
            }
            let mut acts = Vec::with_capacity(s.steps);
            for k in 0..s.steps {
                let a = match action_space.dtype() {
                    DType::F32 => Tensor::from_f32(
                        &shape,
                        s.actions_f32.get(k * width..(k + 1) * width).ok_or_else(bad)?.to_vec(),
                    ),
                    DType::I64 => Tensor::from_i64(
                        &shape,
                        s.actions_i64.get(k * width..(k + 1) * width).ok_or_else(bad)?.to_vec(),
                    ),
                    DType::U8 => return Err(Error::Unsupported("resuming with u8 actions".into())),
                }?;
                acts.push(a);
            }
            log.episode[i] = s.episode;
            log.actions[i] = acts.clone();
            replays.push(Replay {
                episode: s.episode,
                actions: acts,
            });
        }
        Ok((log, replays))
    }
}

fn bad() -> Error {
    Error::Shape("trainer.json: the recorded actions do not match the action space".into())
}

/// The directory of a run's latest complete checkpoint (`checkpoints/iter-N`, named by
/// `checkpoints/latest`).
pub fn latest_checkpoint(run_dir: &Path) -> Result<PathBuf> {
    let root = run_dir.join("checkpoints");
    let latest = root.join("latest");
    let name = std::fs::read_to_string(&latest).map_err(|e| {
        Error::Io(format!(
            "{} has no complete checkpoint ({}: {e}); was the run stopped before its first checkpoint?",
            run_dir.display(),
            latest.display()
        ))
    })?;
    let p = root.join(name.trim());
    if !p.is_dir() {
        return Err(Error::Io(format!(
            "{} names {}, which is missing",
            latest.display(),
            p.display()
        )));
    }
    Ok(p)
}

/// The `--checkpoint` value of the run's agent (the default of `wmrun eval` and `export`).
pub const AGENT: &str = "agent";

/// The checkpoint a `--checkpoint` value names in `run_dir`: `agent` (the default: the run's
/// agent, which is `best` when the run evaluated itself on its validation tracks during
/// training, `eval.every`, and `latest` otherwise), `latest`, or a directory under
/// `checkpoints/` (`best`, `iter-NNNNNNNN`).
pub fn checkpoint_dir(run_dir: &Path, name: &str) -> Result<PathBuf> {
    if name == AGENT {
        let best = run_dir.join("checkpoints").join("best");
        if crate::files::existing(&best, crate::files::POLICY).exists() {
            return Ok(best);
        }
        return latest_checkpoint(run_dir);
    }
    if name == "latest" {
        return latest_checkpoint(run_dir);
    }
    let p = run_dir.join("checkpoints").join(name);
    if !crate::files::existing(&p, crate::files::POLICY).exists() {
        return Err(Error::config(
            "--checkpoint",
            format!("{} holds no checkpoint ({})", p.display(), crate::files::POLICY),
        ));
    }
    Ok(p)
}

/// Makes `ckpt` the latest checkpoint (an atomic rename of the `latest` pointer), then
/// removes the older ones beyond the `keep` newest (0 keeps all) and any newer one (a
/// write a crash left behind). Until the pointer moves, the previous checkpoint stays the
/// latest, so a crash while writing never leaves a mix of two checkpoints.
pub(crate) fn commit_checkpoint(run_dir: &Path, ckpt: &Path, keep: usize) -> Result<()> {
    let root = run_dir.join("checkpoints");
    let name = ckpt.file_name().unwrap_or_default().to_string_lossy().into_owned();
    wm_core::write_atomic(&root.join("latest"), name.as_bytes())?;
    let mut older = Vec::new();
    if let Ok(entries) = std::fs::read_dir(&root) {
        for e in entries.flatten() {
            let n = e.file_name().to_string_lossy().into_owned();
            if !n.starts_with("iter-") || n == name {
                continue;
            }
            // The names are zero-padded, so they sort as their iterations do.
            if n > name {
                let _ = std::fs::remove_dir_all(e.path());
            } else {
                older.push(n);
            }
        }
    }
    older.sort();
    let remove = match keep {
        0 => 0,
        k => older.len().saturating_sub(k - 1),
    };
    for n in &older[..remove] {
        let _ = std::fs::remove_dir_all(root.join(n));
    }
    Ok(())
}

pub(crate) fn read_trainer_state(ckpt: &Path) -> Result<TrainerState> {
    let p = ckpt.join("trainer.json");
    let text = std::fs::read_to_string(&p).map_err(|e| {
        Error::Io(format!(
            "cannot read {} ({e}): the run has no complete checkpoint to resume from",
            p.display()
        ))
    })?;
    parse_trainer_state(&text, &p)
}

/// Parses the text of `trainer.json` (`p` names it in errors).
pub(crate) fn parse_trainer_state(text: &str, p: &Path) -> Result<TrainerState> {
    let st: TrainerState =
        serde_json::from_str(text).map_err(|e| Error::Io(format!("{} is corrupt ({e})", p.display())))?;
    if st.format != TRAINER_FORMAT {
        return Err(Error::Io(format!(
            "{} is `{}`, expected `{TRAINER_FORMAT}`",
            p.display(),
            st.format
        )));
    }
    Ok(st)
}

/// Keeps the metrics lines of iterations up to `iteration` (work after the last checkpoint
/// of a killed run is redone).
pub(crate) fn truncate_metrics(path: &Path, iteration: u64) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<Json>(l)
                .ok()
                .and_then(|j| j.get("iteration").and_then(|i| i.as_u64()))
                .is_some_and(|i| i <= iteration)
        })
        .collect();
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    wm_core::write_atomic(path, out.as_bytes())
}

/// Writes checkpoint `checkpoints/iter-N` of the run in `dir`: the agent, then `st` as
/// `trainer.json` (refused if it holds a value JSON cannot), then makes it the latest,
/// removing older checkpoints only once it is complete.
pub(crate) fn write_checkpoint(dir: &Path, agent: &Agent, st: &TrainerState, keep: usize) -> Result<()> {
    st.check_finite()?;
    let ckpt = dir.join("checkpoints").join(format!("iter-{:08}", st.iteration));
    agent.save(&ckpt)?;
    wm_core::write_atomic(&ckpt.join("trainer.json"), serde_json::to_string(st)?.as_bytes())?;
    commit_checkpoint(dir, &ckpt, keep)
}

/// What `checkpoints/best/best.json` says of the best agent: when it was kept and what it
/// scored on the validation tracks (`eval.seed..`, never `wmrun eval`'s test range).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BestInfo {
    /// The iteration after whose policy update it was evaluated.
    pub iteration: u64,
    /// Env steps (decisions) it had trained for.
    pub env_steps: u64,
    /// Env frames it had trained on (decisions times the action repeat, with pretraining's).
    pub frames: u64,
    /// Mean return on the validation tracks.
    pub validation_mean: f64,
    /// Number of validation tracks.
    pub validation_episodes: usize,
    /// Seed of the first validation track.
    pub validation_seed: u64,
}

/// The name of [`BestInfo`]'s file in `checkpoints/best`.
pub const BEST_INFO: &str = "best.json";

/// Saves `agent` as `<run>/checkpoints/best` with `info`, replacing the previous best only
/// once the new one is complete.
pub(crate) fn save_best(agent: &Agent, dir: &Path, info: &BestInfo) -> Result<()> {
    save_evaluated(agent, dir, "best", info)
}

/// Writes an evaluated agent with what it scored as `checkpoints/<name>` (with `best.json`),
/// replacing any earlier one of that name only once the new one is complete.
pub(crate) fn save_evaluated(agent: &Agent, dir: &Path, name: &str, info: &BestInfo) -> Result<()> {
    let root = dir.join("checkpoints");
    let tmp = root.join(format!("{name}.tmp"));
    let _ = std::fs::remove_dir_all(&tmp);
    agent.save(&tmp)?;
    wm_core::write_atomic(&tmp.join(BEST_INFO), serde_json::to_string_pretty(info)?.as_bytes())?;
    let dest = root.join(name);
    let old = root.join(format!("{name}.old"));
    let _ = std::fs::remove_dir_all(&old);
    if dest.exists() {
        std::fs::rename(&dest, &old).map_err(|e| Error::Io(format!("cannot replace {}: {e}", dest.display())))?;
    }
    std::fs::rename(&tmp, &dest).map_err(|e| Error::Io(format!("cannot write {}: {e}", dest.display())))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// The [`BestInfo`] of checkpoint directory `ckpt`, if it is a best agent that has one.
pub fn best_info(ckpt: &Path) -> Option<BestInfo> {
    let text = std::fs::read_to_string(ckpt.join(BEST_INFO)).ok()?;
    serde_json::from_str(&text).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trainer_state_with_absurd_step_counts_is_an_error_not_an_allocation() {
        let space = Space::discrete(5);
        let state = |steps: usize, actions: Vec<i64>| EnvState {
            episode: 3,
            actions_f32: vec![],
            actions_i64: actions,
            steps,
        };
        let (log, replays) = EpisodeLog::from_states(&[state(2, vec![1, 4])], &space).unwrap();
        assert_eq!((log.episode[0], replays[0].actions.len()), (3, 2));
        for bad in [state(usize::MAX, vec![1]), state(1 << 40, vec![]), state(3, vec![1, 4])] {
            let e = EpisodeLog::from_states(&[bad], &space).err().unwrap().to_string();
            assert!(e.contains("trainer.json") && e.contains("action values"), "{e}");
        }
    }

    /// Corrupted `trainer.json` files are errors on the way a resume reads them (parse, the
    /// envs' episodes, the generator), never panics or huge allocations.
    #[test]
    fn corrupted_trainer_states_never_panic() {
        let mut returns = ReturnWindow::new(4);
        returns.push(812.5, 250);
        returns.push(-31.0, 90);
        let st = TrainerState {
            format: TRAINER_FORMAT.into(),
            iteration: 20,
            env_steps: 40_960,
            returns,
            history: vec![(2048, 812.5), (4096, -31.0)],
            rng: RngState::of(&ChaCha8Rng::seed_from_u64(7)),
            envs: (0..3)
                .map(|i| EnvState {
                    episode: i,
                    actions_f32: vec![],
                    actions_i64: vec![1, 3, 3, 0],
                    steps: 4,
                })
                .collect(),
            wm_state: vec![0.25; 6],
            wall_time_s: 61.5,
            best_eval: Some(805.0),
            eval_time_s: 4.0,
        };
        let valid = vec![
            serde_json::to_vec_pretty(&st).unwrap(),
            serde_json::to_vec(&st).unwrap(),
        ];
        let space = Space::discrete(5);
        let path = Path::new("trainer.json");
        let t = wm_core::mutate::fuzz("trainer.json", &valid, 3_000, 21, |b| {
            let Ok(text) = std::str::from_utf8(b) else {
                return false;
            };
            parse_trainer_state(text, path)
                .and_then(|st| {
                    EpisodeLog::from_states(&st.envs, &space)?;
                    st.rng.restore()
                })
                .is_ok()
        });
        assert!(t.refused > 1_000, "{t}");
    }

    /// `run.keep_checkpoints`: the newest N (0: all) of the periodic checkpoints stay, the
    /// pointer names the one just written, and `best` and newer leftovers are not kept
    /// by mistake.
    #[test]
    fn commits_keep_the_newest_checkpoints() {
        let dir = std::env::temp_dir().join(format!("wmrun-keep-{}", std::process::id()));
        let root = dir.join("checkpoints");
        let kept = |keep: usize, upto: u64| {
            let _ = std::fs::remove_dir_all(&dir);
            std::fs::create_dir_all(root.join("best")).unwrap();
            // A leftover of a crashed write, newer than anything committed here.
            std::fs::create_dir_all(root.join("iter-00000090")).unwrap();
            for it in (10..=upto).step_by(10) {
                let ckpt = root.join(format!("iter-{it:08}"));
                std::fs::create_dir_all(&ckpt).unwrap();
                commit_checkpoint(&dir, &ckpt, keep).unwrap();
                let latest = std::fs::read_to_string(root.join("latest")).unwrap();
                assert_eq!(latest, format!("iter-{it:08}"));
            }
            let mut names: Vec<String> = std::fs::read_dir(&root)
                .unwrap()
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n != "latest")
                .collect();
            names.sort();
            names
        };
        assert_eq!(kept(1, 50), ["best", "iter-00000050"]);
        assert_eq!(kept(2, 50), ["best", "iter-00000040", "iter-00000050"]);
        assert_eq!(kept(3, 20), ["best", "iter-00000010", "iter-00000020"]);
        let all: Vec<String> = std::iter::once("best".to_string())
            .chain((10..=50).step_by(10).map(|i| format!("iter-{i:08}")))
            .collect();
        assert_eq!(kept(0, 50), all);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
