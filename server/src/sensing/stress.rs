//! The sensing stage's stress knobs (docs/scenarios.md, `[sensing]`): static occluders, missed
//! detections, clutter (false detections) and latency.
//!
//! Every draw is counter-based, keyed by (episode seed, ego, vehicle or clutter index, step),
//! never a draw of a named stream: a knob at its default draws nothing, so the default
//! scenario's detections and tracks stay bit-identical, and one knob does not move another's
//! draws.

use crate::scenario::Scenario;
use crate::world::geometry::Vec2;
use crate::world::rng::UnitHash;
use crate::world::road::{Lane, LaneId};
use crate::world::traffic::VehicleId;
use nalgebra::Vector2;

/// Most false detections in one step, whatever `sensing.clutter` asks for (the Poisson draw is
/// cut here; at the largest allowed rate, 10, the cut loses under 10⁻¹⁴ of the mass).
pub const MAX_CLUTTER: u32 = 64;

/// Vehicle ids of false detections: `CLUTTER_ID + k` for the step's k-th. Far above any real
/// vehicle's id (ids count the vehicles of one episode), so they sort after a lane's vehicles.
pub const CLUTTER_ID: u32 = u32::MAX - MAX_CLUTTER;

/// Salts of the draws (see [`UnitHash`]); each ego's sensor adds its own offset.
const DETECT_SALT: u64 = 0xde7_0000;
const CLUTTER_SALT: u64 = 0xc1a7_0000;

/// One detection as the tracker receives it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Detection {
    pub(crate) lane: LaneId,
    pub(crate) vehicle: VehicleId,
    /// Measured position of the centre, m.
    pub(crate) z: Vector2<f64>,
}

impl Detection {
    /// A false detection (clutter): it never continues a track.
    pub(crate) fn is_clutter(&self) -> bool {
        self.vehicle.0 >= CLUTTER_ID
    }
}

/// The stress knobs of one ego's sensor in one episode (cheap to make: two hash seeds).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Stress {
    p_detect: f64,
    clutter: f64,
    detect: UnitHash,
    false_alarms: UnitHash,
    /// Whether `sensing.occluders` is not empty.
    pub(crate) occluded: bool,
}

impl Stress {
    pub(crate) fn new(sc: &Scenario, seed: u64, ego: u16) -> Self {
        let s = &sc.sensing;
        let off = ego as u64 * 0x100;
        Self {
            p_detect: s.p_detect,
            clutter: s.clutter,
            detect: UnitHash::new(seed, DETECT_SALT + off),
            false_alarms: UnitHash::new(seed, CLUTTER_SALT + off),
            occluded: !s.occluders.is_empty(),
        }
    }

    /// Whether a vehicle in range and in sight is detected at `step` (`sensing.p_detect`).
    #[inline]
    pub(crate) fn detects(&self, vehicle: VehicleId, step: u64) -> bool {
        self.p_detect >= 1.0 || self.detect.at(vehicle.0 as u64, step) < self.p_detect
    }

    /// How many false detections `step` has: Poisson(`sensing.clutter`) by inversion of one
    /// uniform, cut at [`MAX_CLUTTER`].
    pub(crate) fn clutter_count(&self, step: u64) -> u32 {
        if self.clutter <= 0.0 {
            return 0;
        }
        let u = self.false_alarms.at(u64::MAX, step);
        let mut p = (-self.clutter).exp();
        let mut cdf = p;
        let mut k = 0;
        while u >= cdf && k < MAX_CLUTTER {
            k += 1;
            p *= self.clutter / k as f64;
            cdf += p;
        }
        k
    }

    /// The k-th false detection of `step`: a lane (of `lanes`) and a position along it, a
    /// uniform fraction of the sensed stretch `[centre − range, centre + range]`.
    pub(crate) fn clutter_at(&self, k: u32, step: u64, lanes: usize) -> (usize, f64) {
        let lane = (self.false_alarms.at(2 * k as u64, step) * lanes as f64) as usize;
        (lane.min(lanes.saturating_sub(1)), self.false_alarms.at(2 * k as u64 + 1, step))
    }
}

/// Whether the segment from `eye` to `target` passes through one of the polygons (it crosses an
/// edge, or `target` lies inside). A target exactly on an edge counts as hidden.
pub(crate) fn hidden(eye: Vec2, target: Vec2, occluders: &[Vec<[f64; 2]>]) -> bool {
    occluders.iter().any(|poly| {
        let n = poly.len();
        let mut inside = false;
        for i in 0..n {
            let a = Vec2::new(poly[i][0], poly[i][1]);
            let b = Vec2::new(poly[(i + 1) % n][0], poly[(i + 1) % n][1]);
            if segments_cross(eye, target, a, b) {
                return true;
            }
            // Even-odd rule for the target.
            if (a.y > target.y) != (b.y > target.y) {
                let x = a.x + (target.y - a.y) / (b.y - a.y) * (b.x - a.x);
                if target.x < x {
                    inside = !inside;
                }
            }
        }
        inside
    })
}

