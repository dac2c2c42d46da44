//! Safety costs, beside the reward (docs/environment.md, "Costs"): which terms fire in a world
//! step, from the world's truth and the shield's interventions, and what they cost under the
//! scenario's `[cost]` section. Like the reward, a decision step's cost is the sum over the world
//! steps it spans.

use crate::scenario::{CostSpec, CostTerm};
use crate::world::ego::EgoMotion;
use crate::world::World;

/// Per-term values, in [`CostTerm::ALL`] order.
pub(crate) type Terms = [f64; CostTerm::COUNT];

/// The terms that fired for one agent in one world step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Fired {
    pub(crate) collision: bool,
    pub(crate) near_miss: bool,
    pub(crate) intervention: bool,
}

impl Fired {
    fn get(&self, term: CostTerm) -> bool {
        match term {
            CostTerm::Collision => self.collision,
            CostTerm::NearMiss => self.near_miss,
            CostTerm::Intervention => self.intervention,
        }
    }
}

/// Whether agent `i` is in a near miss now: it has gone and is driving into or through its
/// conflict zones (`gap` is its trial gap: the lanes it still has to clear), closer than
/// `cost.near_miss_gap` to a traffic vehicle there.
pub(crate) fn near_miss(spec: &CostSpec, world: &World, i: usize, gap: f64) -> bool {
    matches!(world.egos[i].motion, EgoMotion::Driving { .. })
        && world.egos[i].s <= world.road.paths[i].clear_s
        && gap < spec.near_miss_gap
}

/// The cost of one world step in which `fired` fired, and each term's part of it (weighted; a
/// term of weight 0 never fires). Indicator costs: 1 if any term fired, else the weighted sum.
pub(crate) fn world_step(spec: &CostSpec, fired: Fired) -> (f64, Terms) {
    let mut terms = [0.0; CostTerm::COUNT];
    let mut any = false;
    for (k, term) in CostTerm::ALL.into_iter().enumerate() {
        let w = spec.weights.of(term);
        if w > 0.0 && fired.get(term) {
            terms[k] = w;
            any = true;
        }
    }
    let cost = if spec.indicator { any as u8 as f64 } else { terms.iter().sum() };
    (cost, terms)
}
