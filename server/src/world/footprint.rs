//! Vehicles as oriented rectangles: overlap (collision) and the gap between footprints.

use super::geometry::{Pose, Vec2};

/// An oriented rectangle: centre, unit heading, half length along it, half width across it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Footprint {
    pub centre: Vec2,
    pub axis: Vec2,
    pub half_length: f64,
    pub half_width: f64,
}

impl Footprint {
    /// The footprint of a vehicle whose *centre* pose is `pose`.
    pub(crate) fn new(pose: Pose, length: f64, width: f64) -> Self {
        Self {
            centre: pose.pos,
            axis: Vec2::from_heading(pose.heading),
            half_length: length / 2.0,
            half_width: width / 2.0,
        }
    }

    /// The same rectangle grown by `margin` on every side.
    pub(crate) fn inflated(self, margin: f64) -> Self {
        Self { half_length: self.half_length + margin, half_width: self.half_width + margin, ..self }
    }

    /// Radius of the circle around the centre that contains the rectangle.
    pub(crate) fn bounding_radius(&self) -> f64 {
        self.half_length.hypot(self.half_width)
    }

    pub(crate) fn corners(&self) -> [Vec2; 4] {
        let l = self.axis.scale(self.half_length);
        let w = self.axis.left().scale(self.half_width);
        let c = self.centre;
        [c + l + w, c - l + w, c - l - w, c + l - w]
    }

    /// Half the extent of the rectangle's projection on unit direction `n`.
    fn half_extent(&self, n: Vec2) -> f64 {
        self.half_length * self.axis.dot(n).abs() + self.half_width * self.axis.left().dot(n).abs()
    }

    /// Separating-axis test; touching counts as overlap.
    pub(crate) fn overlaps(&self, other: &Footprint) -> bool {
        let d = other.centre - self.centre;
        [self.axis, self.axis.left(), other.axis, other.axis.left()]
            .into_iter()
            .all(|n| d.dot(n).abs() <= self.half_extent(n) + other.half_extent(n))
    }

    /// Euclidean distance between the two rectangles, 0 when they touch or overlap.
    pub fn gap(&self, other: &Footprint) -> f64 {
        if self.overlaps(other) {
            return 0.0;
        }
        // Disjoint convex polygons: the nearest points lie on their boundaries, so the distance
        // is the smallest distance from a corner of one to an edge of the other.
        let a = self.corners();
        let b = other.corners();
        let mut best = f64::INFINITY;
        for i in 0..4 {
            let (a0, a1) = (a[i], a[(i + 1) % 4]);
            let (b0, b1) = (b[i], b[(i + 1) % 4]);
            for j in 0..4 {
                best = best.min(point_segment(b[j], a0, a1));
                best = best.min(point_segment(a[j], b0, b1));
            }
        }
        best
    }

    /// [`Footprint::gap`] capped at `cap`, skipping the exact test when the bounding circles
    /// already prove the gap is at least `cap`.
    pub(crate) fn gap_capped(&self, other: &Footprint, cap: f64) -> f64 {
        let centres = (other.centre - self.centre).norm();
        if centres - self.bounding_radius() - other.bounding_radius() >= cap {
            return cap;
        }
        self.gap(other).min(cap)
    }
}

fn point_segment(p: Vec2, a: Vec2, b: Vec2) -> f64 {
    let ab = b - a;
    let t = ((p - a).dot(ab) / ab.dot(ab)).clamp(0.0, 1.0);
    (p - (a + ab.scale(t))).norm()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn car(x: f64, y: f64, heading: f64) -> Footprint {
        Footprint::new(Pose { pos: Vec2::new(x, y), heading }, 5.0, 1.8)
    }

    #[test]
    fn in_line_gap_is_bumper_to_bumper() {
        let a = car(0.0, 0.0, 0.0);
        let b = car(8.0, 0.0, 0.0);
        assert!((a.gap(&b) - 3.0).abs() < 1e-12);
        assert!(!a.overlaps(&b));
    }

    #[test]
    fn crossing_cars_overlap_and_touching_counts() {
        assert!(car(0.0, 0.0, 0.0).overlaps(&car(2.0, 0.5, PI / 2.0)));
        let touching = car(5.0, 0.0, 0.0);
        assert!(car(0.0, 0.0, 0.0).overlaps(&touching));
        assert_eq!(car(0.0, 0.0, 0.0).gap(&touching), 0.0);
    }

    #[test]
    fn rotated_corner_gap_matches_hand_computation() {
        // A car turned 45° whose nearest corner points at the other car's side.
        let a = car(0.0, 0.0, 0.0);
        let b = car(0.0, 0.9 + 3.0 + 2.5f64.hypot(0.9), PI / 2.0);
        let g = a.gap(&b);
        assert!((g - 3.0 - (2.5f64.hypot(0.9) - 2.5)).abs() < 1e-9, "gap {g}");
        let c = Footprint::new(Pose { pos: Vec2::new(0.0, 6.0), heading: PI / 4.0 }, 2.0, 2.0);
        let corner = 2f64.sqrt();
        assert!((a.gap(&c) - (6.0 - corner - 0.9)).abs() < 1e-9);
    }

    #[test]
    fn capped_gap_agrees_with_exact_gap() {
        let a = car(0.0, 0.0, 0.3);
        for i in 0..200 {
            let b = car(i as f64 * 0.7 - 60.0, (i % 7) as f64 - 3.0, i as f64 * 0.1);
            assert_eq!(a.gap_capped(&b, 50.0), a.gap(&b).min(50.0));
        }
    }
}
