//! The conformance suite: gymnasium's `check_env`, stricter, for envs, policies and world
//! models. Every check reports what was expected and what came; panics are caught and
//! reported as failures, so a broken plugin cannot take the checker down.
//!
//! Env checks compare **copies** of every observation, and hand the env a buffer filled with
//! fresh noise before every call: an env that does not write its whole observation, that
//! reads its buffer, or that keeps state anywhere but in itself fails the determinism check.

use crate::batch::{TensorDict, rollout, sequences};
use crate::env::{Env, EnvGuard, EnvSpec, Info};
use crate::policy::{ActMode, Policy, PolicyContext};
use crate::space::Space;
use crate::tensor::{DType, Tensor};
use crate::world_model::{WorldModel, WorldModelContext};
use crate::{Error, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::fmt;
use std::panic::{AssertUnwindSafe, catch_unwind};

/// The outcome of one check.
#[derive(Clone, Debug, PartialEq)]
pub struct CheckResult {
    /// Short name of the check.
    pub name: String,
    /// Passed, failed, or skipped (with the reason).
    pub outcome: Outcome,
}

/// Passed, failed or skipped.
#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    /// The check passed.
    Pass,
    /// The check failed: what was expected and what came.
    Fail(String),
    /// The check does not apply (the reason).
    Skip(String),
}

/// Every check run against one plugin.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CheckReport {
    /// What was checked (`env reach`).
    pub subject: String,
    /// The checks in the order they ran.
    pub results: Vec<CheckResult>,
}

impl CheckReport {
    fn new(subject: impl Into<String>) -> Self {
        CheckReport {
            subject: subject.into(),
            results: Vec::new(),
        }
    }

    fn record(&mut self, name: &str, outcome: Outcome) {
        self.results.push(CheckResult {
            name: name.to_string(),
            outcome,
        });
    }

    fn pass(&mut self, name: &str) {
        self.record(name, Outcome::Pass)
    }

    fn fail(&mut self, name: &str, why: impl Into<String>) {
        self.record(name, Outcome::Fail(why.into()))
    }

    fn record_result(&mut self, name: &str, r: Result<()>) -> bool {
        match r {
            Ok(()) => {
                self.pass(name);
                true
            }
            Err(e) => {
                self.fail(name, e.to_string());
                false
            }
        }
    }

    /// True when no check failed.
    pub fn passed(&self) -> bool {
        self.failures().next().is_none()
    }

    /// The failed checks.
    pub fn failures(&self) -> impl Iterator<Item = &CheckResult> {
        self.results.iter().filter(|r| matches!(r.outcome, Outcome::Fail(_)))
    }

    /// The failure message of check `name`, if it failed.
    pub fn failure(&self, name: &str) -> Option<&str> {
        self.results.iter().find_map(|r| match &r.outcome {
            Outcome::Fail(m) if r.name == name => Some(m.as_str()),
            _ => None,
        })
    }
}

impl fmt::Display for CheckReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "conformance of {}", self.subject)?;
        for r in &self.results {
            match &r.outcome {
                Outcome::Pass => writeln!(f, "  ok    {}", r.name)?,
                Outcome::Skip(why) => writeln!(f, "  skip  {} ({why})", r.name)?,
                Outcome::Fail(why) => writeln!(f, "  FAIL  {}: {why}", r.name)?,
            }
        }
        let failed = self.failures().count();
        write!(
            f,
            "{} checks, {} passed, {} failed",
            self.results.len(),
            self.results.len() - failed,
            failed
        )
    }
}

/// Runs `f`, turning a panic into [`Error::Panic`] with its message.
pub fn catch<T>(f: impl FnOnce() -> Result<T>) -> Result<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(payload) => Err(Error::Panic(panic_message(payload.as_ref()))),
    }
}

/// The message of a panic payload.
pub fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic with a non-string payload".to_string()
    }
}

