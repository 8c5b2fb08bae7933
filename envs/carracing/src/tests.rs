//! Env-level tests: conformance, rewards, episode ends, observations.

use super::*;
use wm_core::check::assert_env_conforms;
use wm_core::{EnvExt, Tensor};

fn env_with(cfg: serde_json::Value) -> CarRacing {
    CarRacing::new(parse_config(&cfg).unwrap()).unwrap()
}

fn noop() -> Tensor {
    Tensor::vector(vec![0.0, 0.0, 0.0])
}

/// Puts the car at rest on centre-line point `i`, facing along the track, and takes one
/// do-nothing step there.
fn visit(env: &mut CarRacing, i: usize) -> Transition {
    let p = env.track.points[i % env.track.len()];
    env.car.place(p.x as f32, p.y as f32, p.beta as f32);
    env.step_owned(&noop()).unwrap().1
}

#[test]
fn passes_the_conformance_suite() {
    let configs = [
        serde_json::json!({}),
        serde_json::json!({"continuous": false, "max_steps": 300}),
        serde_json::json!({"observation": "vector", "frame_stack": 2}),
        serde_json::json!({"frame_size": 64, "grayscale": true, "frame_stack": 4,
                           "frame_skip": 2, "max_steps": 300}),
        serde_json::json!({"domain_randomize": true, "max_steps": 300,
                           "render_mode_full_track": true, "render_size": [120, 160]}),
    ];
    assert_env_conforms("carracing", &configs, make);
}

#[test]
fn no_tiles_are_credited_at_reset() {
    let mut env = env_with(serde_json::json!({}));
    env.reset_owned(Some(4)).unwrap();
    assert_eq!(env.tiles_visited(), 0);
    assert!(env.ncontacts.iter().any(|&n| n > 0), "the car starts on the road");
    let (_, t) = env.step_owned(&noop()).unwrap();
    assert_eq!(t.reward, STEP_REWARD, "standing still pays only the step cost");
    assert_eq!(env.tiles_visited(), 0);
}

#[test]
fn visiting_every_tile_pays_exactly_1000_and_revisits_pay_nothing() {
    let mut env = env_with(serde_json::json!({"lap_complete_percent": 1.0, "max_steps": 5000}));
    env.reset_owned(Some(11)).unwrap();
    let n = env.track.len();
    let (mut total, mut steps) = (0.0, 0);
    let mut end = None;
    for i in 1..=n + 1 {
        let t = visit(&mut env, i);
        total += t.reward;
        steps += 1;
        if i == n / 2 {
            // Back over tiles already paid for: only the step cost.
            let before = env.tiles_visited();
            let back = visit(&mut env, i - 3);
            assert_eq!(back.reward, STEP_REWARD);
            assert_eq!(env.tiles_visited(), before);
            total += back.reward;
            steps += 1;
            let again = visit(&mut env, i);
            assert_eq!(again.reward, STEP_REWARD);
            total += again.reward;
            steps += 1;
        }
        if t.done() {
            end = Some(t);
            break;
        }
    }
    let t = end.expect("the lap ends once every tile is visited");
    assert!(t.terminated && !t.truncated);
    assert_eq!(t.info["lap_finished"], true);
    assert_eq!(env.tiles_visited(), n);
    let tile_reward = total - steps as f64 * STEP_REWARD;
    assert!((tile_reward - TRACK_REWARD).abs() < 1e-9, "tiles paid {tile_reward}");
}

#[test]
fn the_lap_rule_fires_at_the_configured_fraction() {
    let mut env = env_with(serde_json::json!({"lap_complete_percent": 0.5}));
    env.reset_owned(Some(2)).unwrap();
    let n = env.track.len();
    let need = (0.5 * n as f64).ceil() as usize;
    let mut i = 1;
    while env.tiles_visited() + 3 < need {
        assert!(!visit(&mut env, i).done());
        i += 1;
    }
    // On the start tile too early: tile 0 is paid for, the lap goes on.
    let t = visit(&mut env, 0);
    assert!(!t.done(), "{} of {n} visited", env.tiles_visited());
    while env.tiles_visited() < need {
        let t = visit(&mut env, i);
        assert!(!t.done(), "away from the start tile the lap does not end");
        i += 1;
    }
    let t = visit(&mut env, 0);
    assert!(t.terminated, "{} of {n} visited, back on tile 0", env.tiles_visited());
    assert_eq!(t.info["lap_finished"], true);
}

