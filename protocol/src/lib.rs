//! The junction wire protocol (normative text: `docs/protocol.md`).
//!
//! Every message is one ZeroMQ frame holding a MessagePack map with named fields. Requests name
//! their command in `cmd`; replies carry `ok`. Bulk arrays (observations, masks, rewards, flags)
//! travel as MessagePack `bin` of little-endian values, one contiguous block per field for the
//! whole batch, with their shape beside them. These types are the one definition: the server
//! decodes requests and encodes replies with them, the Rust client does the reverse.

use serde::{Deserialize, Serialize};
use serde_bytes::ByteBuf;
use std::collections::BTreeMap;

/// Bumped on any incompatible change.
pub const PROTOCOL_VERSION: u32 = 1;

/// The fields every request has; decoded first to route it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub cmd: String,
    #[serde(default)]
    pub v: Option<u32>,
    #[serde(default)]
    pub id: Option<u64>,
}

// ----------------------------------------------------------------------------------------------
// Requests. Unknown fields are refused, so a misspelt field is an error, not a silent default.

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Hello {
    pub cmd: String,
    #[serde(default)]
    pub v: Option<u32>,
    #[serde(default)]
    pub id: Option<u64>,
    /// Shared secret, when the server requires one.
    #[serde(default)]
    pub token: Option<String>,
    /// Free text naming the client, for the server's log.
    #[serde(default)]
    pub client: Option<String>,
}

/// `scenarios` and other requests with no fields of their own.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bare {
    pub cmd: String,
    #[serde(default)]
    pub v: Option<u32>,
    #[serde(default)]
    pub id: Option<u64>,
}

/// A scenario override value (TOML scalars, or a list of them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Value {
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    List(Vec<Value>),
}

/// Dotted scenario keys (`traffic.density`) or their short aliases (`density`, `reward`, `z`,
/// `margin`) to values.
pub type Overrides = BTreeMap<String, Value>;

/// How a batched handle restarts finished envs (Gymnasium 1.x `AutoresetMode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Autoreset {
    /// The step after an env finished resets it (its action is ignored, reward 0).
    #[default]
    NextStep,
    /// An env that finishes is reset in the same step; its final observation and info come
    /// beside the new observation.
    SameStep,
    /// Finished envs stay finished until a `reset` names them.
    Disabled,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Make {
    pub cmd: String,
    #[serde(default)]
    pub v: Option<u32>,
    #[serde(default)]
    pub id: Option<u64>,
    /// A built-in scenario name. Exactly one of `scenario` and `toml` is given.
    #[serde(default)]
    pub scenario: Option<String>,
    /// An inline scenario in TOML (may `extends` a built-in).
    #[serde(default)]
    pub toml: Option<String>,
    #[serde(default)]
    pub overrides: Option<Overrides>,
    #[serde(default = "one")]
    pub num_envs: u32,
    /// Env i's first episode uses seed + i unless `reset` gives seeds.
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub autoreset: Autoreset,
}

