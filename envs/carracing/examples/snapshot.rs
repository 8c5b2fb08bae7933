//! Writes frames of a scripted drive as binary PPM images, to look at what the env draws.
//!
//! `cargo run --release -p wm-env-carracing --example snapshot -- OUT_DIR [SEED]`
//! writes `obs_STEP.ppm` (the observation) and `render_STEP.ppm` (the `render()` frame) at a few
//! steps of a drive that follows the track, plus `track.ppm` (the whole track).

use std::io::Write;
use wm_core::{Env, EnvExt, Tensor};
use wm_env_carracing::{CarRacing, CarRacingConfig};

fn write_ppm(path: &std::path::Path, w: usize, h: usize, rgb: &[u8]) -> std::io::Result<()> {
    let mut f = std::fs::File::create(path)?;
    write!(f, "P6\n{w} {h}\n255\n")?;
    f.write_all(rgb)
}

/// Steers towards the centre-line point a few tiles ahead, at a gentle speed.
fn follow(env: &CarRacing) -> Tensor {
    let car = env.car();
    let [x, y] = car.position();
    let track = env.track();
    let i = track.nearest_point(x as f64, y as f64);
    let target = track.points[(i + 4) % track.len()];
    let want = (-(target.x - x as f64)).atan2(target.y - y as f64) as f32;
    let err = (want - car.angle() + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI;
    let steer = (-2.0 * err).clamp(-1.0, 1.0);
    let gas = if car.speed() < 25.0 { 0.3 } else { 0.0 };
    Tensor::vector(vec![steer, gas, 0.0])
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = std::path::PathBuf::from(args.next().ok_or("usage: snapshot OUT_DIR [SEED]")?);
    let seed: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(1);
    std::fs::create_dir_all(&dir)?;
    let mut env = CarRacing::new(CarRacingConfig::default())?;
    let (obs, _) = env.reset_owned(Some(seed))?;
    write_ppm(&dir.join("obs_0000.ppm"), 96, 96, obs.as_u8().unwrap())?;
    for step in 1..=300 {
        let a = follow(&env);
        let (obs, t) = env.step_owned(&a)?;
        if [10, 60, 150, 300].contains(&step) || t.done() {
            write_ppm(&dir.join(format!("obs_{step:04}.ppm")), 96, 96, obs.as_u8().unwrap())?;
            let frame = env.render_owned()?;
            write_ppm(
                &dir.join(format!("render_{step:04}.ppm")),
                400,
                400,
                frame.as_u8().unwrap(),
            )?;
        }
        if t.done() {
            break;
        }
    }
    let mut full = CarRacing::new(CarRacingConfig {
        render_mode_full_track: true,
        ..CarRacingConfig::default()
    })?;
    full.reset_owned(Some(seed))?;
    let frame = full.render_owned()?;
    write_ppm(&dir.join("track.ppm"), 400, 400, frame.as_u8().unwrap())?;
    full.close()?;
    println!("wrote frames of seed {seed} to {}", dir.display());
    Ok(())
}
