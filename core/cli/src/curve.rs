//! A learning curve as a self-contained SVG: episode returns against env steps, with a
//! moving average. No fonts or drawing libraries needed; any browser shows it.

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
}
