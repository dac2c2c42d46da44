//! Commands: decode a request, check it, act on the state, encode the reply. Nothing a client
//! sends can panic this code or touch another client's handles.

use super::batch::{Batch, Refusal, Slot, Workers};
use super::wire;
use crate::env::{Env, EnvError};
use crate::scenario::{builtin, builtin_names, overrides_table, Scenario, ScenarioError};
use bytes::{Bytes, BytesMut};
use junction_protocol::{
    encode, Actions, Bare, Close, ErrorCode, ErrorReply, Header, Hello, HelloReply, Limits, Make, MakeReply,
    OkReply, RenderReply, RenderRequest, Reset, ScenarioInfo, ScenariosReply, Step, PROTOCOL_VERSION,
};
use serde::de::DeserializeOwned;
use std::collections::{HashMap, HashSet};
use std::time::{Duration, Instant};

/// Server settings that clients can see (`hello`).
#[derive(Debug, Clone, Copy)]
pub struct Config {
    pub limits: Limits,
    pub threads: usize,
}

struct Handle {
    owner: Vec<u8>,
    batch: Batch,
}

pub struct State {
    config: Config,
    /// When set, a peer must give this token in `hello` before any other command.
    token: Option<String>,
    authorized: HashSet<Vec<u8>>,
    /// Peers silent for longer lose their handles (see [`State::expire_idle`]).
    idle_timeout: Option<Duration>,
    last_seen: HashMap<Vec<u8>, Instant>,
    pool: Workers,
    handles: HashMap<u64, Handle>,
    next_handle: u64,
    envs_total: u64,
    /// Batch replies are written here; its storage is reused once the last reply was sent.
    out: BytesMut,
    /// The current step's actions, decoded (reused from request to request).
    actions: Vec<i64>,
}

/// A reply: encoded by itself, or a batch reply waiting in `State::out`.
enum Answer {
    Encoded(Vec<u8>),
    Batch,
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
    pub fn new(config: Config) -> Result<Self, rayon::ThreadPoolBuildError> {
        let pool = Workers::new(config.threads)?;
        Ok(Self {
            config,
            token: None,
            authorized: HashSet::new(),
            idle_timeout: None,
            last_seen: HashMap::new(),
            pool,
            handles: HashMap::new(),
            next_handle: 1,
            envs_total: 0,
            out: BytesMut::new(),
            actions: Vec::new(),
        })
    }

    /// Requires every peer to present `token` in `hello` before any other command.
    pub(crate) fn require_token(mut self, token: String) -> Self {
        self.token = Some(token);
        self
    }

    /// Frees the handles of peers that have sent nothing for `after`.
    pub(crate) fn with_idle_timeout(mut self, after: Duration) -> Self {
        self.idle_timeout = Some(after);
        self
    }

    /// Frees the handles of every peer idle for longer than the idle timeout; returns how many
    /// handles were freed.
    pub(crate) fn expire_idle(&mut self, now: Instant) -> usize {
        let Some(limit) = self.idle_timeout else { return 0 };
        let idle: Vec<Vec<u8>> = self
            .last_seen
            .iter()
            .filter(|(_, &t)| now.saturating_duration_since(t) > limit)
            .map(|(p, _)| p.clone())
            .collect();
        idle.iter().map(|p| self.forget_peer(p)).sum()
    }

    /// Answers one request from `peer`. Always returns a reply.
    pub fn handle(&mut self, peer: &[u8], payload: &[u8]) -> Vec<u8> {
        self.respond(peer, payload).to_vec()
    }

    /// [`State::handle`] without copying the reply: batch replies are written into a buffer
    /// that is reused once the previous reply has been sent (and dropped).
    pub(crate) fn respond(&mut self, peer: &[u8], payload: &[u8]) -> Bytes {
        self.out.clear();
        match self.answer(peer, payload) {
            Answer::Encoded(v) => Bytes::from(v),
            Answer::Batch => self.out.split().freeze(),
        }
    }

    fn seen(&mut self, peer: &[u8]) {
        let now = Instant::now();
        match self.last_seen.get_mut(peer) {
            Some(t) => *t = now,
            None => {
                self.last_seen.insert(peer.to_vec(), now);
            }
        }
    }

