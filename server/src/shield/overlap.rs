//! The shield's overlap test, reduced to one dimension where that is exact.
//!
//! Traffic is predicted along its (straight) lane, so a traffic region is a lane-aligned
//! rectangle spanning the lane's whole lateral band. An ego footprint overlaps such a rectangle
//! exactly when the part of the footprint inside the band overlaps it along the lane. That part's
//! along-lane extent depends only on the ego's plan, so it is computed once per plan; per step
//! the test is two comparisons.

use crate::world::footprint::Footprint;
use crate::world::road::Lane;

/// Along-lane extent `[lo, hi]` of the part of `fp` whose lateral offset from the lane centre
/// line is within `±half_band`, or `None` if no part is.
pub(crate) fn clipped_span(lane: &Lane, fp: &Footprint, half_band: f64) -> Option<(f64, f64)> {
    let left = lane.dir.left();
    let mut poly = [(0.0f64, 0.0f64); 8];
    let mut n = 0;
    for c in fp.corners() {
        let d = c - lane.start;
        poly[n] = (d.dot(lane.dir), d.dot(left));
        n += 1;
    }
    let (poly, n) = clip(&poly[..n], |(_, l)| half_band - l);
    let (poly, n) = clip(&poly[..n], |(_, l)| l + half_band);
    if n == 0 {
        return None;
    }
    let lo = poly[..n].iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
    let hi = poly[..n].iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
    Some((lo, hi))
}

/// Sutherland–Hodgman: keeps the part of a convex polygon where `inside(p) >= 0`.
fn clip(poly: &[(f64, f64)], inside: impl Fn((f64, f64)) -> f64) -> ([(f64, f64); 8], usize) {
    let mut out = [(0.0, 0.0); 8];
    let mut n = 0;
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
        let (da, db) = (inside(a), inside(b));
        if da >= 0.0 {
            out[n] = a;
            n += 1;
        }
        if (da >= 0.0) != (db >= 0.0) {
            let t = da / (da - db);
            out[n] = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
            n += 1;
        }
    }
    (out, n)
}

/// Whether a traffic region `[front − length − margin, front + margin]` meets `[lo, hi]`.
#[inline]
pub(crate) fn spans_meet(front: f64, length: f64, margin: f64, lo: f64, hi: f64) -> bool {
    front + margin >= lo && front - length - margin <= hi
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::geometry::{Pose, Vec2};
    use crate::world::road::Road;

    fn lane() -> Lane {
        let sc = crate::scenario::Scenario::load("t-junction-left").unwrap();
        Road::build(&sc).lanes[0].clone()
    }

    /// The 1-D test agrees with the 2-D rectangle test on many random placements.
    #[test]
    fn one_dimensional_test_equals_rectangle_overlap() {
        let lane = lane();
        let half_band = 0.9 + 0.3;
        let mut disagreements = 0;
        for i in 0..20_000u64 {
            let u = |k: u64| crate::world::rng::unit_hash(1, k, i, 0);
            let ego = Footprint::new(
                Pose { pos: Vec2::new(u(1) * 16.0 - 8.0, u(2) * 10.0 - 7.0), heading: u(3) * 6.3 },
                5.0 + u(4),
                1.8 + u(5),
            );
            let front = lane.centre_s + u(6) * 20.0 - 10.0;
            let (length, margin) = (5.0, u(7) * 3.0);
            // The traffic region as a rectangle on the lane.
            let mid = front - length / 2.0;
            let region = Footprint {
                centre: lane.start + lane.dir.scale(mid),
                axis: lane.dir,
                half_length: length / 2.0 + margin,
                half_width: half_band,
            };
            let exact = region.overlaps(&ego);
            let fast = clipped_span(&lane, &ego, half_band)
                .is_some_and(|(lo, hi)| spans_meet(front, length, margin, lo, hi));
            disagreements += (exact != fast) as u32;
        }
        assert_eq!(disagreements, 0);
    }
}
