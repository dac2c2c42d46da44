//! `junction certificate --measure`: the certificate's inputs estimated from simulated
//! trajectories of a scenario instead of the paper's illustrative α_c = 0.8, κ_c = 2.
//!
//! A prediction is what the shield does: from a track's estimate, the vehicle's front at
//! constant velocity, compared with where it really was k steps later. The error's RMS per
//! horizon is σ_M (as `junction calibrate` measures it). Its **control** part σ_c is the same RMS
//! with the noise switched off (no driver imperfection, exact detections): what the traffic's
//! own control (IDM: braking for leaders and egos, speeding up to its desired speed) moves it
//! away from constant velocity. The **noise** part is the rest, σ_n² = σ_M² − σ_c² (the noise
//! is taken as independent of the control). κ_c is the control's mean displacement *behind* the
//! prediction in units of σ_c: traffic that slows is later than predicted, which for a vehicle
//! that has yet to reach the ego's path is away from it (docs/safety.md discusses when it is not).
//!
//! Per go profile the bound is evaluated at its binding step, where margin / σ_M is smallest
//! over the steps it is in a conflict zone: k = margin / σ_M, κ_n = (k + κ_c·α_c) / α_n. Beside
//! the paper's halved Chebyshev 1/(2κ_n²), which assumes a symmetric distribution, it gives the
//! one-sided Cantelli bound 1/(1+κ_n²), which holds for any distribution with that variance.

use crate::scenario::Scenario;
use crate::sensing::Sensor;
use crate::shield::certificate::union_delta;
use crate::shield::ShieldPlan;
use crate::world::road::Road;
use crate::world::World;
use serde::Serialize;
use std::sync::Arc;

/// Per-horizon moments of prediction errors (index k = horizon in steps, 0 unused).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ErrorMoments {
    pub(crate) count: Vec<u64>,
    pub(crate) sum: Vec<f64>,
    pub(crate) sum_sq: Vec<f64>,
}

impl ErrorMoments {
    pub(crate) fn new(horizon: usize) -> Self {
        Self { count: vec![0; horizon + 1], sum: vec![0.0; horizon + 1], sum_sq: vec![0.0; horizon + 1] }
    }
    pub(crate) fn add(&mut self, k: usize, e: f64) {
        self.count[k] += 1;
        self.sum[k] += e;
        self.sum_sq[k] += e * e;
    }
    /// Mean signed error at horizon k (truth − prediction: negative = behind the prediction).
    pub(crate) fn mean(&self, k: usize) -> f64 {
        self.sum[k] / self.count[k].max(1) as f64
    }
    /// Root mean square error at horizon k.
    pub(crate) fn rms(&self, k: usize) -> f64 {
        (self.sum_sq[k] / self.count[k].max(1) as f64).sqrt()
    }
}

/// One prediction and what happened: the predicted front and speed at the moment it was made,
/// and the true fronts 1, 2, … steps later (as many as the vehicle stayed on the road).
#[cfg(test)]
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Trajectory {
    pub(crate) front: f64,
    pub(crate) speed: f64,
    pub(crate) truth: Vec<f64>,
}

/// The errors of `trajectories` against constant velocity over steps of `dt`.
#[cfg(test)]
pub(crate) fn moments(
    trajectories: impl IntoIterator<Item = Trajectory>,
    dt: f64,
    horizon: usize,
) -> ErrorMoments {
    let mut m = ErrorMoments::new(horizon);
    for tr in trajectories {
        for (i, &real) in tr.truth.iter().take(horizon).enumerate() {
            let k = i + 1;
            m.add(k, real - (tr.front + tr.speed * k as f64 * dt));
        }
    }
    m
}

