//! `junction calibrate`: how the paper got its quadratic. Run traffic, predict every tracked
//! vehicle at constant velocity from its Kalman estimate, compare with where it really was
//! k steps later, take the spread per horizon, and fit `c0 + c1·t + c2·t²` to
//! `quadratic_sigmas` standard deviations by (non-negative) least squares.

use crate::scenario::Scenario;
use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

/// What `junction calibrate` fits and prints: the prediction error per horizon and the margin quadratic fitted to it.
#[derive(Debug, Clone, Serialize)]
pub struct Calibration {
    pub(crate) episodes: u32,
    pub(crate) steps_per_episode: u32,
    pub(crate) horizon_steps: u32,
    pub(crate) sigmas: f64,
    /// Horizon (s) and RMS prediction error along the lane (m), per horizon step.
    pub(crate) horizon: Vec<f64>,
    pub(crate) rms_error: Vec<f64>,
    pub(crate) samples: Vec<u64>,
    /// The fitted quadratic of `sigmas`·RMS error.
    pub quadratic: [f64; 3],
    /// Largest shortfall of the fit below the target, m (≤ 0 where the fit covers it).
    pub worst_shortfall: f64,
}

/// Records `steps` steps after warm-up in each episode; predicts up to `horizon` steps ahead.
pub fn calibrate(sc: &Scenario, episodes: u32, steps: u32, horizon: u32, seed: u64) -> Calibration {
    let dt = sc.time.dt;
    let h = horizon as usize;
    let mut sum_sq = vec![0.0f64; h + 1];
    let mut count = vec![0u64; h + 1];
    super::measure::record_errors(sc, episodes, steps, horizon, seed, |k, e| {
        sum_sq[k] += e * e;
        count[k] += 1;
    });
    let horizon_s: Vec<f64> = (1..=h).map(|k| k as f64 * dt).collect();
    let rms: Vec<f64> = (1..=h).map(|k| (sum_sq[k] / count[k].max(1) as f64).sqrt()).collect();
    let target: Vec<f64> = rms.iter().map(|r| r * sc.shield.quadratic_sigmas).collect();
    let quadratic = fit_nonnegative(&horizon_s, &target);
    let worst_shortfall = horizon_s
        .iter()
        .zip(&target)
        .map(|(t, y)| y - (quadratic[0] + quadratic[1] * t + quadratic[2] * t * t))
        .fold(f64::NEG_INFINITY, f64::max);
    Calibration {
        episodes,
        steps_per_episode: steps,
        horizon_steps: horizon,
        sigmas: sc.shield.quadratic_sigmas,
        horizon: horizon_s,
        rms_error: rms,
        samples: count[1..].to_vec(),
        quadratic,
        worst_shortfall,
    }
}

/// Least squares of y ≈ c0 + c1·t + c2·t² with every c ≥ 0: the best of the fits over each
/// subset of free coefficients whose solution is feasible.
pub(crate) fn fit_nonnegative(t: &[f64], y: &[f64]) -> [f64; 3] {
    let mut best = ([0.0; 3], f64::INFINITY);
    for subset in 1u8..8 {
        let free: Vec<usize> = (0..3).filter(|i| subset & (1 << i) != 0).collect();
        let mut a = Matrix3::<f64>::zeros();
        let mut b = Vector3::<f64>::zeros();
        for (&ti, &yi) in t.iter().zip(y) {
            let basis = [1.0, ti, ti * ti];
            for (r, &i) in free.iter().enumerate() {
                b[r] += basis[i] * yi;
                for (c, &j) in free.iter().enumerate() {
                    a[(r, c)] += basis[i] * basis[j];
                }
            }
        }
        let n = free.len();
        for d in n..3 {
            a[(d, d)] = 1.0;
        }
        let Some(sol) = a.lu().solve(&b) else { continue };
        let mut c = [0.0; 3];
        for (r, &i) in free.iter().enumerate() {
            c[i] = sol[r];
        }
        if c.iter().any(|v| *v < 0.0 || !v.is_finite()) {
            continue;
        }
        let err: f64 =
            t.iter().zip(y).map(|(ti, yi)| (yi - (c[0] + c[1] * ti + c[2] * ti * ti)).powi(2)).sum();
        if err < best.1 {
            best = (c, err);
        }
    }
    best.0
}

impl Calibration {
    /// The TOML snippet to paste into a scenario.
    pub fn to_toml(&self, scenario: &str, seed: u64) -> String {
        let [c0, c1, c2] = self.quadratic;
        format!(
            "# junction calibrate --scenario {scenario} --episodes {} --steps {} --horizon {} --seed {seed}\n\
             # {}σ of the constant-velocity prediction error along the lane, least-squares quadratic\n\
             # over horizons 0.2..{:.1} s from {} samples (RMS at the longest horizon {:.2} m)\n\
             [shield]\n\
             traffic_quadratic = [{c0:.4}, {c1:.4}, {c2:.4}]\n",
            self.episodes,
            self.steps_per_episode,
            self.horizon_steps,
            self.sigmas,
            self.horizon.last().copied().unwrap_or(0.0),
            self.samples.iter().sum::<u64>(),
            self.rms_error.last().copied().unwrap_or(0.0),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_recovers_a_nonnegative_quadratic_and_clamps_negative_terms() {
        let t: Vec<f64> = (1..50).map(|k| k as f64 * 0.2).collect();
        let y: Vec<f64> = t.iter().map(|t| 0.5 + 0.2 * t + 0.05 * t * t).collect();
        let c = fit_nonnegative(&t, &y);
        assert!((c[0] - 0.5).abs() < 1e-9 && (c[1] - 0.2).abs() < 1e-9 && (c[2] - 0.05).abs() < 1e-9);
        // A curve that would need a negative intercept gets c0 = 0 instead.
        let y: Vec<f64> = t.iter().map(|t| -1.0 + 0.3 * t * t).collect();
        let c = fit_nonnegative(&t, &y);
        assert!(c.iter().all(|v| *v >= 0.0));
        assert_eq!(c[0], 0.0);
    }
}
