//! Charts drawn with [plotters]: the learning curve of a run (`curve.svg` and `curve.png`,
//! redrawn as it trains) and `wmrun plot`, runs side by side.
//!
//! A chart is a grid of [`Panel`]s, each with a title, axis labels, a legend and any number
//! of [`Series`] (a line, optionally with a band around it). The file's extension picks the
//! format: `.svg` (text as text) or `.png` (pixels, encoded with the `png` crate).
//!
//! **Fonts.** plotters measures and draws labels with a TrueType font, which wmrun does not
//! bundle: it uses the file in `$WMRUN_FONT`, else the first of a few common system fonts
//! (DejaVu Sans, Liberation Sans, Arial; Debian's `fonts-dejavu-core`). Without one,
//! [`draw`] is an error that says what to install.
//!
//! **`wmrun plot`** ([`compare`]) reads each run's `metrics.jsonl` and `config.toml`. Runs
//! whose configs differ only in `run.seed`, `run.name` and where they write are seeds of
//! one config: they are drawn as their mean with a band of one standard deviation, over a
//! common grid where every seed has data.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use wm_core::{Error, Result};

/// The environment variable naming a TrueType font for chart labels.
pub const FONT_VAR: &str = "WMRUN_FONT";

const FONTS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation-sans/LiberationSans-Regular.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
    "/Library/Fonts/Arial.ttf",
];

/// Registers the label font once per process (the first call decides).
fn font() -> Result<()> {
    static FONT: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let path = match std::env::var_os(FONT_VAR).filter(|p| !p.is_empty()) {
            Some(p) => PathBuf::from(p),
            None => FONTS.iter().map(PathBuf::from).find(|p| p.is_file()).ok_or_else(|| {
                format!(
                    "charts need a TrueType font for their labels and none was found ({}): install one \
                     (Debian: apt-get install fonts-dejavu-core) or set {FONT_VAR}=/path/to/font.ttf",
                    FONTS.join(", ")
                )
            })?,
        };
        let bytes = std::fs::read(&path).map_err(|e| format!("cannot read the font {}: {e}", path.display()))?;
        // plotters keeps fonts for the life of the process.
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("{} is not a TrueType font", path.display()))
    })
    .clone()
    .map_err(Error::other)
}

/// One line of a panel.
#[derive(Clone, Debug, Default)]
pub struct Series {
    /// Legend text (empty: not in the legend).
    pub label: String,
    /// `(x, y)` points, in order of x.
    pub points: Vec<(f64, f64)>,
    /// `(x, low, high)`: a band drawn under the line (seeds' spread), empty for none.
    pub band: Vec<(f64, f64, f64)>,
    /// Draw thin and pale (raw data under its smoothed line).
    pub faint: bool,
    /// Colour index into the palette (series of one run share it).
    pub color: usize,
}

/// One chart of a grid.
#[derive(Clone, Debug, Default)]
pub struct Panel {
    /// Title above the chart.
    pub title: String,
    /// Label of the x axis.
    pub x_label: String,
    /// Label of the y axis.
    pub y_label: String,
    /// Lines, drawn in order.
    pub series: Vec<Series>,
}

/// Tableau's ten colours (matplotlib's default cycle).
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// Draws `panels` in a grid of `cols` columns into `path` (`.svg` or `.png`, by extension),
/// `size` pixels in all, written atomically.
pub fn draw(path: &Path, panels: &[Panel], cols: usize, size: (u32, u32)) -> Result<()> {
    font()?;
    let cols = cols.clamp(1, panels.len().max(1));
    let rows = panels.len().div_ceil(cols).max(1);
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let bytes = match ext.as_str() {
        "svg" => {
            let mut s = String::new();
            {
                let root = SVGBackend::with_string(&mut s, size).into_drawing_area();
                render(&root, panels, rows, cols)?;
                root.present()
                    .map_err(|e| Error::other(format!("cannot draw a chart: {e}")))?;
            }
            s.into_bytes()
        }
        "png" => {
            let (w, h) = size;
            let mut rgb = vec![255u8; w as usize * h as usize * 3];
            {
                let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
                render(&root, panels, rows, cols)?;
                root.present()
                    .map_err(|e| Error::other(format!("cannot draw a chart: {e}")))?;
            }
            encode_png(&rgb, w, h)?
        }
        _ => {
            return Err(Error::config(
                "--out",
                format!("{} must end in .svg or .png", path.display()),
            ));
        }
    };
    wm_core::write_atomic(path, &bytes)
}

fn encode_png(rgb: &[u8], w: u32, h: u32) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let err = |e: png::EncodingError| Error::other(format!("cannot encode a PNG: {e}"));
    let mut writer = enc.write_header().map_err(err)?;
    writer.write_image_data(rgb).map_err(err)?;
    writer.finish().map_err(err)?;
    Ok(out)
}

