//! A learning curve as a self-contained SVG (episode returns against env steps, with a
//! moving average; any browser shows it) and the same curve as a PNG for image viewers,
//! drawn with a built-in 3x5 digit font for the axis numbers (no font files needed).

use std::fmt::Write;

/// Draws `points` (`(env_steps, return)`) with a moving average over `smooth` episodes.
pub fn svg(title: &str, points: &[(u64, f64)], smooth: usize) -> String {
    let (w, h, left, right, top, bottom) = (720.0, 420.0, 70.0, 20.0, 40.0, 50.0);
    let mut s = String::new();
    let _ = write!(
        s,
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="12">"##
    );
    let _ = write!(
        s,
        r##"<rect width="100%" height="100%" fill="white"/><text x="{}" y="24" text-anchor="middle" font-size="15">{}</text>"##,
        w / 2.0,
        escape(title)
    );
    if points.is_empty() {
        let _ = write!(
            s,
            r##"<text x="{}" y="{}" text-anchor="middle" fill="#777">no finished episode yet</text></svg>"##,
            w / 2.0,
            h / 2.0
        );
        return s;
    }
    let xmax = points.iter().map(|p| p.0).max().unwrap_or(1).max(1) as f64;
    let (mut ymin, mut ymax) = points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
    if (ymax - ymin).abs() < 1e-9 {
        ymin -= 1.0;
        ymax += 1.0;
    }
    let px = |x: f64| left + x / xmax * (w - left - right);
    let py = |y: f64| top + (ymax - y) / (ymax - ymin) * (h - top - bottom);
    let _ = write!(s, r##"<g stroke="#ccc">"##);
    for i in 0..=4 {
        let y = ymin + (ymax - ymin) * i as f64 / 4.0;
        let _ = write!(
            s,
            r##"<line x1="{left}" x2="{}" y1="{:.1}" y2="{:.1}"/>"##,
            w - right,
            py(y),
            py(y)
        );
        let _ = write!(
            s,
            r##"<text x="{}" y="{:.1}" text-anchor="end" stroke="none" fill="#333">{}</text>"##,
            left - 6.0,
            py(y) + 4.0,
            fmt_num(y)
        );
        let x = xmax * i as f64 / 4.0;
        let _ = write!(
            s,
            r##"<text x="{:.1}" y="{}" text-anchor="middle" stroke="none" fill="#333">{}</text>"##,
            px(x),
            h - bottom + 18.0,
            fmt_num(x)
        );
    }
    let _ = write!(s, "</g>");
    let _ = write!(
        s,
        r##"<text x="{}" y="{}" text-anchor="middle">env steps</text>"##,
        w / 2.0,
        h - 10.0
    );
    for p in points {
        let _ = write!(
            s,
            r##"<circle cx="{:.1}" cy="{:.1}" r="1.6" fill="#9bb8d8"/>"##,
            px(p.0 as f64),
            py(p.1)
        );
    }
    let k = smooth.max(1);
    let mut path = String::new();
    for i in 0..points.len() {
        let lo = i.saturating_sub(k - 1);
        let avg = points[lo..=i].iter().map(|p| p.1).sum::<f64>() / (i - lo + 1) as f64;
        let _ = write!(
            path,
            "{}{:.1},{:.1} ",
            if i == 0 { "M" } else { "L" },
            px(points[i].0 as f64),
            py(avg)
        );
    }
    let _ = write!(
        s,
        r##"<path d="{path}" fill="none" stroke="#1f5fa8" stroke-width="2"/>"##
    );
    let _ = write!(
        s,
        r##"<text x="{}" y="{}" text-anchor="end" fill="#1f5fa8">mean of last {k} episodes</text></svg>"##,
        w - right,
        top + 14.0
    );
    s
}

/// Digits and the few signs axis labels need, 3x5 pixels each, rows top to bottom.
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        'k' => [4, 5, 6, 5, 5],
        _ => return None,
    })
}

/// Pixels being drawn, with clipping at the edges.
struct Painter(crate::pictures::Canvas);

impl Painter {
    fn dot(&mut self, x: i64, y: i64, rgb: [u8; 3]) {
        let c = &mut self.0;
        if x >= 0 && y >= 0 && (x as usize) < c.w && (y as usize) < c.h {
            let d = (y as usize * c.w + x as usize) * 3;
            c.px[d..d + 3].copy_from_slice(&rgb);
        }
    }

