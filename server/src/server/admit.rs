//! Admission of scenarios: sizes a scenario may have on this server, checked from the scenario
//! alone before anything is built (`make`, `reset` with options; docs/protocol.md §9,
//! "Admission"). Each limit is a `junction serve` flag; the defaults admit every built-in
//! scenario with room.

use crate::env::size::EnvSize;
use crate::scenario::Scenario;

/// The server's admission limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Admission {
    /// Most `road.arm_length × sensing.range`, m² (every sensor scans the whole road each
    /// step; the built-ins: 250 × 200 = 50,000).
    pub max_road_sensing: f64,
    /// Most `observation.bins` (26 in the built-ins).
    pub max_bins: u32,
    /// Most egos (agents) of one scenario (2 in the built-ins).
    pub max_egos: u32,
    /// Most go-profile steps: egos × go profiles × `shield.horizon_steps` (450 to 900 in the
    /// built-ins).
    pub max_plan_steps: u64,
    /// Least `time.dt`, s (0.2 in the built-ins).
    pub min_dt: f64,
    /// Most IDM sub-steps per world step, `time.dt / traffic.idm.stepping` (1 in the
    /// built-ins).
    pub max_idm_sub_steps: u64,
    /// Most world steps of `time.warmup` (300 in the built-ins; the default, 3600 s at dt 0.01,
    /// is what validation admits: the warm-up's work is metered, `max_request_work`).
    pub max_warmup_steps: u64,
    /// Most bytes of one env, and of what a handle's envs share (tens of kB each in the
    /// built-ins).
    pub max_env_bytes: u64,
    /// Most bytes of one step reply's blocks (a 4096-env `t-junction-left` reply: about 2.7 MB).
    pub max_reply_bytes: u64,
}

impl Default for Admission {
    fn default() -> Self {
        Self {
            max_road_sensing: 2_000_000.0,
            max_bins: 256,
            max_egos: 4,
            max_plan_steps: 10_000,
            min_dt: 0.01,
            max_idm_sub_steps: 20,
            max_warmup_steps: 360_000,
            max_env_bytes: 16 << 20,
            max_reply_bytes: 256 << 20,
        }
    }
}

impl Admission {
    /// Whether a handle of `envs` envs of `sc` is admitted; the refusal names the scenario
    /// field, its value and the flag that bounds it.
    pub fn admit(&self, sc: &Scenario, envs: u64) -> Result<(), String> {
        let size = EnvSize::of(sc);
        let road_sensing = sc.road.arm_length * sc.sensing.range;
        let refuse = |what: String, flag: &str| Err(format!("{what}: above this server's --{flag}"));
        if road_sensing > self.max_road_sensing {
            return refuse(
                format!(
                    "road.arm_length × sensing.range = {} × {} = {road_sensing} m² exceeds {}",
                    sc.road.arm_length, sc.sensing.range, self.max_road_sensing
                ),
                "max-road-sensing",
            );
        }
        if sc.observation.bins > self.max_bins {
            return refuse(
                format!("observation.bins = {} exceeds {}", sc.observation.bins, self.max_bins),
                "max-bins",
            );
        }
        if size.agents > self.max_egos as u64 {
            return refuse(format!("{} egos exceed {}", size.agents, self.max_egos), "max-egos");
        }
        if size.plan_steps > self.max_plan_steps {
            return refuse(
                format!(
                    "egos × go profiles × shield.horizon_steps = {} go-profile steps exceed {}",
                    size.plan_steps, self.max_plan_steps
                ),
                "max-plan-steps",
            );
        }
        if sc.time.dt < self.min_dt {
            return refuse(format!("time.dt = {} is below {}", sc.time.dt, self.min_dt), "min-dt");
        }
        if size.idm_sub_steps > self.max_idm_sub_steps {
            return refuse(
                format!(
                    "time.dt / traffic.idm.stepping = {} / {} = {} IDM sub-steps per step exceed {}",
                    sc.time.dt, sc.traffic.idm.stepping, size.idm_sub_steps, self.max_idm_sub_steps
                ),
                "max-idm-sub-steps",
            );
        }
        if size.warmup_steps > self.max_warmup_steps {
            return refuse(
                format!(
                    "time.warmup / time.dt = {} / {} = {} world steps exceed {}",
                    sc.time.warmup, sc.time.dt, size.warmup_steps, self.max_warmup_steps
                ),
                "max-warmup-steps",
            );
        }
        for (what, bytes) in
            [("an env", size.env_bytes), ("the envs' shared road and plans", size.shared_bytes)]
        {
            if bytes > self.max_env_bytes {
                return refuse(
                    format!("{what} would take {bytes} bytes, more than {}", self.max_env_bytes),
                    "max-env-bytes",
                );
            }
        }
        let reply = size.reply_bytes.saturating_mul(envs);
        if reply > self.max_reply_bytes {
            return refuse(
                format!(
                    "a step reply of {envs} envs would be {reply} bytes ({} per env: agents × \
                     (obs_len × 4 + n_actions + 7)), more than {}",
                    size.reply_bytes, self.max_reply_bytes
                ),
                "max-reply-bytes",
            );
        }
        Ok(())
    }
}