fn one() -> u32 {
    1
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Reset {
    pub cmd: String,
    #[serde(default)]
    pub v: Option<u32>,
    #[serde(default)]
    pub id: Option<u64>,
    pub handle: u64,
    /// Env i gets seed + i. Without `seed` or `seeds`, each env continues its own seed sequence.
    #[serde(default)]
    pub seed: Option<u64>,
    /// One seed per env (or per env named in `envs`).
    #[serde(default)]
    pub seeds: Option<Vec<u64>>,
    /// Scenario overrides for the episodes this reset starts (later autoresets use the scenario
    /// as made), as Gymnasium's `reset(options=...)`.
    #[serde(default)]
    pub options: Option<Overrides>,
    /// Reset only these envs (indices); the others keep running and report unchanged.
    #[serde(default)]
    pub envs: Option<Vec<u32>>,
}

/// Actions for every env and agent of a handle, env-major: `[num_envs, num_agents]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Actions {
    /// A MessagePack array of integers.
    List(Vec<i64>),
    /// Little-endian int32, `num_envs · num_agents` of them (`bin`).
    Bytes(ByteBuf),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Step {
    pub cmd: String,
    #[serde(default)]
    pub v: Option<u32>,
    #[serde(default)]
    pub id: Option<u64>,
    pub handle: u64,
    pub actions: Actions,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Close {
    pub cmd: String,
    #[serde(default)]
    pub v: Option<u32>,
    #[serde(default)]
    pub id: Option<u64>,
    pub handle: u64,
}

/// Draws one env of a handle as it is now (a top-down RGB picture).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderRequest {
    pub cmd: String,
    #[serde(default)]
    pub v: Option<u32>,
    #[serde(default)]
    pub id: Option<u64>,
    pub handle: u64,
    /// Which env of the handle.
    #[serde(default)]
    pub env: u32,
    /// Frame size in pixels (default 600 × 400; each 1 to 4096).
    #[serde(default)]
    pub width: Option<u32>,
    #[serde(default)]
    pub height: Option<u32>,
}

// ----------------------------------------------------------------------------------------------
// Replies.

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Limits {
    pub max_message_bytes: u64,
    pub max_envs_per_handle: u32,
    pub max_envs_total: u32,
    pub max_handles_per_client: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HelloReply {
    pub ok: bool,
    pub id: Option<u64>,
    pub protocol: u32,
    pub server: String,
    pub limits: Limits,
    pub threads: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScenarioInfo {
    pub name: String,
    pub description: String,
    pub agents: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScenariosReply {
    pub ok: bool,
    pub id: Option<u64>,
    pub scenarios: Vec<ScenarioInfo>,
}

/// One named block of an agent's flat float32 observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObsField {
    pub name: String,
    /// Offset into the flat observation, in elements.
    pub offset: usize,
    /// Row-major shape of the block.
    pub shape: Vec<usize>,
    /// What each index of the last axis means.
    pub labels: Vec<String>,
    /// Every value lies in [low, high].
    pub low: f32,
    pub high: f32,
}

/// What an agent sees and does: the env's spaces, declared once (server `env::spec`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    pub scenario: String,
    pub agents: Vec<String>,
    /// Length of one agent's flat float32 observation.
    pub obs_len: usize,
    pub obs_fields: Vec<ObsField>,
    /// Discrete(n): 0 = wait, 1.. = go with `go_accels[i - 1]`.
    pub n_actions: usize,
    pub go_accels: Vec<f64>,
    pub lanes: Vec<String>,
    pub bins: usize,
    pub decision_steps: u32,
    pub dt: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MakeReply {
    pub ok: bool,
    pub id: Option<u64>,
    pub handle: u64,
    pub num_envs: u32,
    pub autoreset: Autoreset,
    pub spec: EnvSpec,
}

/// A finished trial (the episode-summary names of DESIGN §6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// "success", "collision" or "timeout".
    pub outcome: String,
    pub min_distance: f64,
    pub braking_steps: u64,
    /// Braking vehicle-steps of the vehicles whose leader was this agent (absent from older servers).
    #[serde(default)]
    pub ego_braking_steps: u64,
    pub decision_steps: u32,
    pub time_to_go: Option<u32>,
    pub delta_at_go: Option<f64>,
    pub episode_return: f64,
    pub env_steps: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentInfo {
    /// The action was not offered by the shield and wait was taken instead.
    pub replaced: bool,
    /// Set on the step this agent's trial ended.
    pub episode: Option<Episode>,
}

/// Per-env information, sent only for envs with something to say.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvInfo {
    pub env: u32,
    pub agents: Vec<AgentInfo>,
    /// This env was reset in this reply (autoreset or `reset`); `seed` is its episode seed.
    pub reset: bool,
    pub seed: Option<u64>,
    /// Same-step autoreset: the observation (f32 LE `[num_agents, obs_len]`) and mask
    /// (u8 `[num_agents, n_actions]`) the env finished with.
    pub final_obs: Option<ByteBuf>,
    pub final_mask: Option<ByteBuf>,
}

/// The reply to `reset` and `step`: the whole batch, contiguous, little-endian.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchReply {
    pub ok: bool,
    pub id: Option<u64>,
    pub handle: u64,
    pub num_envs: u32,
    pub num_agents: u32,
    /// f32 `[num_envs, num_agents, obs_len]`.
    pub obs: ByteBuf,
    pub obs_shape: [u32; 3],
    /// u8 `[num_envs, num_agents, n_actions]`, 1 = offered.
    pub mask: ByteBuf,
    pub mask_shape: [u32; 3],
    /// f32 `[num_envs, num_agents]`.
    pub reward: ByteBuf,
    /// u8 `[num_envs, num_agents]`.
    pub terminated: ByteBuf,
    pub truncated: ByteBuf,
    /// u8 `[num_envs, num_agents]`: the agent is still in its trial.
    pub active: ByteBuf,
    pub infos: Vec<EnvInfo>,
}

/// One frame: RGB8, row-major (`rgb[3 · (row · width + column) + channel]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RenderReply {
    pub ok: bool,
    pub id: Option<u64>,
    pub width: u32,
    pub height: u32,
    /// `width · height · 3` bytes.
    pub rgb: ByteBuf,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OkReply {
    pub ok: bool,
    pub id: Option<u64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorBody {
    pub code: ErrorCode,
    pub message: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorReply {
    pub ok: bool,
    pub id: Option<u64>,
    pub error: ErrorBody,
}

/// Stable error codes (the `code` field of an error reply).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// Not MessagePack, not a map, a missing or mistyped field, or an unknown field.
    Malformed,
    /// The frame is larger than `limits.max_message_bytes`.
    MessageTooLarge,
    UnknownCommand,
    /// `v` names a protocol this server does not speak.
    UnsupportedVersion,
    /// The handle does not exist or belongs to another client.
    UnknownHandle,
    UnknownScenario,
    /// The scenario TOML is invalid (syntax, unknown key, type or range).
    BadScenario,
    /// An override or reset option is invalid.
    BadOverride,
    /// Wrong number of actions, an action outside Discrete(n), or (strict scenarios) an action
    /// the shield does not offer.
    BadAction,
    /// `step` on an env whose episode is over (before the first reset, or autoreset disabled).
    EpisodeOver,
    /// A configured limit (envs per handle, envs in total, handles per client) would be exceeded.
    LimitExceeded,
    /// The server requires a token and this client has not given the right one in `hello`.
    Unauthorized,
    /// A bug in the server: please report it.
    Internal,
}

impl ErrorReply {
    pub fn new(id: Option<u64>, code: ErrorCode, message: impl Into<String>) -> Self {
        Self { ok: false, id, error: ErrorBody { code, message: message.into() } }
    }
}

/// Encodes a message as a MessagePack map with named fields.
pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    rmp_serde::to_vec_named(msg).expect("protocol types always serialise")
}

pub fn decode<'a, T: Deserialize<'a>>(bytes: &'a [u8]) -> Result<T, rmp_serde::decode::Error> {
    rmp_serde::from_slice(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_round_trip_and_refuse_unknown_fields() {
        let m = Make {
            cmd: "make".into(),
            v: Some(1),
            id: Some(3),
            scenario: Some("t-junction-left".into()),
            toml: None,
            overrides: Some([("density".to_string(), Value::Float(0.2))].into()),
            num_envs: 4,
            seed: 9,
            autoreset: Autoreset::SameStep,
        };
        let bytes = encode(&m);
        assert_eq!(decode::<Make>(&bytes).unwrap(), m);
        let h: Header = decode(&bytes).unwrap();
        assert_eq!(h.cmd, "make");
        let bad = encode(&Bare { cmd: "scenarios".into(), v: None, id: None });
        assert!(decode::<Close>(&bad).is_err(), "missing handle");
        #[derive(Serialize)]
        struct Typo {
            cmd: &'static str,
            num_env: u32,
        }
        assert!(decode::<Make>(&encode(&Typo { cmd: "make", num_env: 2 })).is_err());
    }

    #[test]
    fn render_defaults_to_env_0_and_refuses_unknown_fields() {
        #[derive(Serialize)]
        struct Min {
            cmd: &'static str,
            handle: u64,
        }
        let r: RenderRequest = decode(&encode(&Min { cmd: "render", handle: 2 })).unwrap();
        assert_eq!((r.handle, r.env, r.width, r.height), (2, 0, None, None));
        #[derive(Serialize)]
        struct Typo {
            cmd: &'static str,
            handle: u64,
            envs: u32,
        }
        assert!(decode::<RenderRequest>(&encode(&Typo { cmd: "render", handle: 2, envs: 1 })).is_err());
    }

    #[test]
    fn actions_accept_bytes_or_lists() {
        let s = Step { cmd: "step".into(), v: None, id: None, handle: 1, actions: Actions::List(vec![0, 3]) };
        assert_eq!(decode::<Step>(&encode(&s)).unwrap(), s);
        let b = Step { actions: Actions::Bytes(ByteBuf::from(vec![1, 0, 0, 0])), ..s };
        assert_eq!(decode::<Step>(&encode(&b)).unwrap(), b);
    }
}