/// Runs `episodes` episodes of traffic (no ego manoeuvre), `steps` steps after warm-up, and
/// calls `each(k, error)` for every tracked vehicle's prediction at every horizon k ≤ `horizon`.
/// Returns the mean number of tracks per recorded step.
pub(crate) fn record_errors(
    sc: &Scenario,
    episodes: u32,
    steps: u32,
    horizon: u32,
    seed: u64,
    mut each: impl FnMut(usize, f64),
) -> f64 {
    let road = Arc::new(Road::build(sc));
    let mut world = World::new(Arc::new(sc.clone()), road, seed);
    let mut sensor = Sensor::new(&world, 0);
    let dt = sc.time.dt;
    let len = sc.traffic.length;
    let h = horizon as usize;
    let warmup = (sc.time.warmup / dt).round() as u64;
    let (mut tracks, mut recorded) = (0u64, 0u64);
    for ep in 0..episodes {
        world.reset(seed.wrapping_add(ep as u64));
        sensor.reset();
        for _ in 0..warmup {
            world.step();
            sensor.observe(&world);
        }
        // truth[id] = (first recorded step, front positions from then on); predictions made at
        // step i are compared with truth at i + k.
        let mut truth: Vec<(u64, Vec<f64>)> = Vec::new();
        let mut predictions: Vec<(u64, u32, f64, f64)> = Vec::new(); // (step, id, front, speed)
        for _ in 0..steps + horizon {
            world.step();
            sensor.observe(&world);
            for lane in &world.lanes {
                for v in &lane.vehicles {
                    let id = v.id.0 as usize;
                    if truth.len() <= id {
                        truth.resize(id + 1, (u64::MAX, Vec::new()));
                    }
                    let rec = &mut truth[id];
                    if rec.0 == u64::MAX {
                        rec.0 = world.step;
                    }
                    rec.1.push(v.pos);
                }
            }
            if world.step <= warmup + steps as u64 {
                tracks += sensor.tracks.len() as u64;
                recorded += 1;
                for t in &sensor.tracks {
                    let lane = &world.road.lanes[t.lane.0 as usize];
                    let front = lane.along(t.position()) + len / 2.0;
                    let speed = t.velocity().dot(lane.dir).max(0.0);
                    predictions.push((world.step, t.vehicle.0, front, speed));
                }
            }
        }
        for &(at, id, front, speed) in &predictions {
            let (first, pos) = &truth[id as usize];
            for k in 1..=h {
                let idx = (at + k as u64 - first) as usize;
                let Some(&real) = pos.get(idx) else { break };
                each(k, real - (front + speed * k as f64 * dt));
            }
        }
    }
    tracks as f64 / recorded.max(1) as f64
}

/// σ_M, σ_c, σ_n and κ_c at one horizon, from the errors with and without noise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub(crate) struct Spread {
    pub(crate) t: f64,
    pub(crate) sigma_m: f64,
    pub(crate) sigma_c: f64,
    pub(crate) sigma_n: f64,
    pub(crate) alpha_c: f64,
    pub(crate) kappa_c: f64,
}

/// The spread at horizon k from the full errors and the control-only errors.
pub(crate) fn spread(full: &ErrorMoments, control: &ErrorMoments, k: usize, dt: f64) -> Spread {
    let sigma_m = full.rms(k);
    let sigma_c = control.rms(k).min(sigma_m);
    let sigma_n = (sigma_m * sigma_m - sigma_c * sigma_c).max(0.0).sqrt();
    let alpha_c = if sigma_m > 0.0 { sigma_c / sigma_m } else { 0.0 };
    let kappa_c = if sigma_c > 0.0 { (-control.mean(k)).max(0.0) / sigma_c } else { 0.0 };
    Spread { t: k as f64 * dt, sigma_m, sigma_c, sigma_n, alpha_c, kappa_c }
}

/// The measured certificate of one go profile at its binding step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ProfileBound {
    /// The profile's acceleration, m/s².
    pub accel: f64,
    /// Steps to complete the profile (None: it cannot within the horizon, never offered).
    pub steps: Option<u32>,
    /// The binding step's horizon, s, and the shield's margin there, m.
    pub t: f64,
    /// The binding step's margin, m.
    pub margin: f64,
    /// σ_M, the measured spread of the prediction error there, m.
    pub sigma_m: f64,
    /// σ_c, its control part (the RMS with the noise switched off), m.
    pub sigma_c: f64,
    /// σ_n = √(σ_M² − σ_c²), its noise part, m.
    pub sigma_n: f64,
    /// α_c = σ_c/σ_M.
    pub alpha_c: f64,
    /// κ_c measured there: the control's mean displacement behind the prediction, in σ_c.
    pub kappa_c: f64,
    /// margin / σ_M.
    pub k: f64,
    /// κ_n = (k + κ_c·α_c)/α_n.
    pub kappa_n: f64,
    /// The paper's halved Chebyshev, 1/(2κ_n²), per agent.
    pub chebyshev_half: f64,
    /// Cantelli's one-sided bound, 1/(1+κ_n²), per agent.
    pub cantelli: f64,
    /// Union bounds over the measured mean number of tracked vehicles.
    pub delta: f64,
    /// Cantelli's bound over the same agents.
    pub delta_cantelli: f64,
    /// The sensing range a phantom at the unseen speed needs not to rule this profile out, m.
    pub unseen_range_needed: f64,
}

