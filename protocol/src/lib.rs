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

/// What the server accepts (`hello` reports it; docs/protocol.md §9). Limits a server older
/// than a field does not report decode as that field's default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Limits {
    /// Largest frame, bytes: a larger one closes its connection before it is read.
    pub max_message_bytes: u64,
    pub max_envs_per_handle: u32,
    pub max_envs_total: u32,
    pub max_handles_per_client: u32,
    /// Most envs one client (connection) may hold over all its handles.
    pub max_envs_per_client: u32,
    /// Most world steps one request may cost: `num_envs ×` an episode start's steps (warm-up,
    /// the wait for the first go, one trial), checked at `make` and at `reset` with options.
    pub max_request_cost: u64,
    /// Largest `render` frame, `width × height` pixels.
    pub max_render_pixels: u64,
    /// Messages each peer may have queued each way (requests not yet read, replies not yet
    /// sent); a reply that does not fit is dropped.
    pub peer_queue: u32,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_message_bytes: 64 << 20,
            max_envs_per_handle: 4096,
            max_envs_total: 100_000,
            max_handles_per_client: 256,
            max_envs_per_client: 16_384,
            max_request_cost: 16_000_000,
            max_render_pixels: 2048 * 2048,
            peer_queue: 16,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HelloReply {
    pub ok: bool,
    pub id: Option<u64>,
    pub protocol: u32,
    pub server: String,
    pub limits: Limits,
    pub threads: u32,
    /// Seconds of silence after which a client's handles are freed (`None`: never).
    #[serde(default)]
    pub idle_timeout: Option<f64>,
    /// How clients are admitted: "none", "token", "curve" or "curve+token".
    #[serde(default)]
    pub auth: String,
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

/// A finished trial (the names of docs/environment.md "Metrics").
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
    /// The request is larger than `limits.max_message_bytes`. A frame that large never reaches
    /// the server (its connection is closed); kept for a payload spread over several frames.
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
    /// A configured limit would be exceeded (envs per handle, per client or in total, handles
    /// per client, a request's cost, a render's size, a request's item count); nothing was done.
    LimitExceeded,
    /// The server requires a token and this client has not given the right one in `hello`.
    Unauthorized,
    /// A bug in the server: please report it.
    Internal,
}

/// Longest error message, bytes: a message quoting the request (a field name, a command)
/// is cut here, so an error reply is never large.
pub const MAX_ERROR_MESSAGE: usize = 512;

impl ErrorReply {
    /// An error reply; the message is cut to [`MAX_ERROR_MESSAGE`] bytes (at a character
    /// boundary, ending in "…").
    pub fn new(id: Option<u64>, code: ErrorCode, message: impl Into<String>) -> Self {
        let mut message = message.into();
        if message.len() > MAX_ERROR_MESSAGE {
            let mut cut = MAX_ERROR_MESSAGE - '…'.len_utf8();
            while !message.is_char_boundary(cut) {
                cut -= 1;
            }
            message.truncate(cut);
            message.push('…');
        }
        Self { ok: false, id, error: ErrorBody { code, message } }
    }
}

/// Seed of episode `k` of a sequence started from `seed` (docs/protocol.md §6): independent of
/// batch size, thread count and of every other env.
pub fn episode_seed(seed: u64, k: u64) -> u64 {
    if k == 0 {
        return seed;
    }
    let mut z = seed ^ k.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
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

    /// The test vectors of docs/protocol.md §6.
    #[test]
    fn episode_seed_matches_the_spec_vectors() {
        assert_eq!(episode_seed(42, 0), 42);
        assert_eq!(episode_seed(42, 1), 13679457532755275413);
        assert_eq!(episode_seed(42, 2), 15664533255536094640);
        assert_eq!(episode_seed(3, 1), 10451216379200822465);
        assert_eq!(episode_seed(0, 1), 16294208416658607535);
    }

    #[test]
    fn error_messages_are_bounded() {
        let e = ErrorReply::new(Some(1), ErrorCode::UnknownCommand, "é".repeat(10_000));
        assert!(e.error.message.len() <= MAX_ERROR_MESSAGE, "{}", e.error.message.len());
        assert!(e.error.message.ends_with('…'));
        assert_eq!(ErrorReply::new(None, ErrorCode::Malformed, "short").error.message, "short");
    }

    #[test]
    fn actions_accept_bytes_or_lists() {
        let s = Step { cmd: "step".into(), v: None, id: None, handle: 1, actions: Actions::List(vec![0, 3]) };
        assert_eq!(decode::<Step>(&encode(&s)).unwrap(), s);
        let b = Step { actions: Actions::Bytes(ByteBuf::from(vec![1, 0, 0, 0])), ..s };
        assert_eq!(decode::<Step>(&encode(&b)).unwrap(), b);
    }
}
