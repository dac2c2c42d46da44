//! The junction wire protocol (normative text: `docs/protocol.md`).
//!
//! Every message is one ZeroMQ frame holding a MessagePack map with named fields. Requests name
//! their command in `cmd`; replies carry `ok`. Bulk arrays (observations, masks, rewards, flags)
//! travel as MessagePack `bin` of little-endian values, one contiguous block per field for the
//! whole batch, with their shape beside them. These types are the one definition: the server
//! decodes requests and encodes replies with them, the Rust client does the reverse.

#![warn(missing_docs)]

use serde::{Deserialize, Serialize};
use serde_bytes::ByteBuf;
use std::collections::BTreeMap;

/// Bumped on any incompatible change.
pub const PROTOCOL_VERSION: u32 = 1;

/// The fields every request has; decoded first to route it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// The command's name.
    pub cmd: String,
    /// The protocol version the client speaks; when given it must be [`PROTOCOL_VERSION`].
    #[serde(default)]
    pub v: Option<u32>,
    /// Any number; the reply carries it back.
    #[serde(default)]
    pub id: Option<u64>,
}

// ----------------------------------------------------------------------------------------------
// Requests. Unknown fields are refused, so a misspelt field is an error, not a silent default.

/// `hello`: checks the protocol version, gives the token, asks for the limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Hello {
    /// The command's name.
    pub cmd: String,
    /// The protocol version the client speaks; when given it must be [`PROTOCOL_VERSION`].
    #[serde(default)]
    pub v: Option<u32>,
    /// Any number; the reply carries it back.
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
    /// The command's name.
    pub cmd: String,
    /// The protocol version the client speaks; when given it must be [`PROTOCOL_VERSION`].
    #[serde(default)]
    pub v: Option<u32>,
    /// Any number; the reply carries it back.
    #[serde(default)]
    pub id: Option<u64>,
}

/// A scenario override value (TOML scalars, or a list of them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Value {
    /// A TOML boolean.
    Bool(bool),
    /// A TOML integer.
    Int(i64),
    /// A TOML float.
    Float(f64),
    /// A TOML string.
    Str(String),
    /// A TOML array.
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

/// `make`: creates a handle of `num_envs` envs of one scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Make {
    /// The command's name.
    pub cmd: String,
    /// The protocol version the client speaks; when given it must be [`PROTOCOL_VERSION`].
    #[serde(default)]
    pub v: Option<u32>,
    /// Any number; the reply carries it back.
    #[serde(default)]
    pub id: Option<u64>,
    /// A built-in scenario name. Exactly one of `scenario` and `toml` is given.
    #[serde(default)]
    pub scenario: Option<String>,
    /// An inline scenario in TOML (may `extends` a built-in).
    #[serde(default)]
    pub toml: Option<String>,
    /// Scenario overrides applied to every env of the handle.
    #[serde(default)]
    pub overrides: Option<Overrides>,
    /// Envs in the handle (default 1).
    #[serde(default = "one")]
    pub num_envs: u32,
    /// Env i's first episode uses seed + i unless `reset` gives seeds.
    #[serde(default)]
    pub seed: u64,
    /// How finished envs restart (default next-step).
    #[serde(default)]
    pub autoreset: Autoreset,
}

fn one() -> u32 {
    1
}

/// `reset`: starts new episodes in a handle's envs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Reset {
    /// The command's name.
    pub cmd: String,
    /// The protocol version the client speaks; when given it must be [`PROTOCOL_VERSION`].
    #[serde(default)]
    pub v: Option<u32>,
    /// Any number; the reply carries it back.
    #[serde(default)]
    pub id: Option<u64>,
    /// The handle, as `make` returned it.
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
    /// `num_envs · num_agents` of them as a `bin`: little-endian int32 (discrete), or
    /// little-endian float32 for a handle of the continuous variant (`spec.action`).
    Bytes(ByteBuf),
    /// A MessagePack array of numbers, some of them floats (the continuous variant; a
    /// discrete handle refuses it).
    Numbers(Vec<f64>),
}

/// `step`: one decision step of every env of a handle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Step {
    /// The command's name.
    pub cmd: String,
    /// The protocol version the client speaks; when given it must be [`PROTOCOL_VERSION`].
    #[serde(default)]
    pub v: Option<u32>,
    /// Any number; the reply carries it back.
    #[serde(default)]
    pub id: Option<u64>,
    /// The handle, as `make` returned it.
    pub handle: u64,
    /// One action per env and agent.
    pub actions: Actions,
}

