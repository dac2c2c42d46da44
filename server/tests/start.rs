//! Fresh traffic: a placed road (`env.start = "placed"`) gives the same traffic at the first
//! decision step as a full warm-up of an empty road (`"warm-up"`), and these tests can tell
//! when it does not (a start without settling fails them). docs/environment.md, "Fresh
//! traffic", quotes their figures.
//!
//! For each density, 10,000 episodes of each start method (disjoint seeds, so the samples are
//! independent) are compared with two-sample tests on per-episode quantities (each episode
//! gives one independent value; vehicles within an episode are not independent):
//! vehicles in sensing range per lane (χ²), the speed of the nearest vehicle approaching the
//! junction on each lane and its gap to its follower (Kolmogorov–Smirnov), the slowest speed
//! and smallest gap in range (KS), braking vehicles in range and on the whole road (χ²) and the
//! time to the first offered go (χ²). The family of tests is held at α = 0.01 (Bonferroni).

use junction::env::Env;
use junction::scenario::Scenario;
use junction::world::World;
use std::collections::BTreeMap;
use std::sync::OnceLock;

const EPISODES: u64 = 10_000;
const DENSITIES: [f64; 4] = [0.05, 0.1, 0.2, 0.3];
const FAMILY_ALPHA: f64 = 0.01;

/// What one episode looks like at its first decision step.
#[derive(Debug, Clone, Default)]
struct Look {
    in_range: [u32; 2],
    near_speed: [Option<f64>; 2],
    near_gap: [Option<f64>; 2],
    min_speed: Option<f64>,
    min_gap: Option<f64>,
    braking_in_range: u32,
    braking_road: u32,
    /// World steps from the end of the start (warm-up or settling) to the first offered go.
    wait: u64,
}

fn look(w: &World, start_steps: u64) -> Look {
    let range = w.scenario.sensing.range;
    let len = w.scenario.traffic.length;
    let mut out = Look { wait: w.step - start_steps, braking_road: w.braking, ..Look::default() };
    for (l, (lane, t)) in w.road.lanes.iter().zip(&w.lanes).enumerate() {
        // Front-most first; keep those whose centre is within range of the junction centre.
        let seen: Vec<_> =
            t.vehicles.iter().filter(|v| (v.pos - len / 2.0 - lane.centre_s).abs() <= range).collect();
        out.in_range[l] = seen.len() as u32;
        for (k, v) in seen.iter().enumerate() {
            out.braking_in_range += v.braking as u32;
            out.min_speed = Some(out.min_speed.map_or(v.speed, |m: f64| m.min(v.speed)));
            if let Some(f) = seen.get(k + 1) {
                let gap = v.pos - len - f.pos;
                out.min_gap = Some(out.min_gap.map_or(gap, |m: f64| m.min(gap)));
            }
        }
        if let Some(k) = seen.iter().position(|v| v.pos - len / 2.0 <= lane.centre_s) {
            out.near_speed[l] = Some(seen[k].speed);
            out.near_gap[l] = seen.get(k + 1).map(|f| seen[k].pos - len - f.pos);
        }
    }
    out
}

fn scenario(density: f64, overrides: &[(&str, toml::Value)]) -> Scenario {
    let mut o = toml::Table::new();
    o.insert("traffic.density".into(), toml::Value::Float(density));
    for (k, v) in overrides {
        o.insert((*k).into(), v.clone());
    }
    Scenario::load("t-junction-left").unwrap().with_overrides(o).unwrap()
}

