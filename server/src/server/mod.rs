//! `junction serve`: a libzmq ROUTER socket speaking the protocol of `docs/protocol.md`.
//!
//! One loop receives a request, checks it and queues the reply; it does I/O and bookkeeping
//! only. Every env job (`make`, `reset`, `step`, `render`) runs on the worker threads, which
//! share the cores fairly between clients (`sched.rs`); the loop sends the job's reply when it
//! is done. What a peer can cost is bounded by the socket itself (docs/security.md): a frame
//! larger than `max_message_bytes` is refused by libzmq's decoder before it is allocated and
//! its connection is closed; each peer's queues hold at most `peer_queue` messages each way; a
//! reply that does not fit is held (one per peer, the peer's later requests wait behind it) and
//! the peer counts as not reading if it stays full for `send_timeout` (the loop never waits for
//! a slow reader meanwhile); ZMTP
//! heartbeats close connections whose peer went silent. Sessions (`session.rs`) tie
//! authorisation and handles to the connection a request came on, and free them once that
//! connection is gone, checked from the connection itself rather than from an event queue.
//! Before that, a connection's credentials (the token as its PLAIN password, or its CURVE key)
//! are checked in its handshake by the ZAP handler (`zap.rs`), and the gate (`gate.rs`) bounds
//! the connections themselves.

pub mod admit;
pub(crate) mod batch;
pub(crate) mod cost;
pub mod curve;
pub mod echo;
pub mod gate;
pub mod handler;
pub(crate) mod quota;
mod reply;
pub(crate) mod sched;
pub(crate) mod session;
pub(crate) mod signals;
pub(crate) mod wire;
pub(crate) mod workers;
pub(crate) mod zap;

/// Seed of episode `k` of a sequence started from `seed` (defined by the protocol, docs/protocol.md
/// §6): what a client needs to replay a handle's episodes in process.
pub use junction_protocol::episode_seed;

use anyhow::{bail, Context, Result};
use handler::{Config, Done, Job, Response, State};
use session::{Arrival, Conn, Sessions};
use std::collections::{HashMap, VecDeque};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

/// What `junction serve` serves and how (its command-line options).
pub struct ServeOptions {
    /// The ZeroMQ endpoint to bind (`tcp://127.0.0.1:5555`, `ipc://...`).
    pub endpoint: String,
    /// Limits and threads, as `hello` reports them.
    pub config: Config,
    /// A shared secret every client must give: as its PLAIN password in the handshake, or in
    /// `hello` over CURVE (docs/security.md).
    pub token: Option<String>,
    /// Free the handles of clients silent for this long.
    pub idle_timeout: Option<Duration>,
    /// ZMTP heartbeat interval: a connection that answers no ping for three intervals is closed.
    pub heartbeat: Duration,
    /// How long a reply may wait for room in its peer's full queue before the peer counts as
    /// not reading (the loop never waits for it meanwhile).
    pub send_timeout: Duration,
    /// CURVE encryption and client authentication (docs/security.md).
    pub curve: Option<curve::ServerKeys>,
    /// Sizes of scenarios this server admits (docs/protocol.md §9).
    pub admission: admit::Admission,
    /// How many connections it holds (docs/security.md).
    pub connections: gate::ConnectionLimits,
}

