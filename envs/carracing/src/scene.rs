//! Drawing CarRacing's picture: grass, road, kerbs, the car and the indicator strip.
//!
//! Gymnasium draws on a 1000x800 canvas (zoom 2.7 * SCALE = 16.2 pixels per unit, the car at
//! the horizontal centre, a quarter of the height above the bottom, the view rotating with the
//! car) and shrinks it to 96x96 with pygame's `smoothscale`. Here the same picture is drawn
//! directly at the target size: the canvas coordinates are scaled by `w / 1000` horizontally
//! and `h / 800` vertically (so a 96x96 frame has Gymnasium's squeeze), and exact-area
//! anti-aliasing stands in for the downscale's averaging.

use crate::car::{Car, HULL_POLYS, SIZE, WHEEL_R, WHEEL_W};
use crate::raster::Canvas;
use crate::track::{Aabb, GRASS_DIM, PLAYFIELD, Track, aabb_overlap};

/// Gymnasium's canvas width.
pub const WINDOW_W: f32 = 1000.0;
/// Gymnasium's canvas height.
pub const WINDOW_H: f32 = 800.0;
/// Gymnasium's zoom (times SCALE: 16.2 canvas pixels per world unit).
pub const ZOOM: f32 = 2.7;

/// The colours of a scene (0..=255 per channel).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Colors {
    /// Road tiles.
    pub road: [f32; 3],
    /// Background inside the playfield.
    pub bg: [f32; 3],
    /// Grass patches of the checkerboard.
    pub grass: [f32; 3],
}

impl Default for Colors {
    fn default() -> Self {
        Colors {
            road: [102.0, 102.0, 102.0],
            bg: [102.0, 204.0, 102.0],
            grass: [102.0, 230.0, 102.0],
        }
    }
}

const HULL_COLOR: [f32; 3] = [204.0, 0.0, 0.0];
const WHEEL_COLOR: [f32; 3] = [0.0, 0.0, 0.0];
const WHEEL_WHITE: [f32; 3] = [77.0, 77.0, 77.0];
const KERB_WHITE: [f32; 3] = [255.0, 255.0, 255.0];
const KERB_RED: [f32; 3] = [255.0, 0.0, 0.0];
const BLACK: [f32; 3] = [0.0, 0.0, 0.0];

/// Pygame colours are integers: Gymnasium truncates its float colours.
fn trunc(c: [f32; 3]) -> [f32; 3] {
    [c[0].trunc(), c[1].trunc(), c[2].trunc()]
}

/// An affine map from world coordinates to frame pixels: `X = a x + b y + tx`,
/// `Y = c x + d y + ty`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    a: f32,
    b: f32,
    c: f32,
    d: f32,
    tx: f32,
    ty: f32,
}

impl Camera {
    /// Gymnasium's view: centred on the car at `pos` heading `angle`, `zoom` canvas pixels per
    /// unit, for a `w x h` frame.
    pub fn follow(pos: [f32; 2], angle: f32, zoom: f32, w: usize, h: usize) -> Camera {
        let sx = zoom * w as f32 / WINDOW_W;
        let sy = zoom * h as f32 / WINDOW_H;
        let (s, c) = angle.sin_cos();
        // X = w/2 + sx (cos t dx + sin t dy); Y = 3h/4 - sy (-sin t dx + cos t dy).
        let (a, b, cc, d) = (sx * c, sx * s, sy * s, -sy * c);
        Camera {
            a,
            b,
            c: cc,
            d,
            tx: 0.5 * w as f32 - a * pos[0] - b * pos[1],
            ty: 0.75 * h as f32 - cc * pos[0] - d * pos[1],
        }
    }

