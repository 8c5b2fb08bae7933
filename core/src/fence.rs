//! Panic fences around policies and world models: [`FencedPolicy`] and
//! [`FencedWorldModel`] forward every call to the plugin and turn a panic inside it into an
//! [`Error::Panic`] that names the plugin and the call, so a host (`wmrun train`, `train-wm`,
//! `eval`) reports it and stops cleanly instead of aborting; the checkpoints written before
//! stay as they were. A plugin that panicked may be half-way through an update, so every later
//! call is refused with an error saying so. (Plugins loaded through the C ABI catch their own
//! panics at the boundary; envs are fenced by [`crate::VecEnv`] and [`crate::check`].)

use crate::TensorDict;
use crate::policy::{ActMode, ActOutput, Policy, PolicySpec};
use crate::tensor::{Tensor, TensorView};
use crate::world_model::{Prediction, WorldModel, WorldModelSpec};
use crate::{Error, Metrics, Result};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

/// The text of a panic's payload.
fn panic_text(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic without a message".into())
}

/// What the fences share: the plugin's kind and name, and whether it has panicked.
struct Fence {
    what: &'static str,
    name: String,
    panicked: bool,
}

impl Fence {
    fn new(what: &'static str, name: &str) -> Self {
        Fence {
            what,
            name: name.into(),
            panicked: false,
        }
    }

    /// Runs a plugin's constructor behind a new fence.
    fn make<T>(what: &'static str, name: &str, make: impl FnOnce() -> Result<T>) -> Result<(T, Fence)> {
        let mut fence = Fence::new(what, name);
        let inner = fence.call("its construction", make)?;
        Ok((inner, fence))
    }

    /// Runs `f` (the plugin's `call`) unless the plugin panicked before; a panic in it
    /// becomes an error and marks the plugin.
    fn call<T>(&mut self, call: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
        let (r, panicked) = self.guard(call, f);
        self.panicked |= panicked;
        r
    }

    /// [`Fence::call`] for `&self` methods (save, export): a panic there is reported but
    /// does not mark the plugin, whose state such calls do not change.
    fn call_ref<T>(&self, call: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
        self.guard(call, f).0
    }

    /// The result of `f` behind the fence, and whether it panicked.
    fn guard<T>(&self, call: &str, f: impl FnOnce() -> Result<T>) -> (Result<T>, bool) {
        if self.panicked {
            let m = format!(
                "{} `{}` panicked earlier, so its state is unknown; {call} is refused (restart from a checkpoint)",
                self.what, self.name
            );
            return (Err(Error::Panic(m)), false);
        }
        match catch_unwind(AssertUnwindSafe(f)) {
            Ok(r) => (r, false),
            Err(payload) => {
                let m = format!(
                    "{} `{}` panicked in {call}: {} (a bug in the plugin; the run's checkpoints are unchanged)",
                    self.what,
                    self.name,
                    panic_text(payload.as_ref())
                );
                (Err(Error::Panic(m)), true)
            }
        }
    }
}

/// A policy behind a panic fence (module docs).
pub struct FencedPolicy {
    inner: Box<dyn Policy>,
    fence: Fence,
}

impl FencedPolicy {
    /// Fences `inner`, the policy plugin called `name`.
    pub fn new(inner: Box<dyn Policy>, name: &str) -> Self {
        FencedPolicy {
            inner,
            fence: Fence::new("policy", name),
        }
    }

    /// Makes a policy with `make` behind a fence (a panic while making it is an error too).
    pub fn make(name: &str, make: impl FnOnce() -> Result<Box<dyn Policy>>) -> Result<Box<dyn Policy>> {
        let (inner, fence) = Fence::make("policy", name, make)?;
        Ok(Box::new(FencedPolicy { inner, fence }))
    }
}

impl Policy for FencedPolicy {
    fn spec(&self) -> PolicySpec {
        self.inner.spec()
    }
    fn act(&mut self, inputs: TensorView<'_>, mode: ActMode) -> Result<ActOutput> {
        let inner = &mut self.inner;
        self.fence.call("act", || inner.act(inputs, mode))
    }
    fn learn(&mut self, batch: &TensorDict) -> Result<Metrics> {
        let inner = &mut self.inner;
        self.fence.call("learn", || inner.learn(batch))
    }
    fn save(&self, path: &Path) -> Result<()> {
        self.fence.call_ref("save", || self.inner.save(path))
    }
    fn load(&mut self, path: &Path) -> Result<()> {
        let inner = &mut self.inner;
        self.fence.call("load", || inner.load(path))
    }
    fn export(&self, path: &Path) -> Result<()> {
        self.fence.call_ref("export", || self.inner.export(path))
    }
}

/// A world model behind a panic fence (module docs).
pub struct FencedWorldModel {
    inner: Box<dyn WorldModel>,
    fence: Fence,
}

