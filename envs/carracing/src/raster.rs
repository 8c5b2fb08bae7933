//! A small software rasteriser with exact-area anti-aliasing.
//!
//! Polygons are accumulated into a signed-area buffer (the technique of font rasterisers such
//! as font-rs): every edge adds, to each cell it crosses, the change of coverage it causes to
//! the cells on its right, so that a running sum along a row gives each pixel's exact covered
//! area. Polygons of one *layer* accumulate together, each weighted by its colour, and the
//! layer is then blended over the canvas in one pass: neighbouring polygons of a layer (the
//! road tiles, which share their edges) join without seams, and a pixel shared by two of them
//! gets the area-weighted mix of their colours.
//!
//! Only the rows and columns a layer touched are visited when it is blended, and nothing is
//! allocated after [`Canvas::new`].

/// Largest number of vertices of a polygon after clipping (an 8-gon clipped by 4 planes).
const MAX_VERTS: usize = 16;

/// An RGB canvas of `f32` colour values (0..=255) with one accumulation layer.
pub struct Canvas {
    w: usize,
    h: usize,
    stride: usize,
    rgb: Vec<[f32; 3]>,
    acc: Vec<[f32; 4]>,
    /// Per row, the first and last accumulation cell touched by the current layer.
    span: Vec<(u32, u32)>,
    rows: (usize, usize),
    clip: [f32; 4],
}

impl Canvas {
    /// A black `w x h` canvas.
    pub fn new(w: usize, h: usize) -> Canvas {
        let stride = w + 2;
        Canvas {
            w,
            h,
            stride,
            rgb: vec![[0.0; 3]; w * h],
            acc: vec![[0.0; 4]; stride * h],
            span: vec![(u32::MAX, 0); h],
            rows: (usize::MAX, 0),
            clip: [0.0, 0.0, w as f32, h as f32],
        }
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.w
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.h
    }

    /// The colour of pixel `(x, y)`.
    pub fn pixel(&self, x: usize, y: usize) -> [f32; 3] {
        self.rgb[y * self.w + x]
    }

    /// Restricts polygon drawing to `[x0, x1] x [y0, y1]` (clamped to the canvas).
    pub fn set_clip(&mut self, x0: f32, y0: f32, x1: f32, y1: f32) {
        let (w, h) = (self.w as f32, self.h as f32);
        self.clip = [x0.clamp(0.0, w), y0.clamp(0.0, h), x1.clamp(0.0, w), y1.clamp(0.0, h)];
    }

    /// Paints every pixel `c`.
    pub fn fill(&mut self, c: [f32; 3]) {
        self.rgb.fill(c);
    }

    /// Blends an axis-aligned rectangle of colour `c` with exact fractional coverage (ignores
    /// the clip; clamped to the canvas).
    pub fn fill_rect(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, c: [f32; 3]) {
        let (w, h) = (self.w as f32, self.h as f32);
        let (x0, x1) = (x0.min(x1).clamp(0.0, w), x0.max(x1).clamp(0.0, w));
        let (y0, y1) = (y0.min(y1).clamp(0.0, h), y0.max(y1).clamp(0.0, h));
        if x1 <= x0 || y1 <= y0 {
            return;
        }
        let overlap = |lo: f32, hi: f32, i: usize| (hi.min(i as f32 + 1.0) - lo.max(i as f32)).max(0.0);
        let (xa, xb) = (floor_pos(x0), ceil_pos(x1).min(self.w));
        let (first, last) = (overlap(x0, x1, xa), overlap(x0, x1, xb - 1));
        for y in floor_pos(y0)..ceil_pos(y1).min(self.h) {
            let cy = overlap(y0, y1, y);
            let row = &mut self.rgb[y * self.w + xa..y * self.w + xb];
            let n = row.len();
            for (i, px) in row.iter_mut().enumerate() {
                let cx = if i == 0 {
                    first
                } else if i + 1 == n {
                    last
                } else {
                    1.0
                };
                let a = cy * cx;
                for k in 0..3 {
                    px[k] += (c[k] - px[k]) * a;
                }
            }
        }
    }

