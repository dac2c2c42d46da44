//! The sweep's figures (PNG, plotters): the paper's set, (a)–(e), and (f), every metric against
//! density, which the paper lacks.

use super::cell::PolicyResult;
use super::trials::{Loaded, Trial};
use super::{num, CellKind, SweepSpec};
use anyhow::{anyhow, bail, Context, Result};
use junction::env::Outcome;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

type R = std::result::Result<(), Box<dyn std::error::Error>>;

/// A written figure and what the report says about it.
pub struct Figure {
    pub path: PathBuf,
    pub title: String,
    pub caption: String,
}

const FONT: &str = "sans-serif";
const DARK_RED: RGBColor = RGBColor(139, 0, 0);
const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// Font files tried in order (`$JUNCTION_FONT` first): plotters draws text with ab_glyph from a
/// TrueType file, and DejaVu Sans is on most Linux machines (Debian: fonts-dejavu-core).
const FONT_FILES: [&str; 6] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation-sans/LiberationSans-Regular.ttf",
    "/Library/Fonts/Arial.ttf",
];

fn register_font() -> Result<()> {
    static DONE: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    DONE.get_or_init(|| {
        let mut tried = Vec::new();
        let candidates =
            std::env::var("JUNCTION_FONT").into_iter().chain(FONT_FILES.iter().map(|s| s.to_string()));
        for path in candidates {
            if let Ok(bytes) = std::fs::read(&path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font(FONT, FontStyle::Normal, bytes).is_ok() {
                    return Ok(());
                }
            }
            tried.push(path);
        }
        Err(format!(
            "the figures need a TrueType font and none was found (tried {}); install one \
             (Debian: apt-get install fonts-dejavu-core) or set JUNCTION_FONT=/path/to/font.ttf",
            tried.join(", ")
        ))
    })
    .clone()
    .map_err(|e| anyhow!(e))
}

/// The policies of one density in plotting order: random, go-when-safe at the first margin,
/// then the nets; with their evaluation trials.
fn policies<'a>(spec: &SweepSpec, cells: &'a [Loaded], density: f64) -> Vec<(String, &'a [Trial])> {
    let mut v = Vec::new();
    for l in cells.iter().filter(|l| l.result.cell.density == density) {
        for (r, trials) in l.result.results.iter().zip(&l.eval) {
            if r.policy == "go-when-safe" && r.margin != spec.margins[0] {
                continue;
            }
            v.push((label(r), trials.as_slice()));
        }
    }
    v
}

/// A policy's name in the legends: the baselines with their margin, a net by its label and
/// training seed (each seed drawn on its own, so the figures show the spread over seeds).
fn label(r: &PolicyResult) -> String {
    match (r.policy.as_str(), r.seed) {
        ("random" | "go-when-safe", _) => format!("{} m={}", r.policy, num(r.margin)),
        (net, Some(seed)) => format!("{net} s{seed}"),
        (net, None) => net.to_string(),
    }
}