    fn answer(&mut self, peer: &[u8], payload: &[u8]) -> Answer {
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
            self.seen(peer);
            let result = self
                .admit(peer, "step", s.id, s.v)
                .and_then(|()| self.step_bin(peer, s.id, s.handle, s.actions));
            return result.unwrap_or_else(|e| Answer::Encoded(encode(&e)));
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
        self.seen(peer);
        if let Err(e) = self.admit(peer, &header.cmd, id, header.v) {
            return Answer::Encoded(encode(&e));
        }
        let result = match header.cmd.as_str() {
            "hello" => self.hello(peer, payload, id),
            "scenarios" => self.scenarios(payload, id),
            "make" => self.make(peer, payload, id),
            "reset" => self.reset(peer, payload, id),
            "step" => self.step(peer, payload, id),
            "close" => self.close(peer, payload, id),
            "render" => self.render(peer, payload, id),
            other => Err(err(
                id,
                ErrorCode::UnknownCommand,
                format!(
                    "unknown command '{other}' (commands: hello, scenarios, make, reset, step, render, close)"
                ),
            )),
        };
        result.unwrap_or_else(|e| Answer::Encoded(encode(&e)))
    }

    /// The token and the protocol version.
    fn admit(&self, peer: &[u8], cmd: &str, id: Option<u64>, v: Option<u32>) -> Result<(), ErrorReply> {
        if self.token.is_some() && cmd != "hello" && !self.authorized.contains(peer) {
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

    /// Drops every handle of a peer (its envs are freed).
    pub fn forget_peer(&mut self, peer: &[u8]) -> usize {
        self.authorized.remove(peer);
        self.last_seen.remove(peer);
        let gone: Vec<u64> = self.handles.iter().filter(|(_, h)| h.owner == peer).map(|(k, _)| *k).collect();
        for k in &gone {
            if let Some(h) = self.handles.remove(k) {
                self.envs_total -= h.batch.slots.len() as u64;
            }
        }
        gone.len()
    }

    pub fn handle_count(&self) -> usize {
        self.handles.len()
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

    fn hello(&mut self, peer: &[u8], payload: &[u8], id: Option<u64>) -> Reply {
        let h: Hello = Self::parse(payload, id, "hello")?;
        if let Some(token) = &self.token {
            let given = h.token.as_deref().unwrap_or("");
            if !constant_time_eq(given.as_bytes(), token.as_bytes()) {
                self.authorized.remove(peer);
                return Err(err(id, ErrorCode::Unauthorized, "wrong or missing token"));
            }
            self.authorized.insert(peer.to_vec());
        }
        Ok(Answer::Encoded(encode(&HelloReply {
            ok: true,
            id: h.id,
            protocol: PROTOCOL_VERSION,
            server: format!("junction {}", env!("CARGO_PKG_VERSION")),
            limits: self.config.limits,
            threads: self.config.threads as u32,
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

    fn make(&mut self, peer: &[u8], payload: &[u8], id: Option<u64>) -> Reply {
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
        if self.envs_total + n as u64 > limits.max_envs_total as u64 {
            return Err(err(
                id,
                ErrorCode::LimitExceeded,
                format!(
                    "{} envs exist; {n} more exceed max_envs_total {}",
                    self.envs_total, limits.max_envs_total
                ),
            ));
        }
        let mine = self.handles.values().filter(|h| h.owner == peer).count() as u32;
        if mine >= limits.max_handles_per_client {
            return Err(err(
                id,
                ErrorCode::LimitExceeded,
                format!("this client has {mine} handles, the limit is {}", limits.max_handles_per_client),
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
        let first = Env::new(scenario).map_err(|e| env_error(id, e, ErrorCode::BadScenario))?;
        let spec = first.spec().clone();
        let replicas: Vec<Env> = (1..n).map(|_| first.replica()).collect();
        let mut slots = Vec::with_capacity(n as usize);
        slots.push(Slot { env: first, seed: m.seed, episode: 0, done: false, started: false });
        for (i, env) in (1u64..).zip(replicas) {
            slots.push(Slot { env, seed: m.seed.wrapping_add(i), episode: 0, done: false, started: false });
        }
        let handle = self.next_handle;
        self.next_handle += 1;
        self.envs_total += n as u64;
        self.handles.insert(
            handle,
            Handle { owner: peer.to_vec(), batch: Batch::new(slots, spec.clone(), m.autoreset) },
        );
        Ok(encode(&MakeReply {
            ok: true,
            id,
            handle,
            num_envs: n,
            autoreset: m.autoreset,
            spec: (*spec).clone(),
        })
        .into())
    }

    fn reset(&mut self, peer: &[u8], payload: &[u8], id: Option<u64>) -> Reply {
        let r: Reset = Self::parse(payload, id, "reset")?;
        let id = r.id;
        let pool = &self.pool;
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
        let chosen = h
            .batch
            .reset(pool, r.envs.as_deref(), seeds, options.as_ref())
            .map_err(|e| env_error(id, e, ErrorCode::BadOverride))?;
        h.batch.set_reset_reports(&chosen);
        if let Err(e) = h.batch.write_reply(id, r.handle, &mut self.out) {
            self.out.clear();
            return Err(err(id, ErrorCode::Internal, format!("encoding the reply: {e}")));
        }
        Ok(Answer::Batch)
    }

    fn step(&mut self, peer: &[u8], payload: &[u8], id: Option<u64>) -> Reply {
        let s: Step = Self::parse(payload, id, "step")?;
        match &s.actions {
            Actions::List(l) => {
                let mut actions = std::mem::take(&mut self.actions);
                actions.clear();
                actions.extend_from_slice(l);
                let result = self.step_actions(peer, s.id, s.handle, &actions);
                self.actions = actions;
                result
            }
            Actions::Bytes(b) => self.step_bin(peer, s.id, s.handle, b),
        }
    }

    /// `step` with the actions as int32 LE bytes.
    fn step_bin(&mut self, peer: &[u8], id: Option<u64>, handle: u64, bytes: &[u8]) -> Reply {
        if !bytes.len().is_multiple_of(4) {
            return Err(err(
                id,
                ErrorCode::BadAction,
                format!("actions: {} bytes is not a whole number of int32", bytes.len()),
            ));
        }
        let mut actions = std::mem::take(&mut self.actions);
        actions.clear();
        actions.extend(bytes.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64));
        let result = self.step_actions(peer, id, handle, &actions);
        self.actions = actions;
        result
    }

    fn step_actions(&mut self, peer: &[u8], id: Option<u64>, handle: u64, actions: &[i64]) -> Reply {
        let pool = &self.pool;
        let h = match self.handles.get_mut(&handle) {
            Some(h) if h.owner == peer => h,
            _ => {
                return Err(err(id, ErrorCode::UnknownHandle, format!("no handle {handle} for this client")))
            }
        };
        h.batch.check_actions(actions).map_err(|Refusal { code, message }| err(id, code, message))?;
        h.batch
            .step(pool, actions, id, handle, &mut self.out)
            .map_err(|e| err(id, ErrorCode::Internal, e.to_string()))?;
        Ok(Answer::Batch)
    }

    fn render(&mut self, peer: &[u8], payload: &[u8], id: Option<u64>) -> Reply {
        let r: RenderRequest = Self::parse(payload, id, "render")?;
        let id = r.id;
        let h = self.owned(peer, r.handle, id)?;
        let n = h.batch.slots.len();
        let Some(slot) = h.batch.slots.get(r.env as usize) else {
            return Err(err(
                id,
                ErrorCode::Malformed,
                format!("env: index {} is out of range for {n} envs", r.env),
            ));
        };
        let opts = crate::render::RenderOptions::sized(
            r.width.unwrap_or(crate::render::DEFAULT_WIDTH),
            r.height.unwrap_or(crate::render::DEFAULT_HEIGHT),
        );
        let frame = crate::render::render(&slot.env, &opts)
            .map_err(|e| err(id, ErrorCode::Malformed, format!("width/height: {e}")))?;
        Ok(encode(&RenderReply {
            ok: true,
            id,
            width: frame.width,
            height: frame.height,
            rgb: serde_bytes::ByteBuf::from(frame.rgb),
        })
        .into())
    }

    fn close(&mut self, peer: &[u8], payload: &[u8], id: Option<u64>) -> Reply {
        let c: Close = Self::parse(payload, id, "close")?;
        self.owned(peer, c.handle, c.id)?;
        if let Some(h) = self.handles.remove(&c.handle) {
            self.envs_total -= h.batch.slots.len() as u64;
        }
        Ok(encode(&OkReply { ok: true, id: c.id }).into())
    }
}
