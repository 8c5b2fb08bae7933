//! Steps per second of the carracing env on one thread, with a breakdown.
//!
//! `cargo run --release -p wm-env-carracing --example bench [-- STEPS]`
//!
//! Drives with World Models' Brownian random actions (`a <- clip(a + sqrt(1/50) N(0, 1))`),
//! resetting at episode ends, and reports:
//! - full env steps with 96x96 RGB pixel observations (the default config);
//! - how much of that is the rasteriser (the same states drawn again, timed on their own) and
//!   how much physics, tile contacts and bookkeeping (the rest);
//! - env steps with vector observations (physics, contacts, 7 ray casts; no drawing);
//! - the rapier2d car on its own (tyre model and one rapier step, no track).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::{Duration, Instant};
use wm_core::space::standard_normal;
use wm_core::{DType, Env, EnvExt, Info, Tensor};
use wm_env_carracing::car::Car;
use wm_env_carracing::{CarRacing, CarRacingConfig, DT, Observation};

struct Brownian {
    rng: ChaCha8Rng,
    a: [f32; 3],
}

impl Brownian {
    fn next(&mut self) -> Tensor {
        let lo = [-1.0, 0.0, 0.0];
        for (k, x) in self.a.iter_mut().enumerate() {
            let step = (1.0f64 / 50.0).sqrt() * standard_normal(&mut self.rng);
            *x = (*x + step as f32).clamp(lo[k], 1.0);
        }
        Tensor::vector(self.a.to_vec())
    }
}

fn per_sec(n: usize, d: Duration) -> f64 {
    n as f64 / d.as_secs_f64()
}

/// The fastest of three runs (the machine may be shared).
fn run(cfg: CarRacingConfig, steps: usize, time_raster: bool) -> (Duration, Duration, usize) {
    (0..3)
        .map(|_| run_once(cfg.clone(), steps, time_raster))
        .min_by_key(|r| r.0)
        .expect("three runs")
}

fn run_once(cfg: CarRacingConfig, steps: usize, time_raster: bool) -> (Duration, Duration, usize) {
    let mut env = CarRacing::new(cfg).expect("valid config");
    let mut obs = env.spec().observation_space.zeros();
    env.reset(Some(0), &Info::new(), obs.view_mut()).expect("reset");
    let mut drive = Brownian {
        rng: ChaCha8Rng::seed_from_u64(1),
        a: [0.0; 3],
    };
    let actions: Vec<Tensor> = (0..steps).map(|_| drive.next()).collect();
    let (mut step_time, mut raster_time, mut episodes) = (Duration::ZERO, Duration::ZERO, 0);
    for a in &actions {
        let t0 = Instant::now();
        let t = env.step(a.view(), obs.view_mut()).expect("step");
        let t1 = Instant::now();
        step_time += t1 - t0;
        if time_raster {
            env.redraw();
            raster_time += t1.elapsed();
        }
        if t.done() {
            episodes += 1;
            env.reset(None, &Info::new(), obs.view_mut()).expect("reset");
        }
    }
    (step_time, raster_time, episodes)
}

fn main() {
    let steps: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse().expect("STEPS is a number"))
        .unwrap_or(20_000);
    println!("carracing, one thread, {steps} steps of Brownian random actions, seed 0 (best of 3 runs)");

    let (total, raster, episodes) = run(CarRacingConfig::default(), steps, true);
    let physics = total.saturating_sub(raster);
    println!(
        "pixels 96x96 RGB: {:>8.0} steps/s ({:.1} us/step: rasteriser {:.1} us, physics + contacts + rest {:.1} us; {episodes} episode ends)",
        per_sec(steps, total),
        total.as_secs_f64() * 1e6 / steps as f64,
        raster.as_secs_f64() * 1e6 / steps as f64,
        physics.as_secs_f64() * 1e6 / steps as f64,
    );

    let (total, raster, _) = run(
        CarRacingConfig {
            zoom_animation: false,
            ..CarRacingConfig::default()
        },
        steps,
        true,
    );
    println!(
        "pixels 96x96 RGB, no zoom-in animation: {:>8.0} steps/s (rasteriser {:.1} us/step)",
        per_sec(steps, total),
        raster.as_secs_f64() * 1e6 / steps as f64,
    );

    let (total, _, _) = run(
        CarRacingConfig {
            grayscale: true,
            frame_stack: 4,
            ..CarRacingConfig::default()
        },
        steps,
        false,
    );
    println!("pixels 96x96 gray, 4 stacked: {:>8.0} steps/s", per_sec(steps, total));

    let (total, _, _) = run(
        CarRacingConfig {
            observation: Observation::Vector,
            ..CarRacingConfig::default()
        },
        steps,
        false,
    );
    println!(
        "vector observations: {:>8.0} steps/s ({:.1} us/step)",
        per_sec(steps, total),
        total.as_secs_f64() * 1e6 / steps as f64
    );

    let mut car = Car::new(0.0, 0.0, 0.0);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let n = steps * 5;
    let t0 = Instant::now();
    for i in 0..n {
        if i % 500 == 0 {
            car.place(0.0, 0.0, 0.0);
        }
        let steer = rng.random_range(-1.0..1.0);
        car.control(steer, 0.5, 0.0);
        car.step(DT, [true; 4]);
    }
    let d = t0.elapsed();
    println!(
        "rapier2d car alone (tyres + rapier step): {:>8.0} steps/s",
        per_sec(n, d)
    );

    let mut env = CarRacing::new(CarRacingConfig {
        render_size: [400, 400],
        ..CarRacingConfig::default()
    })
    .expect("valid config");
    env.reset_owned(Some(0)).expect("reset");
    let mut frame = Tensor::zeros(DType::U8, &[400, 400, 3]);
    let t0 = Instant::now();
    for _ in 0..200 {
        env.render(frame.view_mut()).expect("render");
    }
    println!("render() 400x400: {:>8.0} frames/s", per_sec(200, t0.elapsed()));
}
