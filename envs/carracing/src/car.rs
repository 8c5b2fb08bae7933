//! The car: Gymnasium's `car_dynamics.py` on rapier2d.
//!
//! One dynamic rapier2d body carries the hull (and the mass of the four wheels); there is no
//! gravity. The wheels are not bodies of their own: their spin, steering angle and tyre forces
//! are computed here, every physics step, from the body's velocity at each wheel, and applied
//! to the body as impulses at the wheel positions — what Box2D's wheel bodies on revolute
//! joints amount to in Gymnasium.
//!
//! The constants are Gymnasium's, scaled by `SIZE = 0.02` exactly as `car_dynamics.py` scales
//! them.

use rapier2d::math::{Pose, Vector};
use rapier2d::parry::mass_properties::MassProperties;
use rapier2d::prelude::{PhysicsWorld, RigidBodyBuilder, RigidBodyHandle};

/// Gymnasium's car scale.
pub const SIZE: f32 = 0.02;
/// `1e8 * SIZE^2` = 40000.
pub const ENGINE_POWER: f32 = 100_000_000.0 * SIZE * SIZE;
/// `4000 * SIZE^2` = 1.6.
pub const WHEEL_MOMENT_OF_INERTIA: f32 = 4000.0 * SIZE * SIZE;
/// `1e6 * SIZE^2` = 400 on the road (0.6 times that on grass).
pub const FRICTION_LIMIT: f32 = 1_000_000.0 * SIZE * SIZE;
/// Grip on grass relative to the road.
pub const GRASS_FRICTION: f32 = 0.6;
/// Tyre stiffness `205000 * SIZE^2` = 82 (Gymnasium's "random coefficient to cut oscillations").
pub const TYRE_STIFFNESS: f32 = 205_000.0 * SIZE * SIZE;
/// Wheel radius `27 * SIZE` = 0.54.
pub const WHEEL_R: f32 = 27.0 * SIZE;
/// Wheel half-width `14 * SIZE` = 0.28.
pub const WHEEL_W: f32 = 14.0 * SIZE;
/// Wheel positions in the car frame (front left, front right, rear left, rear right); the car
/// faces `+y`.
pub const WHEEL_POS: [[f32; 2]; 4] = [
    [-55.0 * SIZE, 80.0 * SIZE],
    [55.0 * SIZE, 80.0 * SIZE],
    [-55.0 * SIZE, -82.0 * SIZE],
    [55.0 * SIZE, -82.0 * SIZE],
];
/// Steering limit of the front wheels (the revolute joints' limits), radians.
pub const STEER_LIMIT: f32 = 0.4;
/// Braking of the wheel spin per step at full (below-lock) brake, radians per second.
pub const BRAKE_FORCE: f32 = 15.0;
/// Brake at or above which the wheels lock.
pub const BRAKE_LOCK: f32 = 0.9;
/// Largest increase of the gas per step.
pub const GAS_RAMP: f32 = 0.1;
/// Box2D's `b2_maxTranslation`: a body moves at most 2 units per step.
pub const MAX_TRANSLATION: f32 = 2.0;
/// Box2D's `b2_maxRotation`: a body turns at most pi/2 per step.
pub const MAX_ROTATION: f32 = 0.5 * std::f32::consts::PI;

/// The hull polygons (Gymnasium's `HULL_POLY1..4`, in units of `SIZE`).
pub const HULL_POLYS: [&[[f32; 2]]; 4] = [
    &[[-60.0, 130.0], [60.0, 130.0], [60.0, 110.0], [-60.0, 110.0]],
    &[[-15.0, 120.0], [15.0, 120.0], [20.0, 20.0], [-20.0, 20.0]],
    &[
        [25.0, 20.0],
        [50.0, -10.0],
        [50.0, -40.0],
        [20.0, -90.0],
        [-20.0, -90.0],
        [-50.0, -40.0],
        [-50.0, -10.0],
        [-25.0, 20.0],
    ],
    &[[-50.0, -120.0], [50.0, -120.0], [50.0, -90.0], [-50.0, -90.0]],
];
/// Density of the hull polygons.
const HULL_DENSITY: f32 = 1.0;
/// Density of the wheel boxes.
const WHEEL_DENSITY: f32 = 0.1;

/// State of one wheel.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Wheel {
    /// Spin, radians per second (positive rolls the car forward).
    pub omega: f32,
    /// Accumulated rotation, for drawing the tyre stripe.
    pub phase: f32,
    /// Current gas (rear wheels only), ramped towards the command.
    pub gas: f32,
    /// Current brake.
    pub brake: f32,
    /// Steering target, radians (before the joint limit).
    pub steer: f32,
    /// Steering angle relative to the hull, radians.
    pub angle: f32,
}

