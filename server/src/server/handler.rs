//! Commands: decode a request, check it, act on the state, encode the reply. Nothing a client
//! sends can panic this code or touch another client's handles. What the server knows of the
//! connection a request came on (its authorisation, when it was last heard from) is its
//! `Session` (`session.rs`); this module only reads and sets its authorisation.

use super::admit::Admission;
use super::batch::{Batch, Refusal, Slot, StepError, Workers};
pub(crate) use super::cost::episode_cost;
use super::quota::{self, Holding};
use super::sched::ClientKey;
use super::session::Session;
use super::wire;
use crate::env::{Env, EnvError, StepActions};
use crate::scenario::{builtin, builtin_names, overrides_table, Scenario, ScenarioError};
use bytes::{Bytes, BytesMut};
use junction_protocol::{
    encode, Actions, Bare, Close, ErrorCode, ErrorReply, Header, Hello, HelloReply, Limits, Make, MakeReply,
    OkReply, RenderReply, RenderRequest, Reset, ScenarioInfo, ScenariosReply, Step, PROTOCOL_VERSION,
};
use serde::de::DeserializeOwned;
use std::collections::HashMap;
use std::time::{Duration, Instant};

/// Server settings that clients can see (`hello`).
#[derive(Debug, Clone, Copy)]
pub struct Config {
    /// Caps on message size, envs, handles, request cost and frame size, as `hello` reports them.
    pub limits: Limits,
    /// Worker threads that step a handle's envs.
    pub threads: usize,
}

struct Handle {
    /// The connection that made it: the only one that can use it.
    owner: Vec<u8>,
    /// Whom its envs count against (`quota.rs`).
    client: ClientKey,
    batch: Batch,
    /// When a request last used it (made, reset, stepped, rendered): one unused for the idle
    /// timeout is freed.
    last_used: Instant,
    /// The current step's actions (their storage reused from step to step).
    actions: OwnedActions,
    /// Its replies are written here; the storage is reused once the last one was sent.
    out: BytesMut,
}

/// Everything the server holds between requests: the config, the handles and their envs; it answers each decoded request.
pub struct State {
    config: Config,
    /// When set, a peer must give this token in `hello` before any other command (over
    /// CURVE; without CURVE the token is checked in the handshake, `zap.rs`).
    token: Option<String>,
    /// Every connection gave the token in its handshake (reported by `hello`).
    token_at_handshake: bool,
    /// Reported by `hello` (the sessions enforce it).
    idle_timeout: Option<Duration>,
    /// Reported by `hello` (libzmq enforces it).
    curve: bool,
    /// Sizes of scenarios admitted at `make` and `reset` with options.
    admission: Admission,
    /// The sessions of [`State::handle`]'s callers (one long-lived connection per peer).
    local: HashMap<Vec<u8>, Session>,
    pool: std::sync::Arc<Workers>,
    handles: HashMap<u64, Handle>,
    /// Handles out with a [`Job`], by their owner (forgotten peers' are dropped on return).
    busy: HashMap<u64, Vec<u8>>,
    /// The clients of handles being made (their envs are counted from the `make`).
    pending: HashMap<u64, ClientKey>,
    next_handle: u64,
    envs_total: u64,
    /// Handles freed so far (the serving loop gives freed memory back to the OS after some).
    pub(crate) dropped: u64,
    /// Envs and handles held by each client identity (those out with a job included).
    holding: HashMap<ClientKey, Holding>,
    /// The current step's actions, decoded (reused from request to request).
    actions: Vec<i64>,
    /// The current step's continuous actions, decoded (reused from request to request).
    accels: Vec<f32>,
}

/// A reply: encoded by itself, or env work for a worker thread.
enum Answer {
    Encoded(Vec<u8>),
    Deferred(Box<Job>),
}

/// What [`State::respond_in`] gives back.
pub(crate) enum Response {
    Reply(Bytes),
    /// Env work (every `make`, `reset`, `step` and `render` that passed its checks): run
    /// [`Job::run`] on a worker thread, then hand its [`Done`] to [`State::finish`] for the
    /// reply. The handle travels with the job.
    Deferred(Box<Job>),
}

/// Work units one pixel of a `render` is charged (some 20 ns to draw), against
/// `max_request_work`, before it is drawn.
pub(crate) const RENDER_PIXEL_WORK: u64 = 1;

/// Work units each go-profile step a `render` draws is charged (some 2 µs: finding 10 of
/// issue 30 drew 320,000 in 0.75 s).
pub(crate) const RENDER_PLAN_STEP_WORK: u64 = 64;

/// A step's actions, owned by the handle until the step's job runs.
enum OwnedActions {
    Discrete(Vec<i64>),
    Continuous(Vec<f32>),
}

