//! What the phantom beyond the sensing range covers: the share of drivers whose speed factor
//! is at most `shield.unseen_speed_factor` (docs/safety.md §8.1, "Speeders").
//!
//! The shield puts a phantom vehicle just outside the sensing range at the speed limit ×
//! `shield.unseen_speed_factor`; a driver faster than that can arrive from beyond the range
//! sooner than the phantom and is not covered by the guarantee. A driver's factor is drawn
//! from `traffic.speed_factor` (normal, clipped to `[min, max]`), or with probability
//! `traffic.speeders.share` uniformly from `[traffic.speeders.min, traffic.speeders.max]`
//! (`world::drivers`); the cover is the mixture's distribution function at the phantom's factor.

use super::Scenario;
use serde::Serialize;

/// The share of the speed-factor distribution the phantom covers, and its two parts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SpeedCover {
    /// The phantom's factor, `shield.unseen_speed_factor` (0: no phantom, nothing covered).
    pub unseen_speed_factor: f64,
    /// P(a driver's speed factor ≤ the phantom's): 0.9 means that 10 % of drivers may arrive
    /// from beyond the sensing range faster than the phantom, outside the guarantee.
    pub unseen_speed_cover: f64,
    /// The same share among the normal drivers (`traffic.speed_factor`).
    pub drivers_cover: f64,
    /// The share of speeders, `traffic.speeders.share`.
    pub speeders_share: f64,
    /// The same share among the speeders (`traffic.speeders`; 1 where there are none).
    pub speeders_cover: f64,
}

impl SpeedCover {
    /// The cover of `sc`'s driver distribution by its phantom.
    pub fn of(sc: &Scenario) -> Self {
        let u = sc.shield.unseen_speed_factor;
        let f = &sc.traffic.speed_factor;
        let sp = &sc.traffic.speeders;
        // The phantom off: it covers nobody (the range's edge is not watched at all).
        let on = u > 0.0;
        // Clipping to [min, max] moves the tails onto the clips: below `max` the distribution
        // function is the normal's, from `max` on it is 1.
        let drivers_cover = if !on {
            0.0
        } else if u >= f.max {
            1.0
        } else if u < f.min {
            0.0
        } else if f.dev > 0.0 {
            normal_cdf((u - f.mean) / f.dev)
        } else if f.mean <= u {
            1.0
        } else {
            0.0
        };
        let speeders_share = sp.share.clamp(0.0, 1.0);
        let speeders_cover = if speeders_share <= 0.0 {
            1.0
        } else if !on {
            0.0
        } else if sp.max > sp.min {
            ((u - sp.min) / (sp.max - sp.min)).clamp(0.0, 1.0)
        } else if sp.min <= u {
            1.0
        } else {
            0.0
        };
        let cover = (1.0 - speeders_share) * drivers_cover + speeders_share * speeders_cover;
        Self {
            unseen_speed_factor: u,
            unseen_speed_cover: cover,
            drivers_cover,
            speeders_share,
            speeders_cover,
        }
    }

    /// One readable line: the cover and which drivers it leaves out.
    pub fn text(&self) -> String {
        let mut s = format!(
            "unseen speed cover: {:.6} of drivers' speed factors are at most shield.unseen_speed_factor = {} \
             (normal drivers {:.6}",
            self.unseen_speed_cover, self.unseen_speed_factor, self.drivers_cover
        );
        if self.speeders_share > 0.0 {
            s += &format!("; speeders, {} of drivers, {:.6}", self.speeders_share, self.speeders_cover);
        }
        s += &format!(
            "); {:.2e} may arrive from beyond the sensing range faster than the phantom",
            1.0 - self.unseen_speed_cover
        );
        s
    }
}

/// The standard normal distribution function Φ(z), from erfc (fractional error below
/// 1.2·10⁻⁷ everywhere: Numerical Recipes' Chebyshev fit).
fn normal_cdf(z: f64) -> f64 {
    if z.is_nan() {
        return f64::NAN;
    }
    0.5 * erfc(-z / std::f64::consts::SQRT_2)
}

fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let r = t * poly.exp();
    if x >= 0.0 {
        r
    } else {
        2.0 - r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenario() -> Scenario {
        Scenario::load("t-junction-left").unwrap()
    }

    #[test]
    fn normal_cdf_matches_known_values() {
        for (z, p) in [(0.0, 0.5), (1.0, 0.841_344_746), (-1.96, 0.024_997_895), (4.0, 0.999_968_329)] {
            assert!((normal_cdf(z) - p).abs() < 2e-7, "Φ({z}) = {} against {p}", normal_cdf(z));
        }
    }

    #[test]
    fn default_scenario_covers_all_but_the_normal_tail_above_1_4() {
        // normal(1, 0.1) clipped to [0.2, 2]: 1.4 is 4 σ up, Φ(4) = 0.99996833.
        let c = SpeedCover::of(&scenario());
        assert_eq!(c.unseen_speed_factor, 1.4);
        assert!((c.drivers_cover - 0.999_968_33).abs() < 1e-6, "{c:?}");
        assert_eq!(c.speeders_cover, 1.0);
        assert_eq!(c.unseen_speed_cover, c.drivers_cover);
    }

    #[test]
    fn speeders_half_uncovered_at_their_midpoint() {
        // 10 % speeders uniform in [1.5, 2.0], phantom at 1.75: half of them uncovered.
        let mut sc = scenario();
        sc.traffic.speeders.share = 0.1;
        sc.traffic.speeders.min = 1.5;
        sc.traffic.speeders.max = 2.0;
        sc.shield.unseen_speed_factor = 1.75;
        let c = SpeedCover::of(&sc);
        assert!((c.speeders_cover - 0.5).abs() < 1e-12, "{c:?}");
        // The normal drivers at 7.5 σ: covered to within 1e-12.
        assert!(c.drivers_cover > 1.0 - 1e-9, "{c:?}");
        assert!((c.unseen_speed_cover - 0.95).abs() < 1e-9, "{c:?}");
        // The fix: the phantom as fast as the fastest speeder covers every speeder; at the
        // normal drivers' clip (2.0) it covers everyone.
        sc.shield.unseen_speed_factor = 2.0;
        let c = SpeedCover::of(&sc);
        assert_eq!((c.speeders_cover, c.drivers_cover, c.unseen_speed_cover), (1.0, 1.0, 1.0));
        // Below every speeder: the speeders' whole share is out.
        sc.shield.unseen_speed_factor = 1.4;
        let c = SpeedCover::of(&sc);
        assert_eq!(c.speeders_cover, 0.0);
        assert!((c.unseen_speed_cover - 0.9 * 0.999_968_33).abs() < 1e-6, "{c:?}");
    }

    #[test]
    fn no_phantom_covers_nobody_and_a_fixed_speed_is_a_step() {
        let mut sc = scenario();
        sc.shield.unseen_speed_factor = 0.0;
        assert_eq!(SpeedCover::of(&sc).unseen_speed_cover, 0.0);
        sc.shield.unseen_speed_factor = 1.0;
        sc.traffic.speed_factor.dev = 0.0;
        assert_eq!(SpeedCover::of(&sc).drivers_cover, 1.0);
        sc.shield.unseen_speed_factor = 0.99;
        assert_eq!(SpeedCover::of(&sc).drivers_cover, 0.0);
    }

    #[test]
    fn check_warns_of_speeders_faster_than_the_phantom_naming_both_keys() {
        let mut sc = scenario();
        assert!(sc.warnings().is_empty(), "the default scenario: {:?}", sc.warnings());
        sc.traffic.speeders.share = 0.1;
        sc.validate().unwrap(); // a warning, not an error: the stress grid runs this point
        let w = sc.warnings();
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(
            w[0].contains("traffic.speeders.max = 2") && w[0].contains("shield.unseen_speed_factor = 1.4")
        );
        assert!(w[0].contains("100.0 % of the speeders"), "{}", w[0]);
        sc.shield.unseen_speed_factor = 1.75;
        assert!(sc.warnings()[0].contains("50.0 % of the speeders"), "{:?}", sc.warnings());
        // The fix: the phantom at the speeders' max.
        sc.shield.unseen_speed_factor = 2.0;
        assert!(sc.warnings().is_empty(), "{:?}", sc.warnings());
        // No shield, no guarantee to warn about.
        sc.shield.unseen_speed_factor = 1.4;
        sc.shield.mode = crate::scenario::ShieldMode::Off;
        assert!(sc.warnings().is_empty());
    }
}