    /// A fixed, north-up view of the whole of `aabb` in the part of a `w x h` frame above the
    /// indicator strip.
    pub fn whole(aabb: &Aabb, w: usize, h: usize) -> Camera {
        let view_h = h as f32 * 7.0 / 8.0;
        let (bw, bh) = ((aabb[2] - aabb[0]).max(1.0), (aabb[3] - aabb[1]).max(1.0));
        let s = 0.95 * (w as f32 / bw).min(view_h / bh);
        let (cx, cy) = (0.5 * (aabb[0] + aabb[2]), 0.5 * (aabb[1] + aabb[3]));
        Camera {
            a: s,
            b: 0.0,
            c: 0.0,
            d: -s,
            tx: 0.5 * w as f32 - s * cx,
            ty: 0.5 * view_h + s * cy,
        }
    }

    /// Frame coordinates of world point `p`.
    #[inline]
    pub fn apply(&self, p: [f32; 2]) -> [f32; 2] {
        [
            self.a * p[0] + self.b * p[1] + self.tx,
            self.c * p[0] + self.d * p[1] + self.ty,
        ]
    }

    /// World point at frame coordinates `q`.
    pub fn invert(&self, q: [f32; 2]) -> [f32; 2] {
        let det = self.a * self.d - self.b * self.c;
        let (x, y) = (q[0] - self.tx, q[1] - self.ty);
        [(self.d * x - self.b * y) / det, (-self.c * x + self.a * y) / det]
    }

    /// World bounding box of the frame rectangle `[0, w] x [0, h]`.
    fn world_aabb(&self, w: f32, h: f32) -> Aabb {
        let mut b = [f32::INFINITY, f32::INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY];
        for q in [[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]] {
            let p = self.invert(q);
            b = [b[0].min(p[0]), b[1].min(p[1]), b[2].max(p[0]), b[3].max(p[1])];
        }
        b
    }
}

/// What a frame shows besides the track.
pub struct SceneState<'a> {
    /// The track.
    pub track: &'a Track,
    /// Its colours.
    pub colors: &'a Colors,
    /// Tiles whose Gymnasium shade was wiped by a wheel's touch.
    pub touched: &'a [bool],
    /// The car.
    pub car: &'a Car,
    /// The number shown in the indicator strip (Gymnasium shows the episode's reward so far).
    pub score: f64,
}

/// Draws the scene through `cam` onto `canvas` (every pixel is written).
pub fn draw(canvas: &mut Canvas, cam: &Camera, scene: &SceneState<'_>) {
    let (w, h) = (canvas.width() as f32, canvas.height() as f32);
    let hud_top = h * 35.0 / 40.0;
    let colors = scene.colors;
    canvas.set_clip(0.0, 0.0, w, hud_top.ceil());
    let view = cam.world_aabb(w, hud_top.ceil());
    let pf = PLAYFIELD as f32;

    // Background: black outside the playfield, `bg` inside.
    let bg = trunc(colors.bg);
    if view[0] >= -pf && view[2] <= pf && view[1] >= -pf && view[3] <= pf {
        canvas.fill(bg);
    } else {
        canvas.fill(BLACK);
        let field = [[pf, pf], [pf, -pf], [-pf, -pf], [-pf, pf]].map(|p| cam.apply(p));
        canvas.add_polygon(&field, bg);
        canvas.composite_solid(bg);
    }

    // Grass patches: a checkerboard of GRASS_DIM squares at even cells, x, y in -20..20.
    let g = GRASS_DIM as f32;
    let grass = trunc(colors.grass);
    let cell_range = |lo: f32, hi: f32| {
        let first = ((lo / g).floor() as i32 - 1).max(-20);
        let last = ((hi / g).ceil() as i32).min(19);
        (first, last)
    };
    let (gx0, gx1) = cell_range(view[0], view[2]);
    let (gy0, gy1) = cell_range(view[1], view[3]);
    let mut drew = false;
    for ix in (gx0..=gx1).filter(|i| i.rem_euclid(2) == 0) {
        for iy in (gy0..=gy1).filter(|i| i.rem_euclid(2) == 0) {
            let (x0, y0) = (g * ix as f32, g * iy as f32);
            let quad = [[x0 + g, y0], [x0, y0], [x0, y0 + g], [x0 + g, y0 + g]].map(|p| cam.apply(p));
            canvas.add_polygon(&quad, grass);
            drew = true;
        }
    }
    if drew {
        canvas.composite_solid(grass);
    }

    // Road tiles and kerbs, one layer.
    let road = colors.road;
    for (i, tile) in scene.track.tiles.iter().enumerate() {
        if !aabb_overlap(&tile.aabb, &view) {
            continue;
        }
        let shade = if scene.touched[i] { 0.0 } else { tile.shade };
        let c = trunc([road[0] + shade, road[1] + shade, road[2] + shade]);
        canvas.add_polygon(&tile.quad.map(|p| cam.apply(p)), c);
    }
    for kerb in &scene.track.kerbs {
        if aabb_overlap(&kerb.aabb, &view) {
            let c = if kerb.white { KERB_WHITE } else { KERB_RED };
            canvas.add_polygon(&kerb.quad.map(|p| cam.apply(p)), c);
        }
    }
    canvas.composite();

    draw_car(canvas, cam, scene.car);
    canvas.set_clip(0.0, 0.0, w, h);
    draw_indicators(canvas, scene.car, scene.score);
}