/// `EPISODES` first looks from seeds `first..`, on every core.
fn sample(sc: &Scenario, first: u64) -> Vec<Look> {
    let start_steps = sc.fresh_start_steps();
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()) as u64;
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|k| {
                s.spawn(move || {
                    let mut env = Env::new(sc.clone()).unwrap();
                    (first + k..first + EPISODES)
                        .step_by(threads as usize)
                        .map(|seed| {
                            env.reset(seed, None).unwrap();
                            (seed, look(&env.world, start_steps))
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        let mut all: Vec<(u64, Look)> = handles.into_iter().flat_map(|h| h.join().unwrap()).collect();
        all.sort_by_key(|(seed, _)| *seed);
        all.into_iter().map(|(_, l)| l).collect()
    })
}

// --- Two-sample tests --------------------------------------------------------------------------

/// Kolmogorov–Smirnov two-sample test: (D, asymptotic p-value).
fn ks(a: &[f64], b: &[f64]) -> (f64, f64) {
    let mut a = a.to_vec();
    let mut b = b.to_vec();
    a.sort_by(f64::total_cmp);
    b.sort_by(f64::total_cmp);
    let (n, m) = (a.len() as f64, b.len() as f64);
    let (mut i, mut j, mut d) = (0, 0, 0.0f64);
    while i < a.len() && j < b.len() {
        let x = a[i].min(b[j]);
        while i < a.len() && a[i] <= x {
            i += 1;
        }
        while j < b.len() && b[j] <= x {
            j += 1;
        }
        d = d.max((i as f64 / n - j as f64 / m).abs());
    }
    let ne = (n * m / (n + m)).sqrt();
    let lambda = (ne + 0.12 + 0.11 / ne) * d;
    // Q_KS(λ) = 2 Σ (−1)^(k−1) exp(−2 k² λ²).
    let mut q = 0.0;
    for k in 1..=100 {
        let term = (-2.0 * (k * k) as f64 * lambda * lambda).exp();
        q += if k % 2 == 1 { 2.0 * term } else { -2.0 * term };
        if term < 1e-12 {
            break;
        }
    }
    (d, q.clamp(0.0, 1.0))
}

/// ln Γ(x) (Lanczos, g = 7).
fn ln_gamma(x: f64) -> f64 {
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    let x = x - 1.0;
    let t = x + 7.5;
    let s: f64 = C[0] + (1..9).map(|i| C[i] / (x + i as f64)).sum::<f64>();
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + s.ln()
}

/// Upper regularised incomplete gamma Q(a, x): series below a + 1, continued fraction above.
fn gamma_q(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 1.0;
    }
    let lead = (a * x.ln() - x - ln_gamma(a)).exp();
    if x < a + 1.0 {
        let (mut sum, mut term, mut ap) = (1.0 / a, 1.0 / a, a);
        for _ in 0..10_000 {
            ap += 1.0;
            term *= x / ap;
            sum += term;
            if term.abs() < sum.abs() * 1e-15 {
                break;
            }
        }
        1.0 - sum * lead
    } else {
        let tiny = 1e-300;
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..10_000 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < tiny {
                d = tiny;
            }
            c = b + an / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            let del = d * c;
            h *= del;
            if (del - 1.0).abs() < 1e-15 {
                break;
            }
        }
        lead * h
    }
}

/// χ² test of homogeneity of two samples of categories (u64 labels); neighbouring categories
/// are merged (in label order) until each expects at least 5 in both samples. (χ², df, p).
fn chi2(a: &[u64], b: &[u64]) -> (f64, usize, f64) {
    let mut counts: BTreeMap<u64, (f64, f64)> = BTreeMap::new();
    for &x in a {
        counts.entry(x).or_default().0 += 1.0;
    }
    for &x in b {
        counts.entry(x).or_default().1 += 1.0;
    }
    let (na, nb) = (a.len() as f64, b.len() as f64);
    let fa = na / (na + nb);
    let enough = |(x, y): (f64, f64)| (x + y) * fa.min(1.0 - fa) >= 5.0;
    let mut cells: Vec<(f64, f64)> = Vec::new();
    let mut acc = (0.0, 0.0);
    for &(x, y) in counts.values() {
        acc = (acc.0 + x, acc.1 + y);
        if enough(acc) {
            cells.push(acc);
            acc = (0.0, 0.0);
        }
    }
    if acc.0 + acc.1 > 0.0 {
        match cells.last_mut() {
            Some(last) => *last = (last.0 + acc.0, last.1 + acc.1),
            None => cells.push(acc),
        }
    }
    if cells.len() < 2 {
        return (0.0, 0, 1.0);
    }
    let stat: f64 = cells
        .iter()
        .map(|&(x, y)| {
            let t = x + y;
            let (ea, eb) = (t * fa, t * (1.0 - fa));
            (x - ea).powi(2) / ea + (y - eb).powi(2) / eb
        })
        .sum();
    let df = cells.len() - 1;
    (stat, df, gamma_q(df as f64 / 2.0, stat / 2.0))
}

/// Every test of one density: (name, statistic, p-value).
fn compare(a: &[Look], b: &[Look]) -> Vec<(String, f64, f64)> {
    let mut out = Vec::new();
    let mut cont = |name: &str, f: &dyn Fn(&Look) -> Option<f64>| {
        let xa: Vec<f64> = a.iter().filter_map(f).collect();
        let xb: Vec<f64> = b.iter().filter_map(f).collect();
        // Whether the quantity exists at all (a vehicle there) is a category of its own.
        let (_, _, p_has) = chi2(
            &a.iter().map(|l| f(l).is_some() as u64).collect::<Vec<_>>(),
            &b.iter().map(|l| f(l).is_some() as u64).collect::<Vec<_>>(),
        );
        if xa.len() >= 50 && xb.len() >= 50 {
            let (d, p) = ks(&xa, &xb);
            out.push((format!("{name} (KS D, n = {}/{})", xa.len(), xb.len()), d, p));
        }
        out.push((format!("{name} present (χ²)"), f64::NAN, p_has));
    };
    for l in 0..2 {
        cont(&format!("lane {l} nearest approaching speed"), &|x: &Look| x.near_speed[l]);
        cont(&format!("lane {l} nearest approaching gap to follower"), &|x: &Look| x.near_gap[l]);
    }
    cont("slowest speed in range", &|x: &Look| x.min_speed);
    cont("smallest gap in range", &|x: &Look| x.min_gap);
    let mut cat = |name: &str, f: &dyn Fn(&Look) -> u64| {
        let (s, df, p) = chi2(&a.iter().map(f).collect::<Vec<_>>(), &b.iter().map(f).collect::<Vec<_>>());
        out.push((format!("{name} (χ², df {df})"), s, p));
    };
    for l in 0..2 {
        cat(&format!("lane {l} vehicles in range"), &|x: &Look| x.in_range[l] as u64);
    }
    cat("braking vehicles in range", &|x: &Look| x.braking_in_range as u64);
    cat("braking vehicles on the road", &|x: &Look| x.braking_road as u64);
    // Bins of the time to the first offered go, world steps.
    cat("time to the first offered go", &|x: &Look| match x.wait {
        0 => 0,
        1 => 1,
        2..=4 => 2,
        5..=9 => 3,
        10..=24 => 4,
        25..=49 => 5,
        50..=99 => 6,
        100..=249 => 7,
        250..=499 => 8,
        _ => 9,
    });
    out
}