fn render<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, panels: &[Panel], rows: usize, cols: usize) -> Result<()> {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| Error::other(format!("cannot draw a chart: {e}"));
    root.fill(&WHITE).map_err(e)?;
    let areas = root.split_evenly((rows, cols));
    for (panel, area) in panels.iter().zip(areas.iter()) {
        panel_into(area, panel).map_err(e)?;
    }
    Ok(())
}

/// The axis ranges of a panel: every point and band, with 5% room above and below.
fn ranges(panel: &Panel) -> (std::ops::Range<f64>, std::ops::Range<f64>) {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for s in &panel.series {
        for &(x, y) in &s.points {
            (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
        }
        for &(x, lo, hi) in &s.band {
            (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(lo), y1.max(hi));
        }
    }
    if !x0.is_finite() || !y0.is_finite() {
        return (0.0..1.0, 0.0..1.0);
    }
    if x1 - x0 < 1e-12 {
        x1 = x0 + 1.0;
    }
    if y1 - y0 < 1e-12 {
        (y0, y1) = (y0 - 1.0, y1 + 1.0);
    }
    let pad = 0.05 * (y1 - y0);
    (x0.min(0.0)..x1, (y0 - pad)..(y1 + pad))
}

fn panel_into<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    panel: &Panel,
) -> std::result::Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let (xr, yr) = ranges(panel);
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, ("sans-serif", 17))
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(62)
        .build_cartesian_2d(xr, yr)?;
    chart
        .configure_mesh()
        .x_desc(panel.x_label.as_str())
        .y_desc(panel.y_label.as_str())
        .label_style(("sans-serif", 13))
        .axis_desc_style(("sans-serif", 14))
        .light_line_style(RGBColor(235, 235, 235))
        .bold_line_style(RGBColor(215, 215, 215))
        .x_label_formatter(&|v| short(*v))
        .y_label_formatter(&|v| short(*v))
        .draw()?;
    let mut labelled = false;
    for s in &panel.series {
        let color = PALETTE[s.color % PALETTE.len()];
        if !s.band.is_empty() {
            let outline: Vec<(f64, f64)> = s
                .band
                .iter()
                .map(|&(x, _, hi)| (x, hi))
                .chain(s.band.iter().rev().map(|&(x, lo, _)| (x, lo)))
                .collect();
            chart.draw_series(std::iter::once(Polygon::new(outline, color.mix(0.18).filled())))?;
        }
        let style = if s.faint {
            color.mix(0.3).stroke_width(1)
        } else {
            color.stroke_width(2)
        };
        if s.points.len() == 1 {
            chart.draw_series(s.points.iter().map(|&p| Circle::new(p, 3, color.filled())))?;
        }
        let drawn = chart.draw_series(LineSeries::new(s.points.iter().copied(), style))?;
        if !s.label.is_empty() {
            labelled = true;
            drawn
                .label(s.label.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(2)));
        }
    }
    if labelled {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .label_font(("sans-serif", 13))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .draw()?;
    }
    Ok(())
}

/// A tick label: 1.5M, 250k, 0.25, 900.
fn short(v: f64) -> String {
    let a = v.abs();
    if a >= 1e6 {
        format!("{}M", trim(v / 1e6))
    } else if a >= 1e4 {
        format!("{}k", trim(v / 1e3))
    } else {
        trim(v)
    }
}