/// Where a wheel is, for contact tests and drawing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WheelPose {
    /// World position of the wheel centre.
    pub pos: [f32; 2],
    /// World angle of the wheel.
    pub angle: f32,
}

/// The car: a rapier2d world holding the one body, plus the wheels.
pub struct Car {
    world: PhysicsWorld,
    body: RigidBodyHandle,
    /// The wheels, in [`WHEEL_POS`] order.
    pub wheels: [Wheel; 4],
}

/// The hull's mass properties plus the four wheels', about the body origin.
pub fn mass_properties() -> MassProperties {
    let mut m = MassProperties::default();
    for poly in HULL_POLYS {
        let pts: Vec<Vector> = poly.iter().map(|p| Vector::new(p[0] * SIZE, p[1] * SIZE)).collect();
        m += MassProperties::from_convex_polygon(HULL_DENSITY, &pts);
    }
    for w in WHEEL_POS {
        let wheel = MassProperties::from_cuboid(WHEEL_DENSITY, Vector::new(WHEEL_W, WHEEL_R));
        m += wheel.transform_by(&Pose::from_translation(Vector::new(w[0], w[1])));
    }
    m
}

impl Car {
    /// A car at rest at `(x, y)` facing `angle` (the car's `+y` axis rotated by `angle`).
    pub fn new(x: f32, y: f32, angle: f32) -> Car {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::ZERO;
        world.integration_parameters.dt = crate::DT;
        let body = world.insert_body(
            RigidBodyBuilder::dynamic()
                .translation(Vector::new(x, y))
                .rotation(angle)
                .additional_mass_properties(mass_properties())
                .can_sleep(false),
        );
        // Apply the additional mass now rather than at the first step, so the first impulses
        // already see it.
        let colliders = &world.colliders;
        world.bodies[body].recompute_mass_properties_from_colliders(colliders);
        Car {
            world,
            body,
            wheels: [Wheel::default(); 4],
        }
    }

    /// Sets the controls as Gymnasium's `steer`, `gas` and `brake` do: `steer` is the wheels'
    /// target angle (Gymnasium passes `-action[0]`), gas ramps up by at most [`GAS_RAMP`] per
    /// call on the rear wheels (and drops at once), brake acts on all four.
    pub fn control(&mut self, steer: f32, gas: f32, brake: f32) {
        let gas = gas.clamp(0.0, 1.0);
        for w in &mut self.wheels[2..4] {
            w.gas += (gas - w.gas).min(GAS_RAMP);
        }
        for w in &mut self.wheels {
            w.brake = brake;
        }
        self.wheels[0].steer = steer;
        self.wheels[1].steer = steer;
    }

    /// Position of the body origin.
    pub fn position(&self) -> [f32; 2] {
        let t = self.world.bodies[self.body].translation();
        [t.x, t.y]
    }

    /// Heading angle (the car faces `(-sin angle, cos angle)`).
    pub fn angle(&self) -> f32 {
        self.world.bodies[self.body].rotation().angle()
    }

    /// Velocity of the centre of mass.
    pub fn linvel(&self) -> [f32; 2] {
        let v = self.world.bodies[self.body].linvel();
        [v.x, v.y]
    }

    /// Angular velocity, radians per second (counter-clockwise positive).
    pub fn angvel(&self) -> f32 {
        self.world.bodies[self.body].angvel()
    }

    /// Speed of the centre of mass.
    pub fn speed(&self) -> f32 {
        let v = self.linvel();
        (v[0] * v[0] + v[1] * v[1]).sqrt()
    }

    /// `(forward, sideways)` velocity of the centre of mass in the car frame (sideways positive
    /// to the car's right).
    pub fn local_velocity(&self) -> [f32; 2] {
        let v = self.linvel();
        let a = self.angle();
        let (s, c) = a.sin_cos();
        [-s * v[0] + c * v[1], c * v[0] + s * v[1]]
    }

    /// Mass of the body (hull and wheels).
    pub fn mass(&self) -> f32 {
        self.world.bodies[self.body].mass()
    }

    /// The pose of the body origin.
    pub fn pose(&self) -> Pose {
        *self.world.bodies[self.body].position()
    }

