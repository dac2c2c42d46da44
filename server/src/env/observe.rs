//! Encodes what an ego believes (its Kalman tracks) as the paper's lane grid plus an ego vector.
//!
//! Grid: one row per main-road lane, `bins` bins over [−range, +range] along the road (x) from
//! the junction centre. An occupied bin holds (heading, speed, 1): heading as
//! `((h + π/2) mod 2π)/π − 1`, which is −0.5 eastbound and +0.5 westbound and wraps only for
//! southward motion that main-road traffic never has; speed as `v / speed_limit` (≤ 2, since
//! speed factors are at most 2). Two tracks in one bin: the one nearer the junction wins.

use super::spec::{EGO_FEATURES, GRID_CHANNELS};
use crate::sensing::Track;
use std::f64::consts::{FRAC_PI_2, PI, TAU};

/// A heading (radians, 0 = east, counter-clockwise) mapped to [-1, 1), north = 0.
pub fn normalised_heading(h: f64) -> f32 {
    (((h + FRAC_PI_2).rem_euclid(TAU)) / PI - 1.0) as f32
}

/// What the ego vector is made of.
#[derive(Debug, Clone, Copy)]
pub struct EgoFeatures {
    /// Ego speed, m/s.
    pub speed: f64,
    /// The speed the ego holds once through the turn, m/s (normalises `speed`).
    pub target_speed: f64,
    /// How far the ego is from its stop line (0) to clear of the junction (1).
    pub progress: f64,
    /// Share of the trial's decision steps still left, 1 at the start.
    pub steps_left: f64,
    /// The ego has gone: it no longer waits at the stop line.
    pub committed: bool,
}

/// The grid's geometry.
#[derive(Debug, Clone, Copy)]
pub struct Grid {
    /// Main-road lanes, one grid row each.
    pub lanes: usize,
    /// Bins per row.
    pub bins: usize,
    /// Reach either way along the main road, m.
    pub range: f64,
    /// Speed limit, m/s (normalises the speed channel).
    pub speed_limit: f64,
}

/// Writes one agent's observation into `out` (length `lanes·bins·3 + 4`); `nearest` is scratch
/// of length `lanes·bins`. Allocates nothing.
pub fn encode(out: &mut [f32], nearest: &mut [f64], tracks: &[Track], g: &Grid, ego: &EgoFeatures) {
    let (bins, range, speed_limit) = (g.bins, g.range, g.speed_limit);
    let ch = GRID_CHANNELS.len();
    let grid_len = g.lanes * bins * ch;
    out[..grid_len].fill(0.0);
    nearest.fill(f64::INFINITY);
    let width = 2.0 * range / bins as f64;
    for t in tracks {
        let p = t.position();
        let b = ((p.x + range) / width).floor();
        if !(0.0..bins as f64).contains(&b) {
            continue;
        }
        let cell = t.lane.0 as usize * bins + b as usize;
        if p.x.abs() >= nearest[cell] {
            continue;
        }
        nearest[cell] = p.x.abs();
        let i = cell * ch;
        let v = t.velocity();
        out[i] = normalised_heading(t.heading());
        out[i + 1] = (v.norm() / speed_limit).min(2.0) as f32;
        out[i + 2] = 1.0;
    }
    let e = &mut out[grid_len..grid_len + EGO_FEATURES.len()];
    e[0] = (ego.speed / ego.target_speed).clamp(0.0, 1.0) as f32;
    e[1] = ego.progress.clamp(0.0, 1.0) as f32;
    e[2] = ego.steps_left.clamp(0.0, 1.0) as f32;
    e[3] = ego.committed as u8 as f32;
}
