//! Arc-length-parameterised plane curves built from lines and circular arcs.
//!
//! Lanes and ego paths are [`Curve`]s: every query takes `s`, the distance travelled along the
//! curve from its start, so a vehicle's state is one number and its pose is derived on demand.

use std::f64::consts::PI;

/// A point or direction in the junction frame: x east, y north, metres.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Vec2 {
    /// East, m.
    pub x: f64,
    /// North, m.
    pub y: f64,
}

impl Vec2 {
    /// The vector (x, y).
    pub const fn new(x: f64, y: f64) -> Self {
        Self { x, y }
    }
    pub(crate) fn from_heading(heading: f64) -> Self {
        let (s, c) = heading.sin_cos();
        Self::new(c, s)
    }
    /// Dot product.
    pub fn dot(self, o: Self) -> f64 {
        self.x * o.x + self.y * o.y
    }
    /// z component of the cross product: positive when `o` is counter-clockwise of `self`.
    pub fn cross(self, o: Self) -> f64 {
        self.x * o.y - self.y * o.x
    }
    /// Euclidean length.
    pub fn norm(self) -> f64 {
        self.dot(self).sqrt()
    }
    /// The vector turned 90° counter-clockwise (to the left of a heading).
    pub fn left(self) -> Self {
        Self::new(-self.y, self.x)
    }
    /// The vector times `k`.
    pub fn scale(self, k: f64) -> Self {
        Self::new(self.x * k, self.y * k)
    }
}

impl std::ops::Add for Vec2 {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        Self::new(self.x + o.x, self.y + o.y)
    }
}

impl std::ops::Sub for Vec2 {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        Self::new(self.x - o.x, self.y - o.y)
    }
}

/// Position and heading (radians, counter-clockwise from +x) of a point on a curve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// The point, m.
    pub pos: Vec2,
    /// Direction of travel there, radians.
    pub heading: f64,
}

#[derive(Debug, Clone, PartialEq)]
enum Piece {
    Line {
        start: Vec2,
        dir: Vec2,
    },
    /// `sweep` is signed: positive turns left.
    Arc {
        centre: Vec2,
        radius: f64,
        start_angle: f64,
        sweep: f64,
    },
}

#[derive(Debug, Clone, PartialEq)]
struct Segment {
    piece: Piece,
    s0: f64,
    length: f64,
}

impl Segment {
    fn pose(&self, ds: f64) -> Pose {
        match self.piece {
            Piece::Line { start, dir } => Pose { pos: start + dir.scale(ds), heading: dir.y.atan2(dir.x) },
            Piece::Arc { centre, radius, start_angle, sweep } => {
                let turn = sweep.signum();
                let angle = start_angle + turn * ds / radius;
                Pose {
                    pos: centre + Vec2::from_heading(angle).scale(radius),
                    heading: angle + turn * PI / 2.0,
                }
            }
        }
    }

    /// Arc length (clamped to the segment) and signed lateral offset (left positive) of the
    /// point of this segment nearest to `p`.
    #[cfg(test)]
    fn project(&self, p: Vec2) -> (f64, f64) {
        match self.piece {
            Piece::Line { start, dir } => {
                let d = p - start;
                (d.dot(dir).clamp(0.0, self.length), dir.cross(d))
            }
            Piece::Arc { centre, radius, start_angle, sweep } => {
                let d = p - centre;
                let turn = sweep.signum();
                let mut rel = (d.y.atan2(d.x) - start_angle) * turn;
                rel = rel.rem_euclid(2.0 * PI);
                let span = sweep.abs();
                // Outside the swept angle: pick the nearer end.
                if rel > span {
                    rel = if rel - span < 2.0 * PI - rel { span } else { 0.0 };
                }
                // Left of travel is towards the centre for a left turn.
                (rel * radius, turn * (radius - d.norm()))
            }
        }
    }
}

/// A continuous chain of lines and arcs, queried by arc length.
#[derive(Debug, Clone, PartialEq)]
pub struct Curve {
    segments: Vec<Segment>,
    length: f64,
}

/// Builds a [`Curve`] piece by piece, each piece starting where the last one ended, tangent to it.
#[derive(Debug, Clone)]
pub(crate) struct CurveBuilder {
    segments: Vec<Segment>,
    at: Pose,
    length: f64,
}

impl CurveBuilder {
    pub(crate) fn start(at: Vec2, heading: f64) -> Self {
        Self { segments: Vec::new(), at: Pose { pos: at, heading }, length: 0.0 }
    }

    pub(crate) fn line(mut self, length: f64) -> Self {
        let dir = Vec2::from_heading(self.at.heading);
        self.push(Piece::Line { start: self.at.pos, dir }, length);
        self
    }