/// Settings of the env checks.
#[derive(Clone, Debug)]
pub struct EnvCheckOptions {
    /// Steps compared between two runs with the same seed (at least 200 by default).
    pub steps: usize,
    /// The seed of the compared runs.
    pub seed: u64,
    /// Most steps spent driving an episode to its end for the step-after-end check.
    pub max_steps_to_end: usize,
}

impl Default for EnvCheckOptions {
    fn default() -> Self {
        EnvCheckOptions {
            steps: 200,
            seed: 0,
            max_steps_to_end: 20_000,
        }
    }
}

/// Everything recorded of one rollout, as copies.
#[derive(Default)]
struct Recording {
    obs: Vec<Tensor>,
    rewards: Vec<f64>,
    flags: Vec<(bool, bool)>,
    episode_lengths: Vec<u64>,
}

/// Runs `steps` steps from `reset(seed)` with the given actions, resetting (without a seed)
/// after each episode end; every call gets a buffer freshly filled with noise.
fn record(env: &mut EnvGuard<Box<dyn Env>>, seed: u64, actions: &[Tensor], noise_seed: u64) -> Result<Recording> {
    let spec = env.spec_ref().clone();
    let mut noise = ChaCha8Rng::seed_from_u64(noise_seed);
    let fresh = |noise: &mut ChaCha8Rng| {
        let mut buf = spec.observation_space.zeros();
        buf.view_mut().fill_bytes(|| noise.random());
        buf
    };
    let mut rec = Recording::default();
    let mut obs = fresh(&mut noise);
    catch(|| env.reset(Some(seed), &Info::new(), obs.view_mut()))?;
    rec.obs.push(obs);
    let mut len = 0;
    for a in actions {
        let mut obs = fresh(&mut noise);
        let t = catch(|| env.step(a.view(), obs.view_mut()))?;
        len += 1;
        rec.obs.push(obs);
        rec.rewards.push(t.reward);
        rec.flags.push((t.terminated, t.truncated));
        if t.done() {
            rec.episode_lengths.push(len);
            len = 0;
            let mut obs = fresh(&mut noise);
            catch(|| env.reset(None, &Info::new(), obs.view_mut()))?;
            rec.obs.push(obs);
        }
    }
    Ok(rec)
}

fn compare(a: &Recording, b: &Recording) -> Option<String> {
    for (i, (x, y)) in a.rewards.iter().zip(&b.rewards).enumerate() {
        if x.to_bits() != y.to_bits() {
            return Some(format!("reward of step {}: {x} vs {y}", i + 1));
        }
    }
    for (i, (x, y)) in a.flags.iter().zip(&b.flags).enumerate() {
        if x != y {
            return Some(format!("(terminated, truncated) of step {}: {x:?} vs {y:?}", i + 1));
        }
    }
    for (i, (x, y)) in a.obs.iter().zip(&b.obs).enumerate() {
        if let Some(d) = x.view().first_difference(y.view()) {
            return Some(format!("observation {i} (0 = after reset): {d}"));
        }
    }
    None
}