/// Whether a tcp endpoint binds only to the loopback interface (ipc is local by nature).
pub fn is_local_endpoint(endpoint: &str) -> bool {
    let Some(rest) = endpoint.strip_prefix("tcp://") else {
        return endpoint.starts_with("ipc://");
    };
    let host = rest.rsplit_once(':').map_or(rest, |(h, _)| h);
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// Whether an endpoint is a Linux abstract Unix socket (`ipc://@name`): no file, so no file
/// permissions guard it.
fn abstract_ipc(endpoint: &str) -> bool {
    endpoint.starts_with("ipc://@")
}

/// The socket file of an `ipc://` endpoint (none for an abstract socket).
fn ipc_file(endpoint: &str) -> Option<&str> {
    endpoint.strip_prefix("ipc://").filter(|p| !p.starts_with('@'))
}

/// Makes an ipc path free to bind: a socket file nobody listens on (left by a killed server) is
/// removed; a socket another process answers on is never touched, and nor is any other file.
pub(crate) fn prepare_ipc(endpoint: &str) -> Result<()> {
    let Some(path) = ipc_file(endpoint) else { return Ok(()) };
    let p = std::path::Path::new(path);
    let Ok(meta) = std::fs::symlink_metadata(p) else { return Ok(()) };
    use std::os::unix::fs::FileTypeExt;
    if !meta.file_type().is_socket() {
        bail!("{path} exists and is not a socket; refusing to remove it");
    }
    match std::os::unix::net::UnixStream::connect(p) {
        Ok(_) => bail!(
            "another process is listening on {path}: refusing to take over its endpoint (stop \
             that server first, or choose another path)"
        ),
        Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => {
            std::fs::remove_file(p).with_context(|| format!("removing stale ipc socket {path}"))
        }
        Err(e) => Err(e).with_context(|| format!("checking whether a server listens on {path}")),
    }
}

/// The device and inode of a path, to know at exit whether an ipc file is still ours.
fn file_id(path: &str) -> Option<(u64, u64)> {
    use std::os::unix::fs::MetadataExt;
    std::fs::symlink_metadata(path).ok().map(|m| (m.dev(), m.ino()))
}

/// One request as it came off the socket.
struct Incoming {
    peer: Vec<u8>,
    /// A REQ peer puts an empty delimiter before its payload; the reply gets one too.
    delimited: bool,
    /// `None` when the message is not one payload frame (answered `malformed`).
    payload: Option<zmq::Message>,
    conn: Option<Conn>,
    /// The CURVE public key the connection authenticated with (libzmq's `User-Id`).
    user: Option<String>,
}

/// Receives one message without waiting; `Ok(None)` when none is queued. Frames beyond the
/// three a request can have are read and dropped at once.
fn receive(sock: &zmq::Socket) -> Result<Option<Incoming>, zmq::Error> {
    let peer = match sock.recv_msg(zmq::DONTWAIT) {
        Ok(m) => m,
        Err(zmq::Error::EAGAIN) => return Ok(None),
        Err(e) => return Err(e),
    };
    let mut frames: Vec<zmq::Message> = Vec::with_capacity(2);
    let mut extra = false;
    let mut more = peer.get_more();
    while more {
        let f = sock.recv_msg(0)?;
        more = f.get_more();
        if frames.len() < 2 {
            frames.push(f);
        } else {
            extra = true;
        }
    }
    let mut meta = frames.last_mut().map(|f| {
        let fd = f.gets("__fd").and_then(|s| s.parse::<i32>().ok());
        let user = f.gets("User-Id").filter(|u| !u.is_empty()).map(str::to_string);
        (fd, user)
    });
    let (fd, user) = meta.take().unwrap_or((None, None));
    let delimited = !extra && frames.len() == 2 && frames[0].is_empty();
    let payload = match (extra, delimited, frames.len()) {
        (false, _, 1) => frames.pop(),
        (false, true, 2) => frames.pop(),
        _ => None,
    };
    Ok(Some(Incoming { peer: peer.to_vec(), delimited, payload, conn: fd.and_then(Conn::of_fd), user }))
}

/// Returns the free pages of every malloc arena to the OS (glibc only; elsewhere nothing).
fn give_back_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim takes no pointers and only releases memory malloc holds free.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Queues a reply without waiting. With `ROUTER_MANDATORY`, `EAGAIN` means the peer's queue is
/// full and `EHOSTUNREACH` that the peer is gone; nothing was queued in either case.
fn send(sock: &zmq::Socket, peer: &[u8], delimited: bool, payload: &[u8]) -> Result<(), zmq::Error> {
    sock.send(peer, zmq::SNDMORE | zmq::DONTWAIT)?;
    if delimited {
        sock.send(&[][..], zmq::SNDMORE | zmq::DONTWAIT)?;
    }
    sock.send(payload, zmq::DONTWAIT)
}

/// Every bound the socket enforces for the server (docs/security.md).
fn configure(sock: &zmq::Socket, opts: &ServeOptions) -> Result<()> {
    let limits = &opts.config.limits;
    sock.set_router_mandatory(true)?;
    let max = i64::try_from(limits.max_message_bytes).unwrap_or(i64::MAX);
    sock.set_maxmsgsize(max)?;
    let queue = i32::try_from(limits.peer_queue).unwrap_or(i32::MAX).max(1);
    sock.set_sndhwm(queue)?;
    sock.set_rcvhwm(queue)?;
    let ivl = i32::try_from(opts.heartbeat.as_millis()).unwrap_or(i32::MAX).max(1);
    sock.set_heartbeat_ivl(ivl)?;
    sock.set_heartbeat_timeout(ivl.saturating_mul(3))?;
    sock.set_heartbeat_ttl(ivl.saturating_mul(3))?;
    // A connection must finish its ZMTP (and CURVE) handshake within this.
    sock.set_handshake_ivl(5_000)?;
    sock.set_linger(200)?;
    if let Some(keys) = &opts.curve {
        sock.set_zap_domain(zap::ZAP_DOMAIN)?;
        sock.set_curve_server(true)?;
        sock.set_curve_secretkey(&keys.secret)?;
    } else if opts.token.is_some() {
        // The token is the PLAIN password, checked by the ZAP handler during the handshake.
        sock.set_zap_domain(zap::ZAP_DOMAIN)?;
        sock.set_plain_server(true)?;
    }
    Ok(())
}

/// The env jobs out on the worker threads (`sched.rs`), and how their ends come back.
struct Jobs {
    sched: sched::Sched<Box<Job>>,
    done: mpsc::Receiver<Done>,
    wake: Arc<sched::Wake>,
    in_flight: usize,
}

impl Jobs {
    fn start(threads: usize) -> Result<Self> {
        let (finished, done) = mpsc::channel::<Done>();
        let wake = Arc::new(sched::Wake::new().context("creating the jobs' eventfd")?);
        let woken = wake.clone();
        let run = Arc::new(move |job: Box<Job>| {
            if finished.send(job.run()).is_ok() {
                woken.notify();
            }
        });
        Ok(Self { sched: sched::Sched::new(threads, run), done, wake, in_flight: 0 })
    }
}

/// Most requests of one peer that wait for its job beyond `peer_queue`, if they are small.
const WAITING_SMALL: usize = 1024;

/// Most bytes of the requests one peer has waiting beyond `peer_queue` of them.
const WAITING_BYTES: usize = 1 << 20;

/// A peer whose request runs as a job: its later requests wait here, in order, for its reply.
struct Waiting {
    delimited: bool,
    queue: VecDeque<Incoming>,
    warned: bool,
}

/// A reply that found its peer's queue full, kept (one per peer) until it fits.
struct Held {
    delimited: bool,
    reply: Vec<u8>,
    since: Instant,
}

/// Everything the serving loop works on.
struct Serving<'a> {
    sock: &'a zmq::Socket,
    state: State,
    sessions: Sessions,
    gate: gate::Gate,
    jobs: Jobs,
    /// Peers whose replies must wait (a job runs, or a reply is held): their requests, in order.
    waiting: HashMap<Vec<u8>, Waiting>,
    held: HashMap<Vec<u8>, Held>,
    send_timeout: Duration,
}

