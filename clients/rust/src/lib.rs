//! A blocking Rust client for the junction server (normative text: `docs/protocol.md`).
//!
//! The messages are the types of `junction-protocol`, the one definition the server uses too, so
//! client and server cannot drift. The simulator itself is not a dependency: this crate only
//! speaks the protocol over a libzmq DEALER socket (the `zmq` crate).
//!
//! Calls block. Every request has a deadline (the client's timeout), so no call hangs when the
//! server is gone. [`ConnectOptions`] adds the server's token and CURVE encryption
//! (docs/security.md).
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

#![warn(missing_docs)]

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
    /// Frame width, pixels.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// The pixels, RGB8, row-major.
    pub rgb: Vec<u8>,
}

use junction_protocol::{
    decode, encode, Actions, Bare, BatchReply, Close, ErrorReply, Hello, Make, MakeReply, OkReply, Overrides,
    RenderReply, RenderRequest, Reset, ScenariosReply, Step, PROTOCOL_VERSION,
};
use serde::de::DeserializeOwned;
use serde_bytes::ByteBuf;
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

type Bytes = Vec<u8>;

/// How to reach a server beyond its endpoint (docs/security.md).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ConnectOptions {
    /// The server's shared secret: the password of ZeroMQ's PLAIN mechanism, checked by the
    /// server in the handshake before any request (with `curve`, sent in [`Client::hello`]
    /// instead: CURVE's handshake carries no password).
    pub token: Option<String>,
    /// CURVE: encrypt the connection and authenticate with these keys.
    pub curve: Option<CurveKeys>,
}

/// A CURVE client's keys, Z85-encoded (40 characters each).
#[derive(Debug, Clone, PartialEq)]
pub struct CurveKeys {
    /// The server's public key.
    pub server_public: String,
    /// This client's public key.
    pub public: String,
    /// This client's secret key.
    pub secret: String,
}

impl CurveKeys {
    /// Reads the server's public certificate (`server.key`) and this client's secret one
    /// (`client.key_secret`), as `junction keygen` (or pyzmq's `zmq.auth`) writes them.
    pub fn from_files(server_public: &Path, client_secret: &Path) -> Result<Self> {
        let read = |p: &Path| -> Result<(Option<String>, Option<String>)> {
            let text = std::fs::read_to_string(p)
                .map_err(|e| Error::Config(format!("reading {}: {e}", p.display())))?;
            let (mut public, mut secret) = (None, None);
            for line in text.lines().map(str::trim).filter(|l| !l.starts_with('#')) {
                if let Some((k, v)) = line.split_once('=') {
                    let v = v.trim().trim_matches('"').to_string();
                    match k.trim() {
                        "public-key" => public = Some(v),
                        "secret-key" => secret = Some(v),
                        _ => {}
                    }
                }
            }
            Ok((public, secret))
        };
        let missing = |p: &Path, what: &str| Error::Config(format!("{}: no {what} line", p.display()));
        let server_public = read(server_public)?.0.ok_or_else(|| missing(server_public, "public-key"))?;
        let (public, secret) = read(client_secret)?;
        Ok(Self {
            server_public,
            public: public.ok_or_else(|| missing(client_secret, "public-key"))?,
            secret: secret.ok_or_else(|| missing(client_secret, "secret-key"))?,
        })
    }
}

/// Paths of a CURVE client's certificate files (see [`CurveKeys::from_files`]).
#[derive(Debug, Clone, PartialEq)]
pub struct CurveFiles {
    /// The server's public certificate (`server.key`).
    pub server_public: PathBuf,
    /// This client's secret certificate.
    pub client_secret: PathBuf,
}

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
    /// A built-in name or inline TOML.
    pub scenario: ScenarioSource,
    /// Dotted scenario keys (`traffic.density`) or their aliases (`density`, `reward`, …).
    pub overrides: Overrides,
    /// Envs in the handle.
    pub num_envs: u32,
    /// Env i's first episode uses `seed + i`.
    pub seed: u64,
    /// What happens to an env whose episode ended (the protocol's autoreset modes).
    pub autoreset: Autoreset,
}

