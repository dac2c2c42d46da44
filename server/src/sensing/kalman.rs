//! A constant-velocity Kalman filter in the plane: state (x, y, vx, vy), measurement (x, y).
//!
//! Process noise is the white-acceleration model: each axis gets
//! Q = q²·[[dt⁴/4, dt³/2], [dt³/2, dt²]], with q the acceleration standard deviation.

use nalgebra::{Matrix2, Matrix2x4, Matrix4, Matrix4x2, Vector2, Vector4};

/// Model constants shared by every track of a sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CvModel {
    f: Matrix4<f64>,
    q: Matrix4<f64>,
    r: Matrix2<f64>,
    h: Matrix2x4<f64>,
}

impl CvModel {
    /// `accel_std`: σ of the white acceleration (m/s²); `meas_std`: σ of each position axis (m).
    pub fn new(dt: f64, accel_std: f64, meas_std: f64) -> Self {
        #[rustfmt::skip]
        let f = Matrix4::new(
            1.0, 0.0, dt, 0.0,
            0.0, 1.0, 0.0, dt,
            0.0, 0.0, 1.0, 0.0,
            0.0, 0.0, 0.0, 1.0,
        );
        let q2 = accel_std * accel_std;
        let (a, b, c) = (dt.powi(4) / 4.0 * q2, dt.powi(3) / 2.0 * q2, dt * dt * q2);
        #[rustfmt::skip]
        let q = Matrix4::new(
            a, 0.0, b, 0.0,
            0.0, a, 0.0, b,
            b, 0.0, c, 0.0,
            0.0, b, 0.0, c,
        );
        let r = Matrix2::from_diagonal_element(meas_std * meas_std);
        #[rustfmt::skip]
        let h = Matrix2x4::new(
            1.0, 0.0, 0.0, 0.0,
            0.0, 1.0, 0.0, 0.0,
        );
        Self { f, q, r, h }
    }
}

/// The predicted covariance F·P·Fᵀ + Q.
fn predicted(m: &CvModel, p: &Matrix4<f64>) -> Matrix4<f64> {
    m.f * p * m.f.transpose() + m.q
}

/// The Kalman gain for the predicted covariance `p`, with S⁻¹; `None` if S is singular.
fn gain(m: &CvModel, p: &Matrix4<f64>) -> Option<(Matrix4x2<f64>, Matrix2<f64>)> {
    let s = m.h * p * m.h.transpose() + m.r;
    let s_inv = s.try_inverse()?;
    Some((p * m.h.transpose() * s_inv, s_inv))
}

/// The covariance after the update with gain `k` (Joseph form: it keeps P symmetric and
/// positive definite in floating point).
fn updated(m: &CvModel, p: &Matrix4<f64>, k: &Matrix4x2<f64>) -> Matrix4<f64> {
    let i_kh = Matrix4::identity() - k * m.h;
    i_kh * p * i_kh.transpose() + k * m.r * k.transpose()
}

fn same_bits(a: &Matrix4<f64>, b: &Matrix4<f64>) -> bool {
    a.iter().zip(b.iter()).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// One predict + update of the covariance, from a given covariance.
#[derive(Debug, Clone, PartialEq)]
pub struct GainStep {
    before: Matrix4<f64>,
    /// `None` where S was singular (the update then leaves the prediction as it is).
    gain: Option<Matrix4x2<f64>>,
    after: Matrix4<f64>,
}

/// The covariance of a constant-velocity filter never depends on its measurements: every track
/// started with the same prior goes through the same covariances and gains, one per update.
/// `Gains` holds that sequence, computed once with the filter's own code, until it reaches a
/// fixed point (bit for bit), so a track's update only moves its mean.
#[derive(Debug, Clone, PartialEq)]
pub struct Gains {
    /// `steps[a]`: the update of a track that has had `a` updates.
    steps: Vec<GainStep>,
    /// The last step leaves its covariance unchanged: it holds for every later update too.
    fixed_point: bool,
}

/// Updates a table follows at most before it gives up looking for the fixed point (older
/// tracks then take the full computation).
const MAX_GAIN_STEPS: usize = 4096;

impl Gains {
    /// The sequence for tracks started by [`Kalman::start`] with `velocity_std`.
    pub fn new(model: &CvModel, velocity_std: f64) -> Self {
        let mut p = Kalman::start(model, Vector2::zeros(), Vector2::zeros(), velocity_std).p;
        let mut steps = Vec::new();
        let mut fixed_point = false;
        while steps.len() < MAX_GAIN_STEPS {
            let before = p;
            let pred = predicted(model, &before);
            let (gain, after) = match gain(model, &pred) {
                Some((k, _)) => (Some(k), updated(model, &pred, &k)),
                None => (None, pred),
            };
            steps.push(GainStep { before, gain, after });
            p = after;
            if same_bits(&after, &before) {
                fixed_point = true;
                break;
            }
        }
        Self { steps, fixed_point }
    }

    /// Updates held before the fixed point (or the cap).
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// No update is held (never so for a table made by [`Gains::new`]).
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    fn step(&self, age: u32) -> Option<&GainStep> {
        match self.steps.get(age as usize) {
            Some(s) => Some(s),
            None if self.fixed_point => self.steps.last(),
            None => None,
        }
    }
}

/// One filter: mean and covariance of (x, y, vx, vy).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kalman {
    /// State mean (x, y, vx, vy): m and m/s.
    pub x: Vector4<f64>,
    /// State covariance.
    pub p: Matrix4<f64>,
}