fn trim(v: f64) -> String {
    let s = format!("{v:.2}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" { "0".into() } else { s.into() }
}

/// Moving average of `ys` over a trailing window of `w`.
pub fn moving_average(points: &[(f64, f64)], w: usize) -> Vec<(f64, f64)> {
    let w = w.max(1);
    let mut sum = 0.0;
    let mut out = Vec::with_capacity(points.len());
    for (i, &(x, y)) in points.iter().enumerate() {
        sum += y;
        if i >= w {
            sum -= points[i - w].1;
        }
        out.push((x, sum / (i + 1).min(w) as f64));
    }
    out
}

/// The learning curve of a run: each episode's return (pale) and their moving average over
/// `smooth` episodes, against env steps.
pub fn curve(path: &Path, title: &str, episodes: &[(u64, f64)], smooth: usize) -> Result<()> {
    let points: Vec<(f64, f64)> = episodes.iter().map(|&(x, y)| (x as f64, y)).collect();
    let panel = Panel {
        title: title.into(),
        x_label: "env steps".into(),
        y_label: "episode return".into(),
        series: vec![
            Series {
                label: "episodes".into(),
                points: points.clone(),
                faint: true,
                ..Series::default()
            },
            Series {
                label: format!("mean of the last {smooth}"),
                points: moving_average(&points, smooth),
                ..Series::default()
            },
        ],
    };
    draw(path, &[panel], 1, (760, 440))
}

/// One run's curves, read from its directory.
#[derive(Clone, Debug)]
struct RunCurves {
    dir: PathBuf,
    /// Config minus seed, name and output place: runs equal here are seeds of one config.
    key: String,
    /// `(frames, wall minutes, training mean return)`.
    train: Vec<(f64, f64, f64)>,
    /// `(frames, wall minutes, eval mean return)`.
    eval: Vec<(f64, f64, f64)>,
}

fn read_run(dir: &Path) -> Result<RunCurves> {
    let metrics_path = dir.join("metrics.jsonl");
    let text = std::fs::read_to_string(&metrics_path).map_err(|e| {
        Error::Io(format!(
            "cannot read {}: {e} (is {} a wmrun run directory?)",
            metrics_path.display(),
            dir.display()
        ))
    })?;
    let (mut train, mut eval) = (Vec::new(), Vec::new());
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let m: serde_json::Value = serde_json::from_str(line)
            .map_err(|e| Error::Io(format!("{} line {}: {e}", metrics_path.display(), i + 1)))?;
        let num = |k: &str| m.get(k).and_then(|v| v.as_f64());
        // Runs from before the `frames` metric count decisions only.
        let Some(x) = num("frames").or_else(|| num("env_steps")) else {
            continue;
        };
        let wall = num("wall_time_s").unwrap_or(0.0) / 60.0;
        if let Some(r) = num("return_mean") {
            train.push((x, wall, r));
        }
        if let Some(r) = num("eval/return_mean") {
            eval.push((x, wall, r));
        }
    }
    let key = match std::fs::read_to_string(dir.join("config.toml")) {
        Ok(t) => {
            let mut v: toml::Table =
                toml::from_str(&t).map_err(|e| Error::Io(format!("{}: {e}", dir.join("config.toml").display())))?;
            if let Some(toml::Value::Table(run)) = v.get_mut("run") {
                for k in ["seed", "name", "out_dir", "progress"] {
                    run.remove(k);
                }
            }
            toml::to_string(&v).unwrap_or_default()
        }
        // No config: a group of its own.
        Err(_) => format!("{}", dir.display()),
    };
    Ok(RunCurves {
        dir: dir.to_path_buf(),
        key,
        train,
        eval,
    })
}

/// The legend name of a group: a lone run's directory name, or the seeds' common name
/// without its `-sN` suffix and with their count.
fn group_label(runs: &[&RunCurves]) -> String {
    let names: Vec<String> = runs
        .iter()
        .map(|r| {
            r.dir
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        })
        .collect();
    let stem = |n: &str| match n.rsplit_once("-s") {
        Some((a, b)) if !b.is_empty() && b.bytes().all(|c| c.is_ascii_digit()) => a.to_string(),
        _ => n.to_string(),
    };
    if runs.len() == 1 {
        return names[0].clone();
    }
    let first = stem(&names[0]);
    let base = if names.iter().all(|n| stem(n) == first) {
        first
    } else {
        names[0].clone()
    };
    format!("{base} ({} seeds)", runs.len())
}

/// `y` of the polyline `pts` (sorted by x) at `x`, linearly interpolated; `None` outside it.
fn interp(pts: &[(f64, f64)], x: f64) -> Option<f64> {
    let i = pts.partition_point(|p| p.0 < x);
    if i == pts.len() {
        return None;
    }
    if pts[i].0 == x {
        return Some(pts[i].1);
    }
    if i == 0 {
        return None;
    }
    let (a, b) = (pts[i - 1], pts[i]);
    Some(a.1 + (b.1 - a.1) * (x - a.0) / (b.0 - a.0))
}

