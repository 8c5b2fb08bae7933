//! Track generation, the way Gymnasium's CarRacing builds its tracks.
//!
//! Twelve checkpoints are laid around a circle of radius [`TRACK_RAD`] (the first and last
//! pinned at 1.5 times that radius), a heading follows them in steps of [`TRACK_DETAIL_STEP`],
//! turning by at most [`TRACK_TURN_RATE`] per step, for several laps; one full lap is cut out
//! and kept if its ends meet within one step. Every pair of consecutive centre-line points
//! makes one road tile (a convex quad [`TRACK_WIDTH`] to each side); hard turns get red and
//! white kerbs. All the geometry is computed once per track: the tiles as parry2d shapes for the
//! wheel contact tests, the road edges as parry2d polylines for ray casts, and flat vertex
//! arrays for the rasteriser.

use rand::Rng;
use rapier2d::parry::math::{Pose, Vector};
use rapier2d::parry::query::{Ray, RayCast};
use rapier2d::parry::shape::{ConvexPolygon, Polyline};
use std::f64::consts::{PI, TAU};

/// World units per Gymnasium "pixel" of track design.
pub const SCALE: f64 = 6.0;
/// Radius of the circle the checkpoints are laid around.
pub const TRACK_RAD: f64 = 900.0 / SCALE;
/// Half-size of the playfield: leaving `|x| <= PLAYFIELD, |y| <= PLAYFIELD` ends the episode.
pub const PLAYFIELD: f64 = 2000.0 / SCALE;
/// Distance between consecutive centre-line points (the length of a tile).
pub const TRACK_DETAIL_STEP: f64 = 21.0 / SCALE;
/// Largest heading change per centre-line step, in radians.
pub const TRACK_TURN_RATE: f64 = 0.31;
/// Half-width of the road.
pub const TRACK_WIDTH: f64 = 40.0 / SCALE;
/// Width of a kerb.
pub const BORDER: f64 = 8.0 / SCALE;
/// Consecutive same-sign sharp turns that make a kerb.
pub const BORDER_MIN_COUNT: usize = 4;
/// Side of a grass patch of the checkerboard.
pub const GRASS_DIM: f64 = PLAYFIELD / 20.0;
/// Number of checkpoints.
const CHECKPOINTS: usize = 12;

/// One centre-line point: polar angle `alpha` around the origin, heading angle `beta` (the road
/// runs along `(-sin beta, cos beta)`), and position.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackPoint {
    /// Polar angle of the point (as the generator tracked it, possibly shifted by 2 pi).
    pub alpha: f64,
    /// Heading: the road runs along `(-sin beta, cos beta)` here.
    pub beta: f64,
    /// x position.
    pub x: f64,
    /// y position.
    pub y: f64,
}

/// An axis-aligned box `[min_x, min_y, max_x, max_y]`.
pub type Aabb = [f32; 4];

/// One road tile: the quad between centre-line points `i - 1` and `i`.
#[derive(Clone, Debug)]
pub struct Tile {
    /// Corners `[left_i, right_i, right_{i-1}, left_{i-1}]` (Gymnasium's order).
    pub quad: [[f32; 2]; 4],
    /// Bounding box of `quad`.
    pub aabb: Aabb,
    /// `quad` as a parry2d convex polygon, for wheel contact tests.
    pub shape: ConvexPolygon,
    /// Gymnasium's slight shade of every third tile: `0.01 * (i % 3) * 255` added to the road
    /// colour until a wheel first touches the tile.
    pub shade: f32,
}

/// A red or white kerb on the outside of a hard turn.
#[derive(Clone, Debug)]
pub struct Kerb {
    /// Corners (inner edge shared with the road edge).
    pub quad: [[f32; 2]; 4],
    /// Bounding box of `quad`.
    pub aabb: Aabb,
    /// White (even tile index) or red (odd).
    pub white: bool,
}

