//! The scripted drivers of `docs/ENVS.md`, on the carracing env.
//!
//! `cargo run --release -p wm-env-carracing --example drivers [-- TRACKS.json [GYM_FRAMES_DIR]]`
//!
//! Runs, on each track: full throttle from the start (speed after 1 s and 3 s), a coasting
//! circle at full right lock (radius = speed / yaw rate), and a pure-pursuit track follower
//! for up to 1000 steps (tiles visited, return). With `TRACKS.json` (written by
//! `benches/gym_carracing.py --tracks`) the tracks are Gymnasium's own, passed with the
//! `"track"` reset option; without it, this env's tracks of seeds 0..4. The logic is the same as
//! in the Python script, line for line. With `GYM_FRAMES_DIR` (from `--frames`) it also compares
//! its observations with Gymnasium's on the seed-1 track.

use wm_core::{Env, Info, Json, Tensor};
use wm_env_carracing::{CarRacing, CarRacingConfig};

fn act(steer: f32, gas: f32, brake: f32) -> Tensor {
    Tensor::vector(vec![steer, gas, brake])
}

/// Steer towards the centre-line point 5 ahead of the nearest one; hold about 30 units/s.
fn follow(env: &CarRacing) -> Tensor {
    let car = env.car();
    let [x, y] = car.position();
    let track = env.track();
    let i = track.nearest_point(x as f64, y as f64);
    let t = track.points[(i + 5) % track.len()];
    let want = (-(t.x - x as f64)).atan2(t.y - y as f64);
    let err =
        (want - car.angle() as f64 + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    let steer = (-2.0 * err).clamp(-1.0, 1.0) as f32;
    let v = car.speed();
    let gas = if v < 30.0 { 0.4 } else { 0.0 };
    let brake = if v > 35.0 { 0.3 } else { 0.0 };
    act(steer, gas, brake)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let given: Option<Json> = match std::env::args().nth(1) {
        Some(path) => Some(serde_json::from_str(&std::fs::read_to_string(path)?)?),
        None => None,
    };
    let cases: Vec<(u64, Info)> = match &given {
        Some(g) => g["tracks"]
            .as_array()
            .ok_or("no \"tracks\" list")?
            .iter()
            .zip(g["seeds"].as_array().ok_or("no \"seeds\" list")?)
            .map(|(t, s)| {
                let mut o = Info::new();
                o.insert("track".into(), t.clone());
                (s.as_u64().unwrap_or(0), o)
            })
            .collect(),
        None => (0..5).map(|s| (s, Info::new())).collect(),
    };
    println!(
        "carracing drivers on {}",
        if given.is_some() {
            "Gymnasium's tracks"
        } else {
            "this env's tracks"
        }
    );
    let mut env = CarRacing::new(CarRacingConfig::default())?;
    let mut obs = env.spec().observation_space.zeros();
    for (seed, options) in &cases {
        env.reset(Some(*seed), options, obs.view_mut())?;
        let tiles = env.track().len();
        let (mut v1, mut v3) = (0.0, 0.0);
        for k in 1..=150 {
            env.step(act(0.0, 1.0, 0.0).view(), obs.view_mut())?;
            if k == 50 {
                v1 = env.car().speed();
            }
            if k == 150 {
                v3 = env.car().speed();
            }
        }

        env.reset(Some(*seed), options, obs.view_mut())?;
        for _ in 0..50 {
            env.step(act(0.0, 0.2, 0.0).view(), obs.view_mut())?;
        }
        let (mut radii, mut speeds) = (Vec::new(), Vec::new());
        for k in 0..100 {
            env.step(act(1.0, 0.0, 0.0).view(), obs.view_mut())?;
            if k >= 50 {
                let w = env.car().angvel().abs().max(1e-9);
                radii.push(env.car().speed() / w);
                speeds.push(env.car().speed());
            }
        }
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;

        env.reset(Some(*seed), options, obs.view_mut())?;
        let (mut ret, mut steps, mut finished) = (0.0, 0, false);
        for _ in 0..1000 {
            let t = env.step(follow(&env).view(), obs.view_mut())?;
            ret += t.reward;
            steps += 1;
            if t.done() {
                finished = t.info.get("lap_finished") == Some(&Json::Bool(true));
                break;
            }
        }
        println!(
            "  seed {seed}: {tiles} tiles | full throttle {v1:.1} after 1 s, {v3:.1} after 3 s | circle radius {:.2} at {:.1} | follower {} tiles, return {ret:.1} in {steps} steps{}",
            mean(&radii),
            mean(&speeds),
            env.tiles_visited(),
            if finished { ", lap finished" } else { "" }
        );
    }
    if let (Some(dir), Some(g)) = (std::env::args().nth(2), &given) {
        compare_frames(&mut env, &g["tracks"][1], std::path::Path::new(&dir))?;
    }
    Ok(())
}

/// Compares this env's observations of Gymnasium's seed-1 track under the action [0, 0.3, 0]
/// with Gymnasium's own (written by `benches/gym_carracing.py --frames DIR`), and writes its
/// own frames next to them as `wmrun_obs_STEP.ppm`.
fn compare_frames(env: &mut CarRacing, track: &Json, dir: &std::path::Path) -> Result<(), Box<dyn std::error::Error>> {
    let mut options = Info::new();
    options.insert("track".into(), track.clone());
    let mut obs = env.spec().observation_space.zeros();
    env.reset(Some(1), &options, obs.view_mut())?;
    println!("frames against Gymnasium's (seed 1, action [0, 0.3, 0]):");
    for k in 0..=120 {
        if k > 0 {
            env.step(act(0.0, 0.3, 0.0).view(), obs.view_mut())?;
        }
        if ![0, 30, 60, 120].contains(&k) {
            continue;
        }
        let ppm = std::fs::read(dir.join(format!("gym_obs_{k}.ppm")))?;
        let theirs = &ppm[ppm.len() - 96 * 96 * 3..];
        let ours = obs.as_u8().ok_or("u8 observation")?;
        let mut ppm_out = b"P6\n96 96\n255\n".to_vec();
        ppm_out.extend_from_slice(ours);
        std::fs::write(dir.join(format!("wmrun_obs_{k}.ppm")), ppm_out)?;
        let diff: Vec<u32> = ours.iter().zip(theirs).map(|(a, b)| a.abs_diff(*b) as u32).collect();
        let view = 84 * 96 * 3; // above the indicator strip
        let mean = |d: &[u32]| d.iter().sum::<u32>() as f64 / d.len() as f64;
        let far = diff[..view]
            .chunks_exact(3)
            .filter(|p| p.iter().any(|&c| c > 20))
            .count();
        println!(
            "  step {k:3}: mean |difference| {:.2} per channel ({:.2} above the strip), {far} of {} view pixels differ by more than 20",
            mean(&diff),
            mean(&diff[..view]),
            84 * 96
        );
    }
    Ok(())
}