impl FencedWorldModel {
    /// Makes a world model with `make` behind a fence (a panic while making it is an error too).
    pub fn make(name: &str, make: impl FnOnce() -> Result<Box<dyn WorldModel>>) -> Result<Box<dyn WorldModel>> {
        let (inner, fence) = Fence::make("world model", name, make)?;
        Ok(Box::new(FencedWorldModel { inner, fence }))
    }
}

impl WorldModel for FencedWorldModel {
    fn spec(&self) -> WorldModelSpec {
        self.inner.spec()
    }
    fn encode(&mut self, obs: TensorView<'_>) -> Result<Tensor> {
        let inner = &mut self.inner;
        self.fence.call("encode", || inner.encode(obs))
    }
    fn decode(&mut self, z: TensorView<'_>) -> Result<Tensor> {
        let inner = &mut self.inner;
        self.fence.call("decode", || inner.decode(z))
    }
    fn initial_state(&mut self, batch: usize) -> Result<Tensor> {
        let inner = &mut self.inner;
        self.fence.call("initial_state", || inner.initial_state(batch))
    }
    fn predict(&mut self, state: TensorView<'_>, z: TensorView<'_>, action: TensorView<'_>) -> Result<Prediction> {
        let inner = &mut self.inner;
        self.fence.call("predict", || inner.predict(state, z, action))
    }
    fn features(&mut self, z: TensorView<'_>, state: TensorView<'_>) -> Result<Tensor> {
        let inner = &mut self.inner;
        self.fence.call("features", || inner.features(z, state))
    }
    fn sample(&mut self, prediction: &Prediction, temperature: f32, seed: u64) -> Result<Tensor> {
        let inner = &mut self.inner;
        self.fence
            .call("sample", || inner.sample(prediction, temperature, seed))
    }
    fn train(&mut self, batch: &TensorDict) -> Result<Metrics> {
        let inner = &mut self.inner;
        self.fence.call("train", || inner.train(batch))
    }
    fn evaluate(&mut self, batch: &TensorDict) -> Result<Metrics> {
        let inner = &mut self.inner;
        self.fence.call("evaluate", || inner.evaluate(batch))
    }
    fn save(&self, path: &Path) -> Result<()> {
        self.fence.call_ref("save", || self.inner.save(path))
    }
    fn load(&mut self, path: &Path) -> Result<()> {
        let inner = &mut self.inner;
        self.fence.call("load", || inner.load(path))
    }
    fn export(&self, path: &Path) -> Result<()> {
        self.fence.call_ref("export", || self.inner.export(path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::space::Space;
    use crate::tensor::DType;

    /// A policy that panics in `act` on its second call.
    struct Flaky {
        calls: usize,
    }

    impl Policy for Flaky {
        fn spec(&self) -> PolicySpec {
            PolicySpec {
                input_space: Space::uniform_box(&[1], DType::F32, -1.0, 1.0),
                action_space: Space::Discrete { n: 2, start: 0 },
            }
        }
        fn act(&mut self, inputs: TensorView<'_>, _: ActMode) -> Result<ActOutput> {
            self.calls += 1;
            if self.calls == 2 {
                panic!("index out of bounds in act");
            }
            let b = inputs.shape()[0];
            Ok(ActOutput {
                actions: Tensor::from_i64(&[b], vec![0; b])?,
                log_probs: vec![0.0; b],
                values: vec![0.0; b],
            })
        }
        fn learn(&mut self, _: &TensorDict) -> Result<Metrics> {
            Ok(Metrics::new())
        }
        fn save(&self, _: &Path) -> Result<()> {
            panic!("save is broken")
        }
        fn load(&mut self, _: &Path) -> Result<()> {
            Ok(())
        }
    }

    #[test]
    fn a_panic_becomes_an_error_naming_the_plugin_and_later_calls_are_refused() {
        let mut p = FencedPolicy::make("flaky", || Ok(Box::new(Flaky { calls: 0 }))).unwrap();
        let x = Tensor::from_f32(&[3, 1], vec![0.0; 3]).unwrap();
        assert!(p.act(x.view(), ActMode::Deterministic).is_ok());
        let e = p.act(x.view(), ActMode::Deterministic).unwrap_err();
        assert!(matches!(e, Error::Panic(_)), "{e:?}");
        let e = e.to_string();
        assert!(
            e.contains("policy `flaky` panicked in act") && e.contains("index out of bounds"),
            "{e}"
        );
        let e = p.learn(&TensorDict::new()).unwrap_err().to_string();
        assert!(e.contains("panicked earlier") && e.contains("learn"), "{e}");
    }

    #[test]
    fn panics_in_save_and_construction_are_errors() {
        let p = FencedPolicy::new(Box::new(Flaky { calls: 0 }), "flaky");
        let e = p.save(Path::new("x")).unwrap_err().to_string();
        assert!(e.contains("panicked in save") && e.contains("save is broken"), "{e}");
        let e = FencedPolicy::make("boom", || panic!("no config"))
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("policy `boom` panicked in its construction: no config"),
            "{e}"
        );
        let e = FencedWorldModel::make("wm", || panic!("{}", String::from("owned message")))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("world model `wm`") && e.contains("owned message"), "{e}");
    }
}