#[test]
fn leaving_the_playfield_costs_100_and_terminates() {
    let mut env = env_with(serde_json::json!({}));
    env.reset_owned(Some(3)).unwrap();
    env.car.place(PLAYFIELD as f32 + 1.0, 0.0, 0.0);
    let (_, t) = env.step_owned(&noop()).unwrap();
    assert_eq!(t.reward, OFF_PLAYFIELD_REWARD);
    assert!(t.terminated && !t.truncated);
    assert_eq!(t.info["lap_finished"], false);
    // Just inside is fine.
    env.reset_owned(Some(3)).unwrap();
    env.car.place(0.0, PLAYFIELD as f32 - 1.0, 0.0);
    let (_, t) = env.step_owned(&noop()).unwrap();
    assert!(!t.done());
    assert_eq!(t.reward, STEP_REWARD);
}

#[test]
fn tiles_left_behind_are_counted_as_skipped() {
    let mut env = env_with(serde_json::json!({"max_steps": 5000}));
    env.reset_owned(Some(11)).unwrap();
    let n = env.track.len();
    for i in 1..=20 {
        let t = visit(&mut env, i);
        assert_eq!(t.info["tiles_skipped"], 0, "tile {i} in turn");
    }
    // Jump from point 20 to point 30: tiles 21-29 lie between and were never touched (the
    // car at rest on point 30 touches tiles 30 and 31 only).
    let t = visit(&mut env, 30);
    let skipped = t.info["tiles_skipped"].as_u64().unwrap() as usize;
    assert_eq!(skipped, env.tiles_skipped());
    assert!((8..=10).contains(&skipped), "{skipped}");
    // Going back for them brings the count down again.
    for i in 21..=29 {
        visit(&mut env, i);
    }
    assert_eq!(env.tiles_skipped(), 0);
    // Driving the wrong way from the start skips nothing: tiles behind the start do not move
    // the progress on.
    env.reset_owned(Some(11)).unwrap();
    for i in (n - 10..n).rev() {
        assert_eq!(visit(&mut env, i).info["tiles_skipped"], 0);
    }
}

#[test]
fn truncates_at_max_steps() {
    let mut env = env_with(serde_json::json!({"max_steps": 5, "frame_skip": 3}));
    env.reset_owned(Some(0)).unwrap();
    for i in 1..=5 {
        let (_, t) = env.step_owned(&noop()).unwrap();
        assert!(!t.terminated);
        assert_eq!(t.truncated, i == 5);
        assert!((t.reward - 3.0 * STEP_REWARD).abs() < 1e-12, "frame skip sums rewards");
    }
}

#[test]
fn actions_are_clipped_and_counted_nan_is_an_error() {
    let mut env = env_with(serde_json::json!({}));
    env.reset_owned(Some(0)).unwrap();
    let (_, t) = env.step_owned(&Tensor::vector(vec![2.0, 0.5, -1.0])).unwrap();
    assert_eq!(t.info["clipped_actions"], 2);
    let (_, t) = env.step_owned(&Tensor::vector(vec![0.5, 0.5, 0.0])).unwrap();
    assert_eq!(t.info["clipped_actions"], 0);
    let e = env.step_owned(&Tensor::vector(vec![f32::NAN, 0.0, 0.0])).unwrap_err();
    assert!(matches!(e, Error::InvalidValue(_)), "{e}");

    let mut env = env_with(serde_json::json!({"continuous": false}));
    env.reset_owned(Some(0)).unwrap();
    let e = env.step_owned(&Tensor::scalar_i64(5)).unwrap_err();
    assert!(matches!(e, Error::InvalidValue(_)), "{e}");
}

#[test]
fn discrete_actions_follow_gymnasium() {
    let mut env = env_with(serde_json::json!({"continuous": false}));
    env.reset_owned(Some(0)).unwrap();
    for _ in 0..40 {
        env.step_owned(&Tensor::scalar_i64(3)).unwrap();
    }
    assert!(env.car.wheels[2].gas > 0.19 && env.car.wheels[2].gas <= 0.2 + 1e-6);
    assert!(env.car.speed() > 1.0, "gas 0.2 moves the car");
    for _ in 0..20 {
        env.step_owned(&Tensor::scalar_i64(1)).unwrap();
    }
    assert!(env.car.wheels[0].angle < -0.3, "action 1 steers right");
    assert!(env.car.angvel() < 0.0, "turning clockwise (right)");
    for _ in 0..30 {
        env.step_owned(&Tensor::scalar_i64(2)).unwrap();
    }
    assert!(env.car.wheels[0].angle > 0.3, "action 2 steers left");
    env.step_owned(&Tensor::scalar_i64(4)).unwrap();
    assert_eq!(env.car.wheels[0].brake, 0.8);
    assert_eq!(env.car.wheels[2].gas, 0.0, "no gas while braking");
}