    /// Adds a polygon (any simple polygon, either orientation) of colour `c` to the current
    /// layer. Nothing shows until [`Canvas::composite`].
    pub fn add_polygon(&mut self, pts: &[[f32; 2]], c: [f32; 3]) {
        let mut a = [[0.0f32; 2]; MAX_VERTS];
        let mut b = [[0.0f32; 2]; MAX_VERTS];
        let n = pts.len().min(MAX_VERTS / 2);
        // Quick reject against the clip box before copying.
        let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
        for (dst, p) in a.iter_mut().zip(&pts[..n]) {
            *dst = *p;
            lo = [lo[0].min(p[0]), lo[1].min(p[1])];
            hi = [hi[0].max(p[0]), hi[1].max(p[1])];
        }
        let [cx0, cy0, cx1, cy1] = self.clip;
        if hi[0] <= cx0 || lo[0] >= cx1 || hi[1] <= cy0 || lo[1] >= cy1 || n < 3 {
            return;
        }
        let mut m = n;
        if lo[0] < cx0 {
            m = clip_poly(&a[..m], &mut b, |p| p[0] - cx0, 0, cx0);
            a[..m].copy_from_slice(&b[..m]);
        }
        if hi[0] > cx1 {
            m = clip_poly(&a[..m], &mut b, |p| cx1 - p[0], 0, cx1);
            a[..m].copy_from_slice(&b[..m]);
        }
        if lo[1] < cy0 {
            m = clip_poly(&a[..m], &mut b, |p| p[1] - cy0, 1, cy0);
            a[..m].copy_from_slice(&b[..m]);
        }
        if hi[1] > cy1 {
            m = clip_poly(&a[..m], &mut b, |p| cy1 - p[1], 1, cy1);
            a[..m].copy_from_slice(&b[..m]);
        }
        if m < 3 {
            return;
        }
        let poly = &a[..m];
        let mut area2 = 0.0;
        for i in 0..m {
            let (p, q) = (poly[i], poly[(i + 1) % m]);
            area2 += p[0] * q[1] - q[0] * p[1];
        }
        if area2.abs() < 1e-9 {
            return;
        }
        // With y pointing down, a negative shoelace sum means positive coverage inside.
        let sgn = if area2 < 0.0 { 1.0 } else { -1.0 };
        let cw = [sgn, sgn * c[0], sgn * c[1], sgn * c[2]];
        for i in 0..m {
            self.line(poly[i], poly[(i + 1) % m], cw);
        }
    }

    /// Accumulates one edge. Coordinates lie within the canvas (the polygon was clipped).
    fn line(&mut self, a: [f32; 2], b: [f32; 2], c: [f32; 4]) {
        let (dir, p0, p1) = if a[1] < b[1] {
            (1.0f32, a, b)
        } else if a[1] > b[1] {
            (-1.0f32, b, a)
        } else {
            return;
        };
        let wmax = self.w as f32;
        let dxdy = (p1[0] - p0[0]) / (p1[1] - p0[1]);
        let y_start = floor_pos(p0[1].max(0.0));
        let y_end = ceil_pos(p1[1]).min(self.h);
        self.rows = (self.rows.0.min(y_start), self.rows.1.max(y_end));
        for y in y_start..y_end {
            let top = (y as f32).max(p0[1]);
            let bot = ((y + 1) as f32).min(p1[1]);
            let dy = bot - top;
            if dy <= 0.0 {
                continue;
            }
            let xa = (p0[0] + dxdy * (top - p0[1])).clamp(0.0, wmax);
            let xb = (p0[0] + dxdy * (bot - p0[1])).clamp(0.0, wmax);
            let d = dy * dir;
            let (x0, x1) = if xa < xb { (xa, xb) } else { (xb, xa) };
            let row = &mut self.acc[y * self.stride..(y + 1) * self.stride];
            let add = |cell: &mut [f32; 4], k: f32| {
                for j in 0..4 {
                    cell[j] += c[j] * k;
                }
            };
            let x0i = floor_pos(x0);
            let x0f = x0i as f32;
            let x1i = ceil_pos(x1);
            let x1c = x1i as f32;
            let last = if x1i <= x0i + 1 {
                let xmf = 0.5 * (x0 + x1) - x0f;
                add(&mut row[x0i], d * (1.0 - xmf));
                add(&mut row[x0i + 1], d * xmf);
                x0i + 1
            } else {
                let s = 1.0 / (x1 - x0);
                let fx0 = x0 - x0f;
                let a0 = 0.5 * s * (1.0 - fx0) * (1.0 - fx0);
                let fx1 = x1 - x1c + 1.0;
                let am = 0.5 * s * fx1 * fx1;
                add(&mut row[x0i], d * a0);
                if x1i == x0i + 2 {
                    add(&mut row[x0i + 1], d * (1.0 - a0 - am));
                } else {
                    let a1 = s * (1.5 - fx0);
                    add(&mut row[x0i + 1], d * (a1 - a0));
                    for cell in &mut row[x0i + 2..x1i - 1] {
                        add(cell, d * s);
                    }
                    let a2 = a1 + (x1i - x0i - 3) as f32 * s;
                    add(&mut row[x1i - 1], d * (1.0 - a2 - am));
                }
                add(&mut row[x1i], d * am);
                x1i
            };
            let span = &mut self.span[y];
            span.0 = span.0.min(x0i as u32);
            span.1 = span.1.max(last as u32);
        }
    }

