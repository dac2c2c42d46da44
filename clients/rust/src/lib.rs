//! A blocking Rust client for the junction server (DESIGN §5; normative text `docs/protocol.md`).
//!
//! The messages are the types of `junction-protocol`, the one definition the server uses too, so
//! client and server cannot drift. The simulator itself is not a dependency: this crate only
//! speaks the protocol over a ZeroMQ DEALER socket.
//!
//! The `zeromq` crate is async; a trainer wants plain calls, so each [`Client`] owns a private
//! current-thread tokio runtime and blocks on it. Every request has a deadline (the client's
//! timeout), so no call hangs when the server is gone.
//!
//! ```no_run
//! use junction_client::{Client, MakeOptions, ResetOptions};
//! use std::time::Duration;
//!
//! let mut client = Client::connect("tcp://127.0.0.1:5555", Duration::from_secs(5))?;
//! let envs = client.make(&MakeOptions::builtin("t-junction-left").num_envs(16).seed(7))?;
//! let mut batch = client.reset(&envs, &ResetOptions::default())?;
//! let wait = vec![0; envs.num_envs as usize * envs.spec.agents.len()];
//! for _ in 0..10 {
//!     batch = client.step(&envs, &wait)?;
//! }
//! println!("{:?}", batch.observations().shape());
//! client.close(envs)?;
//! # Ok::<(), junction_client::Error>(())
//! ```

mod batch;
mod error;
pub mod local;
pub mod spread;

pub use batch::Batch;
pub use error::{Error, Result};
pub use junction_protocol as protocol;
pub use junction_protocol::{
    Autoreset, EnvInfo, EnvSpec, Episode, ErrorCode, HelloReply, ScenarioInfo, Value,
};
pub use ndarray;

/// A rendered frame: `rgb` is row-major RGB8, `height × width × 3` bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

use bytes::Bytes;
use junction_protocol::{
    decode, encode, Actions, Bare, BatchReply, Close, ErrorReply, Hello, Make, MakeReply, OkReply, Overrides,
    RenderReply, RenderRequest, Reset, ScenariosReply, Step, PROTOCOL_VERSION,
};
use serde::de::DeserializeOwned;
use serde_bytes::ByteBuf;
use std::collections::{HashMap, HashSet};
use std::time::Duration;
use zeromq::{DealerSocket, Socket, SocketRecv, SocketSend, ZmqMessage};

/// Where a handle's scenario comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum ScenarioSource {
    /// A built-in scenario name (see [`Client::scenarios`]).
    Builtin(String),
    /// An inline scenario in TOML (it may `extends` a built-in).
    Toml(String),
}

/// What `make` asks for. Built with [`MakeOptions::builtin`] or [`MakeOptions::toml`] and the
/// chained setters; the defaults are the protocol's (1 env, seed 0, next-step autoreset).
#[derive(Debug, Clone, PartialEq)]
pub struct MakeOptions {
    pub scenario: ScenarioSource,
    /// Dotted scenario keys (`traffic.density`) or their aliases (`density`, `reward`, …).
    pub overrides: Overrides,
    pub num_envs: u32,
    /// Env i's first episode uses `seed + i`.
    pub seed: u64,
    pub autoreset: Autoreset,
}

impl MakeOptions {
    pub fn builtin(name: impl Into<String>) -> Self {
        Self::new(ScenarioSource::Builtin(name.into()))
    }

    pub fn toml(text: impl Into<String>) -> Self {
        Self::new(ScenarioSource::Toml(text.into()))
    }

    fn new(scenario: ScenarioSource) -> Self {
        Self { scenario, overrides: Overrides::new(), num_envs: 1, seed: 0, autoreset: Autoreset::default() }
    }

    pub fn num_envs(mut self, n: u32) -> Self {
        self.num_envs = n;
        self
    }

    pub fn seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    pub fn autoreset(mut self, mode: Autoreset) -> Self {
        self.autoreset = mode;
        self
    }

    /// Adds one scenario override.
    pub fn set(mut self, key: impl Into<String>, value: Value) -> Self {
        self.overrides.insert(key.into(), value);
        self
    }
}