/// The car as Gymnasium draws it: black wheels with a grey stripe showing their spin, then
/// the red hull.
fn draw_car(canvas: &mut Canvas, cam: &Camera, car: &Car) {
    let wheels = car.wheel_poses();
    for wp in &wheels {
        let (s, c) = wp.angle.sin_cos();
        let to_world = |p: [f32; 2]| [wp.pos[0] + c * p[0] - s * p[1], wp.pos[1] + s * p[0] + c * p[1]];
        let quad = [
            [-WHEEL_W, WHEEL_R],
            [WHEEL_W, WHEEL_R],
            [WHEEL_W, -WHEEL_R],
            [-WHEEL_W, -WHEEL_R],
        ];
        canvas.add_polygon(&quad.map(|p| cam.apply(to_world(p))), WHEEL_COLOR);
    }
    canvas.composite_solid(WHEEL_COLOR);
    // Stripes: the visible part of a band 1.2 rad wide on the spinning tyre.
    let mut any = false;
    for (wp, wheel) in wheels.iter().zip(&car.wheels) {
        let (a1, a2) = (wheel.phase, wheel.phase + 1.2);
        let (s1, s2) = (a1.sin(), a2.sin());
        if s1 > 0.0 && s2 > 0.0 {
            continue;
        }
        let (mut c1, mut c2) = (a1.cos(), a2.cos());
        if s1 > 0.0 {
            c1 = c1.signum();
        }
        if s2 > 0.0 {
            c2 = c2.signum();
        }
        let (s, c) = wp.angle.sin_cos();
        let to_world = |p: [f32; 2]| [wp.pos[0] + c * p[0] - s * p[1], wp.pos[1] + s * p[0] + c * p[1]];
        let quad = [
            [-WHEEL_W, WHEEL_R * c1],
            [WHEEL_W, WHEEL_R * c1],
            [WHEEL_W, WHEEL_R * c2],
            [-WHEEL_W, WHEEL_R * c2],
        ];
        canvas.add_polygon(&quad.map(|p| cam.apply(to_world(p))), WHEEL_WHITE);
        any = true;
    }
    if any {
        canvas.composite_solid(WHEEL_WHITE);
    }
    let pose = car.pose();
    for poly in HULL_POLYS {
        let mut pts = [[0.0f32; 2]; 8];
        for (dst, p) in pts.iter_mut().zip(poly) {
            let v = pose.transform_point(rapier2d::math::Vector::new(p[0] * SIZE, p[1] * SIZE));
            *dst = cam.apply([v.x, v.y]);
        }
        canvas.add_polygon(&pts[..poly.len()], HULL_COLOR);
    }
    canvas.composite_solid(HULL_COLOR);
}

/// Seven-segment masks of the digits 0-9 (bits a..g = 0..6).
const DIGITS: [u8; 10] = [
    0b011_1111, 0b000_0110, 0b101_1011, 0b100_1111, 0b110_0110, 0b110_1101, 0b111_1101, 0b000_0111, 0b111_1111,
    0b110_1111,
];