impl OwnedActions {
    /// Copies `actions` in, reusing the storage (a handle's actions are all of one kind).
    fn set(&mut self, actions: StepActions<'_>) {
        match (self, actions) {
            (OwnedActions::Discrete(v), StepActions::Discrete(a)) => {
                v.clear();
                v.extend_from_slice(a);
            }
            (OwnedActions::Continuous(v), StepActions::Continuous(a)) => {
                v.clear();
                v.extend_from_slice(a);
            }
            (this, StepActions::Discrete(a)) => *this = OwnedActions::Discrete(a.to_vec()),
            (this, StepActions::Continuous(a)) => *this = OwnedActions::Continuous(a.to_vec()),
        }
    }
    fn view(&self) -> StepActions<'_> {
        match self {
            OwnedActions::Discrete(a) => StepActions::Discrete(a),
            OwnedActions::Continuous(a) => StepActions::Continuous(a),
        }
    }
}

enum Work {
    Reset {
        envs: Option<Vec<u32>>,
        seeds: Option<Vec<u64>>,
        options: Option<toml::Table>,
    },
    /// The actions are in the handle's `actions`.
    Step,
    Render {
        env: usize,
        opts: crate::render::RenderOptions,
    },
}

/// A `make` whose envs take long to build (a long free-flow profile to precompute).
struct Making {
    scenario: Scenario,
    n: u32,
    seed: u64,
    autoreset: junction_protocol::Autoreset,
}

// A task lives in a boxed `Job`: its size is moved once.
#[allow(clippy::large_enum_variant)]
enum Task {
    /// Work on an existing handle, which travels with the job.
    On(Handle, Work),
    /// A new handle to build; its key and envs are reserved until it is done.
    Make(Box<Making>),
}

/// A request's env work (a reset, a step, a render, a `make`), run off the serving thread.
pub(crate) struct Job {
    id: Option<u64>,
    key: u64,
    owner: Vec<u8>,
    client: ClientKey,
    task: Task,
    pool: std::sync::Arc<Workers>,
    /// The request's work budget (`max_request_work`).
    work: u64,
}

/// A finished [`Job`]: its handle (none when a `make` failed), the envs it accounts for, and
/// its encoded reply.
pub(crate) struct Done {
    key: u64,
    owner: Vec<u8>,
    handle: Option<Handle>,
    envs: u64,
    reply: Bytes,
}

impl Done {
    /// The peer whose request this was.
    pub(crate) fn owner(&self) -> &[u8] {
        &self.owner
    }
}

impl Job {
    /// Whom the job's CPU time is charged to (server::sched).
    pub(crate) fn client(&self) -> ClientKey {
        self.client.clone()
    }

    /// Runs the job. Input never panics it (fuzzed); should a bug do so anyway, the request
    /// gets an `internal` error, its handle is lost and its envs are given back, and the
    /// server, and every other client's envs, live on.
    pub(crate) fn run(mut self) -> Done {
        let (id, key) = (self.id, self.key);
        let envs = match &self.task {
            Task::On(h, _) => h.batch.slots.len() as u64,
            Task::Make(m) => m.n as u64,
        };
        let owner = std::mem::take(&mut self.owner);
        let ran = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.work(&owner)));
        let (handle, reply) = ran.unwrap_or_else(|_| {
            tracing::error!("a request panicked its job; answered with an internal error");
            let e =
                err(id, ErrorCode::Internal, "the server hit a bug running this request; its handle is lost");
            (None, Bytes::from(encode(&e)))
        });
        Done { key, owner, handle, envs, reply }
    }

    fn work(self, owner: &[u8]) -> (Option<Handle>, Bytes) {
        let Job { id, key, client, task, pool, work: budget, .. } = self;
        let (mut handle, work) = match task {
            Task::On(handle, work) => (handle, work),
            Task::Make(making) => {
                let (handle, reply) = match build(id, key, owner, client, *making) {
                    Ok((h, reply)) => (Some(h), reply),
                    Err(e) => (None, encode(&e)),
                };
                return (handle, Bytes::from(reply));
            }
        };
        let mut out = std::mem::take(&mut handle.out);
        out.clear();
        let result = match work {
            Work::Reset { envs, seeds, options } => {
                let count = envs.as_ref().map_or(handle.batch.slots.len(), |e| e.len());
                handle
                    .batch
                    .reset(&pool, envs.as_deref(), seeds, options.as_ref(), budget)
                    .map_err(|e| reset_error(id, e, &mut handle.batch, budget, count))
                    .and_then(|chosen| {
                        handle.batch.set_reset_reports(&chosen);
                        handle
                            .batch
                            .write_reply(id, key, &mut out)
                            .map_err(|e| err(id, ErrorCode::Internal, format!("encoding the reply: {e}")))
                    })
            }
            Work::Step => {
                let n = handle.batch.slots.len();
                let actions = std::mem::replace(&mut handle.actions, OwnedActions::Discrete(Vec::new()));
                let stepped = handle.batch.step(&pool, actions.view(), id, key, budget, &mut out);
                handle.actions = actions;
                stepped.map_err(|e| step_error(id, e, &mut handle.batch, budget, n))
            }
            Work::Render { env, opts } => {
                // The frame's reply as it is encoded, without a copy through `out`.
                let reply =
                    render_reply(id, &handle.batch.slots[env].env, &opts).unwrap_or_else(|e| encode(&e));
                handle.out = out;
                return (Some(handle), Bytes::from(reply));
            }
        };
        let reply = match result {
            Ok(()) => out.split().freeze(),
            Err(e) => {
                out.clear();
                Bytes::from(encode(&e))
            }
        };
        handle.out = out;
        (Some(handle), reply)
    }
}

