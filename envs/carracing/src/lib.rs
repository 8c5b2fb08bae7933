//! # carracing
//!
//! Gymnasium's `CarRacing-v3`, rebuilt in Rust: the same tracks (Gymnasium's generator), the
//! same car (Gymnasium's tyre model, on a rapier2d body), the same rewards and the same picture
//! (drawn by a pure-Rust anti-aliased rasteriser, no window or GPU), at more than 10,000 steps
//! per second with pixel observations on one core where Gymnasium manages about a hundred
//! (`docs/ENVS.md` has the measurements and a side-by-side comparison).
//!
//! - **Observation** (`observation = "pixels"`, default): `u8 [S, S, 3]` with
//!   `S = frame_size` (96 or 64), the car-centred view rotating with the car and the indicator
//!   strip at the bottom; `grayscale = true` gives `[S, S, 1]`; `frame_stack = k` stacks the last
//!   `k` frames along the channel axis, oldest first (`[S, S, 3k]`). With
//!   `observation = "vector"`: `f32 [15 k]`, see [`VECTOR_FEATURES`].
//! - **Action** (`continuous = true`, default): `f32 [3]`, steer in `[-1, 1]` (+1 = right), gas
//!   in `[0, 1]`, brake in `[0, 1]`. Values outside are clipped and counted in the step's info
//!   (`"clipped_actions"`); NaN is an [`Error::InvalidValue`]. With `continuous = false`:
//!   `Discrete(5)`, as Gymnasium: 0 nothing, 1 steer right, 2 steer left, 3 gas 0.2,
//!   4 brake 0.8; or, with `discrete_actions = [[steer, gas, brake], ...]`, `Discrete(k)` over
//!   those `k` continuous actions (an agent's choice of action set: the car, the track and
//!   the reward are the same).
//! - **Reward**: -0.1 per physics step, +1000/N for each of the N tiles the first time a wheel
//!   touches it; leaving the playfield (`|x|` or `|y|` > 333.3) makes the step's reward -100
//!   and terminates.
//! - **Episode end**: terminated when the lap is complete (below), or off the playfield;
//!   truncated after `max_steps` steps (default 1000). A step's info has `"clipped_actions"`,
//!   `"tiles_visited"`, `"tiles_skipped"` (the tiles between the start and the furthest one
//!   reached in lap order that were not visited: [`CarRacing::tiles_skipped`]) and
//!   `"lap_finished"` when the episode terminates (true for a lap, false off the field);
//!   reset's info has `"track_tiles"` (N).
//! - **Reset options**: `"randomize": false` keeps the colours under `domain_randomize`
//!   (as Gymnasium); `"track": [[alpha, beta, x, y], ...]` drives on that closed centre line
//!   (Gymnasium's `env.unwrapped.track`) instead of a generated one.
//! - **Determinism**: the same seed and actions give bit-identical observations and rewards
//!   (rapier2d's `enhanced-determinism`; one ChaCha8 generator drives the track and the
//!   colours).
//!
//! ## Two Gymnasium bugs, fixed
//!
//! 1. *Tiles credited at reset.* Gymnasium's reset runs one physics step in which the wheels
//!    already touch the start tiles, so they are paid for in the first reward and never by
//!    driving. Here the tiles under the car at reset are not credited; each is paid for the
//!    first time a wheel *begins* touching it afterwards (the start tile when the car comes
//!    round again), so a full lap pays exactly 1000.
//! 2. *A lap rule that never fires.* Gymnasium checks `lap_complete_percent` only when tile 0
//!    is newly visited, which (by bug 1) never happens, so a lap ends only when every tile has
//!    been touched. Here the episode terminates, with `"lap_finished": true`, as soon as a
//!    wheel is on the start tile (tile 0) while at least `lap_complete_percent` of the tiles
//!    (default 0.95) have been visited, or when every tile has been visited. The fraction is
//!    compared with `>=` (Gymnasium wrote `>`), so `lap_complete_percent = 1.0` means every
//!    tile.
//!
//! ## Other differences from Gymnasium (by design)
//!
//! - Random numbers come from ChaCha8, not NumPy: a seed gives a track of the same kind, not
//!   the same track as Gymnasium's for that seed.
//! - The wheels are not bodies of their own: one rapier2d body carries the hull's and the
//!   wheels' mass (7.06 + 4 x 0.06); tyre forces are applied as impulses at the wheel
//!   positions, the steering joint is the motor law of `car_dynamics.py`
//!   (`speed = sign * min(50 |error|, 3)` rad/s) within +-0.4 rad, and Box2D's speed limits
//!   (2 units and pi/2 rad per step) are kept. Box2D's soft joint limit lets Gymnasium's
//!   steering reach about 0.42 rad; here the limit is exactly 0.4. Gymnasium creates its wheel
//!   bodies unrotated, so its reset step snaps the joints and leaves the hull turned a few
//!   milliradians from the track; here the car starts exactly on the track's heading.
//! - A wheel touches a tile when its box intersects the tile's quad (parry2d); only wheels wipe
//!   a tile's shade (in Gymnasium the hull does too).
//! - The picture is drawn directly at the frame size with exact-area anti-aliasing instead of
//!   at 1000x800 and shrunk; the score in the indicator strip is drawn in seven-segment
//!   figures instead of pygame's font; `render()` draws no skid marks.
//! - `frame_skip = k` repeats an action for `k` physics steps and sums their rewards (an
//!   off-playfield step still makes the whole step's reward -100); `max_steps` counts env
//!   steps.