    /// Blends the current layer over the canvas in the one colour `c`, whatever colours its
    /// polygons were added with (cheaper than [`Canvas::composite`]), and clears it.
    pub fn composite_solid(&mut self, c: [f32; 3]) {
        let (y0, y1) = self.rows;
        for y in y0..y1.min(self.h) {
            let (lo, hi) = self.span[y];
            self.span[y] = (u32::MAX, 0);
            if lo > hi {
                continue;
            }
            let acc = &mut self.acc[y * self.stride..(y + 1) * self.stride];
            let rgb = &mut self.rgb[y * self.w..(y + 1) * self.w];
            let mut s = 0.0f32;
            let hi = hi as usize;
            for x in lo as usize..=hi.min(self.w - 1) {
                s += acc[x][0];
                acc[x] = [0.0; 4];
                let cov = s.clamp(0.0, 1.0);
                let px = &mut rgb[x];
                for k in 0..3 {
                    px[k] += (c[k] - px[k]) * cov;
                }
            }
            for cell in &mut acc[self.w.min(hi + 1)..=hi] {
                *cell = [0.0; 4];
            }
        }
        self.rows = (usize::MAX, 0);
    }

    /// Blends the current layer over the canvas and clears it.
    pub fn composite(&mut self) {
        let (y0, y1) = self.rows;
        for y in y0..y1.min(self.h) {
            let (lo, hi) = self.span[y];
            self.span[y] = (u32::MAX, 0);
            if lo > hi {
                continue;
            }
            let acc = &mut self.acc[y * self.stride..(y + 1) * self.stride];
            let rgb = &mut self.rgb[y * self.w..(y + 1) * self.w];
            let mut s = [0.0f32; 4];
            for x in lo as usize..=hi as usize {
                let cell = &mut acc[x];
                for j in 0..4 {
                    s[j] += cell[j];
                }
                *cell = [0.0; 4];
                if x >= self.w {
                    continue;
                }
                let cov = s[0].min(1.0);
                if cov > 1e-4 {
                    let inv = 1.0 / s[0];
                    let px = &mut rgb[x];
                    for k in 0..3 {
                        px[k] += (s[k + 1] * inv - px[k]) * cov;
                    }
                }
            }
        }
        self.rows = (usize::MAX, 0);
    }

    /// Writes the canvas as interleaved RGB bytes (`out.len() == w * h * 3`).
    pub fn write_rgb(&self, out: &mut [u8]) {
        for (o, &p) in out.iter_mut().zip(self.rgb.as_flattened()) {
            *o = to_byte(p);
        }
    }

    /// Writes the canvas as luminance bytes (ITU-R 601 weights; `out.len() == w * h`).
    pub fn write_gray(&self, out: &mut [u8]) {
        for (o, p) in out.iter_mut().zip(&self.rgb) {
            *o = to_byte(0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2]);
        }
    }
}

/// `v` clamped to `0..=255` and rounded (to nearest, ties to even) to a byte. Adding 2^23 puts
/// the rounded integer in the low mantissa bits: exact, branch-free and vectorisable.
#[inline]
fn to_byte(v: f32) -> u8 {
    let v = if v < 255.0 { v } else { 255.0 };
    let v = if v > 0.0 { v } else { 0.0 };
    ((v + 8_388_608.0).to_bits() & 0xff) as u8
}

/// `floor` of a non-negative `x` (an integer conversion; the baseline x86-64 target would
/// otherwise call libm).
#[inline]
fn floor_pos(x: f32) -> usize {
    x as usize
}

/// `ceil` of a non-negative `x`.
#[inline]
fn ceil_pos(x: f32) -> usize {
    let i = x as usize;
    if (i as f32) < x { i + 1 } else { i }
}

