//! Ego kinematics: wait at the stop line, or drive the path at a chosen acceleration up to the
//! target speed and hold it (a go commits).

/// Where an ego is in its trial.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EgoMotion {
    /// Stopped at the stop line.
    Waiting,
    /// Committed: accelerating at `accel` until `target_speed`, then holding it.
    Driving {
        /// The go profile's acceleration, m/s².
        accel: f64,
    },
}

/// An ego vehicle's state along its path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ego {
    /// Front-bumper arc length along its path.
    pub s: f64,
    /// Speed along its path, m/s.
    pub speed: f64,
    /// Waiting at the stop line or driving a go profile.
    pub motion: EgoMotion,
    /// The speed it holds once reached, m/s.
    pub target_speed: f64,
}

impl Ego {
    pub(crate) fn waiting(stop_s: f64, target_speed: f64) -> Self {
        Self { s: stop_s, speed: 0.0, motion: EgoMotion::Waiting, target_speed }
    }

    /// Starts a go at `accel` (m/s²); an ego already driving keeps its profile.
    pub fn commit(&mut self, accel: f64) {
        if self.motion == EgoMotion::Waiting {
            self.motion = EgoMotion::Driving { accel };
        }
    }

    /// The same update as traffic (semi-implicit Euler): new speed first, then position.
    pub(crate) fn step(&mut self, dt: f64) {
        if let EgoMotion::Driving { accel } = self.motion {
            self.speed = (self.speed + accel * dt).min(self.target_speed);
            self.s += self.speed * dt;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn waiting_ego_does_not_move_and_go_reaches_then_holds_target() {
        let mut e = Ego::waiting(19.0, 8.0);
        e.step(0.2);
        assert_eq!((e.s, e.speed), (19.0, 0.0));
        e.commit(1.5);
        let mut prev = e.s;
        for k in 1..=200 {
            e.step(0.2);
            let expect = (1.5 * 0.2 * k as f64).min(8.0);
            assert!((e.speed - expect).abs() < 1e-9);
            assert!((e.s - prev - e.speed * 0.2).abs() < 1e-12);
            prev = e.s;
        }
        // A second go does not change the committed profile.
        e.commit(0.5);
        assert_eq!(e.motion, EgoMotion::Driving { accel: 1.5 });
    }
}