/// Binds `opts.endpoint` and answers requests until SIGINT or SIGTERM.
pub fn serve(opts: ServeOptions) -> Result<()> {
    // Before any thread starts (libzmq's, the worker pool's), so that the signal thread alone
    // takes SIGINT and SIGTERM.
    let stop = signals::Stop::install(ipc_file(&opts.endpoint).map(str::to_string))?;
    if abstract_ipc(&opts.endpoint) && opts.token.is_none() && opts.curve.is_none() {
        bail!(
            "{} is an abstract Unix socket: any local user can connect to it (no file permissions \
             guard it), so it needs --token or --curve-secret; or use an ipc:// path in a directory \
             only you can read (docs/security.md)",
            opts.endpoint
        );
    }
    if opts.token.as_ref().is_some_and(|t| t.len() > zap::MAX_TOKEN_BYTES) {
        bail!("--token is at most {} bytes (it is the PLAIN mechanism's password)", zap::MAX_TOKEN_BYTES);
    }
    gate::reserve_descriptors(&opts.connections)?;
    let ctx = zmq::Context::new();
    let _zap = match (&opts.curve, &opts.token) {
        (Some(keys), _) => {
            if !zmq::has("curve").unwrap_or(false) {
                bail!(
                    "this build's libzmq has no CURVE support: link a libzmq built with libsodium \
                     (Debian: apt-get install libzmq3-dev libsodium-dev; see docs/security.md)"
                );
            }
            Some(zap::Zap::start(&ctx, zap::Credential::Curve(keys.authorized.clone()))?)
        }
        (None, Some(token)) => Some(zap::Zap::start(&ctx, zap::Credential::Token(token.clone()))?),
        (None, None) => None,
    };
    let sock = ctx.socket(zmq::ROUTER).context("creating the ROUTER socket")?;
    configure(&sock, &opts).context("configuring the socket")?;
    let gate = gate::Gate::start(&ctx, &sock, opts.connections)?;
    prepare_ipc(&opts.endpoint)?;
    sock.bind(&opts.endpoint).with_context(|| format!("binding {}", opts.endpoint))?;
    let ours = ipc_file(&opts.endpoint).and_then(file_id);
    let bound = sock.get_last_endpoint().ok().and_then(Result::ok).unwrap_or_else(|| opts.endpoint.clone());
    let mut state = State::new(opts.config).context("starting the worker pool")?;
    match (&opts.curve, opts.token.clone()) {
        // CURVE's handshake carries no password: the token comes in `hello`.
        (Some(_), Some(t)) => state = state.require_token(t),
        (None, Some(_)) => state = state.with_token_at_handshake(),
        _ => {}
    }
    state = state
        .with_idle_timeout(opts.idle_timeout)
        .with_curve(opts.curve.is_some())
        .with_admission(opts.admission);
    let sessions = Sessions::new(opts.idle_timeout);
    let mut srv = Serving {
        sock: &sock,
        state,
        sessions,
        gate,
        jobs: Jobs::start(opts.config.threads)?,
        waiting: HashMap::new(),
        held: HashMap::new(),
        send_timeout: opts.send_timeout,
    };
    tracing::info!(
        endpoint = %bound,
        threads = opts.config.threads,
        curve = opts.curve.is_some(),
        token = opts.token.is_some(),
        "junction serve: listening"
    );
    let sweep_every = Duration::from_millis(250);
    let mut next_sweep = Instant::now() + sweep_every;
    // After handles are freed, the sweeps of the next second give glibc's free pages back to
    // the OS (a big handle's buffers, and the replies libzmq frees when a dropped peer's
    // connection closes, would otherwise stay in the process's arenas).
    let (mut dropped_seen, mut trims_left) = (0u64, 0u32);
    while !stop.requested() {
        // A stop request is seen within 100 ms when idle; a job's end wakes the loop at once.
        let wait = if !srv.held.is_empty() { 2 } else { 100 };
        let mut items =
            [sock.as_poll_item(zmq::POLLIN), zmq::PollItem::from_fd(srv.jobs.wake.fd(), zmq::POLLIN)];
        match zmq::poll(&mut items, wait) {
            Ok(_) => {}
            Err(zmq::Error::EINTR) => continue,
            Err(e) => bail!("polling the socket: {e}"),
        }
        srv.jobs.wake.clear();
        // At most this many requests between two looks at the clock and the stop flag.
        for _ in 0..64 {
            if stop.requested() {
                break;
            }
            let msg = match receive(&sock) {
                Ok(Some(m)) => m,
                Ok(None) => break,
                Err(zmq::Error::EINTR) => continue,
                Err(e) => {
                    tracing::warn!(error = %e, "receive failed");
                    break;
                }
            };
            srv.answer(msg);
        }
        while let Ok(done) = srv.jobs.done.try_recv() {
            srv.jobs.in_flight -= 1;
            srv.finished(done);
        }
        srv.retry_held();
        let now = Instant::now();
        if now >= next_sweep {
            next_sweep = now + sweep_every;
            let waiting = &srv.waiting;
            let (gone, idle) = srv.sessions.sweep(now, |p| waiting.contains_key(p));
            for p in &idle {
                let handles = srv.state.handles_of(p);
                if !handles.is_empty() {
                    tracing::warn!(
                        ?handles,
                        "a client silent for longer than --idle-timeout: its handles are freed"
                    );
                }
            }
            tracing::trace!(sessions = srv.sessions.len(), gone = gone.len(), "sweep");
            for p in gone.iter().chain(&idle) {
                srv.waiting.remove(p);
                srv.held.remove(p);
            }
            let freed: usize = gone.iter().chain(&idle).map(|p| srv.state.forget_peer(p)).sum();
            if freed > 0 {
                tracing::info!(freed, disconnected = gone.len(), idle = idle.len(), "peers' handles freed");
            }
            if let Some(after) = opts.idle_timeout {
                // A handle no request used for the idle timeout is freed, however often its
                // connection sends anything else (`hello` keeps no envs).
                let unused = srv.state.expire_unused(now, after);
                if !unused.is_empty() {
                    let handles: Vec<u64> = unused.iter().map(|(_, k)| *k).collect();
                    tracing::warn!(?handles, "handles unused for longer than --idle-timeout: freed");
                }
            }
            if srv.state.dropped != dropped_seen {
                dropped_seen = srv.state.dropped;
                trims_left = 4;
            }
            if trims_left > 0 {
                trims_left -= 1;
                give_back_free_memory();
            }
        }
    }
    tracing::info!(handles = srv.state.handle_count(), "stopping");
    drop(srv);
    drop(sock);
    drop(ctx);
    if let Some(path) = ipc_file(&opts.endpoint) {
        // Only the file this server made: never one a later server bound in its place.
        if ours.is_some() && file_id(path) == ours {
            let _ = std::fs::remove_file(path);
        }
    }
    stop.finished();
    tracing::info!("stopped");
    Ok(())
}