/// What `certificate --measure` prints.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Measured {
    /// The scenario measured.
    pub scenario: String,
    /// Episodes played.
    pub episodes: u32,
    /// Steps recorded per episode after warm-up.
    pub steps_per_episode: u32,
    /// Prediction-error samples measured.
    pub samples: u64,
    /// Mean tracked vehicles per step: the union bound's m.
    pub agents: f64,
    /// The worst profile's values (largest δ among the profiles that can complete).
    pub alpha_c: f64,
    /// κ_c of the worst profile.
    pub kappa_c: f64,
    /// κ_n of the worst profile.
    pub kappa_n: f64,
    /// δ (halved Chebyshev, union bound) of the worst profile.
    pub delta: f64,
    /// δ with Cantelli's bound, of the worst profile.
    pub delta_cantelli: f64,
    /// The scenario's stated (illustrative) α_c and κ_c, for comparison.
    pub stated_alpha_c: f64,
    /// The scenario's stated κ_c.
    pub stated_kappa_c: f64,
    /// The share of drivers' speed factors at most `shield.unseen_speed_factor`: the drivers
    /// the certificate covers from beyond the sensing range (docs/safety.md §8.1).
    pub unseen_speed: crate::scenario::SpeedCover,
    /// Each go profile's measured certificate.
    pub profiles: Vec<ProfileBound>,
    /// The spread at every horizon, s.
    pub(crate) spread: Vec<Spread>,
}

/// The profile's bound at its binding step given the measured spreads (index k − 1).
pub(crate) fn profile_bound(
    plan: &crate::shield::GoPlan,
    lanes: &[crate::world::road::Lane],
    sc: &Scenario,
    spreads: &[Spread],
    agents: f64,
) -> ProfileBound {
    let dt = sc.time.dt;
    let mut best: Option<(f64, f64, Spread)> = None; // (k, margin, spread)
    let mut needed = f64::NEG_INFINITY;
    let v_unseen = sc.road.speed_limit * sc.shield.unseen_speed_factor;
    for lane in lanes {
        for s in plan.lane_steps(lane.id) {
            let k_step = (s.t / dt).round() as usize;
            if let Some(sp) = spreads.get(k_step.saturating_sub(1)) {
                if sp.sigma_m > 0.0 {
                    let k = s.margin / sp.sigma_m;
                    if best.is_none_or(|b| k < b.0) {
                        best = Some((k, s.margin, *sp));
                    }
                }
            }
            needed = needed.max(
                lane.centre_s + sc.traffic.length / 2.0 + v_unseen * s.t + sc.shield.detection_margin - s.lo,
            );
        }
    }
    let (k, margin, sp) = best.unwrap_or((
        f64::INFINITY,
        0.0,
        Spread { t: 0.0, sigma_m: 0.0, sigma_c: 0.0, sigma_n: 0.0, alpha_c: 0.0, kappa_c: 0.0 },
    ));
    let alpha_n = (1.0 - sp.alpha_c * sp.alpha_c).max(0.0).sqrt();
    let kappa_n = if alpha_n > 0.0 { (k + sp.kappa_c * sp.alpha_c) / alpha_n } else { f64::INFINITY };
    let cantelli = 1.0 / (1.0 + kappa_n * kappa_n);
    ProfileBound {
        accel: plan.accel,
        steps: plan.steps,
        t: sp.t,
        margin,
        sigma_m: sp.sigma_m,
        sigma_c: sp.sigma_c,
        sigma_n: sp.sigma_n,
        alpha_c: sp.alpha_c,
        kappa_c: sp.kappa_c,
        k,
        kappa_n,
        chebyshev_half: union_delta(1, kappa_n),
        cantelli,
        delta: (agents / (2.0 * kappa_n * kappa_n)).min(1.0),
        delta_cantelli: (agents * cantelli).min(1.0),
        unseen_range_needed: needed.max(0.0),
    }
}

/// The scenario with the noise switched off: what is left of the prediction error is control.
pub(crate) fn control_only(sc: &Scenario) -> Scenario {
    let mut c = sc.clone();
    c.traffic.imperfection = 0.0;
    c.sensing.position_noise = 0.0;
    c
}