    /// `s` in the 3x5 font at twice the size, top-left corner at `(x, y)`.
    fn text(&mut self, s: &str, x: i64, y: i64) {
        for (k, ch) in s.chars().enumerate() {
            let Some(g) = glyph(ch) else { continue };
            for (r, bits) in g.iter().enumerate() {
                for b in 0..3 {
                    if bits & (4 >> b) != 0 {
                        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                            self.dot(x + k as i64 * 8 + b * 2 + dx, y + r as i64 * 2 + dy, [60, 60, 60]);
                        }
                    }
                }
            }
        }
    }

    /// A 2-pixel-wide line.
    fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), rgb: [u8; 3]) {
        let n = (x1 - x0).abs().max((y1 - y0).abs()).max(1);
        for k in 0..=n {
            let (x, y) = (x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n);
            for (dx, dy) in [(0, 0), (0, 1), (1, 0)] {
                self.dot(x + dx, y + dy, rgb);
            }
        }
    }
}

/// The curve of [`svg`] as PNG-ready pixels: points in light blue, the moving average in
/// dark blue, grid lines and axis numbers in grey.
pub fn raster(points: &[(u64, f64)], smooth: usize) -> crate::pictures::Canvas {
    let (w, h, left, right, top, bottom) = (720usize, 420usize, 70usize, 20usize, 20usize, 40usize);
    let mut p = Painter(crate::pictures::Canvas::new(w, h, [255, 255, 255]));
    let (pw, ph) = ((w - left - right) as f64, (h - top - bottom) as f64);
    let xmax = points.iter().map(|p| p.0).max().unwrap_or(1).max(1) as f64;
    let (mut ymin, mut ymax) = points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
    if !ymin.is_finite() || (ymax - ymin).abs() < 1e-9 {
        ymin = if ymin.is_finite() { ymin - 1.0 } else { 0.0 };
        ymax = ymin + 2.0;
    }
    let px = |x: f64| (left as f64 + x / xmax * pw) as i64;
    let py = |y: f64| (top as f64 + (ymax - y) / (ymax - ymin) * ph) as i64;
    for i in 0..=4 {
        let y = ymin + (ymax - ymin) * i as f64 / 4.0;
        for x in left..w - right {
            p.dot(x as i64, py(y), [215, 215, 215]);
        }
        let label = fmt_num(y);
        p.text(&label, left as i64 - 6 - label.len() as i64 * 8, py(y) - 5);
        let xv = xmax * i as f64 / 4.0;
        let label = fmt_num(xv);
        p.text(&label, px(xv) - label.len() as i64 * 4, (h - bottom) as i64 + 8);
    }
    for q in points {
        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1), (-1, 0), (0, -1)] {
            p.dot(px(q.0 as f64) + dx, py(q.1) + dy, [155, 184, 216]);
        }
    }
    let k = smooth.max(1);
    let mut prev = None;
    for i in 0..points.len() {
        let lo = i.saturating_sub(k - 1);
        let avg = points[lo..=i].iter().map(|p| p.1).sum::<f64>() / (i - lo + 1) as f64;
        let q = (px(points[i].0 as f64), py(avg));
        if let Some(a) = prev {
            p.line(a, q, [31, 95, 168]);
        }
        prev = Some(q);
    }
    p.0
}

fn fmt_num(v: f64) -> String {
    if v.abs() >= 10_000.0 {
        format!("{:.0}k", v / 1000.0)
    } else if v.abs() >= 100.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.2}")
    }
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    #[test]
    fn draws_points_and_average() {
        let s = super::svg("t <x>", &[(10, 1.0), (20, 3.0), (30, 2.0)], 2);
        assert!(s.starts_with("<svg") && s.ends_with("</svg>"));
        assert_eq!(s.matches("<circle").count(), 3);
        assert!(s.contains("t &lt;x&gt;"));
        assert!(super::svg("empty", &[], 5).contains("no finished episode"));
    }

    #[test]
    fn raster_draws_the_average_line() {
        let c = super::raster(&[(10, 1.0), (20, 3.0), (30, 2.0)], 2);
        assert_eq!((c.w, c.h), (720, 420));
        let dark = c.px.chunks(3).filter(|p| p == &[31, 95, 168]).count();
        assert!(dark > 100, "{dark} pixels of the average line");
        let empty = super::raster(&[], 2);
        assert!(empty.px.chunks(3).all(|p| p != [31, 95, 168]));
    }
}