impl Serving<'_> {
    /// Answers one request and queues its reply (or starts it as a job).
    fn answer(&mut self, msg: Incoming) {
        let arrival = self.sessions.arrive(&msg.peer, msg.conn, msg.user.clone());
        if arrival != Arrival::Known {
            if let Err(why) = self.gate.admit(msg.conn) {
                // Past --max-connections: refused, and the connection is closed shortly.
                self.sessions.remove(&msg.peer);
                self.waiting.remove(&msg.peer);
                self.state.forget_peer(&msg.peer);
                let refusal = junction_protocol::encode(&junction_protocol::ErrorReply::new(
                    None,
                    junction_protocol::ErrorCode::LimitExceeded,
                    why,
                ));
                self.reply(&msg.peer, msg.delimited, &refusal);
                return;
            }
        }
        match arrival {
            Arrival::Known | Arrival::New => {}
            Arrival::Replaced => {
                // The routing id came back on another connection: the old one is gone, and with
                // it its authorisation and its handles.
                self.waiting.remove(&msg.peer);
                let freed = self.state.forget_peer(&msg.peer);
                tracing::info!(freed, "a routing id reconnected; the old connection's handles were freed");
            }
        }
        if let Some(w) = self.waiting.get_mut(&msg.peer) {
            // Replies go out in request order: this one waits for the job's.
            // Up to `peer_queue` requests of any size; more while they are small (a trainer
            // pipelining steps): at most WAITING_SMALL, of WAITING_BYTES in all.
            let len = msg.payload.as_ref().map_or(0, |p| p.len());
            let bytes: usize = w.queue.iter().map(|m| m.payload.as_ref().map_or(0, |p| p.len())).sum();
            let small = w.queue.len() < WAITING_SMALL && bytes + len <= WAITING_BYTES;
            if w.queue.len() < self.state.limits().peer_queue as usize || small {
                w.queue.push_back(msg);
            } else if !std::mem::replace(&mut w.warned, true) {
                tracing::debug!("a peer sent more requests than its queue holds while it waited; dropped");
            }
            return;
        }
        let Incoming { peer, delimited, payload, .. } = msg;
        let Some(session) = self.sessions.get_mut(&peer) else { return };
        let bytes: &[u8] = payload.as_deref().unwrap_or(&[]);
        let state = &mut self.state;
        // Input never panics the handler (fuzzed); should a bug do so anyway, this request gets
        // an `internal` error and the server, and every other client's envs, live on.
        let response = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            if payload.is_none() {
                return Response::Reply(bytes::Bytes::from(junction_protocol::encode(
                    &junction_protocol::ErrorReply::new(
                        None,
                        junction_protocol::ErrorCode::Malformed,
                        "a request is one frame (after an optional empty delimiter)",
                    ),
                )));
            }
            state.respond_in(&peer, session, bytes)
        }))
        .unwrap_or_else(|_| {
            tracing::error!("a request panicked the handler; answered with an internal error");
            Response::Reply(bytes::Bytes::from(junction_protocol::encode(
                &junction_protocol::ErrorReply::new(
                    None,
                    junction_protocol::ErrorCode::Internal,
                    "the server hit a bug answering this request; please report it",
                ),
            )))
        });
        match response {
            Response::Reply(reply) => self.reply(&peer, delimited, &reply),
            Response::Deferred(job) => {
                let client = job.client();
                match self.jobs.sched.submit(client, job) {
                    Ok(()) => {
                        self.jobs.in_flight += 1;
                        self.waiting
                            .insert(peer, Waiting { delimited, queue: VecDeque::new(), warned: false });
                    }
                    Err(e) => tracing::error!(error = %e, "no thread could be started for a job"),
                }
            }
        }
    }

    /// A job ended: its reply goes out, then the requests its peer sent meanwhile are answered.
    fn finished(&mut self, done: Done) {
        let peer = done.owner().to_vec();
        // The idle clock of a peer whose request ran long starts again at its reply.
        if let Some(s) = self.sessions.get_mut(&peer) {
            s.last_seen = Instant::now();
        }
        let reply = self.state.finish(done);
        let Some(w) = self.waiting.remove(&peer) else { return };
        self.reply(&peer, w.delimited, &reply);
        self.release(w.queue);
    }

    /// Answers requests that waited, in order (those after one that must wait again queue up
    /// behind it once more).
    fn release(&mut self, queue: VecDeque<Incoming>) {
        for msg in queue {
            self.answer(msg);
        }
    }

    /// Sends the held replies that fit now; a peer whose reply found no room for
    /// `send_timeout` is not reading: its handles are freed, its waiting requests dropped, one
    /// warning is logged, and its later replies are dropped until one fits.
    fn retry_held(&mut self) {
        let peers: Vec<Vec<u8>> = self.held.keys().cloned().collect();
        for peer in peers {
            let Some(h) = self.held.get(&peer) else { continue };
            match send(self.sock, &peer, h.delimited, &h.reply) {
                Ok(()) => {
                    self.held.remove(&peer);
                    if let Some(w) = self.waiting.remove(&peer) {
                        self.release(w.queue);
                    }
                }
                Err(zmq::Error::EAGAIN) if h.since.elapsed() < self.send_timeout => {}
                Err(zmq::Error::EAGAIN) => {
                    self.held.remove(&peer);
                    self.waiting.remove(&peer);
                    let freed = self.state.forget_peer(&peer);
                    let Some(s) = self.sessions.get_mut(&peer) else { continue };
                    // The replies libzmq queued for it go with its connection.
                    s.shut_down();
                    s.deaf = true;
                    if !std::mem::replace(&mut s.warned, true) {
                        tracing::warn!(
                            freed,
                            queue = self.state.limits().peer_queue,
                            "peer is not reading its replies: its queue stayed full, so its replies \
                             are dropped until it reads again, and its handles were freed"
                        );
                    }
                }
                Err(_) => {
                    self.held.remove(&peer);
                    self.waiting.remove(&peer);
                    self.sessions.remove(&peer);
                    self.state.forget_peer(&peer);
                }
            }
        }
    }

    /// Queues a reply, or drops it when the peer is not reading (see the module docs).
    fn reply(&mut self, peer: &[u8], delimited: bool, reply: &[u8]) {
        match send(self.sock, peer, delimited, reply) {
            Ok(()) => {
                if let Some(s) = self.sessions.get_mut(peer) {
                    if std::mem::take(&mut s.deaf) {
                        tracing::info!("a peer reads its replies again");
                    }
                }
            }
            Err(zmq::Error::EAGAIN) => {
                let Some(s) = self.sessions.get_mut(peer) else { return };
                if s.deaf {
                    return; // dropped: it is not reading
                }
                // Kept until it fits; the peer's next requests wait behind it (retry_held).
                let since = Instant::now();
                self.held.insert(peer.to_vec(), Held { delimited, reply: reply.to_vec(), since });
                self.waiting.entry(peer.to_vec()).or_insert(Waiting {
                    delimited,
                    queue: VecDeque::new(),
                    warned: false,
                });
            }
            Err(zmq::Error::EHOSTUNREACH) => {
                self.sessions.remove(peer);
                self.waiting.remove(peer);
                self.held.remove(peer);
                let freed = self.state.forget_peer(peer);
                tracing::info!(freed, "peer left before its reply; its handles were freed");
            }
            Err(e) => tracing::warn!(error = %e, "reply could not be sent"),
        }
    }
}