#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod car;
pub mod raster;
pub mod scene;
pub mod track;

use car::{Car, WHEEL_R, WHEEL_W};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::parry::math::{Pose, Vector};
use rapier2d::parry::query::intersection_test;
use rapier2d::parry::shape::Cuboid;
use raster::Canvas;
use scene::{Camera, Colors, SceneState, ZOOM};
use serde::{Deserialize, Serialize};
use std::f32::consts::PI;
use track::{PLAYFIELD, SCALE, TRACK_WIDTH, Track, aabb_overlap};
use wm_core::plugin::{Factory, Json, parse_config, resolve_config};
use wm_core::{DType, Env, EnvSpec, Error, Info, Result, Space, StaticPlugin, TensorView, TensorViewMut, Transition};

/// Physics step, seconds (Gymnasium's 50 frames per second).
pub const DT: f32 = 1.0 / 50.0;
/// Reward per physics step.
pub const STEP_REWARD: f64 = -0.1;
/// Reward of the step that leaves the playfield.
pub const OFF_PLAYFIELD_REWARD: f64 = -100.0;
/// Total reward for visiting every tile.
pub const TRACK_REWARD: f64 = 1000.0;
/// Length of a ray of the vector observation, world units.
pub const RAY_LENGTH: f32 = 50.0;
/// Ray directions of the vector observation, radians from the heading (positive = left).
pub const RAY_ANGLES: [f32; 7] = [-PI / 2.0, -PI / 3.0, -PI / 6.0, 0.0, PI / 6.0, PI / 3.0, PI / 2.0];
/// The elements of one vector observation, in order, with their scaling.
pub const VECTOR_FEATURES: [&str; 15] = [
    "forward speed / 100 (units per second; Box2D caps speed at 100)",
    "sideways speed / 100 (positive to the car's right)",
    "yaw rate / 5 (radians per second, counter-clockwise positive)",
    "front-wheel steering angle / 0.4 (positive = left)",
    "heading error / pi: track direction at the nearest centre-line point minus the car's heading",
    "offset from the centre line / road half-width (positive = left of centre)",
    "distance to the road edge along a ray 90 degrees right / 50",
    "distance to the road edge along a ray 60 degrees right / 50",
    "distance to the road edge along a ray 30 degrees right / 50",
    "distance to the road edge straight ahead / 50",
    "distance to the road edge along a ray 30 degrees left / 50",
    "distance to the road edge along a ray 60 degrees left / 50",
    "distance to the road edge along a ray 90 degrees left / 50",
    "rear-wheel surface speed / 100 (spin times radius)",
    "fraction of the tiles visited",
];
const VECTOR_DIM: usize = VECTOR_FEATURES.len();
/// Most frames `frame_stack` may stack.
const MAX_STACK: usize = 32;
/// Most tiles one wheel is tracked touching at once.
const MAX_CONTACTS: usize = 8;

/// What the agent observes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Observation {
    /// The rendered view, `u8 [S, S, C]`.
    Pixels,
    /// The [`VECTOR_FEATURES`], `f32`.
    Vector,
}