impl MakeOptions {
    /// Options for the built-in scenario `name`.
    pub fn builtin(name: impl Into<String>) -> Self {
        Self::new(ScenarioSource::Builtin(name.into()))
    }

    /// Options for an inline TOML scenario.
    pub fn toml(text: impl Into<String>) -> Self {
        Self::new(ScenarioSource::Toml(text.into()))
    }

    fn new(scenario: ScenarioSource) -> Self {
        Self { scenario, overrides: Overrides::new(), num_envs: 1, seed: 0, autoreset: Autoreset::default() }
    }

    /// Sets the number of envs.
    pub fn num_envs(mut self, n: u32) -> Self {
        self.num_envs = n;
        self
    }

    /// Sets the seed: env i's first episode uses `seed + i`.
    pub fn seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    /// Sets the autoreset mode.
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
    /// Resets every env, env i with `seed + i`.
    pub fn seed(seed: u64) -> Self {
        Self { seed: Some(seed), ..Self::default() }
    }

    /// Resets every env with its own seed, one per env.
    pub fn seeds(seeds: Vec<u64>) -> Self {
        Self { seeds: Some(seeds), ..Self::default() }
    }

    /// Restricts the reset to these envs.
    pub fn only(mut self, envs: Vec<u32>) -> Self {
        self.envs = Some(envs);
        self
    }

    /// Sets scenario overrides for the episodes this reset starts.
    pub fn with_options(mut self, options: Overrides) -> Self {
        self.options = Some(options);
        self
    }
}

/// A handle's envs as `make` made them: pass it to [`Client::reset`], [`Client::step`] and
/// [`Client::close`] of the client that made it (handles belong to one connection).
#[derive(Debug, Clone, PartialEq)]
pub struct EnvSet {
    /// The server's id for the handle.
    pub handle: u64,
    /// Envs in the handle.
    pub num_envs: u32,
    /// Its autoreset mode, as made.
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
    /// Declared before `_ctx`, so it is closed before its context ends.
    socket: zmq::Socket,
    /// The socket monitor's handshake events, until a reply shows the handshake succeeded.
    monitor: Option<zmq::Socket>,
    _ctx: zmq::Context,
    timeout: Duration,
    /// The token for `hello` (over CURVE only).
    token: Option<String>,
    /// The mechanism this client offers ("NULL", "PLAIN" or "CURVE"), for refusals' messages.
    mechanism: &'static str,
    next_id: u64,
    /// Ids of the steps in flight, and replies to them that came while another was awaited.
    pending: HashSet<u64>,
    early: HashMap<u64, (bool, Bytes)>,
}

impl Client {
    /// Connects a DEALER socket to `endpoint` (`tcp://host:port` or `ipc://path`); `timeout`
    /// is every request's deadline. Connecting does not wait for or talk to the server (libzmq
    /// connects in the background): call [`Client::hello`] to check it answers.
    pub fn connect(endpoint: &str, timeout: Duration) -> Result<Self> {
        Self::connect_with(endpoint, timeout, &ConnectOptions::default())
    }