/// Builds a handle's envs (the first from the scenario, the others sharing its road and plans)
/// and the `make` reply.
fn build(
    id: Option<u64>,
    key: u64,
    owner: &[u8],
    client: ClientKey,
    m: Making,
) -> Result<(Handle, Vec<u8>), ErrorReply> {
    let Making { scenario, n, seed, autoreset } = m;
    let first = Env::new(scenario).map_err(|e| env_error(id, e, ErrorCode::BadScenario))?;
    let spec = first.spec().clone();
    let replicas: Vec<Env> = (1..n).map(|_| first.replica()).collect();
    let mut slots = Vec::with_capacity(n as usize);
    slots.push(Slot { env: first, seed, episode: 0, done: false, started: false, cut: false });
    for (i, env) in (1u64..).zip(replicas) {
        let seed = seed.wrapping_add(i);
        slots.push(Slot { env, seed, episode: 0, done: false, started: false, cut: false });
    }
    let reply =
        encode(&MakeReply { ok: true, id, handle: key, num_envs: n, autoreset, spec: (*spec).clone() });
    let handle = Handle {
        owner: owner.to_vec(),
        client,
        batch: Batch::new(slots, spec, autoreset),
        last_used: Instant::now(),
        actions: OwnedActions::Discrete(Vec::new()),
        out: BytesMut::new(),
    };
    Ok((handle, reply))
}

type Reply = Result<Answer, ErrorReply>;

impl From<Vec<u8>> for Answer {
    fn from(v: Vec<u8>) -> Self {
        Answer::Encoded(v)
    }
}

fn err(id: Option<u64>, code: ErrorCode, msg: impl Into<String>) -> ErrorReply {
    ErrorReply::new(id, code, msg)
}

/// Longest inline scenario accepted by `make`: scenarios are a few kB; parsing TOML costs
/// several times its size.
pub(crate) const MAX_TOML_BYTES: usize = 256 << 10;

/// A name from a request as an error message quotes it: at most 64 characters.
fn quoted(name: &str) -> String {
    match name.char_indices().nth(64) {
        Some((cut, _)) => format!("{}…", &name[..cut]),
        None => name.to_string(),
    }
}

/// A `render` reply: the frame of `env`.
fn render_reply(
    id: Option<u64>,
    env: &Env,
    opts: &crate::render::RenderOptions,
) -> Result<Vec<u8>, ErrorReply> {
    let frame = crate::render::render(env, opts)
        .map_err(|e| err(id, ErrorCode::Malformed, format!("width/height: {e}")))?;
    Ok(encode(&RenderReply {
        ok: true,
        id,
        width: frame.width,
        height: frame.height,
        rgb: serde_bytes::ByteBuf::from(frame.rgb),
    }))
}

/// Refuses a request that would start `envs` episodes of `sc` when that costs more than `max`
/// world steps, before any work.
fn check_cost(id: Option<u64>, sc: &Scenario, envs: u64, max: u64) -> Result<(), ErrorReply> {
    let per_env = episode_cost(sc);
    let cost = per_env.saturating_mul(envs);
    if cost > max {
        return Err(err(
            id,
            ErrorCode::LimitExceeded,
            format!(
                "{envs} envs x {per_env} world steps per episode start (fresh start, wait for the \
                 first go, one trial) = {cost} exceeds max_request_cost {max}"
            ),
        ));
    }
    Ok(())
}

/// The reply to a request whose work on some of its `envs` envs was cut by its budget
/// (`max_request_work`): those envs are marked and named; each needs a reset.
fn cut_reply(id: Option<u64>, batch: &mut Batch, work: u64, envs: usize) -> ErrorReply {
    let cut = batch.take_cut();
    let share = work / envs.max(1) as u64;
    err(
        id,
        ErrorCode::LimitExceeded,
        format!(
            "{} of this request's {envs} envs spent their share of max_request_work ({share} of {work} \
             work units) and were stopped: reset them (error.envs); the others completed the request",
            cut.len()
        ),
    )
    .with_envs(cut)
}

/// A failed reset's reply: cut by the work budget, or refused by the env.
fn reset_error(id: Option<u64>, e: EnvError, batch: &mut Batch, work: u64, envs: usize) -> ErrorReply {
    match e {
        EnvError::WorkExceeded { .. } => cut_reply(id, batch, work, envs),
        e => env_error(id, e, ErrorCode::BadOverride),
    }
}

/// A failed step's reply: cut by the work budget, or a bug.
fn step_error(id: Option<u64>, e: StepError, batch: &mut Batch, work: u64, envs: usize) -> ErrorReply {
    match e {
        StepError::Env(EnvError::WorkExceeded { .. }) => cut_reply(id, batch, work, envs),
        e => err(id, ErrorCode::Internal, e.to_string()),
    }
}