/// Mean colour of each 24x24 cell of a 96x96 RGB frame, row by row.
fn region_means(px: &[u8]) -> Vec<[f64; 3]> {
    let mut out = vec![[0.0; 3]; 16];
    for y in 0..96 {
        for x in 0..96 {
            for k in 0..3 {
                out[(y / 24) * 4 + x / 24][k] += px[(y * 96 + x) * 3 + k] as f64 / 576.0;
            }
        }
    }
    out
}

#[test]
fn golden_frame_of_seed_0() {
    // Recorded from this rasteriser after checking the picture by eye: the start straight
    // running up the middle, green grass with lighter patches, the car at the bottom centre,
    // the black indicator strip with "0000".
    const GOLDEN: [[f64; 3]; 16] = [
        [102.0, 213.0, 102.0],
        [103.2, 172.9, 103.2],
        [103.2, 169.3, 103.2],
        [102.0, 224.0, 102.0],
        [102.0, 210.8, 102.0],
        [103.0, 169.2, 103.0],
        [103.0, 163.3, 103.0],
        [102.0, 210.1, 102.0],
        [102.0, 204.2, 102.0],
        [103.2, 160.8, 101.7],
        [103.2, 160.5, 101.7],
        [102.0, 213.2, 102.0],
        [58.0, 112.4, 58.0],
        [51.9, 86.0, 49.6],
        [51.9, 79.7, 49.6],
        [51.0, 114.9, 51.0],
    ];
    let mut env = env_with(serde_json::json!({"zoom_animation": false}));
    let (obs, _) = env.reset_owned(Some(0)).unwrap();
    let means = region_means(obs.as_u8().unwrap());
    for (i, (m, g)) in means.iter().zip(&GOLDEN).enumerate() {
        for k in 0..3 {
            assert!(
                (m[k] - g[k]).abs() < 2.0,
                "region {i} channel {k}: {:.1} vs golden {:.1}",
                m[k],
                g[k]
            );
        }
    }
}

#[test]
fn the_car_sits_at_the_bottom_centre_and_the_strip_is_black() {
    let mut env = env_with(serde_json::json!({"zoom_animation": false}));
    let (obs, _) = env.reset_owned(Some(5)).unwrap();
    let px = obs.as_u8().unwrap();
    let at = |x: usize, y: usize| &px[(y * 96 + x) * 3..(y * 96 + x) * 3 + 3];
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
    for y in 0..84 {
        for x in 0..96 {
            let p = at(x, y);
            // The hull's (204, 0, 0), not a kerb's (255, 0, 0).
            if p[0] > 170 && p[0] < 230 && p[1] < 30 && p[2] < 30 {
                sx += x as f64 + 0.5;
                sy += y as f64 + 0.5;
                n += 1.0;
            }
        }
    }
    assert!(n >= 6.0, "hull pixels: {n}");
    let (cx, cy) = (sx / n, sy / n);
    // Gymnasium puts the car at (W/2, 3H/4) of its canvas: (48, 72) here.
    assert!((cx - 48.0).abs() < 1.0 && (cy - 72.0).abs() < 1.5, "({cx}, {cy})");
    // At rest the strip holds only the score: rows 84.. are black right of it.
    for y in 84..96 {
        for x in 12..96 {
            assert_eq!(at(x, y), [0, 0, 0], "({x}, {y})");
        }
    }
    // Driving lights the speed bar (x in 12.0..14.4, above row 93.6).
    for _ in 0..30 {
        env.step_owned(&Tensor::vector(vec![0.0, 1.0, 0.0])).unwrap();
    }
    let (obs, _) = env.step_owned(&noop()).unwrap();
    let px = obs.as_u8().unwrap();
    let p = &px[(92 * 96 + 13) * 3..(92 * 96 + 13) * 3 + 3];
    assert!(p.iter().all(|&c| c > 200), "white speed bar: {p:?}");
}

#[test]
fn road_edges_are_anti_aliased() {
    let mut env = env_with(serde_json::json!({"zoom_animation": false, "grayscale": true}));
    let (obs, _) = env.reset_owned(Some(0)).unwrap();
    let px = obs.as_u8().unwrap();
    // Along a row crossing the road (102 to 107 with the tile shades), values between grass
    // and road appear at the edges.
    let row = &px[40 * 96..41 * 96];
    let (road, grass) = (102u8, (0.299 * 102.0 + 0.587 * 204.0 + 0.114 * 102.0) as u8);
    let between = row.iter().filter(|&&v| v > road + 2 && v < grass - 2).count();
    assert!(between >= 1, "{row:?}");
    assert!(row.iter().filter(|&&v| v.abs_diff(road) <= 6).count() >= 15, "{row:?}");
}