fn went(t: &[Trial]) -> Vec<f64> {
    t.iter().filter(|t| t.outcome != Outcome::Timeout).map(|t| t.min_gap).collect()
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

fn quantile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let pos = q * (s.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    s[lo] + (s[hi] - s[lo]) * (pos - lo as f64)
}

/// Writes every figure into `dir`.
pub fn all(spec: &SweepSpec, cells: &[Loaded], dir: &Path) -> Result<Vec<Figure>> {
    register_font()?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut figs = Vec::new();
    let mut add = |name: &str, title: &str, caption: String, draw: &dyn Fn(&Path) -> R| -> Result<()> {
        let path = dir.join(name);
        draw(&path).map_err(|e| anyhow!("drawing {}: {e}", path.display()))?;
        figs.push(Figure { path, title: title.into(), caption });
        Ok(())
    };
    // (a) and (d) draw one panel per net: the first training seed only, to keep them readable
    // (and small); the other figures draw every seed.
    let first = spec.seeds.first().copied();
    let nets: Vec<&Loaded> = cells
        .iter()
        .filter(|l| l.result.cell.kind != CellKind::Baselines && l.result.cell.seed == first)
        .collect();
    if !nets.is_empty() {
        add(
            "a_training.png",
            "(a) Minimum gap of every training trial",
            format!(
                "The training trials' minimum footprint gaps (the first agent's, m) as a density: each column \
                 holds 1/100 of the trials, shaded by the share of them per 1 m of gap (darker: more; √ scale, 8 shades); \
                 timeouts fill the row at −1 in black, collisions would be red dots; dark red: the mean gap over the last 200 trials that went (a timeout has no gap); blue \
                 line: the share of timeouts over the last 200 trials, drawn ×50 (50 = every trial timed out). Rows: densities; columns: \
                 nets, training seed {} (of {}).",
                first.unwrap_or_default(),
                spec.seeds.len()
            ),
            &|p| training(spec, &nets, p),
        )?;
    }
    add(
        "b_min_gap.png",
        "(b) Minimum gap per policy",
        "Bars: mean minimum gap d of the evaluation trials that went; whiskers: the 25th–75th percentiles. \
         A net has one bar per training seed (the spread over seeds). One panel per density."
            .into(),
        &|p| per_policy(spec, cells, p, Metric::Gap),
    )?;
    add(
        "c_braking.png",
        "(c) Braking time steps per policy",
        "Bars: mean traffic vehicle-steps with the brake light on per evaluation trial; whiskers: ±1.96 \
         standard errors. A net has one bar per training seed. One panel per density."
            .into(),
        &|p| per_policy(spec, cells, p, Metric::Braking),
    )?;
    if !nets.is_empty() {
        add(
            "d_histograms.png",
            "(d) Minimum gaps before and after training",
            format!(
                "Fraction of trials per 2 m bin of minimum gap; the bar at −2 counts timeouts. Grey: the first {} \
                 training trials (ε near 1, before learning); colour: the trained net's {} greedy evaluation \
                 trials. Rows: densities; columns: nets, training seed {}.",
                before_window(spec),
                spec.eval_episodes,
                first.unwrap_or_default()
            ),
            &|p| histograms(spec, &nets, p),
        )?;
    }
    add(
        "e_margins.png",
        "(e) Learned nets against go-when-safe over a sweep of margins",
        format!(
            "Timeouts (% of evaluation trials) against the mean minimum gap d: go-when-safe with the shield's \
             margin widened over {} m (line; every policy on the same clock, from the first go the scenario's \
             own shield offers), random inside the shield, and each net, one triangle per training seed. Up \
             and left is worse. One panel per density.",
            spec.margins.iter().map(|m| num(*m)).collect::<Vec<_>>().join(", ")
        ),
        &|p| margins(spec, cells, p),
    )?;
    add(
        "f_density.png",
        "(f) Every metric against traffic density",
        "Each policy's evaluation metrics against the density (vehicles per second per lane); a net has one \
         line per training seed."
            .into(),
        &|p| density(spec, cells, p),
    )?;
    Ok(figs)
}

fn before_window(spec: &SweepSpec) -> u64 {
    (spec.train_episodes / 10).clamp(1, 1000)
}

fn panel_title(l: &Loaded) -> String {
    format!("{} at density {}", l.result.cell.net().unwrap_or_default(), num(l.result.cell.density))
}

/// Rows = densities, columns = nets.
fn grid(spec: &SweepSpec, nets: &[&Loaded]) -> (usize, usize) {
    let rows = spec.densities.len();
    (rows, nets.len().div_ceil(rows.max(1)).max(1))
}

/// Columns of training trials in a panel of (a): about four pixels each.
const TRAINING_COLUMNS: usize = 100;
/// 1 m rows of gap, 0–50 m (the cap); one row more holds the timeouts.
const GAP_ROWS: usize = 51;

/// `colour` mixed with white: `strength` 0 is white, 1 the colour itself (opaque, so no blending).
fn shade(colour: RGBColor, strength: f64) -> RGBColor {
    let mix = |c: u8| (255.0 - (255.0 - c as f64) * strength).round() as u8;
    RGBColor(mix(colour.0), mix(colour.1), mix(colour.2))
}

/// The trials in order, cut into at most `columns` equal columns, each counted per 1 m row of gap
/// (rows `0..GAP_ROWS`, the capped 50 m in the last) with the timeouts in row `GAP_ROWS`.
fn bin_trials(trials: &[Trial], columns: usize) -> Vec<[u32; GAP_ROWS + 1]> {
    let columns = trials.len().clamp(1, columns.max(1));
    let width = trials.len().max(1) as f64 / columns as f64;
    let mut counts = vec![[0u32; GAP_ROWS + 1]; columns];
    for (i, t) in trials.iter().enumerate() {
        let c = ((i as f64 / width) as usize).min(columns - 1);
        let r = match t.outcome {
            Outcome::Timeout => GAP_ROWS,
            _ => (t.min_gap.max(0.0) as usize).min(GAP_ROWS - 1),
        };
        counts[c][r] += 1;
    }
    counts
}

fn training(spec: &SweepSpec, nets: &[&Loaded], path: &Path) -> R {
    let (rows, cols) = grid(spec, nets);
    let root = BitMapBackend::new(path, (420 * cols as u32, 280 * rows as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    for (area, l) in root.split_evenly((rows, cols)).iter().zip(nets) {
        let n = l.train.len().max(1) as f64;
        let mut chart = ChartBuilder::on(area)
            .caption(panel_title(l), (FONT, 15))
            .margin(8)
            .x_label_area_size(32)
            .y_label_area_size(40)
            .build_cartesian_2d(0.0..n, -2.0..52.0)?;
        chart
            .configure_mesh()
            .x_labels(5)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .x_desc("training trial")
            .y_desc("min gap (m)")
            .light_line_style(WHITE)
            .draw()?;
        // The trials as a binned density (share of each column's trials per 1 m of gap) rather than
        // one dot each: 20,000 dots per panel blur into noise that a PNG cannot compress, while flat
        // cells keep the figure small enough to commit. Timeouts fill the row at −1 in black.
        let columns = bin_trials(&l.train, TRAINING_COLUMNS);
        let width = n / columns.len() as f64;
        let cells = columns.iter().enumerate().flat_map(|(c, rows)| {
            let total = rows.iter().sum::<u32>().max(1) as f64;
            rows.iter().enumerate().filter(|(_, &k)| k > 0).map(move |(r, &k)| {
                // √ so that a few trials in a bin still show; full colour at a quarter of the column;
                // eight shades, which is what keeps the PNG small.
                let strength = ((k as f64 / total / 0.25).sqrt().min(1.0) * 8.0).ceil() / 8.0;
                let (y0, y1, colour) =
                    if r == GAP_ROWS { (-1.5, -0.5, BLACK) } else { (r as f64, r as f64 + 1.0, PALETTE[0]) };
                let x0 = c as f64 * width;
                Rectangle::new([(x0, y0), (x0 + width, y1)], shade(colour, strength).filled())
            })
        });
        chart.draw_series(cells)?;
        // Collisions (there should be none) as red dots on top, each one visible.
        let hits = l.train.iter().enumerate().filter(|(_, t)| t.outcome == Outcome::Collision);
        chart.draw_series(hits.map(|(i, t)| Circle::new((i as f64, t.min_gap), 3, RED.filled())))?;
        // Mean gap of the trials that went among the last 200.
        let mut ma = Vec::new();
        let (mut sum, mut cnt) = (0.0, 0usize);
        for (i, t) in l.train.iter().enumerate() {
            if t.outcome != Outcome::Timeout {
                sum += t.min_gap;
                cnt += 1;
            }
            if i >= 200 {
                let old = &l.train[i - 200];
                if old.outcome != Outcome::Timeout {
                    sum -= old.min_gap;
                    cnt -= 1;
                }
            }
            if cnt > 0 {
                ma.push((i as f64, sum / cnt as f64));
            }
        }
        chart.draw_series(LineSeries::new(ma, DARK_RED.stroke_width(2)))?;
        // Share of timeouts among the last 200 trials, on the same axis ×50.
        let mut share = Vec::new();
        let mut n_to = 0usize;
        for (i, t) in l.train.iter().enumerate() {
            n_to += (t.outcome == Outcome::Timeout) as usize;
            if i >= 200 && l.train[i - 200].outcome == Outcome::Timeout {
                n_to -= 1;
            }
            share.push((i as f64, 50.0 * n_to as f64 / (i + 1).min(200) as f64));
        }
        chart.draw_series(LineSeries::new(share, BLUE.stroke_width(2)))?;
    }
    root.present()?;
    Ok(())
}

#[derive(Clone, Copy)]
enum Metric {
    Gap,
    Braking,
}

fn per_policy(spec: &SweepSpec, cells: &[Loaded], path: &Path, metric: Metric) -> R {
    let cols = spec.densities.len();
    let n_pol = policies(spec, cells, spec.densities[0]).len();
    let root = BitMapBackend::new(path, (440 * cols as u32, 120 + 34 * n_pol as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    for (area, &d) in root.split_evenly((1, cols)).iter().zip(&spec.densities) {
        let pols = policies(spec, cells, d);
        // (label, bar, whisker low, whisker high)
        let bars: Vec<(String, f64, f64, f64)> = pols
            .iter()
            .map(|(label, t)| match metric {
                Metric::Gap => {
                    let g = went(t);
                    (label.clone(), mean(&g), quantile(&g, 0.25), quantile(&g, 0.75))
                }
                Metric::Braking => {
                    let b: Vec<f64> = t.iter().map(|t| t.braking_steps).collect();
                    let m = mean(&b);
                    let var = b.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (b.len().max(2) - 1) as f64;
                    let se = (var / b.len().max(1) as f64).sqrt();
                    (label.clone(), m, (m - 1.96 * se).max(0.0), m + 1.96 * se)
                }
            })
            .collect();
        let xmax = bars.iter().map(|b| b.3.max(b.1)).fold(1.0, f64::max) * 1.1;
        let k = bars.len();
        let labels: Vec<String> = bars.iter().map(|b| b.0.clone()).collect();
        let mut chart = ChartBuilder::on(area)
            .caption(format!("density {}", num(d)), (FONT, 15))
            .margin(8)
            .x_label_area_size(32)
            .y_label_area_size(130)
            .build_cartesian_2d(0.0..xmax, -0.5..(k as f64 - 0.5))?;
        chart
            .configure_mesh()
            .y_labels(k)
            .y_label_formatter(&|y| {
                let i = y.round();
                if (y - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < labels.len() {
                    labels[i as usize].clone()
                } else {
                    String::new()
                }
            })
            .x_desc(match metric {
                Metric::Gap => "min gap d (m)",
                Metric::Braking => "braking vehicle-steps per trial",
            })
            .light_line_style(WHITE)
            .draw()?;
        for (i, b) in bars.iter().enumerate() {
            let y = i as f64;
            let c = PALETTE[i % PALETTE.len()];
            chart.draw_series(std::iter::once(Rectangle::new(
                [(0.0, y - 0.35), (b.1, y + 0.35)],
                c.filled(),
            )))?;
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(b.2, y), (b.3, y)],
                BLACK.stroke_width(2),
            )))?;
        }
    }
    root.present()?;
    Ok(())
}

fn histograms(spec: &SweepSpec, nets: &[&Loaded], path: &Path) -> R {
    let (rows, cols) = grid(spec, nets);
    let root = BitMapBackend::new(path, (420 * cols as u32, 280 * rows as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let window = before_window(spec) as usize;
    // Bin 0: timeouts, drawn at [−3, −1]; then 2 m bins over [0, 50].
    let bins = |t: &[Trial]| -> Vec<f64> {
        let mut h = vec![0.0; 26];
        for x in t {
            let b = if x.outcome == Outcome::Timeout { 0 } else { 1 + ((x.min_gap / 2.0) as usize).min(24) };
            h[b] += 1.0;
        }
        let n = t.len().max(1) as f64;
        h.iter().map(|c| c / n).collect()
    };
    let x0 = |b: usize| if b == 0 { -3.0 } else { 2.0 * (b - 1) as f64 };
    for (i, (area, l)) in root.split_evenly((rows, cols)).iter().zip(nets).enumerate() {
        let before = bins(&l.train[..window.min(l.train.len())]);
        let after = bins(l.eval.first().map(|v| v.as_slice()).unwrap_or(&[]));
        let ymax = before.iter().chain(&after).fold(0.05, |a, &b| f64::max(a, b)) * 1.1;
        let mut chart = ChartBuilder::on(area)
            .caption(panel_title(l), (FONT, 15))
            .margin(8)
            .x_label_area_size(32)
            .y_label_area_size(44)
            .build_cartesian_2d(-4.0..51.0, 0.0..ymax)?;
        chart
            .configure_mesh()
            .x_desc("min gap (m); timeouts at −2")
            .y_desc("fraction of trials")
            .light_line_style(WHITE)
            .draw()?;
        let c = PALETTE[i % PALETTE.len()];
        chart
            .draw_series(before.iter().enumerate().map(|(b, &f)| {
                Rectangle::new([(x0(b), 0.0), (x0(b) + 2.0, f)], RGBColor(160, 160, 160).mix(0.7).filled())
            }))?
            .label("before")
            .legend(|(x, y)| Rectangle::new([(x, y - 4), (x + 12, y + 4)], RGBColor(160, 160, 160).filled()));
        chart
            .draw_series(
                after.iter().enumerate().map(|(b, &f)| {
                    Rectangle::new([(x0(b) + 0.3, 0.0), (x0(b) + 1.7, f)], c.mix(0.8).filled())
                }),
            )?
            .label("after")
            .legend(move |(x, y)| Rectangle::new([(x, y - 4), (x + 12, y + 4)], c.filled()));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font((FONT, 12))
            .draw()?;
    }
    root.present()?;
    Ok(())
}

fn margins(spec: &SweepSpec, cells: &[Loaded], path: &Path) -> R {
    let cols = spec.densities.len();
    let root = BitMapBackend::new(path, (460 * cols as u32, 360)).into_drawing_area();
    root.fill(&WHITE)?;
    for (area, &d) in root.split_evenly((1, cols)).iter().zip(&spec.densities) {
        // (label, mean d, timeout %, is go-when-safe)
        let mut pts: Vec<(String, f64, f64, bool)> = Vec::new();
        for l in cells.iter().filter(|l| l.result.cell.density == d) {
            for r in &l.result.results {
                let s = &r.summary;
                let t = 100.0 * s.timeouts as f64 / s.episodes.max(1) as f64;
                let gws = r.policy == "go-when-safe";
                let name = if gws { format!("m={}", num(r.margin)) } else { label(r) };
                pts.push((name, s.mean_min_distance, t, gws));
            }
        }
        let (xmin, xmax) = pts.iter().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
        let ymax = pts.iter().map(|p| p.2).fold(1.0, f64::max) * 1.2;
        let pad = ((xmax - xmin) * 0.15).max(1.0);
        let mut chart = ChartBuilder::on(area)
            .caption(format!("density {}", num(d)), (FONT, 15))
            .margin(10)
            .x_label_area_size(32)
            .y_label_area_size(44)
            .build_cartesian_2d((xmin - pad)..(xmax + pad), -0.05 * ymax..ymax)?;
        chart
            .configure_mesh()
            .x_desc("mean min gap d (m)")
            .y_desc("timeouts (%)")
            .light_line_style(WHITE)
            .draw()?;
        let line: Vec<(f64, f64)> = pts.iter().filter(|p| p.3).map(|p| (p.1, p.2)).collect();
        chart
            .draw_series(LineSeries::new(line.clone(), BLACK.stroke_width(1)))?
            .label("go-when-safe over margins")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 14, y)], BLACK));
        chart.draw_series(line.iter().map(|&p| Circle::new(p, 3, BLACK.filled())))?;
        for (i, p) in pts.iter().filter(|p| !p.3).enumerate() {
            let c = PALETTE[(i + 1) % PALETTE.len()];
            chart
                .draw_series(std::iter::once(TriangleMarker::new((p.1, p.2), 6, c.filled())))?
                .label(p.0.clone())
                .legend(move |(x, y)| TriangleMarker::new((x + 6, y), 5, c.filled()));
        }
        // Margin labels above their points, at staggered heights so that neighbours do not overlap.
        chart.draw_series(pts.iter().filter(|p| p.3).enumerate().map(|(i, p)| {
            EmptyElement::at((p.1, p.2))
                + Text::new(p.0.clone(), (-8, -16 - 12 * (i as i32 % 4)), (FONT, 11).into_font())
        }))?;
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT, 11))
            .draw()?;
    }
    root.present()?;
    Ok(())
}