/// `close`: frees a handle and its envs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Close {
    /// The command's name.
    pub cmd: String,
    /// The protocol version the client speaks; when given it must be [`PROTOCOL_VERSION`].
    #[serde(default)]
    pub v: Option<u32>,
    /// Any number; the reply carries it back.
    #[serde(default)]
    pub id: Option<u64>,
    /// The handle to free.
    pub handle: u64,
}

/// Draws one env of a handle as it is now (a top-down RGB picture).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderRequest {
    /// The command's name.
    pub cmd: String,
    /// The protocol version the client speaks; when given it must be [`PROTOCOL_VERSION`].
    #[serde(default)]
    pub v: Option<u32>,
    /// Any number; the reply carries it back.
    #[serde(default)]
    pub id: Option<u64>,
    /// The handle, as `make` returned it.
    pub handle: u64,
    /// Which env of the handle.
    #[serde(default)]
    pub env: u32,
    /// Frame size in pixels (default 600 × 400; each 1 to 4096).
    #[serde(default)]
    pub width: Option<u32>,
    /// Frame height in pixels (default 400).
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
    /// Most envs one handle may hold.
    pub max_envs_per_handle: u32,
    /// Most envs the server holds over all clients.
    pub max_envs_total: u32,
    /// Most handles one client may hold: one identity (a CURVE key, an authenticated user)
    /// over all its connections, else one connection (docs/protocol.md §9, "Quotas").
    pub max_handles_per_client: u32,
    /// Most envs one client may hold over all its handles (counted as
    /// `max_handles_per_client`).
    pub max_envs_per_client: u32,
    /// Envs kept for newcomers: a `make` that takes a client beyond its first
    /// `reserved_envs` envs must leave this many of `max_envs_total` free.
    pub reserved_envs: u32,
    /// Most world steps one request may cost: `num_envs ×` an episode start's steps (warm-up,
    /// the wait for the first go, one trial), checked at `make` and at `reset` with options.
    pub max_request_cost: u64,
    /// Most work units one request may spend as it runs (a vehicle moved through one IDM
    /// sub-step, a vehicle scanned or a track updated by a sensor, a track checked against a
    /// go profile; docs/protocol.md §9), shared equally by the envs it works on: an env whose
    /// share runs out stops there and needs a reset (`limit_exceeded`, `error.envs`).
    pub max_request_work: u64,
    /// Largest `render` frame, `width × height` pixels.
    pub max_render_pixels: u64,
    /// Messages each peer may have queued each way (requests not yet read, replies not yet
    /// sent); a reply that does not fit is dropped.
    pub peer_queue: u32,
}

/// The default `max_request_work`: some seconds of one core's work (docs/protocol.md §9).
pub const DEFAULT_MAX_REQUEST_WORK: u64 = 1_000_000_000;

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_message_bytes: 64 << 20,
            max_envs_per_handle: 4096,
            max_envs_total: 100_000,
            max_handles_per_client: 256,
            max_envs_per_client: 16_384,
            reserved_envs: 64,
            max_request_cost: 16_000_000,
            max_request_work: DEFAULT_MAX_REQUEST_WORK,
            max_render_pixels: 2048 * 2048,
            peer_queue: 16,
        }
    }
}

/// The reply to `hello`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HelloReply {
    /// `true`: the request succeeded.
    pub ok: bool,
    /// The request's `id`; `None` if it had none or could not be read that far.
    pub id: Option<u64>,
    /// The protocol version the server speaks.
    pub protocol: u32,
    /// The server's name and version (`"junction 0.1.0"`).
    pub server: String,
    /// What the server accepts.
    pub limits: Limits,
    /// Threads stepping a handle's envs (the server's own and `threads − 1` workers).
    pub threads: u32,
    /// Seconds of silence after which a client's handles are freed (`None`: never).
    #[serde(default)]
    pub idle_timeout: Option<f64>,
    /// How clients are admitted: "none", "token", "curve" or "curve+token".
    #[serde(default)]
    pub auth: String,
    /// `reset`/`step` replies carry `cost`, `costs` and `costs_shape`, and episodes their cost
    /// (false from a server older than the cost channel).
    #[serde(default)]
    pub costs: bool,
}

/// One built-in scenario, as `scenarios` lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScenarioInfo {
    /// Its name, for `make`'s `scenario`.
    pub name: String,
    /// One line about it.
    pub description: String,
    /// Its agents' names, in agent order.
    pub agents: Vec<String>,
}