/// Configuration of the carracing env (TOML section `[env]`). Every key is optional.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CarRacingConfig {
    /// `Box(3)` continuous actions (default `true`) or `Discrete(5)` (`false`).
    pub continuous: bool,
    /// With `continuous = false`: the continuous actions `[steer, gas, brake]` that the
    /// choices of a `Discrete(k)` action mean. Default empty: Gymnasium's five (nothing,
    /// right 0.6, left 0.6, gas 0.2, brake 0.8).
    pub discrete_actions: Vec<[f32; 3]>,
    /// With `continuous = true`: `Box(2)` actions `[steer, throttle]` in `[-1, 1]`, where a
    /// positive throttle is gas and a negative one brake (the agent's action set; car, track and
    /// reward unchanged). A head centred on 0 then neither accelerates nor brakes, where
    /// Gymnasium's `[steer, gas, brake]` centred in its bounds brakes at 0.5. Default `false`.
    pub throttle_axis: bool,
    /// `pixels` (default) or `vector`.
    pub observation: Observation,
    /// Side of a pixel observation: 96 (default, Gymnasium's) or 64.
    pub frame_size: usize,
    /// One luminance channel instead of RGB. Default `false`.
    pub grayscale: bool,
    /// Physics steps per env step, the action repeated and the rewards summed. Default 1.
    pub frame_skip: u32,
    /// Observations stacked along the last axis, oldest first. Default 1.
    pub frame_stack: u32,
    /// New road, background and grass colours from the seeded generator at every reset
    /// (reset option `"randomize": false` keeps the current ones). Default `false`.
    pub domain_randomize: bool,
    /// Fraction of tiles that, once visited, makes reaching the start tile end the lap.
    /// In `(0, 1]`, default 0.95.
    pub lap_complete_percent: f64,
    /// Env steps before truncation. Default 1000.
    pub max_steps: u64,
    /// Size of a `render()` frame, `[height, width]`. Default `[400, 400]`.
    pub render_size: [usize; 2],
    /// `render()` shows the whole track, north up, instead of the car-centred view.
    /// Default `false`.
    pub render_mode_full_track: bool,
    /// Gymnasium's zoom-in over the first second of an episode (from 0.6 to 16.2 pixels per
    /// unit of its 1000x800 canvas). Default `true`; `false` starts at full zoom.
    pub zoom_animation: bool,
    /// Seed used if the first reset gives none. Default 0.
    pub seed: u64,
}

impl Default for CarRacingConfig {
    fn default() -> Self {
        CarRacingConfig {
            continuous: true,
            discrete_actions: Vec::new(),
            throttle_axis: false,
            observation: Observation::Pixels,
            frame_size: 96,
            grayscale: false,
            frame_skip: 1,
            frame_stack: 1,
            domain_randomize: false,
            lap_complete_percent: 0.95,
            max_steps: 1000,
            render_size: [400, 400],
            render_mode_full_track: false,
            zoom_animation: true,
            seed: 0,
        }
    }
}

impl CarRacingConfig {
    fn validate(&self) -> Result<()> {
        if ![64, 96].contains(&self.frame_size) {
            return Err(Error::config(
                "frame_size",
                format!("{} is not supported: use 96 or 64", self.frame_size),
            ));
        }
        if self.continuous && !self.discrete_actions.is_empty() {
            return Err(Error::config(
                "discrete_actions",
                "is an action set for continuous = false",
            ));
        }
        if self.throttle_axis && !self.continuous {
            return Err(Error::config(
                "throttle_axis",
                "is an action set for continuous = true (for discrete actions use discrete_actions)",
            ));
        }
        for (i, [steer, gas, brake]) in self.discrete_actions.iter().enumerate() {
            if !((-1.0..=1.0).contains(steer) && (0.0..=1.0).contains(gas) && (0.0..=1.0).contains(brake)) {
                return Err(Error::config(
                    format!("discrete_actions[{i}]"),
                    format!("[{steer}, {gas}, {brake}] is outside steer [-1, 1], gas [0, 1], brake [0, 1]"),
                ));
            }
        }
        if !(1..=100).contains(&self.frame_skip) {
            return Err(Error::config("frame_skip", "must be within 1..=100"));
        }
        if !(1..=MAX_STACK as u32).contains(&self.frame_stack) {
            return Err(Error::config("frame_stack", "must be within 1..=32"));
        }
        if !(self.lap_complete_percent > 0.0 && self.lap_complete_percent <= 1.0) {
            return Err(Error::config(
                "lap_complete_percent",
                format!("{} is outside (0, 1]", self.lap_complete_percent),
            ));
        }
        if self.max_steps == 0 {
            return Err(Error::config("max_steps", "must be at least 1"));
        }
        if self.render_size.iter().any(|s| !(16..=4096).contains(s)) {
            return Err(Error::config(
                "render_size",
                format!("{:?}: each side must be within 16..=4096", self.render_size),
            ));
        }
        Ok(())
    }

    fn channels(&self) -> usize {
        if self.grayscale { 1 } else { 3 }
    }
}