/// Runs every env check. `make` builds a fresh instance (called several times).
pub fn check_env(name: &str, make: &mut dyn FnMut() -> Result<Box<dyn Env>>, opts: &EnvCheckOptions) -> CheckReport {
    let mut report = CheckReport::new(format!("env `{name}`"));
    let mut build = |report: &mut CheckReport, what: &str| -> Option<EnvGuard<Box<dyn Env>>> {
        match catch(&mut *make).and_then(|e| catch(|| EnvGuard::new(e))) {
            Ok(e) => Some(e),
            Err(e) => {
                report.fail(what, format!("could not create the env: {e}"));
                None
            }
        }
    };
    let Some(mut env) = build(&mut report, "create") else {
        return report;
    };
    report.pass("create");
    let spec: EnvSpec = env.spec_ref().clone();
    // EnvGuard::new validated the spaces; record it as a check of its own.
    report.pass("spaces are well formed");

    // Step before reset.
    let mut buf = spec.observation_space.zeros();
    let probe = spec.action_space.sample(&mut ChaCha8Rng::seed_from_u64(0));
    match catch(|| env.step(probe.view(), buf.view_mut())) {
        Err(Error::NeedsReset(_)) => report.pass("step before reset is refused"),
        Err(e) => report.fail(
            "step before reset is refused",
            format!("expected a needs-reset error, got: {e}"),
        ),
        Ok(_) => report.fail(
            "step before reset is refused",
            "expected a needs-reset error, got a transition",
        ),
    }

    // The compared rollouts.
    let mut arng = ChaCha8Rng::seed_from_u64(opts.seed ^ 0x5eed);
    let actions: Vec<Tensor> = (0..opts.steps).map(|_| spec.action_space.sample(&mut arng)).collect();
    let first = match record(&mut env, opts.seed, &actions, 1) {
        Ok(r) => {
            report.pass(&format!("{} steps from reset(seed={})", opts.steps, opts.seed));
            r
        }
        Err(e) => {
            report.fail(
                &format!("{} steps from reset(seed={})", opts.steps, opts.seed),
                e.to_string(),
            );
            return report;
        }
    };

    // Every observation in the space.
    let bad = first.obs.iter().enumerate().find_map(|(i, o)| {
        spec.observation_space
            .why_not_contains(o.view())
            .map(|w| format!("observation {i}: {w}"))
    });
    match bad {
        None => report.pass("observations lie in the observation space"),
        Some(w) => report.fail("observations lie in the observation space", w),
    }
    match first.rewards.iter().position(|r| !r.is_finite()) {
        None => report.pass("rewards are finite"),
        Some(i) => report.fail("rewards are finite", format!("step {}: {}", i + 1, first.rewards[i])),
    }
    match spec.max_episode_steps {
        Some(max) => match first.episode_lengths.iter().find(|&&l| l > max) {
            None => report.pass("episodes respect max_episode_steps"),
            Some(l) => report.fail(
                "episodes respect max_episode_steps",
                format!("an episode ran {l} steps, the limit is {max}"),
            ),
        },
        None => report.record(
            "episodes respect max_episode_steps",
            Outcome::Skip("no limit declared".into()),
        ),
    }

    // Determinism.
    if spec.deterministic {
        let same = "same seed and actions give the same episode (same instance)";
        match record(&mut env, opts.seed, &actions, 2) {
            Ok(second) => match compare(&first, &second) {
                None => report.pass(same),
                Some(d) => report.fail(
                    same,
                    format!(
                        "declared deterministic, but two runs from reset(seed={}) differ at {d}",
                        opts.seed
                    ),
                ),
            },
            Err(e) => report.fail(same, e.to_string()),
        }
        let fresh = "same seed and actions give the same episode (fresh instance)";
        if let Some(mut other) = build(&mut report, fresh) {
            match record(&mut other, opts.seed, &actions, 3) {
                Ok(third) => match compare(&first, &third) {
                    None => report.pass(fresh),
                    Some(d) => report.fail(
                        fresh,
                        format!("declared deterministic, but a new instance differs at {d}"),
                    ),
                },
                Err(e) => report.fail(fresh, e.to_string()),
            }
        }
    } else {
        report.record(
            "same seed gives the same episode",
            Outcome::Skip("env declares itself nondeterministic".into()),
        );
    }
    let differ = "different seeds give different episodes";
    match record(&mut env, opts.seed.wrapping_add(1), &actions, 4) {
        Ok(other) => match compare(&first, &other) {
            Some(_) => report.pass(differ),
            None => report.fail(
                differ,
                format!("seeds {} and {} gave identical episodes", opts.seed, opts.seed + 1),
            ),
        },
        Err(e) => report.fail(differ, e.to_string()),
    }

    // Step after the end.
    let end = "step after the episode ended is refused";
    let r = catch(|| {
        env.reset(Some(opts.seed), &Info::new(), buf.view_mut())?;
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..opts.max_steps_to_end {
            let a = spec.action_space.sample(&mut rng);
            if env.step(a.view(), buf.view_mut())?.done() {
                let a = spec.action_space.sample(&mut rng);
                return match env.step(a.view(), buf.view_mut()) {
                    Err(Error::NeedsReset(_)) => Ok(true),
                    Err(e) => Err(Error::other(format!("expected a needs-reset error, got: {e}"))),
                    Ok(_) => Err(Error::other("expected a needs-reset error, got a transition")),
                };
            }
        }
        Ok(false)
    });
    match r {
        Ok(true) => report.pass(end),
        Ok(false) => report.record(
            end,
            Outcome::Skip(format!(
                "no episode ended within {} random steps",
                opts.max_steps_to_end
            )),
        ),
        Err(e) => report.fail(end, e.to_string()),
    }

    // Render.
    match spec.render_size {
        Some([h, w]) => {
            let r = catch(|| {
                env.reset(Some(opts.seed), &Info::new(), buf.view_mut())?;
                let mut frame = Tensor::zeros(DType::U8, &[h, w, 3]);
                env.render(frame.view_mut())?;
                let px = frame.as_u8().expect("u8 frame");
                if px.iter().all(|&p| p == px[0]) {
                    return Err(Error::other(format!(
                        "the [{h}, {w}, 3] frame is a single value ({}): nothing was drawn",
                        px[0]
                    )));
                }
                Ok(())
            });
            report.record_result("render gives a frame of the declared size", r);
        }
        None => report.record(
            "render gives a frame of the declared size",
            Outcome::Skip("env does not render".into()),
        ),
    }

    let r = catch(|| {
        env.close()?;
        env.close()
    });
    report.record_result("close() twice is fine", r);
    report
}