/// One group's series on one axis: a run's own points, or the seeds' mean with a band of
/// one standard deviation over 200 grid points where every seed has data.
fn group_series(curves: &[Vec<(f64, f64)>], label: String, color: usize) -> Option<Series> {
    let curves: Vec<&Vec<(f64, f64)>> = curves.iter().filter(|c| !c.is_empty()).collect();
    match curves.len() {
        0 => None,
        1 => Some(Series {
            label,
            points: curves[0].clone(),
            color,
            ..Series::default()
        }),
        n => {
            let lo = curves.iter().map(|c| c[0].0).fold(f64::NEG_INFINITY, f64::max);
            let hi = curves.iter().map(|c| c[c.len() - 1].0).fold(f64::INFINITY, f64::min);
            if hi <= lo {
                return None;
            }
            let (mut points, mut band) = (Vec::new(), Vec::new());
            for i in 0..=200 {
                let x = lo + (hi - lo) * i as f64 / 200.0;
                let ys: Vec<f64> = curves.iter().filter_map(|c| interp(c, x)).collect();
                if ys.len() != n {
                    continue;
                }
                let mean = ys.iter().sum::<f64>() / n as f64;
                let sd = (ys.iter().map(|y| (y - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
                points.push((x, mean));
                band.push((x, mean - sd, mean + sd));
            }
            Some(Series {
                label,
                points,
                band,
                color,
                faint: false,
            })
        }
    }
}

/// `wmrun plot`: the training mean return and the evaluation return of `runs`, over env
/// frames and over wall time, one line per config (seeds of one config as mean and band),
/// into `out` (`.svg` or `.png`). Returns the legend names in order.
pub fn compare(runs: &[PathBuf], out: &Path) -> Result<Vec<String>> {
    if runs.is_empty() {
        return Err(Error::config("RUNS", "name at least one run directory"));
    }
    let curves = runs.iter().map(|d| read_run(d)).collect::<Result<Vec<_>>>()?;
    // Groups in order of first appearance.
    let mut order: Vec<String> = Vec::new();
    let mut groups: BTreeMap<String, Vec<&RunCurves>> = BTreeMap::new();
    for c in &curves {
        if !groups.contains_key(&c.key) {
            order.push(c.key.clone());
        }
        groups.entry(c.key.clone()).or_default().push(c);
    }
    let titles = [
        ("training: mean return of the last episodes", "env frames"),
        ("training: mean return of the last episodes", "wall time (minutes)"),
        ("evaluation: mean return on held-out tracks", "env frames"),
        ("evaluation: mean return on held-out tracks", "wall time (minutes)"),
    ];
    let mut panels: Vec<Panel> = titles
        .iter()
        .map(|(t, x)| Panel {
            title: t.to_string(),
            x_label: x.to_string(),
            y_label: "return".into(),
            series: Vec::new(),
        })
        .collect();
    let mut labels = Vec::new();
    for (g, key) in order.iter().enumerate() {
        let members = &groups[key];
        let label = group_label(members);
        labels.push(label.clone());
        for (p, panel) in panels.iter_mut().enumerate() {
            let pick = |r: &RunCurves| -> Vec<(f64, f64)> {
                let data = if p < 2 { &r.train } else { &r.eval };
                data.iter()
                    .map(|&(f, w, y)| (if p % 2 == 0 { f } else { w }, y))
                    .collect()
            };
            let per_run: Vec<Vec<(f64, f64)>> = members.iter().map(|r| pick(r)).collect();
            if let Some(s) = group_series(&per_run, label.clone(), g) {
                panel.series.push(s);
            }
        }
    }
    draw(out, &panels, 2, (1400, 900))?;
    Ok(labels)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolation_and_moving_average() {
        let pts = [(0.0, 0.0), (10.0, 100.0)];
        assert_eq!(interp(&pts, 5.0), Some(50.0));
        assert_eq!(interp(&pts, 10.0), Some(100.0));
        assert_eq!(interp(&pts, 11.0), None);
        assert_eq!(interp(&pts, -1.0), None);
        let ma = moving_average(&[(0.0, 1.0), (1.0, 3.0), (2.0, 5.0)], 2);
        assert_eq!(ma, vec![(0.0, 1.0), (1.0, 2.0), (2.0, 4.0)]);
        assert_eq!(short(1_500_000.0), "1.5M");
        assert_eq!(short(250_000.0), "250k");
        assert_eq!(short(0.25), "0.25");
    }

    /// Seeds become a mean and a band over the range all of them cover.
    #[test]
    fn seeds_are_a_mean_and_a_band() {
        let a = vec![(0.0, 0.0), (100.0, 100.0)];
        let b = vec![(0.0, 100.0), (50.0, 150.0)];
        let s = group_series(&[a, b], "x".into(), 0).unwrap();
        assert!((s.points.last().unwrap().0 - 50.0).abs() < 1e-9);
        let (x, lo, hi) = s.band[100];
        assert!((x - 25.0).abs() < 1e-9);
        // a: 25, b: 125 -> mean 75, sd 50.
        assert!((lo - 25.0).abs() < 1e-9 && (hi - 125.0).abs() < 1e-9, "{lo} {hi}");
    }

    #[test]
    fn group_labels_drop_the_seed_suffix() {
        let run = |n: &str| RunCurves {
            dir: PathBuf::from(format!("runs/{n}")),
            key: String::new(),
            train: vec![],
            eval: vec![],
        };
        let (a, b, c) = (run("latent-s0"), run("latent-s1"), run("pixels"));
        assert_eq!(group_label(&[&a, &b]), "latent (2 seeds)");
        assert_eq!(group_label(&[&c]), "pixels");
        assert_eq!(group_label(&[&a]), "latent-s0");
    }
}