/// The carracing env.
pub struct CarRacing {
    cfg: CarRacingConfig,
    rng: ChaCha8Rng,
    colors: Colors,
    track: Track,
    car: Car,
    visited: Vec<bool>,
    touched: Vec<bool>,
    visited_count: usize,
    /// The furthest tile the car has reached in lap order (0 at the start).
    progress: usize,
    contacts: [[u32; MAX_CONTACTS]; 4],
    ncontacts: [usize; 4],
    time: f32,
    steps: u64,
    score: f64,
    canvas: Canvas,
    render_canvas: Option<Canvas>,
    history: Vec<u8>,
    vhistory: Vec<f32>,
    newest: usize,
}

/// What one physics step did.
struct SubStep {
    reward: f64,
    lap: bool,
    off_field: bool,
}

impl CarRacing {
    /// A carracing env with `cfg`, validated. Its first episode starts at `reset`.
    pub fn new(cfg: CarRacingConfig) -> Result<Self> {
        cfg.validate()?;
        let s = cfg.frame_size;
        let k = cfg.frame_stack as usize;
        // An initial episode (so render() before reset draws something) from a generator of
        // its own: the env's generator is untouched until the first reset.
        let track = Track::generate(&mut ChaCha8Rng::seed_from_u64(cfg.seed));
        let p0 = track.points[0];
        let n = track.len();
        let (history, vhistory) = match cfg.observation {
            Observation::Pixels => (vec![0; s * s * cfg.channels() * k], Vec::new()),
            Observation::Vector => (Vec::new(), vec![0.0; VECTOR_DIM * k]),
        };
        Ok(CarRacing {
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            colors: Colors::default(),
            car: Car::new(p0.x as f32, p0.y as f32, p0.beta as f32),
            track,
            visited: vec![false; n],
            touched: vec![false; n],
            visited_count: 0,
            progress: 0,
            contacts: [[0; MAX_CONTACTS]; 4],
            ncontacts: [0; 4],
            time: DT,
            steps: 0,
            score: 0.0,
            canvas: Canvas::new(s, s),
            render_canvas: None,
            history,
            vhistory,
            newest: 0,
            cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &CarRacingConfig {
        &self.cfg
    }

    /// The current track.
    pub fn track(&self) -> &Track {
        &self.track
    }

    /// The car.
    pub fn car(&self) -> &Car {
        &self.car
    }

    /// Tiles visited so far this episode.
    pub fn tiles_visited(&self) -> usize {
        self.visited_count
    }

    /// Tiles behind the car's progress that it has not visited: those between the start and
    /// the furthest tile it has reached in lap order. A car that cuts across a hairpin, or
    /// leaves the road and rejoins it further on, leaves them behind; 0 while it visits every
    /// tile in turn.
    pub fn tiles_skipped(&self) -> usize {
        self.visited[1..self.progress.max(1)].iter().filter(|&&v| !v).count()
    }

    /// Reward collected so far this episode (what the indicator strip shows).
    pub fn episode_reward(&self) -> f64 {
        self.score
    }

    /// Draws the current state into the internal observation canvas, nothing else (for
    /// timing the rasteriser on its own).
    pub fn redraw(&mut self) {
        let cam = self.camera(self.cfg.frame_size, self.cfg.frame_size);
        let scene = SceneState {
            track: &self.track,
            colors: &self.colors,
            touched: &self.touched,
            car: &self.car,
            score: self.score,
        };
        scene::draw(&mut self.canvas, &cam, &scene);
    }

    fn zoom(&self) -> f32 {
        let full = ZOOM * SCALE as f32;
        if self.cfg.zoom_animation {
            0.1 * SCALE as f32 * (1.0 - self.time).max(0.0) + full * self.time.min(1.0)
        } else {
            full
        }
    }

    fn camera(&self, w: usize, h: usize) -> Camera {
        Camera::follow(self.car.position(), self.car.angle(), self.zoom(), w, h)
    }

    /// Finds the tiles each wheel touches; with `credit`, pays for tiles a wheel begins to
    /// touch that were not visited yet. Returns the tile reward.
    fn update_contacts(&mut self, credit: bool) -> f64 {
        let poses = self.car.wheel_poses();
        let per_tile = TRACK_REWARD / self.track.len() as f64;
        let shape = Cuboid::new(Vector::new(WHEEL_W, WHEEL_R));
        let reach = WHEEL_W.hypot(WHEEL_R);
        let mut reward = 0.0;
        for (k, wp) in poses.iter().enumerate() {
            let bb = [
                wp.pos[0] - reach,
                wp.pos[1] - reach,
                wp.pos[0] + reach,
                wp.pos[1] + reach,
            ];
            let pose = Pose::new(Vector::new(wp.pos[0], wp.pos[1]), wp.angle);
            let mut now = [0u32; MAX_CONTACTS];
            let mut m = 0;
            for (i, tile) in self.track.tiles.iter().enumerate() {
                if m == MAX_CONTACTS || !aabb_overlap(&tile.aabb, &bb) {
                    continue;
                }
                let hit = intersection_test(&pose, &shape, &Pose::IDENTITY, &tile.shape)
                    .map(|r| r.intersecting)
                    .unwrap_or(false);
                if hit {
                    now[m] = i as u32;
                    m += 1;
                }
            }
            for &i in &now[..m] {
                let i = i as usize;
                self.touched[i] = true;
                let began = !self.contacts[k][..self.ncontacts[k]].contains(&(i as u32));
                if credit && began && !self.visited[i] {
                    self.visited[i] = true;
                    self.visited_count += 1;
                    reward += per_tile;
                    // Forward (at most half a lap ahead) moves the progress on; a tile behind
                    // the start reached by driving the wrong way does not.
                    let n = self.track.len();
                    let ahead = (i + n - self.progress) % n;
                    if ahead > 0 && ahead <= n / 2 && i != 0 {
                        self.progress = i;
                    }
                }
            }
            self.contacts[k] = now;
            self.ncontacts[k] = m;
        }
        reward
    }

    fn on_road(&self) -> [bool; 4] {
        std::array::from_fn(|k| self.ncontacts[k] > 0)
    }

    fn on_start_tile(&self) -> bool {
        (0..4).any(|k| self.contacts[k][..self.ncontacts[k]].contains(&0))
    }

    /// One physics step with the controls already set.
    fn substep(&mut self) -> SubStep {
        self.car.step(DT, self.on_road());
        self.time += DT;
        let reward = STEP_REWARD + self.update_contacts(true);
        self.score += reward;
        let n = self.track.len();
        let lap = self.visited_count == n
            || (self.on_start_tile() && self.visited_count as f64 >= self.cfg.lap_complete_percent * n as f64);
        let [x, y] = self.car.position();
        let pf = PLAYFIELD as f32;
        SubStep {
            reward,
            lap,
            off_field: x.abs() > pf || y.abs() > pf,
        }
    }

    /// Starts an episode on `given` or else a freshly generated track (colours redrawn when
    /// `randomize`).
    fn new_episode(&mut self, randomize: bool, given: Option<Track>) {
        if randomize {
            let mut draw = || std::array::from_fn::<f32, 3, _>(|_| (self.rng.random::<f64>() * 210.0) as f32);
            let road = draw();
            let bg = draw();
            let mut grass = bg;
            grass[self.rng.random_range(0..3usize)] += 20.0;
            self.colors = Colors { road, bg, grass };
        }
        self.track = match given {
            Some(track) => track,
            None => Track::generate(&mut self.rng),
        };
        let p0 = self.track.points[0];
        self.car = Car::new(p0.x as f32, p0.y as f32, p0.beta as f32);
        let n = self.track.len();
        self.visited.clear();
        self.visited.resize(n, false);
        self.touched.clear();
        self.touched.resize(n, false);
        self.visited_count = 0;
        self.progress = 0;
        self.ncontacts = [0; 4];
        self.update_contacts(false);
        // Gymnasium's reset advances the clock by one (motionless) physics step.
        self.time = DT;
        self.steps = 0;
        self.score = 0.0;
    }

    fn vector_features(&self) -> [f32; VECTOR_DIM] {
        let car = &self.car;
        let [x, y] = car.position();
        let angle = car.angle();
        let [vf, vs] = car.local_velocity();
        let p = self.track.points[self.track.nearest_point(x as f64, y as f64)];
        let wrap = |a: f32| (a + PI).rem_euclid(2.0 * PI) - PI;
        let heading_error = wrap(p.beta as f32 - angle);
        let (dx, dy) = (x - p.x as f32, y - p.y as f32);
        let offset = -(dx * p.beta.cos() as f32 + dy * p.beta.sin() as f32) / TRACK_WIDTH as f32;
        let mut f = [0.0f32; VECTOR_DIM];
        // Box2D's speed cap keeps these within [-1, 1]; the clamp absorbs its rounding.
        f[0] = (vf / 100.0).clamp(-1.0, 1.0);
        f[1] = (vs / 100.0).clamp(-1.0, 1.0);
        f[2] = car.angvel() / 5.0;
        f[3] = car.wheels[0].angle / car::STEER_LIMIT;
        f[4] = (heading_error / PI).clamp(-1.0, 1.0);
        f[5] = offset;
        for (j, da) in RAY_ANGLES.iter().enumerate() {
            let (s, c) = (angle + da).sin_cos();
            f[6 + j] = self.track.ray_to_edge([x, y], [-s, c], RAY_LENGTH) / RAY_LENGTH;
        }
        f[13] = 0.5 * (car.wheels[2].omega + car.wheels[3].omega) * WHEEL_R / 100.0;
        f[14] = self.visited_count as f32 / self.track.len() as f32;
        f
    }

    /// Records the current observation (the newest of the stack) and writes the whole stack
    /// into `obs`. With `fill`, every slot of the stack gets the current observation.
    fn observe(&mut self, mut obs: TensorViewMut<'_>, fill: bool) -> Result<()> {
        let k = self.cfg.frame_stack as usize;
        self.newest = (self.newest + 1) % k;
        match self.cfg.observation {
            Observation::Pixels => {
                self.redraw();
                let c = self.cfg.channels();
                let s = self.cfg.frame_size;
                let len = s * s * c;
                let slot = &mut self.history[self.newest * len..(self.newest + 1) * len];
                if self.cfg.grayscale {
                    self.canvas.write_gray(slot);
                } else {
                    self.canvas.write_rgb(slot);
                }
                if fill {
                    let src = self.newest * len..(self.newest + 1) * len;
                    for j in (0..k).filter(|&j| j != self.newest) {
                        self.history.copy_within(src.clone(), j * len);
                    }
                }
                let shape = obs.shape().to_vec();
                let buf = obs
                    .as_u8_mut()
                    .ok_or_else(|| Error::Shape("carracing pixel observations need a u8 buffer".into()))?;
                if buf.len() != len * k {
                    return Err(Error::Shape(format!(
                        "observation buffer of shape {shape:?}, expected [{s}, {s}, {}]",
                        c * k
                    )));
                }
                if k == 1 {
                    buf.copy_from_slice(&self.history[..len]);
                } else if c == 1 {
                    interleave::<1>(buf, &self.history, k, self.newest);
                } else {
                    interleave::<3>(buf, &self.history, k, self.newest);
                }
                Ok(())
            }
            Observation::Vector => {
                let f = self.vector_features();
                let d = VECTOR_DIM;
                if fill {
                    for chunk in self.vhistory.chunks_exact_mut(d) {
                        chunk.copy_from_slice(&f);
                    }
                } else {
                    self.vhistory[self.newest * d..(self.newest + 1) * d].copy_from_slice(&f);
                }
                let buf = obs
                    .as_f32_mut()
                    .ok_or_else(|| Error::Shape("carracing vector observations need an f32 buffer".into()))?;
                if buf.len() != d * k {
                    return Err(Error::Shape(format!(
                        "observation buffer of {} values, expected {}",
                        buf.len(),
                        d * k
                    )));
                }
                for (j, out) in buf.chunks_exact_mut(d).enumerate() {
                    let slot = (self.newest + 1 + j) % k;
                    out.copy_from_slice(&self.vhistory[slot * d..(slot + 1) * d]);
                }
                Ok(())
            }
        }
    }

    /// `(steer, gas, brake)` and the number of clipped elements.
    fn parse_action(&self, action: TensorView<'_>) -> Result<([f32; 3], usize)> {
        if self.cfg.continuous && self.cfg.throttle_axis {
            let a = action.expect_f32("carracing actions")?;
            if a.len() != 2 {
                return Err(Error::Shape(format!(
                    "carracing actions with throttle_axis have 2 elements [steer, throttle], got {}",
                    a.len()
                )));
            }
            let mut v = [a[0], a[1]];
            let clipped = self.action_space().clip_in_place(&mut v)?;
            let [steer, t] = v;
            Ok(([steer, t.max(0.0), (-t).max(0.0)], clipped))
        } else if self.cfg.continuous {
            let a = action.expect_f32("carracing actions")?;
            if a.len() != 3 {
                return Err(Error::Shape(format!(
                    "carracing actions have 3 elements, got {}",
                    a.len()
                )));
            }
            let mut v = [a[0], a[1], a[2]];
            let clipped = self.action_space().clip_in_place(&mut v)?;
            Ok((v, clipped))
        } else {
            let a = action
                .as_i64()
                .ok_or_else(|| Error::Shape("discrete carracing actions are i64".into()))?;
            if !self.cfg.discrete_actions.is_empty() {
                let k = self.cfg.discrete_actions.len();
                return match a.first() {
                    Some(&i) if (0..k as i64).contains(&i) => Ok((self.cfg.discrete_actions[i as usize], 0)),
                    other => Err(Error::InvalidValue(format!(
                        "action {other:?} is outside Discrete({k})"
                    ))),
                };
            }
            let v = match a.first() {
                Some(0) => [0.0, 0.0, 0.0],
                Some(1) => [0.6, 0.0, 0.0],
                Some(2) => [-0.6, 0.0, 0.0],
                Some(3) => [0.0, 0.2, 0.0],
                Some(4) => [0.0, 0.0, 0.8],
                other => {
                    return Err(Error::InvalidValue(format!("action {other:?} is outside Discrete(5)")));
                }
            };
            Ok((v, 0))
        }
    }

    fn action_space(&self) -> Space {
        if self.cfg.continuous && self.cfg.throttle_axis {
            Space::box_per_element(&[2], DType::F32, vec![-1.0, -1.0], vec![1.0, 1.0])
        } else if self.cfg.continuous {
            Space::box_per_element(&[3], DType::F32, vec![-1.0, 0.0, 0.0], vec![1.0, 1.0, 1.0])
        } else if self.cfg.discrete_actions.is_empty() {
            Space::discrete(5)
        } else {
            Space::discrete(self.cfg.discrete_actions.len() as u64)
        }
    }

    fn observation_space(&self) -> Space {
        let k = self.cfg.frame_stack as usize;
        match self.cfg.observation {
            Observation::Pixels => {
                let s = self.cfg.frame_size;
                Space::uniform_box(&[s, s, self.cfg.channels() * k], DType::U8, 0.0, 255.0)
            }
            Observation::Vector => {
                let inf = f64::INFINITY;
                let mut low = vec![-1.0, -1.0, -inf, -1.0, -1.0, -inf];
                let mut high = vec![1.0, 1.0, inf, 1.0, 1.0, inf];
                low.extend([0.0; 7]);
                high.extend([1.0; 7]);
                low.extend([-inf, 0.0]);
                high.extend([inf, 1.0]);
                let low: Vec<f64> = (0..k).flat_map(|_| low.iter().copied()).collect();
                let high: Vec<f64> = (0..k).flat_map(|_| high.iter().copied()).collect();
                Space::box_per_element(&[VECTOR_DIM * k], DType::F32, low, high)
            }
        }
    }
}

impl Env for CarRacing {
    fn spec(&self) -> EnvSpec {
        let mut metadata = Info::new();
        metadata.insert("render_fps".into(), Json::from(50.0 / self.cfg.frame_skip as f64));
        metadata.insert("physics_dt".into(), Json::from(DT as f64));
        metadata.insert("frame_skip".into(), Json::from(self.cfg.frame_skip));
        metadata.insert("reward_threshold".into(), Json::from(900.0));
        let meaning = if self.cfg.continuous && self.cfg.throttle_axis {
            "[steer (-1 left .. +1 right), throttle (-1 full brake .. 0 nothing .. +1 full gas)]".to_string()
        } else if self.cfg.continuous {
            "[steer (-1 left .. +1 right), gas (0..1), brake (0..1)]".to_string()
        } else if self.cfg.discrete_actions.is_empty() {
            "0 nothing, 1 steer right, 2 steer left, 3 gas 0.2, 4 brake 0.8".to_string()
        } else {
            let list: Vec<String> = self
                .cfg
                .discrete_actions
                .iter()
                .enumerate()
                .map(|(i, a)| format!("{i} [steer {}, gas {}, brake {}]", a[0], a[1], a[2]))
                .collect();
            list.join(", ")
        };
        metadata.insert("action_meaning".into(), Json::from(meaning));
        EnvSpec {
            id: "carracing".into(),
            observation_space: self.observation_space(),
            action_space: self.action_space(),
            render_size: Some(self.cfg.render_size),
            max_episode_steps: Some(self.cfg.max_steps),
            deterministic: true,
            metadata,
        }
    }

    fn reset(&mut self, seed: Option<u64>, options: &Info, obs: TensorViewMut<'_>) -> Result<Info> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        let randomize = self.cfg.domain_randomize && options.get("randomize").and_then(|v| v.as_bool()).unwrap_or(true);
        let given = match options.get("track") {
            None => None,
            Some(v) => Some(parse_track(v)?),
        };
        self.new_episode(randomize, given);
        self.observe(obs, true)?;
        let mut info = Info::new();
        info.insert("track_tiles".into(), Json::from(self.track.len()));
        Ok(info)
    }

    fn step(&mut self, action: TensorView<'_>, obs: TensorViewMut<'_>) -> Result<Transition> {
        let ([steer, gas, brake], clipped) = self.parse_action(action)?;
        let mut reward = 0.0;
        let mut lap = false;
        let mut off_field = false;
        for _ in 0..self.cfg.frame_skip {
            self.car.control(-steer, gas, brake);
            let sub = self.substep();
            reward += sub.reward;
            lap |= sub.lap;
            if sub.off_field {
                off_field = true;
                reward = OFF_PLAYFIELD_REWARD;
            }
            if lap || off_field {
                break;
            }
        }
        self.steps += 1;
        let terminated = lap || off_field;
        let truncated = !terminated && self.steps >= self.cfg.max_steps;
        self.observe(obs, false)?;
        let mut info = Info::new();
        info.insert("clipped_actions".into(), Json::from(clipped));
        info.insert("tiles_visited".into(), Json::from(self.visited_count));
        info.insert("tiles_skipped".into(), Json::from(self.tiles_skipped()));
        if terminated {
            info.insert("lap_finished".into(), Json::from(!off_field));
        }
        Ok(Transition {
            reward,
            terminated,
            truncated,
            info,
        })
    }

    fn render(&mut self, mut frame: TensorViewMut<'_>) -> Result<()> {
        let [h, w] = self.cfg.render_size;
        let buf = frame
            .as_u8_mut()
            .ok_or_else(|| Error::Shape("render frames are u8".into()))?;
        if buf.len() != h * w * 3 {
            return Err(Error::Shape(format!(
                "render buffer of {} bytes, expected [{h}, {w}, 3]",
                buf.len()
            )));
        }
        let cam = if self.cfg.render_mode_full_track {
            Camera::whole(&self.track.aabb, w, h)
        } else {
            self.camera(w, h)
        };
        let canvas = self.render_canvas.get_or_insert_with(|| Canvas::new(w, h));
        let scene = SceneState {
            track: &self.track,
            colors: &self.colors,
            touched: &self.touched,
            car: &self.car,
            score: self.score,
        };
        scene::draw(canvas, &cam, &scene);
        canvas.write_rgb(buf);
        Ok(())
    }
}

/// The `"track"` reset option: `[[alpha, beta, x, y], ...]`, Gymnasium's `track` list.
fn parse_track(v: &Json) -> Result<Track> {
    let bad = |m: String| Error::config("options.track", m);
    let rows = v
        .as_array()
        .ok_or_else(|| bad("expected a list of [alpha, beta, x, y] points".into()))?;
    let mut points = Vec::with_capacity(rows.len());
    for (i, row) in rows.iter().enumerate() {
        let vals: Vec<f64> = row
            .as_array()
            .map(|r| r.iter().filter_map(|x| x.as_f64()).collect())
            .unwrap_or_default();
        let [alpha, beta, x, y] = vals[..] else {
            return Err(bad(format!("point {i} is not four numbers [alpha, beta, x, y]")));
        };
        points.push(track::TrackPoint { alpha, beta, x, y });
    }
    Track::from_centre_line(points).map_err(bad)
}

/// Writes the `k` frames of `history` (each `C` channels per pixel, slot `newest` the latest)
/// into `out`, pixel by pixel, oldest frame first along the channel axis.
fn interleave<const C: usize>(out: &mut [u8], history: &[u8], k: usize, newest: usize) {
    let len = history.len() / k;
    let mut frames: [&[u8]; MAX_STACK] = [&[]; MAX_STACK];
    for (j, f) in frames.iter_mut().enumerate().take(k) {
        let slot = (newest + 1 + j) % k;
        *f = &history[slot * len..(slot + 1) * len];
    }
    for (j, frame) in frames[..k].iter().enumerate() {
        for (px, src) in out.chunks_exact_mut(C * k).zip(frame.chunks_exact(C)) {
            px[j * C..j * C + C].copy_from_slice(src);
        }
    }
}

fn make(config: &Json) -> Result<Box<dyn Env>> {
    Ok(Box::new(CarRacing::new(parse_config(config)?)?))
}

/// The plugins of this crate: the `carracing` env.
pub const PLUGINS: &[StaticPlugin] = &[StaticPlugin {
    name: "carracing",
    version: env!("CARGO_PKG_VERSION"),
    description: "Gymnasium's CarRacing on rapier2d with a software rasteriser (pixels or vector)",
    factory: Factory::Env(make),
    resolve_config: resolve_config::<CarRacingConfig>,
}];

#[cfg(test)]
mod tests;