/// Runs the comparison of a start against the full warm-up at every density; returns every
/// test below the Bonferroni threshold, after printing all of them.
fn failures_against_warm_up(start: &[(&str, toml::Value)], first_seed: u64) -> Vec<String> {
    // The warm-up's looks, sampled once for every test of this file.
    static REFERENCE: OnceLock<Vec<Vec<Look>>> = OnceLock::new();
    let references = REFERENCE.get_or_init(|| {
        DENSITIES.iter().map(|&d| sample(&scenario(d, &[("env.start", "warm-up".into())]), 0)).collect()
    });
    let mut results = Vec::new();
    for (&d, reference) in DENSITIES.iter().zip(references) {
        let reference = reference.as_slice();
        let candidate = sample(&scenario(d, start), first_seed);
        let mean = |s: &[Look]| {
            s.iter().map(|l| (l.in_range[0] + l.in_range[1]) as f64).sum::<f64>() / s.len() as f64
        };
        println!(
            "density {d}: mean vehicles in range {:.3} (warm-up) {:.3} (candidate)",
            mean(reference),
            mean(&candidate)
        );
        for (name, s, p) in compare(reference, &candidate) {
            results.push((d, name, s, p));
        }
    }
    let threshold = FAMILY_ALPHA / results.len() as f64;
    println!("{} tests, each at p < {threshold:.2e}", results.len());
    let mut failed = Vec::new();
    for (d, name, s, p) in &results {
        let mark = if *p < threshold { "FAIL" } else { "ok" };
        println!("  {mark:>4}  density {d:<4}  {name:<60} stat {s:>8.4}  p {p:.3e}");
        if *p < threshold {
            failed.push(format!("density {d}: {name}: p = {p:.2e}"));
        }
    }
    let min_p = results.iter().map(|r| r.3).fold(1.0, f64::min);
    println!("smallest p {min_p:.3e}");
    failed
}

#[test]
fn statistics_helpers_behave() {
    // Same distribution: large p; shifted: tiny p.
    let a: Vec<f64> = (0..5000).map(|i| ((i * 7919) % 5000) as f64 / 5000.0).collect();
    let b: Vec<f64> = (0..4000).map(|i| ((i * 104_729) % 4000) as f64 / 4000.0).collect();
    assert!(ks(&a, &b).1 > 0.5);
    let c: Vec<f64> = b.iter().map(|x| x + 0.1).collect();
    assert!(ks(&a, &c).1 < 1e-6);
    // Q(1, x) = e^(−x); Q(k/2, x/2) of the χ² with 2 df at 5.991 is 0.05.
    assert!((gamma_q(1.0, 2.0) - (-2.0f64).exp()).abs() < 1e-12);
    assert!((gamma_q(1.0, 5.991 / 2.0) - 0.05).abs() < 1e-4);
    assert!((gamma_q(5.0, 18.307 / 2.0) - 0.05).abs() < 1e-4, "df 10");
    let x: Vec<u64> = (0..3000).map(|i| i % 3).collect();
    let y: Vec<u64> = (0..3000).map(|i| (i / 7) % 3).collect();
    assert!(chi2(&x, &y).2 > 0.5);
    let z: Vec<u64> = (0..3000).map(|i| (i % 4).min(2)).collect();
    assert!(chi2(&x, &z).2 < 1e-6);
}

#[test]
fn placed_start_gives_the_warm_up_traffic() {
    let failed =
        failures_against_warm_up(&[("env.start", "placed".into()), ("time.settle", 30.0.into())], 1_000_000);
    assert!(failed.is_empty(), "the placed start differs from the warm-up:\n{}", failed.join("\n"));
}

#[test]
fn the_comparison_catches_a_placed_start_without_settling() {
    let failed =
        failures_against_warm_up(&[("env.start", "placed".into()), ("time.settle", 0.0.into())], 2_000_000);
    assert!(!failed.is_empty(), "a start without settling must fail the comparison");
}