/// The reply to `scenarios`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScenariosReply {
    /// `true`: the request succeeded.
    pub ok: bool,
    /// The request's `id`; `None` if it had none or could not be read that far.
    pub id: Option<u64>,
    /// Every built-in scenario.
    pub scenarios: Vec<ScenarioInfo>,
}

/// One named block of an agent's flat float32 observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObsField {
    /// The block's name (`grid`, `ego`).
    pub name: String,
    /// Offset into the flat observation, in elements.
    pub offset: usize,
    /// Row-major shape of the block.
    pub shape: Vec<usize>,
    /// What each index of the last axis means.
    pub labels: Vec<String>,
    /// Every value lies in [low, high].
    pub low: f32,
    /// Upper bound of every value of the block.
    pub high: f32,
}

/// What an agent sees and does: the env's spaces, declared once (server `env::spec`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// The scenario's name.
    pub scenario: String,
    /// The agents' names, in agent order.
    pub agents: Vec<String>,
    /// Length of one agent's flat float32 observation.
    pub obs_len: usize,
    /// The named blocks of the observation, in order.
    pub obs_fields: Vec<ObsField>,
    /// Discrete(n): 0 = wait, 1.. = go with `go_accels[i - 1]`.
    pub n_actions: usize,
    /// Acceleration of each go action, m/s² (action i ≥ 1 uses `go_accels[i - 1]`).
    pub go_accels: Vec<f64>,
    /// The main-road lanes, one grid row each.
    pub lanes: Vec<String>,
    /// Bins per grid row.
    pub bins: usize,
    /// Decision steps per trial.
    pub decision_steps: u32,
    /// Simulation step, s.
    pub dt: f64,
    /// The safety cost terms, in the order of the last axis of a reply's `costs` and of an
    /// episode's `costs` (empty from a server older than the cost channel).
    #[serde(default)]
    pub cost_terms: Vec<String>,
    /// The action space: `"discrete"` (Discrete(`n_actions`), the default and the paper's) or
    /// `"continuous"` (Box(-1, 1, (1,), float32) per agent, sent as float32: a ≤ 0 waits, a > 0
    /// asks for a go at a × `max_accel`). A server older than the continuous variant sends
    /// none: read its absence as `"discrete"`.
    #[serde(default = "discrete")]
    pub action: String,
    /// The continuous variant's largest acceleration, m/s² (`None` in the discrete variant).
    #[serde(default)]
    pub max_accel: Option<f64>,
    /// The continuous variant: the accelerations, m/s², on which the observation's
    /// `safe_accels` block (and the mask's go entries, `go_accels` being the same list) gives
    /// the shield's verdict. Empty in the discrete variant.
    #[serde(default)]
    pub safe_accels: Vec<f64>,
}

fn discrete() -> String {
    "discrete".into()
}

impl EnvSpec {
    /// The action space is the continuous variant's Box(-1, 1, (1,), float32).
    pub fn is_continuous(&self) -> bool {
        self.action == "continuous"
    }
}

/// The reply to `make`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MakeReply {
    /// `true`: the request succeeded.
    pub ok: bool,
    /// The request's `id`; `None` if it had none or could not be read that far.
    pub id: Option<u64>,
    /// The new handle's id.
    pub handle: u64,
    /// Envs in the handle.
    pub num_envs: u32,
    /// Its autoreset mode.
    pub autoreset: Autoreset,
    /// The spaces of every env of the handle.
    pub spec: EnvSpec,
}

/// A finished trial (the names of docs/environment.md "Metrics").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// "success", "collision" or "timeout".
    pub outcome: String,
    /// The trial's distance d, m, capped at `metrics.distance_cap`.
    pub min_distance: f64,
    /// Braking traffic vehicle-steps over the trial, whole road (the paper's measure).
    pub braking_steps: u64,
    /// Braking vehicle-steps of the vehicles whose leader was this agent (absent from older servers).
    #[serde(default)]
    pub ego_braking_steps: u64,
    /// Decision steps used: the waits (replaced goes included) plus the go.
    pub decision_steps: u32,
    /// Decision steps before the go; `None` if it never went.
    pub time_to_go: Option<u32>,
    /// The shield's δ for the go taken (NaN with the shield disabled); `None` if it never went.
    pub delta_at_go: Option<f64>,
    /// The sum of the agent's rewards over the trial.
    pub episode_return: f64,
    /// World steps since reset at the end of the trial, warm-up and start wait included.
    pub env_steps: u64,
    /// The sum of the agent's step costs over the trial (0 from an older server).
    #[serde(default)]
    pub cost: f64,
    /// The same per cost term, in `EnvSpec::cost_terms` order (empty from an older server).
    #[serde(default)]
    pub costs: Vec<f64>,
}