/// Sutherland-Hodgman: keeps the part of `src` where `dist >= 0`; `axis`/`at` give the exact
/// coordinate of the clip line so points on it land exactly on it.
fn clip_poly(
    src: &[[f32; 2]],
    dst: &mut [[f32; 2]; MAX_VERTS],
    dist: impl Fn(&[f32; 2]) -> f32,
    axis: usize,
    at: f32,
) -> usize {
    let mut m = 0;
    let n = src.len();
    for i in 0..n {
        let (p, q) = (src[i], src[(i + 1) % n]);
        let (dp, dq) = (dist(&p), dist(&q));
        if dp >= 0.0 && m < MAX_VERTS {
            dst[m] = p;
            m += 1;
        }
        if (dp >= 0.0) != (dq >= 0.0) && m < MAX_VERTS {
            let t = dp / (dp - dq);
            let mut r = [p[0] + (q[0] - p[0]) * t, p[1] + (q[1] - p[1]) * t];
            r[axis] = at;
            dst[m] = r;
            m += 1;
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    fn total(c: &Canvas, k: usize) -> f32 {
        c.rgb.iter().map(|p| p[k]).sum()
    }

    #[test]
    fn coverage_is_the_exact_area() {
        let mut c = Canvas::new(16, 16);
        // A triangle of area 0.5 * 7.3 * 5.1, in white on black.
        c.add_polygon(&[[2.2, 3.1], [9.5, 3.1], [2.2, 8.2]], [255.0; 3]);
        c.composite();
        let area = total(&c, 0) / 255.0;
        assert!((area - 0.5 * 7.3 * 5.1).abs() < 1e-3, "{area}");
        // A rotated square, partly off the canvas: only the visible part counts.
        let mut c = Canvas::new(16, 16);
        c.add_polygon(&[[-4.0, 8.0], [0.0, 4.0], [4.0, 8.0], [0.0, 12.0]], [255.0; 3]);
        c.composite();
        let area = total(&c, 0) / 255.0;
        assert!((area - 16.0).abs() < 1e-3, "half of a 32-unit diamond: {area}");
    }

    #[test]
    fn shared_edges_leave_no_seam() {
        let mut c = Canvas::new(20, 20);
        c.fill([0.0, 200.0, 0.0]);
        // Two quads sharing a slanted edge, in two greys.
        c.add_polygon(&[[2.0, 2.0], [11.3, 2.0], [8.7, 18.0], [2.0, 18.0]], [100.0; 3]);
        c.add_polygon(&[[11.3, 2.0], [18.0, 2.0], [18.0, 18.0], [8.7, 18.0]], [110.0; 3]);
        c.composite();
        for y in 2..18 {
            for x in 2..18 {
                let p = c.pixel(x, y);
                assert!(p[1] <= 110.0 + 1e-3, "no green shows through at ({x},{y}): {p:?}");
                assert!(p[0] >= 100.0 - 1e-3, "({x},{y}): {p:?}");
            }
        }
        // Along the seam the colours mix by area.
        let p = c.pixel(10, 10);
        assert!(p[0] > 100.0 && p[0] < 110.0, "{p:?}");
    }

    #[test]
    fn edges_are_anti_aliased_and_orientation_does_not_matter() {
        let quad = [[3.3, 1.0], [12.0, 4.2], [9.1, 14.6], [1.4, 10.0]];
        let mut a = Canvas::new(16, 16);
        a.add_polygon(&quad, [255.0; 3]);
        a.composite();
        let mut rev = quad;
        rev.reverse();
        let mut b = Canvas::new(16, 16);
        b.add_polygon(&rev, [255.0; 3]);
        b.composite();
        let mut partial = 0;
        for y in 0..16 {
            for x in 0..16 {
                let (pa, pb) = (a.pixel(x, y)[0], b.pixel(x, y)[0]);
                assert!((pa - pb).abs() < 1e-3);
                if pa > 1.0 && pa < 254.0 {
                    partial += 1;
                }
            }
        }
        assert!(partial > 20, "edge pixels get partial coverage: {partial}");
    }

    #[test]
    fn rects_and_clip() {
        let mut c = Canvas::new(8, 8);
        c.fill_rect(1.5, 2.0, 3.0, 4.0, [255.0, 0.0, 0.0]);
        assert_eq!(c.pixel(2, 2), [255.0, 0.0, 0.0]);
        assert!((c.pixel(1, 3)[0] - 127.5).abs() < 1e-3);
        assert_eq!(c.pixel(3, 3), [0.0; 3]);
        c.set_clip(0.0, 0.0, 8.0, 4.0);
        c.add_polygon(&[[0.0, 0.0], [8.0, 0.0], [8.0, 8.0], [0.0, 8.0]], [0.0, 0.0, 255.0]);
        c.composite();
        assert_eq!(c.pixel(5, 3), [0.0, 0.0, 255.0]);
        assert_eq!(c.pixel(5, 4), [0.0; 3], "below the clip");
        let mut out = vec![0u8; 8 * 8 * 3];
        c.write_rgb(&mut out);
        assert_eq!(&out[(3 * 8 + 5) * 3..(3 * 8 + 5) * 3 + 3], &[0, 0, 255]);
    }
}