/// A generated track.
#[derive(Clone)]
pub struct Track {
    /// The closed centre line; the car starts at point 0 facing point 1.
    pub points: Vec<TrackPoint>,
    /// Tile `i` lies between points `i - 1` and `i` (tile 0 between the last point and point 0).
    pub tiles: Vec<Tile>,
    /// Kerbs of the hard turns.
    pub kerbs: Vec<Kerb>,
    /// Left and right road edges as closed parry2d polylines.
    edges: [Polyline; 2],
    /// Bounding box of the road and kerbs.
    pub aabb: Aabb,
    /// Attempts the generator needed (Gymnasium retries when the lap does not close); 0 for a
    /// track given as a centre line.
    pub attempts: u32,
}

impl std::fmt::Debug for Track {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Track")
            .field("points", &self.points.len())
            .field("kerbs", &self.kerbs.len())
            .field("aabb", &self.aabb)
            .field("attempts", &self.attempts)
            .finish()
    }
}

fn aabb_of(quad: &[[f32; 2]; 4]) -> Aabb {
    let mut b = [f32::INFINITY, f32::INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY];
    for p in quad {
        b[0] = b[0].min(p[0]);
        b[1] = b[1].min(p[1]);
        b[2] = b[2].max(p[0]);
        b[3] = b[3].max(p[1]);
    }
    b
}

/// True when two boxes overlap.
pub fn aabb_overlap(a: &Aabb, b: &Aabb) -> bool {
    a[0] <= b[2] && b[0] <= a[2] && a[1] <= b[3] && b[1] <= a[3]
}

/// Gymnasium's `_create_track`: one attempt, `None` when it fails (no closed lap found, or the
/// ends do not meet within one step).
fn try_centre_line(rng: &mut impl Rng) -> Option<Vec<TrackPoint>> {
    let mut checkpoints = [(0.0f64, 0.0f64, 0.0f64); CHECKPOINTS];
    let mut start_alpha = 0.0;
    for (c, cp) in checkpoints.iter_mut().enumerate() {
        let noise = rng.random::<f64>() * (TAU / CHECKPOINTS as f64);
        let mut alpha = TAU * c as f64 / CHECKPOINTS as f64 + noise;
        let mut rad = TRACK_RAD / 3.0 + rng.random::<f64>() * (TRACK_RAD - TRACK_RAD / 3.0);
        if c == 0 {
            alpha = 0.0;
            rad = 1.5 * TRACK_RAD;
        }
        if c == CHECKPOINTS - 1 {
            alpha = TAU * c as f64 / CHECKPOINTS as f64;
            start_alpha = TAU * -0.5 / CHECKPOINTS as f64;
            rad = 1.5 * TRACK_RAD;
        }
        *cp = (alpha, rad * alpha.cos(), rad * alpha.sin());
    }

    // Follow the checkpoints for several laps.
    let (mut x, mut y, mut beta) = (1.5 * TRACK_RAD, 0.0f64, 0.0f64);
    let mut dest_i = 0usize;
    let mut laps = 0;
    let mut track = Vec::with_capacity(2500);
    let mut visited_other_side = false;
    for _ in 0..2500 {
        let mut alpha = y.atan2(x);
        if visited_other_side && alpha > 0.0 {
            laps += 1;
            visited_other_side = false;
        }
        if alpha < 0.0 {
            visited_other_side = true;
            alpha += TAU;
        }
        let (dest_x, dest_y) = loop {
            let mut found = None;
            loop {
                let (da, dx, dy) = checkpoints[dest_i % CHECKPOINTS];
                if alpha <= da {
                    found = Some((dx, dy));
                    break;
                }
                dest_i += 1;
                if dest_i.is_multiple_of(CHECKPOINTS) {
                    break;
                }
            }
            match found {
                Some(d) => break d,
                None => alpha -= TAU,
            }
        };
        let (r1x, r1y) = (beta.cos(), beta.sin());
        let (p1x, p1y) = (-r1y, r1x);
        let proj = (r1x * (dest_x - x) + r1y * (dest_y - y)) * SCALE;
        while beta - alpha > 1.5 * PI {
            beta -= TAU;
        }
        while beta - alpha < -1.5 * PI {
            beta += TAU;
        }
        let prev_beta = beta;
        if proj > 0.3 {
            beta -= TRACK_TURN_RATE.min((0.001 * proj).abs());
        }
        if proj < -0.3 {
            beta += TRACK_TURN_RATE.min((0.001 * proj).abs());
        }
        x += p1x * TRACK_DETAIL_STEP;
        y += p1y * TRACK_DETAIL_STEP;
        track.push(TrackPoint {
            alpha,
            beta: prev_beta * 0.5 + beta * 0.5,
            x,
            y,
        });
        if laps > 4 {
            break;
        }
    }

    // The last two passes through the start angle bound one closed lap.
    let mut i2 = None;
    let mut i = track.len();
    let i1 = loop {
        i -= 1;
        if i == 0 {
            return None;
        }
        let pass = track[i].alpha > start_alpha && track[i - 1].alpha <= start_alpha;
        if pass && i2.is_none() {
            i2 = Some(i);
        } else if pass {
            break i;
        }
    };
    let i2 = i2?;
    if i2 < i1 + 2 {
        return None;
    }
    let track: Vec<TrackPoint> = track[i1..i2 - 1].to_vec();
    if track.len() < 2 * BORDER_MIN_COUNT {
        return None;
    }
    let (first, last) = (track[0], track[track.len() - 1]);
    let gap =
        ((first.beta.cos() * (first.x - last.x)).powi(2) + (first.beta.sin() * (first.y - last.y)).powi(2)).sqrt();
    if gap > TRACK_DETAIL_STEP {
        return None;
    }
    Some(track)
}