fn density(spec: &SweepSpec, cells: &[Loaded], path: &Path) -> R {
    // Series: one per policy label (go-when-safe at the first margin only).
    let labels: Vec<String> = policies(spec, cells, spec.densities[0]).into_iter().map(|p| p.0).collect();
    type Get = fn(&[Trial], &junction::study::play::Summary) -> f64;
    let metrics: [(&str, Get); 6] = [
        ("mean min gap d (m)", |_, s| s.mean_min_distance),
        ("mean braking vehicle-steps", |_, s| s.mean_braking_steps),
        ("timeouts (%)", |_, s| 100.0 * s.timeouts as f64 / s.episodes.max(1) as f64),
        ("successes (%)", |_, s| 100.0 * s.successes as f64 / s.episodes.max(1) as f64),
        ("collisions", |_, s| s.collisions as f64),
        ("mean decision steps", |_, s| s.mean_decision_steps),
    ];
    let root = BitMapBackend::new(path, (1320, 700)).into_drawing_area();
    root.fill(&WHITE)?;
    let (dmin, dmax) = spec.densities.iter().fold((f64::MAX, f64::MIN), |(a, b), &d| (a.min(d), b.max(d)));
    let pad = ((dmax - dmin) * 0.08).max(0.01);
    for (k, (area, (title, get))) in root.split_evenly((2, 3)).iter().zip(metrics).enumerate() {
        let mut series: Vec<(String, Vec<(f64, f64)>)> =
            labels.iter().map(|l| (l.clone(), Vec::new())).collect();
        for &d in &spec.densities {
            for l in cells.iter().filter(|l| l.result.cell.density == d) {
                for (r, t) in l.result.results.iter().zip(&l.eval) {
                    if let Some(s) = series.iter_mut().find(|s| s.0 == label(r)) {
                        s.1.push((d, get(t, &r.summary)));
                    }
                }
            }
        }
        let ymax = series.iter().flat_map(|s| s.1.iter().map(|p| p.1)).fold(1.0, f64::max) * 1.15;
        let mut chart = ChartBuilder::on(area)
            .caption(title, (FONT, 15))
            .margin(10)
            .x_label_area_size(32)
            .y_label_area_size(44)
            .build_cartesian_2d((dmin - pad)..(dmax + pad), 0.0..ymax)?;
        chart.configure_mesh().x_desc("density (vehicles/s per lane)").light_line_style(WHITE).draw()?;
        for (i, (label, pts)) in series.into_iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            chart
                .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 14, y)], c.stroke_width(2)));
            chart.draw_series(pts.into_iter().map(|p| Circle::new(p, 3, c.filled())))?;
        }
        // One legend, in the collisions panel (there should be none to hide).
        if k == 4 {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font((FONT, 12))
                .draw()?;
        }
    }
    root.present()?;
    Ok(())
}