/// What one agent reports in a reply.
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
    /// The env's index in the handle.
    pub env: u32,
    /// One per agent.
    pub agents: Vec<AgentInfo>,
    /// This env was reset in this reply (autoreset or `reset`); `seed` is its episode seed.
    pub reset: bool,
    /// The new episode's seed, when `reset` is set.
    pub seed: Option<u64>,
    /// Same-step autoreset: the observation (f32 LE `[num_agents, obs_len]`) and mask
    /// (u8 `[num_agents, n_actions]`) the env finished with.
    pub final_obs: Option<ByteBuf>,
    /// Same-step autoreset: the mask the env finished with (u8 `[num_agents, n_actions]`).
    pub final_mask: Option<ByteBuf>,
}

/// The reply to `reset` and `step`: the whole batch, contiguous, little-endian.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchReply {
    /// `true`: the request succeeded.
    pub ok: bool,
    /// The request's `id`; `None` if it had none or could not be read that far.
    pub id: Option<u64>,
    /// The handle.
    pub handle: u64,
    /// Envs in the reply.
    pub num_envs: u32,
    /// Agents per env.
    pub num_agents: u32,
    /// f32 `[num_envs, num_agents, obs_len]`.
    pub obs: ByteBuf,
    /// `[num_envs, num_agents, obs_len]`.
    pub obs_shape: [u32; 3],
    /// u8 `[num_envs, num_agents, n_actions]`, 1 = offered.
    pub mask: ByteBuf,
    /// `[num_envs, num_agents, n_actions]`.
    pub mask_shape: [u32; 3],
    /// f32 `[num_envs, num_agents]`.
    pub reward: ByteBuf,
    /// u8 `[num_envs, num_agents]`.
    pub terminated: ByteBuf,
    /// u8 `[num_envs, num_agents]`.
    pub truncated: ByteBuf,
    /// u8 `[num_envs, num_agents]`: the agent is still in its trial.
    pub active: ByteBuf,
    /// f32 `[num_envs, num_agents]`: each agent's safety cost of this step (0 after a reset;
    /// empty from a server older than the cost channel).
    #[serde(default)]
    pub cost: ByteBuf,
    /// f32 `[num_envs, num_agents, num_terms]`: the same per cost term (`EnvSpec::cost_terms`).
    #[serde(default)]
    pub costs: ByteBuf,
    /// `[num_envs, num_agents, num_terms]` (zeros from an older server).
    #[serde(default)]
    pub costs_shape: [u32; 3],
    /// Infos of the envs with something to report, by env index.
    pub infos: Vec<EnvInfo>,
}

/// One frame: RGB8, row-major (`rgb[3 · (row · width + column) + channel]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RenderReply {
    /// `true`: the request succeeded.
    pub ok: bool,
    /// The request's `id`; `None` if it had none or could not be read that far.
    pub id: Option<u64>,
    /// Frame width, pixels.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// `width · height · 3` bytes.
    pub rgb: ByteBuf,
}

/// The reply to `close`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OkReply {
    /// `true`: the request succeeded.
    pub ok: bool,
    /// The request's `id`; `None` if it had none or could not be read that far.
    pub id: Option<u64>,
}

/// What went wrong: a stable code and a message for people.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorBody {
    /// Stable: what a program branches on.
    pub code: ErrorCode,
    /// For people; at most [`MAX_ERROR_MESSAGE`] bytes.
    pub message: String,
    /// With `limit_exceeded` for `max_request_work`: the envs whose work was cut (each needs a
    /// reset); absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub envs: Option<Vec<u32>>,
}

/// The reply to any request that failed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorReply {
    /// Always `false`.
    pub ok: bool,
    /// The request's `id`; `None` if it had none or could not be read that far.
    pub id: Option<u64>,
    /// The error.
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
    /// `cmd` names no command.
    UnknownCommand,
    /// `v` names a protocol this server does not speak.
    UnsupportedVersion,
    /// The handle does not exist or belongs to another client.
    UnknownHandle,
    /// `scenario` names no built-in scenario.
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
        Self { ok: false, id, error: ErrorBody { code, message, envs: None } }
    }

    /// The reply naming `envs` (the envs whose work was cut).
    pub fn with_envs(mut self, envs: Vec<u32>) -> Self {
        self.error.envs = Some(envs);
        self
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

/// Decodes a MessagePack message into `T`.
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