/// Spaces used to check a policy or world model when no env is given.
pub fn default_spaces() -> Vec<(Space, Space)> {
    vec![
        (
            Space::uniform_box(&[6], DType::F32, -1.0, 1.0),
            Space::uniform_box(&[2], DType::F32, -1.0, 1.0),
        ),
        (Space::uniform_box(&[6], DType::F32, -1.0, 1.0), Space::discrete(5)),
    ]
}

/// Spaces used to check a world model when no env is given: vector observations (for models
/// such as `linear`) and 64x64 RGB frames (for pixel models such as `vae-mdnrnn`), each with a
/// Box and a Discrete action space. A model refuses the ones it does not support with
/// `Error::Unsupported`, which the suite reports as skipped.
pub fn default_world_model_spaces() -> Vec<(Space, Space)> {
    let pixels = Space::uniform_box(&[64, 64, 3], DType::U8, 0.0, 255.0);
    let mut v = default_spaces();
    v.push((pixels.clone(), Space::uniform_box(&[3], DType::F32, -1.0, 1.0)));
    v.push((pixels, Space::discrete(5)));
    v
}

/// The conformance test of a policy plugin in one call: [`check_policy`] in every pair of
/// [`default_spaces`] (seed 0) on the policies `make` builds for that context; panics with
/// the report of the first that fails.
pub fn assert_policy_conforms(name: &str, make: impl Fn(&PolicyContext) -> Result<Box<dyn Policy>>) {
    for (input_space, action_space) in default_spaces() {
        let ctx = PolicyContext {
            input_space,
            action_space,
            seed: 0,
            planned_updates: None,
        };
        let report = check_policy(name, &ctx, &mut || make(&ctx));
        assert!(report.passed(), "{report}");
    }
}

/// The conformance test of a world-model plugin in one call: [`check_world_model`] in every
/// pair of `spaces` (seed 0) on the models `make` builds; panics with the report of the first
/// that fails (spaces the model refuses as unsupported are skipped).
pub fn assert_world_model_conforms(
    name: &str,
    spaces: Vec<(Space, Space)>,
    make: impl Fn(&WorldModelContext) -> Result<Box<dyn WorldModel>>,
) {
    for (observation_space, action_space) in spaces {
        let ctx = WorldModelContext {
            observation_space,
            action_space,
            seed: 0,
        };
        let report = check_world_model(name, &ctx, &mut || make(&ctx));
        assert!(report.passed(), "{report}");
    }
}