impl Kalman {
    /// A track started from its first detection `z`, with a velocity prior (mean, σ per axis).
    pub fn start(model: &CvModel, z: Vector2<f64>, velocity: Vector2<f64>, velocity_std: f64) -> Self {
        let r = model.r[(0, 0)];
        let v2 = velocity_std * velocity_std;
        Self {
            x: Vector4::new(z.x, z.y, velocity.x, velocity.y),
            p: Matrix4::from_diagonal(&Vector4::new(r, r, v2, v2)),
        }
    }

    /// Advances the estimate one step under the constant-velocity model.
    pub fn predict(&mut self, m: &CvModel) {
        self.x = m.f * self.x;
        self.p = predicted(m, &self.p);
    }

    /// Measurement update; returns the normalised innovation squared (for consistency checks).
    pub fn update(&mut self, m: &CvModel, z: Vector2<f64>) -> f64 {
        let innovation = z - m.h * self.x;
        let Some((k, s_inv)) = gain(m, &self.p) else {
            return f64::NAN;
        };
        self.x += k * innovation;
        self.p = updated(m, &self.p, &k);
        (innovation.transpose() * s_inv * innovation)[(0, 0)]
    }

    /// [`Kalman::predict`] then [`Kalman::update`], with the covariance and gain taken from
    /// `gains` when this filter's covariance is the one it holds for the filter's `age`
    /// (updates so far): the same result to the bit, without the covariance algebra.
    pub(crate) fn predict_update(&mut self, m: &CvModel, z: Vector2<f64>, gains: &Gains, age: u32) {
        match gains.step(age) {
            Some(s) if same_bits(&s.before, &self.p) => {
                self.x = m.f * self.x;
                if let Some(k) = &s.gain {
                    let innovation = z - m.h * self.x;
                    self.x += k * innovation;
                }
                self.p = s.after;
            }
            _ => {
                self.predict(m);
                self.update(m, z);
            }
        }
    }

    pub(crate) fn position(&self) -> Vector2<f64> {
        Vector2::new(self.x[0], self.x[1])
    }

    pub(crate) fn velocity(&self) -> Vector2<f64> {
        Vector2::new(self.x[2], self.x[3])
    }

    /// Heading of the estimated velocity, radians.
    pub(crate) fn heading(&self) -> f64 {
        self.x[3].atan2(self.x[2])
    }