impl Track {
    /// Generates a track from `rng`, retrying (as Gymnasium does) until an attempt closes.
    pub fn generate(rng: &mut impl Rng) -> Track {
        let mut attempts = 0;
        loop {
            attempts += 1;
            if let Some(track) = try_centre_line(rng).and_then(|p| Track::build(p, attempts).ok()) {
                return track;
            }
        }
    }

    /// A track on a given closed centre line (for instance one of Gymnasium's, its
    /// `env.unwrapped.track`): consecutive points about [`TRACK_DETAIL_STEP`] apart, the car
    /// starting at point 0 facing point 1.
    pub fn from_centre_line(points: Vec<TrackPoint>) -> Result<Track, String> {
        Track::build(points, 0)
    }

    /// Builds tiles, kerbs and edges from a closed centre line.
    fn build(points: Vec<TrackPoint>, attempts: u32) -> Result<Track, String> {
        if points.len() < 2 * BORDER_MIN_COUNT {
            return Err(format!(
                "a track needs at least {} points, got {}",
                2 * BORDER_MIN_COUNT,
                points.len()
            ));
        }
        if let Some(i) = points
            .iter()
            .position(|p| ![p.alpha, p.beta, p.x, p.y].iter().all(|v| v.is_finite()))
        {
            return Err(format!("track point {i} is not finite"));
        }
        let n = points.len();
        let prev = |i: usize| (i + n - 1) % n;
        // Road edge points, computed once per centre-line point so neighbouring tiles share
        // their edge exactly (which keeps the anti-aliased road free of seams).
        let side_point =
            |p: &TrackPoint, off: f64| [(p.x + off * p.beta.cos()) as f32, (p.y + off * p.beta.sin()) as f32];
        let left: Vec<[f32; 2]> = points.iter().map(|p| side_point(p, -TRACK_WIDTH)).collect();
        let right: Vec<[f32; 2]> = points.iter().map(|p| side_point(p, TRACK_WIDTH)).collect();

        // Kerbs where BORDER_MIN_COUNT consecutive turns of one sign are sharper than
        // 0.2 * TRACK_TURN_RATE, widened backwards by BORDER_MIN_COUNT tiles.
        let mut border = vec![false; n];
        for (i, b) in border.iter_mut().enumerate() {
            let mut good = true;
            let mut oneside = 0.0f64;
            for neg in 0..BORDER_MIN_COUNT {
                let b1 = points[(i + 2 * n - neg) % n].beta;
                let b2 = points[(i + 2 * n - neg - 1) % n].beta;
                good &= (b1 - b2).abs() > TRACK_TURN_RATE * 0.2;
                oneside += sign(b1 - b2);
            }
            *b = good && oneside.abs() == BORDER_MIN_COUNT as f64;
        }
        let seeds = border.clone();
        for (i, &s) in seeds.iter().enumerate() {
            if s {
                for neg in 0..BORDER_MIN_COUNT {
                    border[(i + n - neg) % n] = true;
                }
            }
        }

        let mut tiles = Vec::with_capacity(n);
        let mut kerbs = Vec::new();
        for i in 0..n {
            let j = prev(i);
            let quad = [left[i], right[i], right[j], left[j]];
            let pts: Vec<Vector> = quad.iter().map(|p| Vector::new(p[0], p[1])).collect();
            let shape = ConvexPolygon::from_convex_hull(&pts).ok_or_else(|| format!("tile {i} is degenerate"))?;
            tiles.push(Tile {
                quad,
                aabb: aabb_of(&quad),
                shape,
                shade: (0.01 * (i % 3) as f64 * 255.0) as f32,
            });
            if border[i] {
                let (p1, p2) = (&points[i], &points[j]);
                let side = sign(p2.beta - p1.beta);
                let inner = side * TRACK_WIDTH;
                let outer = side * (TRACK_WIDTH + BORDER);
                let (b1_in, b2_in) = if side > 0.0 {
                    (right[i], right[j])
                } else if side < 0.0 {
                    (left[i], left[j])
                } else {
                    (side_point(p1, inner), side_point(p2, inner))
                };
                let quad = [b1_in, side_point(p1, outer), side_point(p2, outer), b2_in];
                kerbs.push(Kerb {
                    quad,
                    aabb: aabb_of(&quad),
                    white: i % 2 == 0,
                });
            }
        }
        let mut aabb = [f32::INFINITY, f32::INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY];
        for b in tiles.iter().map(|t| &t.aabb).chain(kerbs.iter().map(|k| &k.aabb)) {
            aabb = [
                aabb[0].min(b[0]),
                aabb[1].min(b[1]),
                aabb[2].max(b[2]),
                aabb[3].max(b[3]),
            ];
        }
        let closed = |v: &[[f32; 2]]| {
            let verts: Vec<Vector> = v.iter().map(|p| Vector::new(p[0], p[1])).collect();
            let idx: Vec<[u32; 2]> = (0..n as u32).map(|i| [i, (i + 1) % n as u32]).collect();
            Polyline::new(verts, Some(idx))
        };
        let edges = [closed(&left), closed(&right)];
        Ok(Track {
            points,
            tiles,
            kerbs,
            edges,
            aabb,
            attempts,
        })
    }