/// What `reset` asks for. The default resets every env, each continuing its own seed sequence
/// (the first reset after `make` uses `make`'s `seed + i`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ResetOptions {
    /// Env i (of those reset) gets `seed + i`.
    pub seed: Option<u64>,
    /// One seed per env reset (exclusive with `seed`).
    pub seeds: Option<Vec<u64>>,
    /// Scenario overrides for the episodes this reset starts (later autoresets use the
    /// scenario as made), as Gymnasium's `reset(options=...)`.
    pub options: Option<Overrides>,
    /// Reset only these envs; the others keep running.
    pub envs: Option<Vec<u32>>,
}

impl ResetOptions {
    pub fn seed(seed: u64) -> Self {
        Self { seed: Some(seed), ..Self::default() }
    }

    pub fn seeds(seeds: Vec<u64>) -> Self {
        Self { seeds: Some(seeds), ..Self::default() }
    }

    /// Restricts the reset to these envs.
    pub fn only(mut self, envs: Vec<u32>) -> Self {
        self.envs = Some(envs);
        self
    }

    pub fn with_options(mut self, options: Overrides) -> Self {
        self.options = Some(options);
        self
    }
}

/// A handle's envs as `make` made them: pass it to [`Client::reset`], [`Client::step`] and
/// [`Client::close`] of the client that made it (handles belong to one connection).
#[derive(Debug, Clone, PartialEq)]
pub struct EnvSet {
    pub handle: u64,
    pub num_envs: u32,
    pub autoreset: Autoreset,
    /// Spaces: observation layout, number of actions, agents.
    pub spec: EnvSpec,
}

impl EnvSet {
    /// How many actions a step takes: one per env and agent, env-major.
    pub fn action_count(&self) -> usize {
        self.num_envs as usize * self.spec.agents.len()
    }
}

/// A step sent by [`Client::step_async`] whose batch [`Client::step_wait`] collects.
#[must_use = "a step in flight is collected with Client::step_wait"]
#[derive(Debug, PartialEq, Eq)]
pub struct PendingStep {
    id: u64,
}

/// One connection to a server. Not `Sync`: one thread drives it. Requests go one at a time, or
/// several steps in flight ([`Client::step_async`]; the server answers in order).
pub struct Client {
    /// Declared before `rt`, so it is dropped while its runtime still exists.
    socket: DealerSocket,
    rt: tokio::runtime::Runtime,
    timeout: Duration,
    next_id: u64,
    /// Ids of the steps in flight, and replies to them that came while another was awaited.
    pending: HashSet<u64>,
    early: HashMap<u64, (bool, Bytes)>,
}