    /// Normalised estimation error squared of the state against the truth.
    #[cfg(test)]
    pub(crate) fn nees(&self, truth: &Vector4<f64>) -> f64 {
        let e = truth - self.x;
        match self.p.try_inverse() {
            Some(p_inv) => (e.transpose() * p_inv * e)[(0, 0)],
            None => f64::NAN,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// Average NEES over many independent runs of a target that moves exactly as the filter
    /// models it must lie in the two-sided 99% chi-square interval for 4·runs degrees of
    /// freedom, at every checked time step.
    #[test]
    fn filter_is_consistent_nees_within_chi_square_bounds() {
        let (dt, q, r) = (0.2, 1.0, 0.3);
        let m = CvModel::new(dt, q, r);
        let runs = 400;
        let steps = 60;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let unit = Normal::new(0.0, 1.0).unwrap();
        let mut nees_sum = vec![0.0; steps];
        for _ in 0..runs {
            let v0 = Vector2::new(12.0 + 2.0 * unit.sample(&mut rng), 2.0 * unit.sample(&mut rng));
            let mut truth = Vector4::new(0.0, 0.0, v0.x, v0.y);
            let meas = |t: &Vector4<f64>, rng: &mut ChaCha8Rng| {
                Vector2::new(t[0] + r * unit.sample(rng), t[1] + r * unit.sample(rng))
            };
            // The prior must match how the truth was drawn for NEES to be chi-square.
            let mut kf = Kalman::start(&m, meas(&truth, &mut rng), Vector2::new(12.0, 0.0), 2.0);
            // The initial position uncertainty is r² and its error is the first noise: consistent.
            for n in nees_sum.iter_mut() {
                // Truth: exactly the discretised white-acceleration model.
                let ax = q * unit.sample(&mut rng);
                let ay = q * unit.sample(&mut rng);
                truth = Vector4::new(
                    truth[0] + truth[2] * dt + ax * dt * dt / 2.0,
                    truth[1] + truth[3] * dt + ay * dt * dt / 2.0,
                    truth[2] + ax * dt,
                    truth[3] + ay * dt,
                );
                kf.predict(&m);
                kf.update(&m, meas(&truth, &mut rng));
                *n += kf.nees(&truth);
            }
        }
        // 99% two-sided bounds of chi2(4N)/N, normal approximation (N = 400 runs).
        let dof = 4.0 * runs as f64;
        let z = 2.576;
        let lo = (dof - z * (2.0 * dof).sqrt()) / runs as f64;
        let hi = (dof + z * (2.0 * dof).sqrt()) / runs as f64;
        let mut outside = 0;
        for (k, s) in nees_sum.iter().enumerate() {
            let avg = s / runs as f64;
            if !(lo..=hi).contains(&avg) {
                outside += 1;
                eprintln!("step {k}: average NEES {avg:.3} outside [{lo:.3}, {hi:.3}]");
            }
        }
        // At 99% per step, a consistent filter leaves the band at about 1 step in 100.
        assert!(outside <= 3, "{outside} of {steps} steps outside the 99% band");
    }

    /// The table path gives the full computation's mean and covariance to the bit, over a
    /// track's whole life (past the fixed point), and a filter whose covariance is not the
    /// table's takes the full computation.
    #[test]
    fn gain_table_updates_are_the_full_updates_to_the_bit() {
        let bits = |k: &Kalman| k.x.iter().chain(k.p.iter()).map(|v| v.to_bits()).collect::<Vec<_>>();
        for (dt, q, r, v_std) in [(0.2, 1.0, 0.3, 4.0), (0.1, 2.0, 0.05, 1.0), (1.0, 0.5, 1.0, 0.0)] {
            let m = CvModel::new(dt, q, r);
            let gains = Gains::new(&m, v_std);
            assert!(gains.fixed_point && gains.len() < MAX_GAIN_STEPS, "{} steps", gains.len());
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let unit = Normal::new(0.0, 1.0).unwrap();
            let z0 = Vector2::new(10.0 * unit.sample(&mut rng), unit.sample(&mut rng));
            let mut full = Kalman::start(&m, z0, Vector2::new(13.4, 0.0), v_std);
            let mut fast = full;
            for age in 0..(gains.len() as u32 + 50) {
                let z = Vector2::new(13.4 * dt * age as f64 + unit.sample(&mut rng), unit.sample(&mut rng));
                full.predict(&m);
                full.update(&m, z);
                fast.predict_update(&m, z, &gains, age);
                assert_eq!(bits(&full), bits(&fast), "age {age}");
            }
            // Not the table's covariance: the full computation.
            let mut odd = Kalman { x: full.x, p: Matrix4::identity() };
            let mut odd_full = odd;
            odd.predict_update(&m, z0, &gains, 3);
            odd_full.predict(&m);
            odd_full.update(&m, z0);
            assert_eq!(bits(&odd), bits(&odd_full));
        }
    }

    #[test]
    fn an_overconfident_filter_fails_the_same_check() {
        // The check can fail: a filter told the truth barely accelerates is inconsistent.
        let (dt, r) = (0.2, 0.3);
        let m = CvModel::new(dt, 0.05, r);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let unit = Normal::new(0.0, 1.0).unwrap();
        let runs = 200;
        let mut sum = 0.0;
        for _ in 0..runs {
            let mut truth = Vector4::new(0.0, 0.0, 12.0, 0.0);
            let mut kf = Kalman::start(&m, Vector2::new(0.0, 0.0), Vector2::new(12.0, 0.0), 1.0);
            for _ in 0..60 {
                let ax = 2.0 * unit.sample(&mut rng);
                truth =
                    Vector4::new(truth[0] + truth[2] * dt + ax * dt * dt / 2.0, 0.0, truth[2] + ax * dt, 0.0);
                kf.predict(&m);
                kf.update(&m, Vector2::new(truth[0] + r * unit.sample(&mut rng), r * unit.sample(&mut rng)));
            }
            sum += kf.nees(&truth);
        }
        assert!(sum / runs as f64 > 8.0, "average NEES {}", sum / runs as f64);
    }
}
