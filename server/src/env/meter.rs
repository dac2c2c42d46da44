//! The work an env does, metered as it runs against a budget: what bounds one server request
//! whatever its scenario (docs/protocol.md §9, `max_request_work`). Metering only reads the
//! world: it changes no trajectory, and it allocates nothing.

/// Work done, in units that each stand for a small, fixed amount of computing: one traffic
/// vehicle moved through one IDM sub-step, one ego moved, one vehicle a sensor scans or one
/// track it updates, one track (or other ego) the shield checks against one go profile, and
/// the precomputation of a rebuilt env (its road's free-flow profile and its go profiles).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Meter {
    pub(crate) used: u64,
    pub(crate) budget: u64,
}

impl Meter {
    /// No budget: what an env made outside the server runs under.
    pub(crate) const UNBOUNDED: Self = Self { used: 0, budget: u64::MAX };

    /// Adds `units`; false once the budget is spent.
    #[inline]
    pub(crate) fn add(&mut self, units: u64) -> bool {
        self.used = self.used.saturating_add(units);
        self.used <= self.budget
    }
}