    /// [`Client::connect`] with a token and/or CURVE keys (docs/security.md).
    pub fn connect_with(endpoint: &str, timeout: Duration, opts: &ConnectOptions) -> Result<Self> {
        let ctx = zmq::Context::new();
        let socket = ctx.socket(zmq::DEALER)?;
        // Nothing is left queued for a server that is gone once the client is dropped.
        socket.set_linger(0)?;
        if let Some(keys) = &opts.curve {
            if !zmq::has("curve").unwrap_or(false) {
                return Err(Error::Config("this build's libzmq has no CURVE support".into()));
            }
            socket.set_curve_serverkey(keys.server_public.as_bytes())?;
            socket.set_curve_publickey(keys.public.as_bytes())?;
            socket.set_curve_secretkey(keys.secret.as_bytes())?;
        } else if let Some(token) = &opts.token {
            if token.len() > 255 {
                return Err(Error::Config("a token is at most 255 bytes (the PLAIN password)".into()));
            }
            socket.set_plain_username(Some("junction-client"))?;
            socket.set_plain_password(Some(token))?;
        }
        // Until a handshake succeeds its refusal is reported at once, not as a timeout.
        use zmq::SocketEvent as E;
        let events = [E::HANDSHAKE_SUCCEEDED, E::HANDSHAKE_FAILED_AUTH, E::HANDSHAKE_FAILED_PROTOCOL]
            .iter()
            .fold(0i32, |all, e| all | i32::from(e.to_raw()));
        socket.monitor("inproc://junction-client.monitor", events)?;
        let monitor = ctx.socket(zmq::PAIR)?;
        monitor.set_linger(0)?;
        // Unbounded: libzmq's I/O thread would block on a full monitor pipe.
        monitor.set_rcvhwm(0)?;
        monitor.connect("inproc://junction-client.monitor")?;
        // libzmq connects in the background (and reconnects); the requests' deadlines bound
        // the wait for a server that is not there.
        socket.connect(endpoint)?;
        let mechanism = match (&opts.curve, &opts.token) {
            (Some(_), _) => "CURVE",
            (None, Some(_)) => "PLAIN",
            (None, None) => "NULL",
        };
        Ok(Self {
            socket,
            _ctx: ctx,
            timeout,
            token: opts.curve.as_ref().and(opts.token.clone()),
            monitor: Some(monitor),
            mechanism,
            next_id: 1,
            pending: HashSet::new(),
            early: HashMap::new(),
        })
    }

    /// The deadline every request has.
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
            token: self.token.clone(),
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

    /// One decision step of every env of a handle of the continuous variant
    /// (`envs.spec.action == "continuous"`): one action in [-1, 1] per env and agent,
    /// env-major, sent as float32 (a ≤ 0 waits, a > 0 asks for a go at a × `spec.max_accel`).
    /// The server refuses a NaN, an infinity or a value outside [-1, 1] with `bad_action`, and
    /// nothing moves; so does a discrete handle.
    pub fn step_continuous(&mut self, envs: &EnvSet, actions: &[f32]) -> Result<Batch> {
        let pending = self.step_continuous_async(envs, actions)?;
        self.step_wait(pending)
    }

    /// [`Client::step_continuous`] without waiting; collect it with [`Client::step_wait`].
    pub fn step_continuous_async(&mut self, envs: &EnvSet, actions: &[f32]) -> Result<PendingStep> {
        let bytes: Vec<u8> = actions.iter().flat_map(|a| a.to_le_bytes()).collect();
        self.send_step(envs, bytes)
    }

    /// Sends a step without waiting for its batch: a trainer with two handles chooses one's
    /// actions while the server steps the other. Collect it with [`Client::step_wait`].
    pub fn step_async(&mut self, envs: &EnvSet, actions: &[i32]) -> Result<PendingStep> {
        let bytes: Vec<u8> = actions.iter().flat_map(|a| a.to_le_bytes()).collect();
        self.send_step(envs, bytes)
    }

    fn send_step(&mut self, envs: &EnvSet, bytes: Vec<u8>) -> Result<PendingStep> {
        let id = self.id();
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
        self.exchange(payload.to_vec(), None)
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
        let ms = i32::try_from(timeout.as_millis()).unwrap_or(i32::MAX);
        self.socket.set_sndtimeo(ms)?;
        match self.socket.send(payload, 0) {
            Ok(()) => Ok(()),
            Err(zmq::Error::EAGAIN) => Err(Error::Timeout { after: timeout }),
            Err(e) => Err(Error::Transport(e)),
        }
    }