/// Spacing of the samples [`hidden_runs`] tests along a lane, m.
pub(crate) const HIDDEN_SAMPLE: f64 = 0.25;

/// The stretches of `lane` within `range` of the junction where a vehicle's centre would be
/// hidden from `eye` by `occluders` (as [`hidden`] judges a detection), as `(from, to)` arc
/// lengths of the centre along the lane, in order. Found by testing centres every
/// [`HIDDEN_SAMPLE`] m and widening each hidden run by one sample on each side, so every
/// hidden centre within the range lies in a run unless its shadow is narrower than a sample
/// (a building's corner casts a shadow metres wide). Computed once per scenario and ego (a
/// waiting ego's eye stands still), so it may allocate.
pub(crate) fn hidden_runs(
    lane: &Lane,
    eye: Vec2,
    range: f64,
    occluders: &[Vec<[f64; 2]>],
) -> Vec<(f64, f64)> {
    let (lo, hi) = (lane.centre_s - range, lane.centre_s + range);
    let n = ((hi - lo) / HIDDEN_SAMPLE).ceil() as usize;
    let at = |k: usize| (lo + k as f64 * HIDDEN_SAMPLE).min(hi);
    let mut runs: Vec<(f64, f64)> = Vec::new();
    for k in 0..=n {
        let c = at(k);
        if !hidden(eye, lane.start + lane.dir.scale(c), occluders) {
            continue;
        }
        let (from, to) = ((c - HIDDEN_SAMPLE).max(lo), (c + HIDDEN_SAMPLE).min(hi));
        match runs.last_mut() {
            Some(r) if r.1 >= from => r.1 = to,
            _ => runs.push((from, to)),
        }
    }
    runs
}

/// Whether segments pq and ab share a point (touching counts).
fn segments_cross(p: Vec2, q: Vec2, a: Vec2, b: Vec2) -> bool {
    let orient = |o: Vec2, u: Vec2, v: Vec2| (u - o).cross(v - o);
    let (d1, d2) = (orient(a, b, p), orient(a, b, q));
    let (d3, d4) = (orient(p, q, a), orient(p, q, b));
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    let on = |o: Vec2, u: Vec2, v: Vec2, d: f64| {
        d == 0.0 && v.x >= o.x.min(u.x) && v.x <= o.x.max(u.x) && v.y >= o.y.min(u.y) && v.y <= o.y.max(u.y)
    };
    on(a, b, p, d1) || on(a, b, q, d2) || on(p, q, a, d3) || on(p, q, b, d4)
}

/// The last `sensing.latency` steps of detections, oldest delivered first: a ring of frames,
/// each with room for a step's detections (allocated once, when the sensor is made).
#[derive(Debug, Clone)]
pub(crate) struct DelayLine {
    frames: Vec<Vec<Detection>>,
    /// The frame written next (and, once full, the oldest).
    head: usize,
    /// Frames written since the reset, up to the ring's length.
    filled: usize,
}

impl DelayLine {
    /// A ring of `steps` (≥ 1) frames of room `per_frame` each.
    pub(crate) fn new(steps: usize, per_frame: usize) -> Self {
        Self { frames: (0..steps).map(|_| Vec::with_capacity(per_frame)).collect(), head: 0, filled: 0 }
    }

    pub(crate) fn reset(&mut self) {
        self.frames.iter_mut().for_each(Vec::clear);
        self.head = 0;
        self.filled = 0;
    }

    /// Whether the frame at the head is `latency` steps old (the ring has been filled).
    pub(crate) fn full(&self) -> bool {
        self.filled == self.frames.len()
    }

    /// The oldest frame: the detections of `latency` steps ago, once [`DelayLine::full`].
    pub(crate) fn oldest(&self) -> &[Detection] {
        &self.frames[self.head]
    }

    /// Replaces the oldest frame with this step's detections and moves the head on.
    pub(crate) fn push(&mut self, now: impl Iterator<Item = Detection>) {
        let f = &mut self.frames[self.head];
        f.clear();
        f.extend(now);
        self.head = (self.head + 1) % self.frames.len();
        self.filled = (self.filled + 1).min(self.frames.len());
    }
}