#[test]
fn frame_stacks_hold_the_last_frames_oldest_first() {
    let mut stacked = env_with(serde_json::json!({"frame_stack": 3, "grayscale": true}));
    let mut single = env_with(serde_json::json!({"grayscale": true}));
    let (s0, _) = stacked.reset_owned(Some(1)).unwrap();
    let (f0, _) = single.reset_owned(Some(1)).unwrap();
    let channel = |t: &Tensor, j: usize| -> Vec<u8> { t.as_u8().unwrap().iter().skip(j).step_by(3).copied().collect() };
    for j in 0..3 {
        assert_eq!(channel(&s0, j), f0.as_u8().unwrap(), "reset fills the stack");
    }
    let gas = Tensor::vector(vec![0.0, 1.0, 0.0]);
    let (_f1, _) = single.step_owned(&gas).unwrap();
    let (f2, _) = single.step_owned(&gas).unwrap();
    stacked.step_owned(&gas).unwrap();
    let (s2, _) = stacked.step_owned(&gas).unwrap();
    assert_eq!(s2.shape(), &[96, 96, 3]);
    assert_eq!(channel(&s2, 2), f2.as_u8().unwrap(), "newest last");
    assert_eq!(channel(&s2, 0), f0.as_u8().unwrap(), "oldest first");
}

#[test]
fn vector_observations_describe_the_start() {
    let mut env = env_with(serde_json::json!({"observation": "vector"}));
    let (obs, _) = env.reset_owned(Some(6)).unwrap();
    let f = obs.as_f32().unwrap();
    assert_eq!(f.len(), VECTOR_FEATURES.len());
    assert_eq!(f[0], 0.0, "at rest");
    assert!(f[4].abs() < 0.05, "heading along the track: {}", f[4]);
    assert!(f[5].abs() < 0.05, "on the centre line: {}", f[5]);
    let half = TRACK_WIDTH as f32 / RAY_LENGTH;
    assert!((f[6] - half).abs() < 0.02, "right edge at the half-width: {}", f[6]);
    assert!((f[12] - half).abs() < 0.02, "left edge at the half-width: {}", f[12]);
    assert!(f[9] > 0.5, "the road goes on ahead: {}", f[9]);
    for _ in 0..50 {
        env.step_owned(&Tensor::vector(vec![0.0, 1.0, 0.0])).unwrap();
    }
    let (obs, _) = env.step_owned(&noop()).unwrap();
    let f = obs.as_f32().unwrap();
    assert!(f[0] > 0.2, "moving forward: {}", f[0]);
    assert!(f[14] > 0.0, "tiles visited");
}

#[test]
fn render_draws_the_declared_frames() {
    let mut env = env_with(serde_json::json!({"zoom_animation": false, "render_size": [200, 300]}));
    assert_eq!(env.spec().render_size, Some([200, 300]));
    env.reset_owned(Some(0)).unwrap();
    let frame = env.render_owned().unwrap();
    assert_eq!(frame.shape(), &[200, 300, 3]);
    let px = frame.as_u8().unwrap();
    // The hull at (W/2, 3H/4) = (150, 150).
    let p = &px[(150 * 300 + 150) * 3..(150 * 300 + 150) * 3 + 3];
    assert!(p[0] > 150 && p[1] < 50, "{p:?}");

    let mut full = env_with(serde_json::json!({"render_mode_full_track": true}));
    full.reset_owned(Some(0)).unwrap();
    let frame = full.render_owned().unwrap();
    let px = frame.as_u8().unwrap();
    let road = px
        .chunks_exact(3)
        .filter(|p| p.iter().all(|&c| c.abs_diff(102) <= 6))
        .count();
    // The whole lap, about 300 tiles of 3.5 x 13.3 units, at a few pixels per tile.
    assert!(road > 3000, "road pixels: {road}");
}

#[test]
fn domain_randomisation_is_seeded_and_can_be_kept() {
    let mut a = env_with(serde_json::json!({"domain_randomize": true}));
    let mut b = env_with(serde_json::json!({"domain_randomize": true}));
    a.reset_owned(Some(9)).unwrap();
    b.reset_owned(Some(9)).unwrap();
    assert_eq!(a.colors, b.colors);
    assert_ne!(a.colors, Colors::default());
    let before = a.colors;
    let mut keep = Info::new();
    keep.insert("randomize".into(), Json::from(false));
    let mut obs = a.spec().observation_space.zeros();
    a.reset(None, &keep, obs.view_mut()).unwrap();
    assert_eq!(a.colors, before);
    a.reset(None, &Info::new(), obs.view_mut()).unwrap();
    assert_ne!(a.colors, before);
}