    /// The reply carrying `id` (the next reply when `None`). Replies to other steps in flight
    /// are kept for their waits; replies with any other id are late answers to requests that
    /// timed out, and are dropped.
    fn receive(&mut self, id: Option<u64>) -> Result<(bool, Bytes)> {
        let timeout = self.timeout;
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let ms = i64::try_from(left.as_millis()).unwrap_or(i64::MAX);
            if left.is_zero() {
                return Err(Error::Timeout { after: timeout });
            }
            if let Some(monitor) = &self.monitor {
                let mut items = [self.socket.as_poll_item(zmq::POLLIN), monitor.as_poll_item(zmq::POLLIN)];
                if zmq::poll(&mut items, ms)? == 0 {
                    return Err(Error::Timeout { after: timeout });
                }
                let (reply, event) = (items[0].is_readable(), items[1].is_readable());
                if event {
                    self.handshake()?;
                }
                if !reply {
                    continue;
                }
                self.stop_monitor(); // a reply came: the handshake succeeded
            } else if self.socket.poll(zmq::POLLIN, ms)? == 0 {
                return Err(Error::Timeout { after: timeout });
            }
            let mut msg = self.socket.recv_multipart(zmq::DONTWAIT)?;
            if msg.len() != 1 {
                return Err(Error::Decode(format!("a reply is one frame, got {}", msg.len())));
            }
            let Some(frame) = msg.pop() else { continue };
            // Every reply has `ok` and `id`; the rest is decoded once it is known to be ours.
            let head: OkReply = decode(&frame)?;
            // An error before the server read the id (malformed, too large) has none.
            if id.is_none() || head.id.is_none() || head.id == id {
                return Ok((head.ok, frame));
            }
            if let Some(other) = head.id.filter(|i| self.pending.contains(i)) {
                self.early.insert(other, (head.ok, frame));
            }
        }
    }

    /// Reads the monitor's handshake events: a refusal is [`ErrorCode::Unauthorized`]; a
    /// success ends the watch.
    fn handshake(&mut self) -> Result<()> {
        use zmq::SocketEvent as E;
        let Some(monitor) = &self.monitor else { return Ok(()) };
        while let Ok(frames) = monitor.recv_multipart(zmq::DONTWAIT) {
            // v1 events: [u16 event, u32 value] (native byte order), then the endpoint.
            let Some(head) = frames.first().filter(|f| f.len() == 6) else { continue };
            let event = u16::from_ne_bytes([head[0], head[1]]);
            let value = u32::from_ne_bytes([head[2], head[3], head[4], head[5]]);
            let message = if event == E::HANDSHAKE_SUCCEEDED.to_raw() {
                self.stop_monitor();
                return Ok(());
            } else if event == E::HANDSHAKE_FAILED_AUTH.to_raw() {
                let what = match self.mechanism {
                    "PLAIN" => "the token is wrong",
                    "CURVE" => "this client's CURVE key is not authorised there",
                    _ => "this client gave no credentials",
                };
                format!("the server refused this client in the handshake (ZAP status {value}): {what}")
            } else if event == E::HANDSHAKE_FAILED_PROTOCOL.to_raw() && value == 0x1100_0002 {
                // ZMQ_PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH
                let given = match self.mechanism {
                    "PLAIN" => "a token",
                    "CURVE" => "CURVE keys",
                    _ => "neither a token nor CURVE keys",
                };
                format!(
                    "the server uses another security mechanism than this client, which gives {given}: \
                     give the token or the keys the server requires, or neither if it requires none"
                )
            } else {
                continue;
            };
            return Err(Error::Server { code: ErrorCode::Unauthorized, message });
        }
        Ok(())
    }

    /// Ends the watch: the socket reports no more events (to a fresh monitor endpoint nobody
    /// reads; a monitor whose reader left would block libzmq's I/O thread on its next event).
    fn stop_monitor(&mut self) {
        let _ = self.socket.monitor("inproc://junction-client.monitor.off", 0);
        self.monitor = None;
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