/// The conformance test of an env plugin in one call: [`check_env`] with the default options
/// on the env `make` builds from each of `configs`; panics with the config and report of the
/// first that fails.
pub fn assert_env_conforms(name: &str, configs: &[crate::Json], make: impl Fn(&crate::Json) -> Result<Box<dyn Env>>) {
    for cfg in configs {
        let report = check_env(name, &mut || make(cfg), &EnvCheckOptions::default());
        assert!(report.passed(), "{cfg}: {report}");
    }
}

impl CheckReport {
    /// True when nothing was checked because the plugin refused the spaces as unsupported.
    pub fn unsupported(&self) -> bool {
        self.results.len() == 1
            && matches!(&self.results[0].outcome, Outcome::Skip(_))
            && self.results[0].name == "create"
    }
}

fn temp_path(tag: &str) -> std::path::PathBuf {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    std::env::temp_dir().join(format!("wmrun-check-{}-{n}-{tag}", std::process::id()))
}

/// Runs every policy check in `context`. `make` builds a fresh instance.
pub fn check_policy(
    name: &str,
    context: &PolicyContext,
    make: &mut dyn FnMut() -> Result<Box<dyn Policy>>,
) -> CheckReport {
    let mut report = CheckReport::new(format!(
        "policy `{name}` with actions in {}",
        serde_json::to_string(&context.action_space).unwrap_or_default()
    ));
    let mut policy = match catch(&mut *make) {
        Ok(p) => {
            report.pass("create");
            p
        }
        Err(Error::Unsupported(m)) => {
            report.record("create", Outcome::Skip(format!("unsupported spaces: {m}")));
            return report;
        }
        Err(e) => {
            report.fail("create", format!("could not create the policy: {e}"));
            return report;
        }
    };
    let b = 5;
    let mut rng = ChaCha8Rng::seed_from_u64(context.seed);
    let rows: Vec<Tensor> = (0..b).map(|_| context.input_space.sample(&mut rng)).collect();
    let views: Vec<_> = rows.iter().map(|t| t.view()).collect();
    let inputs = Tensor::stack(&views).expect("equal rows");

    let act = |p: &mut Box<dyn Policy>, mode| catch(|| p.act(inputs.view(), mode));
    let r = act(&mut policy, ActMode::Stochastic { seed: 1 }).and_then(|out| {
        let mut want = vec![b];
        want.extend(context.action_space.shape());
        if out.actions.shape() != want.as_slice() {
            return Err(Error::Shape(format!(
                "actions of shape {:?}, expected {want:?}",
                out.actions.shape()
            )));
        }
        for i in 0..b {
            if let Some(w) = context.action_space.why_not_contains(out.actions.view().row(i)?) {
                return Err(Error::Shape(format!("action {i}: {w}")));
            }
        }
        if out.log_probs.len() != b || out.values.len() != b {
            return Err(Error::Shape(format!(
                "{} log-probs and {} values for a batch of {b}",
                out.log_probs.len(),
                out.values.len()
            )));
        }
        if !out.log_probs.iter().chain(&out.values).all(|x| x.is_finite()) {
            return Err(Error::InvalidValue("non-finite log-prob or value".into()));
        }
        Ok(())
    });
    report.record_result("actions lie in the action space", r);

    // Two fresh instances given the same calls must answer the same (a policy may keep state
    // between calls, like a recurrent or a Brownian one, so one instance is not asked twice).
    let r = (|| {
        let mut p1 = catch(&mut *make)?;
        let mut p2 = catch(&mut *make)?;
        let calls = [
            ActMode::Deterministic,
            ActMode::Stochastic { seed: 42 },
            ActMode::Stochastic { seed: 43 },
            ActMode::Deterministic,
        ];
        for (k, mode) in calls.into_iter().enumerate() {
            let a = act(&mut p1, mode)?;
            let b2 = act(&mut p2, mode)?;
            if let Some(d) = a.actions.view().first_difference(b2.actions.view()) {
                return Err(Error::other(format!(
                    "call {k} ({mode:?}) on two fresh instances differs at {d}"
                )));
            }
        }
        Ok(())
    })();
    report.record_result("deterministic mode and seeded sampling are reproducible", r);

    // learn on a small synthetic rollout of the policy's own actions.
    let r = (|| {
        let (t, n) = (4usize, 2usize);
        let mut actions = Vec::new();
        let mut log_probs = Vec::new();
        let mut values = Vec::new();
        let mut step_inputs = Vec::new();
        for s in 0..t {
            let rows: Vec<Tensor> = (0..n).map(|_| context.input_space.sample(&mut rng)).collect();
            let v: Vec<_> = rows.iter().map(|x| x.view()).collect();
            let x = Tensor::stack(&v)?;
            let out = catch(|| policy.act(x.view(), ActMode::Stochastic { seed: s as u64 }))?;
            actions.push(out.actions);
            log_probs.extend(out.log_probs);
            values.extend(out.values);
            step_inputs.push(x);
        }
        let sv: Vec<_> = step_inputs.iter().map(|x| x.view()).collect();
        let av: Vec<_> = actions.iter().map(|x| x.view()).collect();
        let last = step_inputs.last().expect("t > 0").clone();
        let mut trunc_flags = vec![0u8; t * n];
        trunc_flags[n] = 1;
        let batch = TensorDict::new()
            .with(rollout::INPUTS, Tensor::stack(&sv)?)
            .with(rollout::ACTIONS, Tensor::stack(&av)?)
            .with(rollout::LOG_PROBS, Tensor::from_f32(&[t, n], log_probs)?)
            .with(rollout::VALUES, Tensor::from_f32(&[t, n], values)?)
            .with(
                rollout::REWARDS,
                Tensor::from_f32(&[t, n], (0..t * n).map(|i| (i % 3) as f32 - 1.0).collect())?,
            )
            .with(
                rollout::TERMINATED,
                Tensor::from_u8(&[t, n], (0..t * n).map(|i| (i == t * n - 1) as u8).collect())?,
            )
            .with(rollout::TRUNCATED, Tensor::from_u8(&[t, n], trunc_flags)?)
            .with(rollout::NEXT_INPUTS, last.clone())
            .with(rollout::TRUNCATED_INDEX, Tensor::from_i64(&[1], vec![n as i64])?)
            .with(rollout::TRUNCATED_INPUTS, Tensor::stack(&[last.view().row(0)?])?);
        let metrics = catch(|| policy.learn(&batch))?;
        match metrics.iter().find(|(_, v)| !v.is_finite()) {
            Some((k, v)) => Err(Error::InvalidValue(format!("metric `{k}` is {v}"))),
            None => Ok(()),
        }
    })();
    report.record_result("learn() on a small rollout gives finite metrics", r);

    let r = (|| {
        let path = temp_path("policy");
        catch(|| policy.save(&path))?;
        let mut other = catch(&mut *make)?;
        catch(|| other.load(&path))?;
        let _ = std::fs::remove_file(&path);
        for mode in [ActMode::Deterministic, ActMode::Stochastic { seed: 5 }] {
            let a = act(&mut policy, mode)?;
            let b2 = act(&mut other, mode)?;
            if let Some(d) = a.actions.view().first_difference(b2.actions.view()) {
                return Err(Error::other(format!(
                    "{mode:?} actions differ after save and load at {d}"
                )));
            }
            let diff = a
                .log_probs
                .iter()
                .zip(&b2.log_probs)
                .chain(a.values.iter().zip(&b2.values))
                .find(|(x, y)| x.to_bits() != y.to_bits());
            if let Some((x, y)) = diff {
                return Err(Error::other(format!(
                    "{mode:?} log-prob or value differ after save and load: {x} vs {y}"
                )));
            }
        }
        Ok(())
    })();
    report.record_result("save then load gives identical actions", r);
    report
}