    /// World poses of the four wheels.
    pub fn wheel_poses(&self) -> [WheelPose; 4] {
        let pose = self.pose();
        let base = self.angle();
        std::array::from_fn(|i| {
            let p = pose.transform_point(Vector::new(WHEEL_POS[i][0], WHEEL_POS[i][1]));
            WheelPose {
                pos: [p.x, p.y],
                angle: base + self.wheels[i].angle,
            }
        })
    }

    /// Teleports the car to a pose at rest (tests and scripted set-ups).
    pub fn place(&mut self, x: f32, y: f32, angle: f32) {
        let b = &mut self.world.bodies[self.body];
        b.set_position(Pose::new(Vector::new(x, y), angle), true);
        b.set_linvel(Vector::ZERO, true);
        b.set_angvel(0.0, true);
        for w in &mut self.wheels {
            w.omega = 0.0;
        }
    }

    /// One physics step of `dt` seconds. `on_road[i]` says whether wheel `i` touched a road
    /// tile after the previous step (grip [`FRICTION_LIMIT`], else [`GRASS_FRICTION`] times it).
    pub fn step(&mut self, dt: f32, on_road: [bool; 4]) {
        let poses = self.wheel_poses();
        let body = &self.world.bodies[self.body];
        let mut impulses = [(Vector::ZERO, Vector::ZERO); 4];
        let mut motor = [0.0f32; 4];
        for (i, w) in self.wheels.iter_mut().enumerate() {
            let diff = w.steer - w.angle;
            motor[i] = diff.signum() * (50.0 * diff.abs()).min(3.0);
            if diff == 0.0 {
                motor[i] = 0.0;
            }
            let friction_limit = if on_road[i] {
                FRICTION_LIMIT
            } else {
                FRICTION_LIMIT * GRASS_FRICTION
            };
            let (s, c) = poses[i].angle.sin_cos();
            let forw = Vector::new(-s, c);
            let side = Vector::new(c, s);
            let at = Vector::new(poses[i].pos[0], poses[i].pos[1]);
            let v = body.velocity_at_point(at);
            let vf = forw.dot(v);
            let vs = side.dot(v);

            w.omega += dt * ENGINE_POWER * w.gas / WHEEL_MOMENT_OF_INERTIA / (w.omega.abs() + 5.0);
            if w.brake >= BRAKE_LOCK {
                w.omega = 0.0;
            } else if w.brake > 0.0 {
                let val = (BRAKE_FORCE * w.brake).min(w.omega.abs());
                w.omega -= w.omega.signum() * val;
            }
            w.phase += w.omega * dt;

            let vr = w.omega * WHEEL_R;
            let mut f_force = (vr - vf) * TYRE_STIFFNESS;
            let mut p_force = -vs * TYRE_STIFFNESS;
            let force = (f_force * f_force + p_force * p_force).sqrt();
            if force > friction_limit {
                f_force *= friction_limit / force;
                p_force *= friction_limit / force;
            }
            w.omega -= dt * f_force * WHEEL_R / WHEEL_MOMENT_OF_INERTIA;
            impulses[i] = ((side * p_force + forw * f_force) * dt, at);
        }
        let body = &mut self.world.bodies[self.body];
        for (impulse, at) in impulses {
            body.apply_impulse_at_point(impulse, at, true);
        }
        // Box2D's speed limits (CarRacing runs under them).
        let v = body.linvel();
        let max_v = MAX_TRANSLATION / dt;
        if v.length() > max_v {
            body.set_linvel(v * (max_v / v.length()), true);
        }
        let max_w = MAX_ROTATION / dt;
        if body.angvel().abs() > max_w {
            body.set_angvel(body.angvel().clamp(-max_w, max_w), true);
        }
        // The steering motors turn the front wheels within the joint limits.
        for (w, m) in self.wheels.iter_mut().zip(motor) {
            w.angle = (w.angle + m * dt).clamp(-STEER_LIMIT, STEER_LIMIT);
        }
        self.world.step();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DT;

    fn run(car: &mut Car, steps: usize, steer: f32, gas: f32, brake: f32) {
        for _ in 0..steps {
            car.control(steer, gas, brake);
            car.step(DT, [true; 4]);
        }
    }

    #[test]
    fn constants_match_gymnasium() {
        assert_eq!(ENGINE_POWER, 40_000.0);
        assert!((WHEEL_MOMENT_OF_INERTIA - 1.6).abs() < 1e-6);
        assert!((FRICTION_LIMIT - 400.0).abs() < 1e-3);
        assert!((WHEEL_R - 0.54).abs() < 1e-6);
        assert!((TYRE_STIFFNESS - 82.0).abs() < 1e-4);
        let m = mass_properties();
        // Hull 7.06 (17650 SIZE^2) plus four 0.06048 wheels.
        assert!((m.mass() - (7.06 + 4.0 * 0.06048)).abs() < 1e-3, "{}", m.mass());
        let car = Car::new(0.0, 0.0, 0.0);
        assert!((car.mass() - m.mass()).abs() < 1e-4);
    }

    #[test]
    fn a_car_at_rest_stays_at_rest() {
        let mut car = Car::new(10.0, -5.0, 0.7);
        let start = (car.position(), car.angle());
        run(&mut car, 100, 0.0, 0.0, 0.0);
        assert_eq!((car.position(), car.angle()), start);
        assert_eq!(car.linvel(), [0.0, 0.0]);
        assert_eq!(car.angvel(), 0.0);
    }

    #[test]
    fn full_gas_accelerates_forward_and_brakes_stop_it() {
        let mut car = Car::new(0.0, 0.0, 0.0);
        run(&mut car, 50, 0.0, 1.0, 0.0);
        let [fwd, side] = car.local_velocity();
        assert!(fwd > 10.0, "forward speed after 1 s of full gas: {fwd}");
        assert!(side.abs() < 1e-3 && car.angvel().abs() < 1e-3, "straight line");
        assert!(car.position()[1] > 3.0 && car.position()[0].abs() < 1e-3);
        // The gas ramped up by 0.1 per step.
        let mut fresh = Car::new(0.0, 0.0, 0.0);
        fresh.control(0.0, 1.0, 0.0);
        assert!((fresh.wheels[2].gas - 0.1).abs() < 1e-6 && fresh.wheels[0].gas == 0.0);
        // Rear-wheel drive: the rear wheels spin faster than the front ones roll.
        assert!(car.wheels[2].omega > car.wheels[0].omega);

        // Friction-limited: both rear tyres at 400 push 7.3 mass units by 2.2 units/s a step.
        assert!(fwd > 40.0 && fwd < 50.0, "{fwd}");
        let v0 = car.speed();
        // The spinning rear wheels still push for a moment; then the brakes win.
        run(&mut car, 5, 0.0, 0.0, 0.5);
        assert!(car.speed() < v0, "{} vs {v0}", car.speed());
        run(&mut car, 250, 0.0, 0.0, 0.5);
        assert!(car.speed() < 0.05, "braking stops the car: {}", car.speed());
    }

    #[test]
    fn wheels_lock_at_brake_0_9() {
        let mut car = Car::new(0.0, 0.0, 0.0);
        run(&mut car, 60, 0.0, 1.0, 0.0);
        let mut partial = Car::new(0.0, 0.0, 0.0);
        run(&mut partial, 60, 0.0, 1.0, 0.0);
        car.control(0.0, 0.0, 0.9);
        car.step(DT, [true; 4]);
        // Locked: the spin is zeroed, then only the tyre force (friction-limited) turns it.
        for w in &car.wheels {
            let max_spin = DT * FRICTION_LIMIT * WHEEL_R / WHEEL_MOMENT_OF_INERTIA;
            assert!(w.omega.abs() <= max_spin + 1e-4, "{}", w.omega);
        }
        partial.control(0.0, 0.0, 0.8);
        partial.step(DT, [true; 4]);
        assert!(
            partial.wheels[0].omega > 5.0,
            "brake 0.8 slows the wheels without locking them"
        );
    }

    #[test]
    fn steering_turns_the_car_right_for_negative_targets() {
        // Gymnasium steers with `steer(-action[0])`; a negative target turns right (clockwise).
        let mut car = Car::new(0.0, 0.0, 0.0);
        run(&mut car, 30, 0.0, 0.5, 0.0);
        run(&mut car, 30, -1.0, 0.3, 0.0);
        assert!((car.wheels[0].angle + STEER_LIMIT).abs() < 1e-6, "at the joint limit");
        assert!(car.angvel() < -0.1, "clockwise: {}", car.angvel());
        assert!(car.position()[0] > 0.0, "drifted to the right (+x)");
    }

    #[test]
    fn grass_has_less_grip() {
        let mut road = Car::new(0.0, 0.0, 0.0);
        let mut grass = Car::new(0.0, 0.0, 0.0);
        for _ in 0..50 {
            road.control(0.0, 1.0, 0.0);
            road.step(DT, [true; 4]);
            grass.control(0.0, 1.0, 0.0);
            grass.step(DT, [false; 4]);
        }
        assert!(grass.speed() < road.speed(), "{} vs {}", grass.speed(), road.speed());
    }
}