/// Gymnasium's indicator strip: the bottom 5/40 of the canvas, black, with the true
/// speed (white), the four wheels' spin ("ABS", blue and violet), the steering angle (green),
/// the yaw rate (red) and the score (white digits, drawn here as seven-segment figures).
fn draw_indicators(canvas: &mut Canvas, car: &Car, score: f64) {
    let (fw, fh) = (canvas.width() as f32, canvas.height() as f32);
    let (kx, ky) = (fw / WINDOW_W, fh / WINDOW_H);
    let (ww, hh) = (WINDOW_W, WINDOW_H);
    let s = ww / 40.0;
    let h = hh / 40.0;
    let rect = |canvas: &mut Canvas, x0: f32, y0: f32, x1: f32, y1: f32, c: [f32; 3]| {
        canvas.fill_rect(x0 * kx, y0 * ky, x1 * kx, y1 * ky, c);
    };
    rect(canvas, 0.0, hh - 5.0 * h, ww, hh, BLACK);
    let vertical = |canvas: &mut Canvas, place: f32, val: f32, c: [f32; 3]| {
        rect(canvas, place * s, hh - (h + h * val), (place + 1.0) * s, hh - h, c);
    };
    let horizontal = |canvas: &mut Canvas, place: f32, val: f32, c: [f32; 3]| {
        rect(canvas, place * s, hh - 4.0 * h, (place + val) * s, hh - 2.0 * h, c);
    };
    let speed = car.speed();
    if speed > 1e-4 {
        vertical(canvas, 5.0, 0.02 * speed, [255.0, 255.0, 255.0]);
    }
    for (i, w) in car.wheels.iter().enumerate() {
        if w.omega.abs() > 1e-4 {
            let c = if i < 2 { [0.0, 0.0, 255.0] } else { [51.0, 0.0, 255.0] };
            vertical(canvas, 7.0 + i as f32, 0.01 * w.omega, c);
        }
    }
    let steer = car.wheels[0].angle;
    if steer.abs() > 1e-4 {
        horizontal(canvas, 20.0, -10.0 * steer, [0.0, 255.0, 0.0]);
    }
    let gyro = car.angvel();
    if gyro.abs() > 1e-4 {
        horizontal(canvas, 30.0, -0.8 * gyro, [255.0, 0.0, 0.0]);
    }

    // The score, "%04.0f", centred at (60, H - 2.5 h) in a 42-pixel font.
    let mut text = [0u8; 24];
    let len = {
        use std::io::Write;
        let mut cur = std::io::Cursor::new(&mut text[..]);
        let _ = write!(cur, "{:04.0}", score);
        cur.position() as usize
    };
    let (gw, gh, t, adv) = (18.0f32, 30.0f32, 4.0f32, 23.0f32);
    let width = len as f32 * adv - (adv - gw);
    let (mut x0, y0) = (60.0 - 0.5 * width, hh - 2.5 * h - 0.5 * gh);
    let white = [255.0, 255.0, 255.0];
    for &ch in &text[..len] {
        let mask = match ch {
            b'0'..=b'9' => DIGITS[(ch - b'0') as usize],
            b'-' => 0b100_0000,
            _ => 0,
        };
        let segs = [
            (x0, y0, x0 + gw, y0 + t),
            (x0 + gw - t, y0, x0 + gw, y0 + 0.5 * gh),
            (x0 + gw - t, y0 + 0.5 * gh, x0 + gw, y0 + gh),
            (x0, y0 + gh - t, x0 + gw, y0 + gh),
            (x0, y0 + 0.5 * gh, x0 + t, y0 + gh),
            (x0, y0, x0 + t, y0 + 0.5 * gh),
            (x0, y0 + 0.5 * (gh - t), x0 + gw, y0 + 0.5 * (gh + t)),
        ];
        for (k, r) in segs.iter().enumerate() {
            if mask & (1 << k) != 0 {
                rect(canvas, r.0, r.1, r.2, r.3, white);
            }
        }
        x0 += adv;
    }
}