/// Runs every world-model check in `context`. `make` builds a fresh instance.
pub fn check_world_model(
    name: &str,
    context: &WorldModelContext,
    make: &mut dyn FnMut() -> Result<Box<dyn WorldModel>>,
) -> CheckReport {
    let mut report = CheckReport::new(format!("world model `{name}`"));
    let mut wm = match catch(&mut *make) {
        Ok(w) => {
            report.pass("create");
            w
        }
        Err(Error::Unsupported(m)) => {
            report.record("create", Outcome::Skip(format!("unsupported spaces: {m}")));
            return report;
        }
        Err(e) => {
            report.fail("create", format!("could not create the world model: {e}"));
            return report;
        }
    };
    let spec = match catch(|| Ok(wm.spec())) {
        Ok(s) => s,
        Err(e) => {
            report.fail("spec", e.to_string());
            return report;
        }
    };
    let b = 3;
    let mut rng = ChaCha8Rng::seed_from_u64(context.seed);
    let sample_batch = |space: &Space, rng: &mut ChaCha8Rng, n: usize| -> Tensor {
        let rows: Vec<Tensor> = (0..n).map(|_| space.sample(rng)).collect();
        let v: Vec<_> = rows.iter().map(|t| t.view()).collect();
        Tensor::stack(&v).expect("equal rows")
    };
    let obs = sample_batch(&context.observation_space, &mut rng, b);
    let actions = sample_batch(&context.action_space, &mut rng, b);
    let shape_is = |t: &Tensor, want: &[usize], what: &str| -> Result<()> {
        if t.shape() != want {
            return Err(Error::Shape(format!(
                "{what} of shape {:?}, expected {want:?}",
                t.shape()
            )));
        }
        if !t.view().all_finite() {
            return Err(Error::InvalidValue(format!("{what} has non-finite values")));
        }
        Ok(())
    };

    let r = catch(|| {
        let z = wm.encode(obs.view())?;
        shape_is(&z, &[b, spec.latent_dim], "latents")
    });
    report.record_result("latents have the declared shape", r);

    let r = catch(|| {
        let z = wm.encode(obs.view())?;
        let s0 = wm.initial_state(b)?;
        shape_is(&s0, &[b, spec.state_dim], "initial state")?;
        let p = wm.predict(s0.view(), z.view(), actions.view())?;
        shape_is(&p.state, &[b, spec.state_dim], "next state")?;
        let (pb, k, l) = p.mixture.dims()?;
        if (pb, k, l) != (b, spec.num_mixtures, spec.latent_dim) {
            return Err(Error::Shape(format!(
                "mixture (B, K, L) = {:?}, expected {:?}",
                (pb, k, l),
                (b, spec.num_mixtures, spec.latent_dim)
            )));
        }
        let w = p.mixture.weights.view().expect_f32("weights")?;
        for r in 0..b {
            let s: f32 = w[r * k..(r + 1) * k].iter().sum();
            if (s - 1.0).abs() > 1e-4 || w[r * k..(r + 1) * k].iter().any(|x| *x < 0.0) {
                return Err(Error::InvalidValue(format!(
                    "mixture weights of row {r} sum to {s}, expected 1 (and none negative)"
                )));
            }
        }
        if p.mixture
            .stds
            .view()
            .expect_f32("stds")?
            .iter()
            .any(|s| s.is_nan() || *s <= 0.0 || !s.is_finite())
        {
            return Err(Error::InvalidValue(
                "a mixture standard deviation is not positive and finite".into(),
            ));
        }
        if p.reward.len() != b || p.done.len() != b {
            return Err(Error::Shape(format!(
                "{} rewards and {} dones for a batch of {b}",
                p.reward.len(),
                p.done.len()
            )));
        }
        if p.done.iter().any(|d| !(0.0..=1.0).contains(d)) || p.reward.iter().any(|r| !r.is_finite()) {
            return Err(Error::InvalidValue(
                "done probabilities must be in [0, 1] and rewards finite".into(),
            ));
        }
        let f = wm.features(z.view(), p.state.view())?;
        shape_is(&f, &[b, spec.feature_dim], "features")?;
        let mut want = vec![b];
        want.extend(context.observation_space.shape());
        let d = wm.decode(z.view())?;
        if d.shape() != want.as_slice() {
            return Err(Error::Shape(format!(
                "decoded observations of shape {:?}, expected {want:?}",
                d.shape()
            )));
        }
        Ok(())
    });
    report.record_result("predictions are well formed (weights sum to 1, stds > 0)", r);

    let r = catch(|| {
        let z = wm.encode(obs.view())?;
        let s0 = wm.initial_state(b)?;
        let p = wm.predict(s0.view(), z.view(), actions.view())?;
        let a = wm.sample(&p, 1.0, 11)?;
        let a2 = wm.sample(&p, 1.0, 11)?;
        if let Some(d) = a.view().first_difference(a2.view()) {
            return Err(Error::other(format!("two samples with seed 11 differ at {d}")));
        }
        shape_is(&a, &[b, spec.latent_dim], "sampled latents")?;
        if a.bitwise_eq(&wm.sample(&p, 1.0, 12)?) {
            return Err(Error::other("seeds 11 and 12 gave the same sample"));
        }
        Ok(())
    });
    report.record_result("seeded sampling is reproducible", r);

    let r = catch(|| {
        let t = 4;
        let seq_obs: Vec<Tensor> = (0..2)
            .map(|_| sample_batch(&context.observation_space, &mut rng, t + 1))
            .collect();
        let seq_act: Vec<Tensor> = (0..2)
            .map(|_| sample_batch(&context.action_space, &mut rng, t))
            .collect();
        let ov: Vec<_> = seq_obs.iter().map(|x| x.view()).collect();
        let av: Vec<_> = seq_act.iter().map(|x| x.view()).collect();
        let batch = TensorDict::new()
            .with(sequences::OBS, Tensor::stack(&ov)?)
            .with(sequences::ACTIONS, Tensor::stack(&av)?)
            .with(sequences::REWARDS, Tensor::from_f32(&[2, t], vec![0.5; 2 * t])?)
            .with(sequences::DONES, Tensor::from_u8(&[2, t], vec![0; 2 * t])?);
        let m = wm.train(&batch)?;
        match m.iter().find(|(_, v)| !v.is_finite()) {
            Some((k, v)) => Err(Error::InvalidValue(format!("metric `{k}` is {v}"))),
            None => Ok(()),
        }
    });
    report.record_result("train() on sequences gives finite metrics", r);

    let r = catch(|| {
        let path = temp_path("wm");
        wm.save(&path)?;
        let mut other = make()?;
        other.load(&path)?;
        let _ = std::fs::remove_file(&path);
        let z1 = wm.encode(obs.view())?;
        let z2 = other.encode(obs.view())?;
        if let Some(d) = z1.view().first_difference(z2.view()) {
            return Err(Error::other(format!("latents differ after save and load at {d}")));
        }
        let s = wm.initial_state(b)?;
        let p1 = wm.predict(s.view(), z1.view(), actions.view())?;
        let p2 = other.predict(s.view(), z1.view(), actions.view())?;
        for (what, x, y) in [
            ("means", &p1.mixture.means, &p2.mixture.means),
            ("weights", &p1.mixture.weights, &p2.mixture.weights),
            ("state", &p1.state, &p2.state),
        ] {
            if let Some(d) = x.view().first_difference(y.view()) {
                return Err(Error::other(format!(
                    "predicted {what} differ after save and load at {d}"
                )));
            }
        }
        Ok(())
    });
    report.record_result("save then load gives identical outputs", r);
    report
}