#[test]
fn bad_config_names_the_key() {
    for (cfg, key) in [
        (serde_json::json!({"frame_size": 80}), "frame_size"),
        (serde_json::json!({"lap_complete_percent": 0.0}), "lap_complete_percent"),
        (serde_json::json!({"frame_stak": 2}), "frame_stak"),
        (serde_json::json!({"observation": "lidar"}), "observation"),
    ] {
        let e = make(&cfg).err().unwrap();
        assert!(e.to_string().contains(key), "{e}");
    }
    let resolved = (PLUGINS[0].resolve_config)(&Json::Null).unwrap();
    assert_eq!(resolved["frame_size"], 96);
    assert_eq!(resolved["lap_complete_percent"], 0.95);
}

#[test]
fn a_track_can_be_given_at_reset() {
    let mut source = env_with(serde_json::json!({}));
    source.reset_owned(Some(21)).unwrap();
    let points: Vec<Json> = source
        .track
        .points
        .iter()
        .map(|p| serde_json::json!([p.alpha, p.beta, p.x, p.y]))
        .collect();
    let mut options = Info::new();
    options.insert("track".into(), Json::from(points));
    let mut env = env_with(serde_json::json!({}));
    let mut obs = env.spec().observation_space.zeros();
    env.reset(Some(0), &options, obs.view_mut()).unwrap();
    assert_eq!(env.track.points, source.track.points);
    let (expected, _) = source.reset_owned(Some(21)).unwrap();
    assert!(obs.bitwise_eq(&expected), "same track, same first frame");
    options.insert("track".into(), serde_json::json!([[0.0, 0.0, 1.0]]));
    let e = env.reset(None, &options, obs.view_mut()).unwrap_err();
    assert!(e.to_string().contains("options.track"), "{e}");
}

#[test]
fn long_random_drives_stay_in_the_observation_space() {
    use rand::{Rng, SeedableRng};
    let mut env = env_with(serde_json::json!({"observation": "vector", "frame_skip": 2}));
    let space = env.spec().observation_space;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut a = [0.0f32, 0.0, 0.0];
    let mut ends = 0;
    env.reset_owned(Some(1)).unwrap();
    for _ in 0..3000 {
        // Wild driving: mostly full throttle with lurching steering, sometimes braking.
        a[0] = (a[0] + rng.random_range(-0.5..0.5)).clamp(-1.0, 1.0);
        a[1] = if rng.random_bool(0.8) { 1.0 } else { 0.0 };
        a[2] = if rng.random_bool(0.05) { 1.0 } else { 0.0 };
        let (obs, t) = env.step_owned(&Tensor::vector(a.to_vec())).unwrap();
        assert!(space.contains(obs.view()), "{:?}", space.why_not_contains(obs.view()));
        assert!(t.reward.is_finite());
        assert!(
            env.car.speed() <= 100.0 + 1e-3,
            "Box2D's speed cap: {}",
            env.car.speed()
        );
        if t.done() {
            ends += 1;
            env.reset_owned(None).unwrap();
        }
    }
    assert!(ends >= 2, "episodes end: {ends}");
}

#[test]
fn a_throttle_axis_is_gas_above_zero_and_brake_below() {
    let cfg = CarRacingConfig {
        throttle_axis: true,
        ..Default::default()
    };
    let mut env = CarRacing::new(cfg).unwrap();
    assert_eq!(env.spec().action_space.shape(), vec![2]);
    env.reset_owned(Some(3)).unwrap();
    for _ in 0..30 {
        env.step_owned(&Tensor::vector(vec![0.0, 1.0])).unwrap();
    }
    assert!(env.car.wheels[2].gas > 0.9, "full throttle is full gas");
    assert!(env.car.speed() > 1.0);
    env.step_owned(&Tensor::vector(vec![0.0, -0.5])).unwrap();
    assert_eq!(env.car.wheels[2].gas, 0.0, "a negative throttle gives no gas");
    assert!(
        env.car.wheels[0].brake > 0.49 && env.car.wheels[0].brake < 0.51,
        "and brakes by its size"
    );
    assert!(
        env.step_owned(&Tensor::vector(vec![0.0, 1.0, 0.0])).is_err(),
        "three elements are refused"
    );
    let bad = CarRacingConfig {
        throttle_axis: true,
        continuous: false,
        ..Default::default()
    };
    let e = CarRacing::new(bad).err().expect("refused").to_string();
    assert!(e.contains("throttle_axis"), "{e}");
}