    /// A circular arc of `radius` turning by `sweep` radians (positive = left).
    pub(crate) fn arc(mut self, radius: f64, sweep: f64) -> Self {
        let turn = sweep.signum();
        let centre = self.at.pos + Vec2::from_heading(self.at.heading).left().scale(turn * radius);
        let start_angle = self.at.heading - turn * PI / 2.0;
        self.push(Piece::Arc { centre, radius, start_angle, sweep }, radius * sweep.abs());
        self
    }

    fn push(&mut self, piece: Piece, length: f64) {
        let seg = Segment { piece, s0: self.length, length };
        self.at = seg.pose(length);
        self.length += length;
        self.segments.push(seg);
    }

    pub(crate) fn build(self) -> Curve {
        assert!(!self.segments.is_empty(), "a curve needs at least one piece");
        Curve { segments: self.segments, length: self.length }
    }
}

impl Curve {
    /// Total arc length, m.
    pub fn length(&self) -> f64 {
        self.length
    }

    /// Pose at arc length `s`; beyond either end the curve continues along its end tangent, so
    /// a footprint that overhangs an end is still well defined.
    pub fn pose(&self, s: f64) -> Pose {
        if s <= 0.0 {
            let p = self.segments[0].pose(0.0);
            return Pose { pos: p.pos + Vec2::from_heading(p.heading).scale(s), heading: p.heading };
        }
        if s >= self.length {
            let last = self.segments.last().expect("non-empty");
            let p = last.pose(last.length);
            let over = s - self.length;
            return Pose { pos: p.pos + Vec2::from_heading(p.heading).scale(over), heading: p.heading };
        }
        // Few segments per curve: a linear scan beats a binary search.
        let seg = self.segments.iter().rev().find(|g| g.s0 <= s).expect("s > 0");
        seg.pose(s - seg.s0)
    }

    /// Arc length and signed lateral offset (left positive) of the nearest point to `p`.
    #[cfg(test)]
    pub(crate) fn project(&self, p: Vec2) -> (f64, f64) {
        let mut best = (0.0, f64::INFINITY);
        let mut best_dist = f64::INFINITY;
        for seg in &self.segments {
            let (ds, lat) = seg.project(p);
            let q = seg.pose(ds).pos;
            let dist = (p - q).norm();
            if dist < best_dist {
                best_dist = dist;
                best = (seg.s0 + ds, lat);
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn line_then_left_quarter_arc_lands_where_geometry_says() {
        let c = CurveBuilder::start(Vec2::new(1.75, -10.0), PI / 2.0)
            .line(6.5)
            .arc(5.25, PI / 2.0)
            .line(10.0)
            .build();
        assert!(close(c.length(), 6.5 + 5.25 * PI / 2.0 + 10.0));
        let end_of_arc = c.pose(6.5 + 5.25 * PI / 2.0);
        assert!(close(end_of_arc.pos.x, 1.75 - 5.25));
        assert!(close(end_of_arc.pos.y, -3.5 + 5.25));
        assert!(close(end_of_arc.heading, PI));
    }

    #[test]
    fn heading_is_continuous_and_steps_match_arc_length() {
        let c = CurveBuilder::start(Vec2::new(0.0, 0.0), 0.3)
            .line(3.0)
            .arc(4.0, -1.2)
            .arc(2.0, 0.7)
            .line(2.0)
            .build();
        let n = 10_000;
        let ds = c.length() / n as f64;
        let mut prev = c.pose(0.0);
        for i in 1..=n {
            let p = c.pose(i as f64 * ds);
            let dh = (p.heading - prev.heading + PI).rem_euclid(2.0 * PI) - PI;
            assert!(dh.abs() <= ds / 2.0 + 1e-9, "heading jump {dh} at step {i}");
            let chord = (p.pos - prev.pos).norm();
            assert!(chord <= ds + 1e-9 && chord >= ds * 0.999, "chord {chord} vs {ds}");
            prev = p;
        }
    }

    #[test]
    fn projection_inverts_pose_on_lines_and_arcs() {
        let c = CurveBuilder::start(Vec2::new(-5.0, 2.0), 1.0).line(4.0).arc(6.0, 1.4).line(3.0).build();
        for i in 0..=40 {
            let s = c.length() * i as f64 / 40.0;
            let p = c.pose(s);
            let off = Vec2::from_heading(p.heading).left().scale(0.4);
            let (s2, lat) = c.project(p.pos + off);
            assert!((s2 - s).abs() < 1e-6, "s {s} projected to {s2}");
            assert!((lat - 0.4).abs() < 1e-6, "lateral {lat}");
        }
    }

    #[test]
    fn pose_extrapolates_along_end_tangents() {
        let c = CurveBuilder::start(Vec2::new(0.0, 0.0), 0.0).line(10.0).build();
        assert!(close(c.pose(-2.0).pos.x, -2.0));
        assert!(close(c.pose(12.0).pos.x, 12.0));
    }
}