impl Client {
    /// Connects a DEALER socket to `endpoint` (`tcp://host:port` or `ipc://path`), waiting at
    /// most `timeout`; `timeout` is then every request's deadline. Connecting does not talk to
    /// the server: call [`Client::hello`] to check it answers.
    pub fn connect(endpoint: &str, timeout: Duration) -> Result<Self> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| Error::Transport(zeromq::ZmqError::Network(e)))?;
        let mut socket = DealerSocket::new();
        // The crate retries a refused connection forever; the deadline bounds it.
        let connected = rt.block_on(async { tokio::time::timeout(timeout, socket.connect(endpoint)).await });
        match connected {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(Error::Transport(e)),
            Err(_) => return Err(Error::Timeout { after: timeout }),
        }
        Ok(Self { socket, rt, timeout, next_id: 1, pending: HashSet::new(), early: HashMap::new() })
    }

    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    /// Changes the deadline of the following requests.
    pub fn set_timeout(&mut self, timeout: Duration) {
        self.timeout = timeout;
    }

    /// The server's version, limits and thread count.
    pub fn hello(&mut self) -> Result<HelloReply> {
        let id = self.id();
        let req = Hello {
            cmd: "hello".into(),
            v: Some(PROTOCOL_VERSION),
            id: Some(id),
            token: None,
            client: Some(format!("junction-client {}", env!("CARGO_PKG_VERSION"))),
        };
        self.request(&req, id)
    }

    /// The built-in scenarios.
    pub fn scenarios(&mut self) -> Result<Vec<ScenarioInfo>> {
        let id = self.id();
        let req = Bare { cmd: "scenarios".into(), v: Some(PROTOCOL_VERSION), id: Some(id) };
        let reply: ScenariosReply = self.request(&req, id)?;
        Ok(reply.scenarios)
    }

    /// Makes a handle of `num_envs` envs. They must be reset before the first step.
    pub fn make(&mut self, opts: &MakeOptions) -> Result<EnvSet> {
        let id = self.id();
        let (scenario, toml) = match &opts.scenario {
            ScenarioSource::Builtin(name) => (Some(name.clone()), None),
            ScenarioSource::Toml(text) => (None, Some(text.clone())),
        };
        let req = Make {
            cmd: "make".into(),
            v: Some(PROTOCOL_VERSION),
            id: Some(id),
            scenario,
            toml,
            overrides: (!opts.overrides.is_empty()).then(|| opts.overrides.clone()),
            num_envs: opts.num_envs,
            seed: opts.seed,
            autoreset: opts.autoreset,
        };
        let r: MakeReply = self.request(&req, id)?;
        Ok(EnvSet { handle: r.handle, num_envs: r.num_envs, autoreset: r.autoreset, spec: r.spec })
    }

    /// Resets the handle's envs (all, or `opts.envs`); envs not reset report unchanged.
    pub fn reset(&mut self, envs: &EnvSet, opts: &ResetOptions) -> Result<Batch> {
        let id = self.id();
        let req = Reset {
            cmd: "reset".into(),
            v: Some(PROTOCOL_VERSION),
            id: Some(id),
            handle: envs.handle,
            seed: opts.seed,
            seeds: opts.seeds.clone(),
            options: opts.options.clone(),
            envs: opts.envs.clone(),
        };
        Batch::from_reply(self.request::<_, BatchReply>(&req, id)?)
    }

    /// One decision step of every env: `actions` holds one action per env and agent,
    /// env-major (`[num_envs, num_agents]`; 0 = wait). The server checks them: a wrong count
    /// or an action outside `Discrete(n)` is refused with `bad_action` and nothing moves.
    pub fn step(&mut self, envs: &EnvSet, actions: &[i32]) -> Result<Batch> {
        let pending = self.step_async(envs, actions)?;
        self.step_wait(pending)
    }

    /// Sends a step without waiting for its batch: a trainer with two handles chooses one's
    /// actions while the server steps the other. Collect it with [`Client::step_wait`].
    pub fn step_async(&mut self, envs: &EnvSet, actions: &[i32]) -> Result<PendingStep> {
        let id = self.id();
        let bytes: Vec<u8> = actions.iter().flat_map(|a| a.to_le_bytes()).collect();
        let req = Step {
            cmd: "step".into(),
            v: Some(PROTOCOL_VERSION),
            id: Some(id),
            handle: envs.handle,
            actions: Actions::Bytes(ByteBuf::from(bytes)),
        };
        self.send(encode(&req))?;
        self.pending.insert(id);
        Ok(PendingStep { id })
    }

    /// The batch of a step [`Client::step_async`] sent, whatever order the waits come in
    /// (replies to other steps in flight that arrive first are kept for their own wait). After
    /// an error or a timeout the step is forgotten: a late reply to it is dropped.
    pub fn step_wait(&mut self, step: PendingStep) -> Result<Batch> {
        let got = match self.early.remove(&step.id) {
            Some(frame) => Ok(frame),
            None => self.receive(Some(step.id)),
        };
        self.pending.remove(&step.id);
        let frame = Self::checked(got?)?;
        Batch::from_reply(decode::<BatchReply>(&frame)?)
    }

    /// Frees the handle's envs on the server.
    pub fn close(&mut self, envs: EnvSet) -> Result<()> {
        let id = self.id();
        let req = Close { cmd: "close".into(), v: Some(PROTOCOL_VERSION), id: Some(id), handle: envs.handle };
        let _: OkReply = self.request(&req, id)?;
        Ok(())
    }

    /// A top-down RGB frame of env `env` (row-major, `height × width × 3` bytes); `size` is
    /// `(width, height)` in pixels, the server's default (600 × 400) when `None`.
    pub fn render(&mut self, envs: &EnvSet, env: u32, size: Option<(u32, u32)>) -> Result<Frame> {
        let id = self.id();
        let req = RenderRequest {
            cmd: "render".into(),
            v: Some(PROTOCOL_VERSION),
            id: Some(id),
            handle: envs.handle,
            env,
            width: size.map(|s| s.0),
            height: size.map(|s| s.1),
        };
        let r: RenderReply = self.request(&req, id)?;
        let want = r.width as usize * r.height as usize * 3;
        if r.rgb.len() != want {
            return Err(Error::Decode(format!(
                "render: {} bytes for {}x{} RGB",
                r.rgb.len(),
                r.width,
                r.height
            )));
        }
        Ok(Frame { width: r.width, height: r.height, rgb: r.rgb.into_vec() })
    }

    /// Escape hatch: sends `payload` as one frame and returns the reply's frame. An error
    /// reply becomes [`Error::Server`]. The reply is not matched by id: the next one is taken.
    pub fn raw(&mut self, payload: &[u8]) -> Result<Vec<u8>> {
        Ok(self.exchange(payload.to_vec(), None)?.to_vec())
    }

    fn id(&mut self) -> u64 {
        let id = self.next_id;
        self.next_id += 1;
        id
    }

    fn request<Q: serde::Serialize, R: DeserializeOwned>(&mut self, req: &Q, id: u64) -> Result<R> {
        let frame = self.exchange(encode(req), Some(id))?;
        Ok(decode(&frame)?)
    }

    /// Sends one frame and waits for the reply carrying `id` (or the next reply when `None`),
    /// each within the timeout. An error reply becomes [`Error::Server`].
    fn exchange(&mut self, payload: Vec<u8>, id: Option<u64>) -> Result<Bytes> {
        self.send(payload)?;
        Self::checked(self.receive(id)?)
    }

    fn send(&mut self, payload: Vec<u8>) -> Result<()> {
        let timeout = self.timeout;
        let socket = &mut self.socket;
        self.rt
            .block_on(async { tokio::time::timeout(timeout, socket.send(ZmqMessage::from(payload))).await })
            .map_err(|_| Error::Timeout { after: timeout })?
            .map_err(Error::Transport)
    }

    /// The reply carrying `id` (the next reply when `None`). Replies to other steps in flight
    /// are kept for their waits; replies with any other id are late answers to requests that
    /// timed out, and are dropped.
    fn receive(&mut self, id: Option<u64>) -> Result<(bool, Bytes)> {
        let timeout = self.timeout;
        let (socket, pending, early) = (&mut self.socket, &self.pending, &mut self.early);
        let work = async move {
            loop {
                let msg = socket.recv().await.map_err(Error::Transport)?;
                if msg.len() != 1 {
                    return Err(Error::Decode(format!("a reply is one frame, got {}", msg.len())));
                }
                let Some(frame) = msg.into_vec().pop() else { continue };
                // Every reply has `ok` and `id`; the rest is decoded once it is known to be ours.
                let head: OkReply = decode(&frame)?;
                // An error before the server read the id (malformed, too large) has none.
                if id.is_none() || head.id.is_none() || head.id == id {
                    return Ok((head.ok, frame));
                }
                if let Some(other) = head.id.filter(|i| pending.contains(i)) {
                    early.insert(other, (head.ok, frame));
                }
            }
        };
        self.rt
            .block_on(async { tokio::time::timeout(timeout, work).await })
            .map_err(|_| Error::Timeout { after: timeout })?
    }

    /// The frame of an `ok` reply, or the error reply as [`Error::Server`].
    fn checked((ok, frame): (bool, Bytes)) -> Result<Bytes> {
        if !ok {
            let e: ErrorReply = decode(&frame)?;
            return Err(Error::Server { code: e.error.code, message: e.error.message });
        }
        Ok(frame)
    }
}