fn env_error(id: Option<u64>, e: EnvError, code_for_scenario: ErrorCode) -> ErrorReply {
    match e {
        EnvError::Scenario(m) => err(id, code_for_scenario, m),
        EnvError::EpisodeOver => err(id, ErrorCode::EpisodeOver, e.to_string()),
        other => err(id, ErrorCode::BadAction, other.to_string()),
    }
}

/// Decodes a request that must be exactly one MessagePack map: rmp-serde alone would also read
/// a struct from an array by position, and ignore bytes after the value.
fn decode_map<T: DeserializeOwned>(payload: &[u8]) -> Result<T, String> {
    let is_map = matches!(payload.first(), Some(0x80..=0x8f | 0xde | 0xdf));
    if !is_map {
        return Err("the payload is not a MessagePack map".into());
    }
    let mut de = rmp_serde::Deserializer::new(payload);
    let value = T::deserialize(&mut de).map_err(|e| e.to_string())?;
    let rest = de.into_inner();
    if !rest.is_empty() {
        return Err(format!("{} bytes follow the request's map", rest.len()));
    }
    Ok(value)
}

/// Compares secrets in time that depends only on their lengths, not on where they differ.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl State {
    /// Server state with no handles yet and a worker pool of `config.threads`.
    pub fn new(config: Config) -> Result<Self, rayon::ThreadPoolBuildError> {
        let pool = std::sync::Arc::new(Workers::new(config.threads)?);
        Ok(Self {
            config,
            token: None,
            token_at_handshake: false,
            idle_timeout: None,
            curve: false,
            admission: Admission::default(),
            local: HashMap::new(),
            pool,
            handles: HashMap::new(),
            busy: HashMap::new(),
            pending: HashMap::new(),
            next_handle: 1,
            envs_total: 0,
            dropped: 0,
            holding: HashMap::new(),
            actions: Vec::new(),
            accels: Vec::new(),
        })
    }

    /// Requires every peer to present `token` in `hello` before any other command.
    pub(crate) fn require_token(mut self, token: String) -> Self {
        self.token = Some(token);
        self
    }

    /// The idle timeout `hello` reports (the sessions free idle peers' handles).
    pub(crate) fn with_idle_timeout(mut self, after: Option<Duration>) -> Self {
        self.idle_timeout = after;
        self
    }

    /// Every connection gave the token as its PLAIN password, checked before any of its
    /// messages was queued (reported by `hello`; its `token` field is then not needed).
    pub(crate) fn with_token_at_handshake(mut self) -> Self {
        self.token_at_handshake = true;
        self
    }

    /// Connections are CURVE-authenticated (reported by `hello`).
    pub(crate) fn with_curve(mut self, curve: bool) -> Self {
        self.curve = curve;
        self
    }

    /// Admits scenarios by `admission` instead of the defaults.
    pub fn with_admission(mut self, admission: Admission) -> Self {
        self.admission = admission;
        self
    }

    pub(crate) fn limits(&self) -> &Limits {
        &self.config.limits
    }

    /// Answers one request from `peer`, as if it came on one long-lived connection of its own.
    /// Always returns a reply.
    pub fn handle(&mut self, peer: &[u8], payload: &[u8]) -> Vec<u8> {
        let mut session = self.local.remove(peer).unwrap_or_else(|| Session::new(None, None));
        let reply = match self.respond_in(peer, &mut session, payload) {
            Response::Reply(b) => b.to_vec(),
            Response::Deferred(job) => self.finish((*job).run()).to_vec(),
        };
        self.local.insert(peer.to_vec(), session);
        reply
    }

    /// Puts a finished job's handle back (unless its owner was forgotten meanwhile) and
    /// returns its reply.
    pub(crate) fn finish(&mut self, done: Done) -> Bytes {
        match (self.busy.remove(&done.key), done.handle) {
            (Some(owner), Some(mut handle)) if owner == done.owner => {
                handle.last_used = Instant::now();
                self.handles.insert(done.key, handle);
            }
            (_, handle) => {
                // A failed make, a lost job, or a handle whose owner was forgotten meanwhile.
                self.envs_total -= done.envs;
                let client = match &handle {
                    Some(h) => Some(h.client.clone()),
                    None => self.pending.remove(&done.key),
                };
                if let Some(c) = client {
                    quota::give_back(&mut self.holding, &c, done.envs);
                }
            }
        }
        self.pending.remove(&done.key);
        done.reply
    }

    /// Answers one request from `peer` on the connection of `session`; batch replies are
    /// written into their handle's buffer, which is reused once the previous reply has been
    /// sent (and dropped).
    pub(crate) fn respond_in(&mut self, peer: &[u8], session: &mut Session, payload: &[u8]) -> Response {
        match self.answer(peer, session, payload) {
            Answer::Encoded(v) => Response::Reply(Bytes::from(v)),
            Answer::Deferred(job) => Response::Deferred(job),
        }
    }

    /// Most MessagePack values one request may hold: enough for a list of actions, seeds or
    /// env indices of the largest handle (docs/protocol.md §9).
    fn max_items(&self) -> usize {
        (self.config.limits.max_envs_per_handle as usize).saturating_mul(4).max(1 << 16)
    }

    fn answer(&mut self, peer: &[u8], session: &mut Session, payload: &[u8]) -> Answer {
        if payload.len() as u64 > self.config.limits.max_message_bytes {
            return Answer::Encoded(encode(&err(
                None,
                ErrorCode::MessageTooLarge,
                format!(
                    "message of {} bytes exceeds the limit of {}",
                    payload.len(),
                    self.config.limits.max_message_bytes
                ),
            )));
        }
        // The hot path: a plain step request, read without serde (same checks, same order).
        if let Some(s) = wire::read_step(payload) {
            let result = self
                .admit(session, "step", s.id, s.v)
                .and_then(|()| self.step_bin(peer, s.id, s.handle, s.actions));
            return result.unwrap_or_else(|e| Answer::Encoded(encode(&e)));
        }
        // Before serde sees it: str keys and `cmd`, and a bounded number of values, so that what
        // decoding allocates is bounded by the message's size.
        if let Err(e) = wire::check_shape(payload, self.max_items()) {
            let code = match e {
                wire::ShapeError::TooManyValues { .. } => ErrorCode::LimitExceeded,
                _ => ErrorCode::Malformed,
            };
            return Answer::Encoded(encode(&err(None, code, e.to_string())));
        }
        let header: Header = match decode_map(payload) {
            Ok(h) => h,
            Err(e) => {
                return Answer::Encoded(encode(&err(
                    None,
                    ErrorCode::Malformed,
                    format!("a request is one MessagePack map with a string field 'cmd': {e}"),
                )))
            }
        };
        let id = header.id;
        if let Err(e) = self.admit(session, &header.cmd, id, header.v) {
            return Answer::Encoded(encode(&e));
        }
        let result = match header.cmd.as_str() {
            "hello" => self.hello(session, payload, id),
            "scenarios" => self.scenarios(payload, id),
            "make" => self.make(peer, session, payload, id),
            "reset" => self.reset(peer, payload, id),
            "step" => self.step(peer, payload, id),
            "close" => self.close(peer, payload, id),
            "render" => self.render(peer, payload, id),
            other => Err(err(
                id,
                ErrorCode::UnknownCommand,
                format!(
                    "unknown command '{}' (commands: hello, scenarios, make, reset, step, render, close)",
                    quoted(other)
                ),
            )),
        };
        result.unwrap_or_else(|e| Answer::Encoded(encode(&e)))
    }

    /// The token and the protocol version.
    fn admit(&self, session: &Session, cmd: &str, id: Option<u64>, v: Option<u32>) -> Result<(), ErrorReply> {
        if self.token.is_some() && cmd != "hello" && !session.authorized {
            return Err(err(
                id,
                ErrorCode::Unauthorized,
                "this server requires a token: send it in 'hello' first",
            ));
        }
        if let Some(v) = v {
            if v != PROTOCOL_VERSION {
                return Err(err(
                    id,
                    ErrorCode::UnsupportedVersion,
                    format!("protocol version {v} is not supported; this server speaks {PROTOCOL_VERSION}"),
                ));
            }
        }
        Ok(())
    }

    /// Drops every handle of a peer (its envs are freed); returns how many.
    pub fn forget_peer(&mut self, peer: &[u8]) -> usize {
        self.local.remove(peer);
        // A handle out with a job is dropped when it comes back.
        self.busy.retain(|_, owner| owner != peer);
        let gone: Vec<u64> = self.handles.iter().filter(|(_, h)| h.owner == peer).map(|(k, _)| *k).collect();
        for k in &gone {
            self.drop_handle(*k);
        }
        gone.len()
    }

    /// Frees handle `key` (not out with a job) and gives its envs back.
    fn drop_handle(&mut self, key: u64) {
        if let Some(h) = self.handles.remove(&key) {
            let envs = h.batch.slots.len() as u64;
            self.envs_total -= envs;
            self.dropped += 1;
            quota::give_back(&mut self.holding, &h.client, envs);
        }
    }

    /// Frees the handles no request has used for longer than `after` (whatever else their
    /// connection sends: `hello` keeps no envs); returns them by owner.
    pub(crate) fn expire_unused(&mut self, now: Instant, after: Duration) -> Vec<(Vec<u8>, u64)> {
        let mut old: Vec<(Vec<u8>, u64)> = self
            .handles
            .iter()
            .filter(|(_, h)| now.saturating_duration_since(h.last_used) > after)
            .map(|(k, h)| (h.owner.clone(), *k))
            .collect();
        old.sort_unstable();
        for (_, k) in &old {
            self.drop_handle(*k);
        }
        old
    }

    /// The keys of `peer`'s handles (those out with a job included).
    pub(crate) fn handles_of(&self, peer: &[u8]) -> Vec<u64> {
        let idle = self.handles.iter().filter(|(_, h)| h.owner == peer).map(|(k, _)| *k);
        let busy = self.busy.iter().filter(|(_, o)| o.as_slice() == peer).map(|(k, _)| *k);
        let mut keys: Vec<u64> = idle.chain(busy).collect();
        keys.sort_unstable();
        keys
    }

    /// Handles alive, idle or with a job running.
    pub fn handle_count(&self) -> usize {
        self.handles.len() + self.busy.len()
    }

    /// Takes a handle (known to exist) out of the map for a job.
    fn take_busy(&mut self, key: u64) -> Option<Handle> {
        let h = self.handles.remove(&key)?;
        self.busy.insert(key, h.owner.clone());
        Some(h)
    }

    fn parse<T: DeserializeOwned>(payload: &[u8], id: Option<u64>, cmd: &str) -> Result<T, ErrorReply> {
        decode_map(payload).map_err(|e| err(id, ErrorCode::Malformed, format!("'{cmd}' request: {e}")))
    }

    fn owned(&mut self, peer: &[u8], handle: u64, id: Option<u64>) -> Result<&mut Handle, ErrorReply> {
        match self.handles.get_mut(&handle) {
            Some(h) if h.owner == peer => Ok(h),
            // Another client's handle looks exactly like a missing one.
            _ => Err(err(id, ErrorCode::UnknownHandle, format!("no handle {handle} for this client"))),
        }
    }

    fn hello(&mut self, session: &mut Session, payload: &[u8], id: Option<u64>) -> Reply {
        let h: Hello = Self::parse(payload, id, "hello")?;
        if let Some(token) = &self.token {
            let given = h.token.as_deref().unwrap_or("");
            if !constant_time_eq(given.as_bytes(), token.as_bytes()) {
                session.authorized = false;
                return Err(err(id, ErrorCode::Unauthorized, "wrong or missing token"));
            }
            session.authorized = true;
        }
        let auth = match (self.curve, self.token.is_some() || self.token_at_handshake) {
            (false, false) => "none",
            (false, true) => "token",
            (true, false) => "curve",
            (true, true) => "curve+token",
        };
        Ok(Answer::Encoded(encode(&HelloReply {
            ok: true,
            id: h.id,
            protocol: PROTOCOL_VERSION,
            server: format!("junction {}", env!("CARGO_PKG_VERSION")),
            limits: self.config.limits,
            threads: self.config.threads as u32,
            idle_timeout: self.idle_timeout.map(|d| d.as_secs_f64()),
            auth: auth.to_string(),
            costs: true,
        })))
    }

    fn scenarios(&mut self, payload: &[u8], id: Option<u64>) -> Reply {
        let b: Bare = Self::parse(payload, id, "scenarios")?;
        let mut scenarios = Vec::new();
        for name in builtin_names() {
            let sc = Scenario::load(name).map_err(|e| err(b.id, ErrorCode::Internal, e.to_string()))?;
            scenarios.push(ScenarioInfo {
                name: name.to_string(),
                description: sc.description.clone(),
                agents: sc.ego.iter().map(|e| e.name.clone()).collect(),
            });
        }
        Ok(encode(&ScenariosReply { ok: true, id: b.id, scenarios }).into())
    }

    fn make(&mut self, peer: &[u8], session: &Session, payload: &[u8], id: Option<u64>) -> Reply {
        let m: Make = Self::parse(payload, id, "make")?;
        let id = m.id;
        let limits = self.config.limits;
        let n = m.num_envs;
        if n == 0 {
            return Err(err(id, ErrorCode::Malformed, "num_envs must be at least 1"));
        }
        if n > limits.max_envs_per_handle {
            return Err(err(
                id,
                ErrorCode::LimitExceeded,
                format!("num_envs {n} exceeds max_envs_per_handle {}", limits.max_envs_per_handle),
            ));
        }
        let client = quota::client_of(peer, session.user.as_deref());
        let held = self.holding.get(&client).copied().unwrap_or_default();
        quota::check(&limits, held, self.envs_total, n).map_err(|m| err(id, ErrorCode::LimitExceeded, m))?;
        if m.toml.as_ref().is_some_and(|t| t.len() > MAX_TOML_BYTES) {
            return Err(err(
                id,
                ErrorCode::LimitExceeded,
                format!("an inline scenario is at most {MAX_TOML_BYTES} bytes of TOML"),
            ));
        }
        let mut scenario = match (&m.scenario, &m.toml) {
            (Some(name), None) => {
                if builtin(name).is_none() {
                    let known = builtin_names().collect::<Vec<_>>().join(", ");
                    return Err(err(
                        id,
                        ErrorCode::UnknownScenario,
                        format!("unknown scenario '{name}' (built-in: {known})"),
                    ));
                }
                Scenario::load(name).map_err(|e| err(id, ErrorCode::Internal, e.to_string()))?
            }
            (None, Some(text)) => Scenario::from_toml(text).map_err(|e| match e {
                ScenarioError::Unknown { .. } => err(id, ErrorCode::UnknownScenario, e.to_string()),
                other => err(id, ErrorCode::BadScenario, other.to_string()),
            })?,
            _ => {
                return Err(err(
                    id,
                    ErrorCode::Malformed,
                    "give exactly one of 'scenario' (a name) and 'toml'",
                ))
            }
        };
        if let Some(o) = &m.overrides {
            scenario = scenario
                .with_overrides(overrides_table(o))
                .map_err(|e| err(id, ErrorCode::BadOverride, e.to_string()))?;
        }
        self.admission.admit(&scenario, n as u64).map_err(|m| err(id, ErrorCode::LimitExceeded, m))?;
        check_cost(id, &scenario, n as u64, limits.max_request_cost)?;
        let making = Making { scenario, n, seed: m.seed, autoreset: m.autoreset };
        let key = self.next_handle;
        // The key and the envs are taken now; a failed build gives the envs back.
        self.next_handle += 1;
        self.envs_total += n as u64;
        quota::take(&mut self.holding, &client, n as u64);
        self.busy.insert(key, peer.to_vec());
        self.pending.insert(key, client.clone());
        let (owner, task, pool) = (peer.to_vec(), Task::Make(Box::new(making)), self.pool.clone());
        let work = limits.max_request_work;
        Ok(Answer::Deferred(Box::new(Job { id, key, owner, client, task, pool, work })))
    }

    /// Takes the handle `key` (known to exist) out for a job doing `work` on it.
    fn defer(&mut self, id: Option<u64>, key: u64, work: Work) -> Reply {
        let handle = self.take_busy(key).ok_or_else(|| err(id, ErrorCode::Internal, "handle vanished"))?;
        let (owner, client, pool) = (handle.owner.clone(), handle.client.clone(), self.pool.clone());
        let budget = self.config.limits.max_request_work;
        Ok(Answer::Deferred(Box::new(Job {
            id,
            key,
            owner,
            client,
            task: Task::On(handle, work),
            pool,
            work: budget,
        })))
    }

    fn reset(&mut self, peer: &[u8], payload: &[u8], id: Option<u64>) -> Reply {
        let r: Reset = Self::parse(payload, id, "reset")?;
        let id = r.id;
        let h = match self.handles.get_mut(&r.handle) {
            Some(h) if h.owner == peer => h,
            _ => {
                return Err(err(
                    id,
                    ErrorCode::UnknownHandle,
                    format!("no handle {} for this client", r.handle),
                ))
            }
        };
        let n = h.batch.slots.len();
        if let Some(envs) = &r.envs {
            if let Some(bad) = envs.iter().find(|&&i| i as usize >= n) {
                return Err(err(
                    id,
                    ErrorCode::Malformed,
                    format!("envs: index {bad} is out of range for {n} envs"),
                ));
            }
            let mut seen = vec![false; n];
            if let Some(dup) = envs.iter().find(|&&i| std::mem::replace(&mut seen[i as usize], true)) {
                return Err(err(id, ErrorCode::Malformed, format!("envs: index {dup} is given twice")));
            }
        }
        let count = r.envs.as_ref().map_or(n, |e| e.len());
        let seeds = match (r.seed, r.seeds) {
            (Some(_), Some(_)) => {
                return Err(err(id, ErrorCode::Malformed, "give 'seed' or 'seeds', not both"))
            }
            (Some(s), None) => Some((0..count).map(|i| s.wrapping_add(i as u64)).collect::<Vec<_>>()),
            (None, Some(s)) if s.len() != count => {
                return Err(err(
                    id,
                    ErrorCode::Malformed,
                    format!("seeds: {} given for {count} envs", s.len()),
                ))
            }
            (None, s) => s,
        };
        let options = r.options.as_ref().map(overrides_table);
        if let Some(o) = options.as_ref().filter(|o| !o.is_empty()) {
            // Options may make an episode dearer (a longer warm-up, a smaller dt): its cost is
            // checked before any env moves (invalid options are refused by the reset itself).
            if let Ok(sc) = h.batch.slots[0].env.base_scenario().with_overrides(o.clone()) {
                self.admission.admit(&sc, n as u64).map_err(|m| err(id, ErrorCode::LimitExceeded, m))?;
                check_cost(id, &sc, count as u64, self.config.limits.max_request_cost)?;
            }
        }
        self.defer(id, r.handle, Work::Reset { envs: r.envs, seeds, options })
    }

    fn step(&mut self, peer: &[u8], payload: &[u8], id: Option<u64>) -> Reply {
        let s: Step = Self::parse(payload, id, "step")?;
        let continuous = self.continuous(s.handle);
        match &s.actions {
            Actions::Bytes(b) => self.step_bin(peer, s.id, s.handle, b),
            // A list of integers: the discrete variant's indices, or (continuous) values
            // -1, 0 or 1.
            Actions::List(l) if !continuous => self.step_discrete(peer, s.id, s.handle, l.iter().copied()),
            Actions::List(l) => self.step_continuous(peer, s.id, s.handle, l.iter().map(|&v| v as f32)),
            // As float32 (a value beyond its range becomes ±inf and is refused).
            Actions::Numbers(l) => self.step_continuous(peer, s.id, s.handle, l.iter().map(|&v| v as f32)),
        }
    }

    /// `step` with continuous actions, decoded into the reused buffer.
    fn step_continuous(
        &mut self,
        peer: &[u8],
        id: Option<u64>,
        handle: u64,
        values: impl Iterator<Item = f32>,
    ) -> Reply {
        let mut accels = std::mem::take(&mut self.accels);
        accels.clear();
        accels.extend(values);
        let result = self.step_actions(peer, id, handle, StepActions::Continuous(&accels));
        self.accels = accels;
        result
    }

    /// Whether `handle` is a handle of the continuous variant (false for an unknown handle,
    /// which the step then refuses as such).
    fn continuous(&self, handle: u64) -> bool {
        self.handles.get(&handle).is_some_and(|h| h.batch.spec.is_continuous())
    }

    /// `step` with the actions as a `bin`: int32 LE, or float32 LE for a continuous handle.
    fn step_bin(&mut self, peer: &[u8], id: Option<u64>, handle: u64, bytes: &[u8]) -> Reply {
        let continuous = self.continuous(handle);
        if !bytes.len().is_multiple_of(4) {
            let kind = if continuous { "float32" } else { "int32" };
            return Err(err(
                id,
                ErrorCode::BadAction,
                format!("actions: {} bytes is not a whole number of {kind}", bytes.len()),
            ));
        }
        let words = bytes.chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]);
        if continuous {
            return self.step_continuous(peer, id, handle, words.map(f32::from_le_bytes));
        }
        self.step_discrete(peer, id, handle, words.map(|w| i32::from_le_bytes(w) as i64))
    }

    /// `step` with discrete actions, decoded into the reused buffer.
    fn step_discrete(
        &mut self,
        peer: &[u8],
        id: Option<u64>,
        handle: u64,
        values: impl Iterator<Item = i64>,
    ) -> Reply {
        let mut actions = std::mem::take(&mut self.actions);
        actions.clear();
        actions.extend(values);
        let result = self.step_actions(peer, id, handle, StepActions::Discrete(&actions));
        self.actions = actions;
        result
    }

    fn step_actions(&mut self, peer: &[u8], id: Option<u64>, handle: u64, actions: StepActions<'_>) -> Reply {
        let h = match self.handles.get_mut(&handle) {
            Some(h) if h.owner == peer => h,
            _ => {
                return Err(err(id, ErrorCode::UnknownHandle, format!("no handle {handle} for this client")))
            }
        };
        h.batch.check_actions(actions).map_err(|Refusal { code, message }| err(id, code, message))?;
        h.actions.set(actions);
        self.defer(id, handle, Work::Step)
    }

    fn render(&mut self, peer: &[u8], payload: &[u8], id: Option<u64>) -> Reply {
        let r: RenderRequest = Self::parse(payload, id, "render")?;
        let id = r.id;
        let max = self.config.limits.max_render_pixels;
        let h = self.owned(peer, r.handle, id)?;
        let n = h.batch.slots.len();
        let Some(slot) = h.batch.slots.get(r.env as usize) else {
            return Err(err(
                id,
                ErrorCode::Malformed,
                format!("env: index {} is out of range for {n} envs", r.env),
            ));
        };
        let (width, height) = (
            r.width.unwrap_or(crate::render::DEFAULT_WIDTH),
            r.height.unwrap_or(crate::render::DEFAULT_HEIGHT),
        );
        let pixels = width as u64 * height as u64;
        let sides = 1..=crate::render::MAX_SIDE;
        // Sides out of range are `malformed` (below); the pixel bound applies to the others.
        if sides.contains(&width) && sides.contains(&height) && pixels > max {
            return Err(err(
                id,
                ErrorCode::LimitExceeded,
                format!("a {width} x {height} frame has {pixels} pixels; max_render_pixels is {max}"),
            ));
        }
        if sides.contains(&width) && sides.contains(&height) {
            // Charged before it is drawn: its pixels and the go-profile steps it draws.
            let plan_steps = crate::env::size::EnvSize::of(slot.env.scenario()).plan_steps;
            let work = pixels
                .saturating_mul(RENDER_PIXEL_WORK)
                .saturating_add(plan_steps.saturating_mul(RENDER_PLAN_STEP_WORK));
            let budget = self.config.limits.max_request_work;
            if work > budget {
                return Err(err(
                    id,
                    ErrorCode::LimitExceeded,
                    format!(
                        "a {width} x {height} frame drawing {plan_steps} go-profile steps costs {work} work \
                         units ({RENDER_PIXEL_WORK} per pixel, {RENDER_PLAN_STEP_WORK} per go-profile step); \
                         max_request_work is {budget}"
                    ),
                ));
            }
        }
        let opts = crate::render::RenderOptions::sized(width, height);
        self.defer(id, r.handle, Work::Render { env: r.env as usize, opts })
    }

    fn close(&mut self, peer: &[u8], payload: &[u8], id: Option<u64>) -> Reply {
        let c: Close = Self::parse(payload, id, "close")?;
        self.owned(peer, c.handle, c.id)?;
        self.drop_handle(c.handle);
        Ok(encode(&OkReply { ok: true, id: c.id }).into())
    }
}