    /// Number of tiles (= centre-line points).
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Always false: a track has tiles.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The centre-line point nearest to `(x, y)`.
    pub fn nearest_point(&self, x: f64, y: f64) -> usize {
        let mut best = (f64::INFINITY, 0);
        for (i, p) in self.points.iter().enumerate() {
            let d = (p.x - x).powi(2) + (p.y - y).powi(2);
            if d < best.0 {
                best = (d, i);
            }
        }
        best.1
    }

    /// Distance from `origin` along the unit vector `dir` to the nearest road edge, at most
    /// `max` (returned when nothing is hit).
    pub fn ray_to_edge(&self, origin: [f32; 2], dir: [f32; 2], max: f32) -> f32 {
        let ray = Ray::new(Vector::new(origin[0], origin[1]), Vector::new(dir[0], dir[1]));
        self.edges
            .iter()
            .filter_map(|e| e.cast_ray(&Pose::IDENTITY, &ray, max, true))
            .fold(max, f32::min)
    }
}

fn sign(v: f64) -> f64 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn track(seed: u64) -> Track {
        Track::generate(&mut ChaCha8Rng::seed_from_u64(seed))
    }

    fn segments_cross(a: [f64; 2], b: [f64; 2], c: [f64; 2], d: [f64; 2]) -> bool {
        let orient =
            |p: [f64; 2], q: [f64; 2], r: [f64; 2]| (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]);
        let (o1, o2) = (orient(a, b, c), orient(a, b, d));
        let (o3, o4) = (orient(c, d, a), orient(c, d, b));
        o1 * o2 < 0.0 && o3 * o4 < 0.0
    }

    #[test]
    fn tracks_are_closed_loops_of_the_expected_size() {
        for seed in 0..40 {
            let t = track(seed);
            let n = t.len();
            assert!((220..=360).contains(&n), "seed {seed}: {n} tiles");
            for i in 0..n {
                let (p, q) = (t.points[i], t.points[(i + 1) % n]);
                let d = ((p.x - q.x).powi(2) + (p.y - q.y).powi(2)).sqrt();
                if i + 1 < n {
                    assert!((d - TRACK_DETAIL_STEP).abs() < 1e-9, "seed {seed} step {i}: {d}");
                } else {
                    // The seam: Gymnasium's cut drops one point, so tile 0 spans about two
                    // steps; the glue rule bounds the sideways jump.
                    assert!(d < 3.0 * TRACK_DETAIL_STEP, "seed {seed}: seam gap {d}");
                }
            }
            // It really goes round the origin once: the polar angle wraps exactly once.
            let mut winding = 0.0;
            for i in 0..n {
                let (p, q) = (t.points[i], t.points[(i + 1) % n]);
                let mut da = q.y.atan2(q.x) - p.y.atan2(p.x);
                if da > PI {
                    da -= TAU;
                }
                if da < -PI {
                    da += TAU;
                }
                winding += da;
            }
            assert!((winding - TAU).abs() < 1e-6, "seed {seed}: winding {winding}");
            // Everything inside the playfield.
            assert!(t.aabb[0] > -PLAYFIELD as f32 && t.aabb[2] < PLAYFIELD as f32);
            assert!(t.aabb[1] > -PLAYFIELD as f32 && t.aabb[3] < PLAYFIELD as f32);
        }
    }

    #[test]
    fn centre_lines_do_not_cross_themselves() {
        for seed in 0..40 {
            let t = track(seed);
            let n = t.len();
            let p = |i: usize| [t.points[i % n].x, t.points[i % n].y];
            for i in 0..n {
                for j in i + 2..n {
                    if (j + 1) % n == i {
                        continue;
                    }
                    assert!(
                        !segments_cross(p(i), p(i + 1), p(j), p(j + 1)),
                        "seed {seed}: segments {i} and {j} cross"
                    );
                }
            }
        }
    }

    #[test]
    fn same_seed_same_track_different_seeds_differ() {
        let (a, b, c) = (track(7), track(7), track(8));
        assert_eq!(a.points, b.points);
        assert_ne!(a.points, c.points);
        assert_eq!(a.kerbs.len(), b.kerbs.len());
    }

    #[test]
    fn tiles_are_convex_quads_sharing_edges() {
        let t = track(3);
        let n = t.len();
        for i in 0..n {
            let (a, b) = (&t.tiles[i], &t.tiles[(i + 1) % n]);
            // Tile i+1's far edge is tile i's near edge, bit for bit.
            assert_eq!(b.quad[3], a.quad[0]);
            assert_eq!(b.quad[2], a.quad[1]);
            assert_eq!(a.shape.points().len(), 4, "tile {i} is a proper quad");
        }
        assert!(!t.kerbs.is_empty(), "a track has hard turns with kerbs");
        assert!(t.kerbs.iter().any(|k| k.white) && t.kerbs.iter().any(|k| !k.white));
    }

    #[test]
    fn a_given_centre_line_gives_the_same_track() {
        let t = track(9);
        let again = Track::from_centre_line(t.points.clone()).unwrap();
        assert_eq!(again.points, t.points);
        assert_eq!(again.tiles.len(), t.tiles.len());
        assert_eq!(again.kerbs.len(), t.kerbs.len());
        assert!(Track::from_centre_line(t.points[..5].to_vec()).is_err());
        let mut bad = t.points.clone();
        bad[3].x = f64::NAN;
        assert!(Track::from_centre_line(bad).is_err());
    }

    #[test]
    fn rays_hit_the_edges_at_the_road_half_width() {
        let t = track(5);
        let p = t.points[10];
        let side = [p.beta.cos() as f32, p.beta.sin() as f32];
        let d = t.ray_to_edge([p.x as f32, p.y as f32], side, 50.0);
        assert!((d - TRACK_WIDTH as f32).abs() < 1e-3, "{d}");
        let back = t.ray_to_edge([p.x as f32, p.y as f32], [-side[0], -side[1]], 50.0);
        assert!((back - TRACK_WIDTH as f32).abs() < 1e-3, "{back}");
        // Far outside the track, looking away from it: nothing within range.
        let away = t.ray_to_edge([330.0, 330.0], [1.0, 0.0], 50.0);
        assert_eq!(away, 50.0);
    }
}