/// Measures the certificate's inputs for `sc` (its first ego's go profiles).
pub fn measure(sc: &Scenario, episodes: u32, steps: u32, seed: u64) -> Measured {
    let road = Road::build(sc);
    let plan = ShieldPlan::new(sc, &road);
    let horizon = plan.plans[0].iter().filter_map(|p| p.steps).max().unwrap_or(sc.shield.horizon_steps);
    let h = horizon as usize;
    let mut full = ErrorMoments::new(h);
    let agents = record_errors(sc, episodes, steps, horizon, seed, |k, e| full.add(k, e));
    let mut control = ErrorMoments::new(h);
    record_errors(&control_only(sc), episodes, steps, horizon, seed, |k, e| control.add(k, e));
    let dt = sc.time.dt;
    let spreads: Vec<Spread> = (1..=h).map(|k| spread(&full, &control, k, dt)).collect();
    let profiles: Vec<ProfileBound> =
        plan.plans[0].iter().map(|p| profile_bound(p, &road.lanes, sc, &spreads, agents)).collect();
    let worst = profiles
        .iter()
        .filter(|p| p.steps.is_some())
        .max_by(|a, b| a.delta.total_cmp(&b.delta))
        .copied()
        .unwrap_or(profiles[0]);
    Measured {
        scenario: sc.name.clone(),
        episodes,
        steps_per_episode: steps,
        samples: full.count.iter().sum(),
        agents,
        alpha_c: worst.alpha_c,
        kappa_c: worst.kappa_c,
        kappa_n: worst.kappa_n,
        delta: worst.delta,
        delta_cantelli: worst.delta_cantelli,
        stated_alpha_c: sc.shield.alpha_c,
        stated_kappa_c: sc.shield.kappa_c,
        unseen_speed: sc.unseen_speed_cover(),
        profiles,
        spread: spreads,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// Synthetic trajectories with a known spread: each vehicle's control is a constant
    /// acceleration a ~ N(−a0, sa) (error ½·a·t²), the noise a speed error ~ N(0, sv) (error
    /// sv·t). Control-only trajectories have the first; full ones both, independently.
    fn synthetic(n: usize, a0: f64, sa: f64, sv: f64, noise: bool, seed: u64) -> Vec<Trajectory> {
        let dt = 0.2;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let acc = Normal::new(-a0, sa).unwrap();
        let vel = Normal::new(0.0, sv).unwrap();
        (0..n)
            .map(|_| {
                let (a, dv) = (acc.sample(&mut rng), if noise { vel.sample(&mut rng) } else { 0.0 });
                let (front, speed) = (-100.0, 12.0);
                let truth = (1..=50)
                    .map(|k| k as f64 * dt)
                    .map(|t| front + (speed + dv) * t + 0.5 * a * t * t)
                    .collect();
                Trajectory { front, speed, truth }
            })
            .collect()
    }

    #[test]
    fn recovers_known_sigmas_from_synthetic_trajectories() {
        let (a0, sa, sv, dt) = (0.3, 0.4, 0.5, 0.2);
        let full = moments(synthetic(40_000, a0, sa, sv, true, 1), dt, 50);
        let control = moments(synthetic(40_000, a0, sa, sv, false, 2), dt, 50);
        for k in [5usize, 20, 50] {
            let t = k as f64 * dt;
            let c = 0.5 * t * t;
            let sigma_c = c * (a0 * a0 + sa * sa).sqrt(); // RMS: the control's mean is part of it
            let sigma_n = sv * t;
            let sigma_m = (sigma_c * sigma_c + sigma_n * sigma_n).sqrt();
            let s = spread(&full, &control, k, dt);
            let close = |got: f64, want: f64, what: &str| {
                assert!((got / want - 1.0).abs() < 0.03, "k {k} {what}: {got} vs {want}");
            };
            close(s.sigma_m, sigma_m, "sigma_m");
            close(s.sigma_c, sigma_c, "sigma_c");
            close(s.sigma_n, sigma_n, "sigma_n");
            close(s.alpha_c, sigma_c / sigma_m, "alpha_c");
            close(s.kappa_c, c * a0 / sigma_c, "kappa_c");
        }
    }

    #[test]
    fn no_control_means_alpha_c_zero_and_kappa_n_equal_to_k() {
        let dt = 0.2;
        let full = moments(synthetic(5_000, 0.0, 1e-12, 0.5, true, 3), dt, 50);
        let control = moments(synthetic(5_000, 0.0, 1e-12, 0.5, false, 4), dt, 50);
        let s = spread(&full, &control, 25, dt);
        assert!(s.alpha_c < 1e-6 && s.kappa_c < 1.0, "{s:?}");
        assert!((s.sigma_n / s.sigma_m - 1.0).abs() < 1e-9);
    }
}