/// Checks a PNG's signature and size (the tests' check that a figure was drawn).
pub fn png_size(path: &Path) -> Result<(u32, u32)> {
    let b = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    if b.len() < 24 || &b[..8] != b"\x89PNG\r\n\x1a\n" {
        bail!("{} is not a PNG", path.display());
    }
    let be = |i: usize| u32::from_be_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
    Ok((be(16), be(20)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trial(outcome: Outcome, min_gap: f64) -> Trial {
        Trial { outcome, min_gap, braking_steps: 0.0, ego_braking_steps: 0.0, seed: None }
    }

    #[test]
    fn every_training_trial_lands_in_one_bin_of_its_column() {
        // 250 trials into 100 columns: 2 or 3 per column, in order.
        let trials: Vec<Trial> = (0..250)
            .map(|i| match i % 5 {
                0 => trial(Outcome::Timeout, 0.0),
                1 => trial(Outcome::Success, 50.0),
                _ => trial(Outcome::Success, (i % 47) as f64 + 0.5),
            })
            .collect();
        let bins = bin_trials(&trials, TRAINING_COLUMNS);
        assert_eq!(bins.len(), TRAINING_COLUMNS);
        assert_eq!(bins.iter().flatten().sum::<u32>(), 250);
        assert!(bins.iter().all(|c| (2..=3).contains(&c.iter().sum::<u32>())));
        assert_eq!(bins.iter().map(|c| c[GAP_ROWS]).sum::<u32>(), 50, "timeouts in their own row");
        assert_eq!(bins.iter().map(|c| c[GAP_ROWS - 1]).sum::<u32>(), 50, "the 50 m cap in the top row");
        // Trial 2 (gap 2.5 m) is in the first column (trials 0–2), row 2; the last column holds
        // trials 248 and 249.
        assert_eq!(bins[0][2], 1);
        assert_eq!(bins[TRAINING_COLUMNS - 1].iter().sum::<u32>(), 2);
        // Fewer trials than columns: one column per trial.
        assert_eq!(bin_trials(&trials[..7], TRAINING_COLUMNS).len(), 7);
        assert_eq!(bin_trials(&[], TRAINING_COLUMNS).len(), 1);
    }
}
