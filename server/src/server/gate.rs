//! Connections: how many the server holds, which it closes, and one warning per burst of
//! refusals (docs/security.md, "Connections").
//!
//! libzmq accepts every connection by itself and gives the server no say, so the gate watches
//! the socket's monitor on a thread of its own and closes connections itself, by `shutdown(2)`
//! on the connection's descriptor (libzmq then sees the connection end and closes it as if the
//! peer had left; the descriptor stays libzmq's). Two kinds are counted:
//!
//! - **pending**: accepted, no request read yet (in its handshake, or authenticated but silent).
//!   Beyond `max_pending` the oldest is closed: a flood of connections that never finish their
//!   handshake pushes out the flood's own oldest, while an honest client, whose handshake and
//!   first request take milliseconds, is through before many newer ones arrive.
//! - **established**: a request of the connection was read. At `max_connections` a new
//!   connection's first request is answered `limit_exceeded` and the connection is closed.
//!
//! Handshakes the server refuses (a wrong token or key, no security mechanism where one is
//! required, broken ZMTP) are reported by the monitor too. Every refusal counts towards one
//! burst: the first logs a warning, the end of the burst (no refusal for [`QUIET`]) an info
//! line with the counts.
//!
//! A connection is known by descriptor and inode (`session::Conn`), so a descriptor number that
//! libzmq reused for a later connection is never taken for the earlier one; the monitor's pipe
//! is unbounded on the gate's side (libzmq would block its I/O thread on a full one) and is
//! drained by the gate's thread whatever the serving loop does.

use super::session::Conn;
use anyhow::{bail, Context, Result};
use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Limits on connections (`junction serve --max-connections`, `--max-pending`).
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// Connections whose requests are served at once.
    pub max_connections: u32,
    /// Connections accepted that have sent no request yet (the oldest is closed beyond).
    pub max_pending: u32,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        Self { max_connections: 1024, max_pending: 256 }
    }
}

/// File descriptors kept free beyond the connections, for the process's own files, libzmq's
/// internal sockets and the connections accepted before the gate closes them.
const FD_RESERVE: u64 = 256;

/// A burst of refusals ends after this long without one.
const QUIET: Duration = Duration::from_secs(2);

/// How long a connection refused at `max_connections` keeps its socket, for its
/// `limit_exceeded` reply to go out.
const REFUSAL_GRACE: Duration = Duration::from_millis(250);

const MONITOR: &str = "inproc://junction.gate.monitor";

/// `ZMQ_PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH` (zmq.h): the peer's greeting named another
/// security mechanism.
const MECHANISM_MISMATCH: u32 = 0x1100_0002;

/// Why a connection was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Refusal {
    Credentials,
    Mechanism,
    Protocol,
    Pending,
    Full,
}

impl Refusal {
    const ALL: [Refusal; 5] =
        [Refusal::Credentials, Refusal::Mechanism, Refusal::Protocol, Refusal::Pending, Refusal::Full];

    fn what(self) -> &'static str {
        match self {
            Refusal::Credentials => {
                "a connection's credentials were not authorised (a wrong token, or a CURVE key not listed)"
            }
            Refusal::Mechanism => {
                "a connection without this server's security mechanism (no token, or no CURVE) failed its \
                 handshake"
            }
            Refusal::Protocol => "a connection broke the ZMTP handshake",
            Refusal::Pending => {
                "more connections without a request than --max-pending: the oldest was closed"
            }
            Refusal::Full => "--max-connections connections are served: a new one was refused",
        }
    }

    fn index(self) -> usize {
        Refusal::ALL.iter().position(|r| *r == self).unwrap_or(0)
    }
}

#[derive(Default)]
struct Burst {
    /// When the burst began and when its last refusal was; `None` outside a burst.
    open: Option<(Instant, Instant)>,
    counts: [u64; 5],
}

struct Tracker {
    limits: ConnectionLimits,
    pending: HashMap<i32, (Conn, Instant)>,
    established: HashMap<i32, Conn>,
    /// Refused at `max_connections`: closed once their refusal had time to go out.
    closing: Vec<(Conn, Instant)>,
    burst: Burst,
}

/// The connection gate; its thread ends with the context.
pub(crate) struct Gate {
    tracker: Arc<Mutex<Tracker>>,
    _thread: std::thread::JoinHandle<()>,
}

/// Makes sure the process may open the descriptors the limits need, raising its soft limit to
/// the hard one; refuses to start when even that is too few.
pub(crate) fn reserve_descriptors(limits: &ConnectionLimits) -> Result<()> {
    let need = u64::from(limits.max_connections) + u64::from(limits.max_pending) + FD_RESERVE;
    let mut lim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit and setrlimit only read and write the struct they are given.
    if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) } != 0 {
        bail!("reading the file descriptor limit: {}", std::io::Error::last_os_error());
    }
    if lim.rlim_cur < lim.rlim_max {
        let raised = libc::rlimit { rlim_cur: lim.rlim_max, rlim_max: lim.rlim_max };
        if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raised) } == 0 {
            lim = raised;
        }
    }
    if lim.rlim_cur < need {
        bail!(
            "--max-connections {} and --max-pending {} need {need} file descriptors (with {FD_RESERVE} \
             to spare), but this process may open only {} (ulimit -n; the hard limit is {}): lower them, \
             or raise the limit",
            limits.max_connections,
            limits.max_pending,
            lim.rlim_cur,
            lim.rlim_max
        );
    }
    Ok(())
}

/// Ends a connection libzmq holds: its reads and writes fail, and libzmq closes it.
fn shut(conn: &Conn) {
    if conn.alive() {
        // SAFETY: shutdown does not release the descriptor; it stays libzmq's to close.
        unsafe { libc::shutdown(conn.fd(), libc::SHUT_RDWR) };
    }
}

impl Tracker {
    fn refuse(&mut self, why: Refusal) {
        let now = Instant::now();
        match &mut self.burst.open {
            Some((_, last)) => *last = now,
            None => {
                self.burst.open = Some((now, now));
                tracing::warn!(
                    max_connections = self.limits.max_connections,
                    max_pending = self.limits.max_pending,
                    "refusing connections: {}; one warning per burst of refusals (its counts follow at \
                     info level when it ends)",
                    why.what()
                );
            }
        }
        self.burst.counts[why.index()] += 1;
    }

    fn accepted(&mut self, fd: i32) {
        let Some(conn) = Conn::of_fd(fd) else { return };
        if self.established.get(&fd) == Some(&conn) {
            return; // its request was read before this event
        }
        self.pending.insert(fd, (conn, Instant::now()));
        while self.pending.len() > self.limits.max_pending as usize {
            let Some((&oldest, _)) = self.pending.iter().min_by_key(|(_, (_, since))| *since) else { break };
            if let Some((conn, _)) = self.pending.remove(&oldest) {
                if conn.alive() {
                    shut(&conn);
                    self.refuse(Refusal::Pending);
                }
            }
        }
    }

    /// The connection on `fd` ended (unless the descriptor already names a newer one).
    fn ended(&mut self, fd: i32) {
        if self.pending.get(&fd).is_some_and(|(c, _)| !c.alive()) {
            self.pending.remove(&fd);
        }
        if self.established.get(&fd).is_some_and(|c| !c.alive()) {
            self.established.remove(&fd);
        }
    }

    fn event(&mut self, event: u16, value: u32) {
        use zmq::SocketEvent as E;
        let fd = i32::try_from(value).unwrap_or(-1);
        match event {
            e if e == E::ACCEPTED.to_raw() => self.accepted(fd),
            e if e == E::DISCONNECTED.to_raw() || e == E::CLOSED.to_raw() => self.ended(fd),
            e if e == E::HANDSHAKE_FAILED_AUTH.to_raw() => self.refuse(Refusal::Credentials),
            e if e == E::HANDSHAKE_FAILED_PROTOCOL.to_raw() => {
                if value == MECHANISM_MISMATCH {
                    self.refuse(Refusal::Mechanism)
                } else {
                    self.refuse(Refusal::Protocol)
                }
            }
            _ => {}
        }
    }

    /// Forgets connections that are gone, closes refused ones whose grace ran out, and ends a
    /// burst that went quiet.
    fn tick(&mut self, now: Instant) {
        self.pending.retain(|_, (c, _)| c.alive());
        self.established.retain(|_, c| c.alive());
        self.closing.retain(|(c, since)| {
            if now.saturating_duration_since(*since) < REFUSAL_GRACE {
                return true;
            }
            shut(c);
            false
        });
        if let Some((first, last)) = self.burst.open {
            if now.saturating_duration_since(last) > QUIET {
                let c = std::mem::take(&mut self.burst.counts);
                tracing::info!(
                    credentials = c[0],
                    mechanism = c[1],
                    protocol = c[2],
                    pending = c[3],
                    full = c[4],
                    seconds = last.saturating_duration_since(first).as_secs_f64(),
                    "a burst of connection refusals ended"
                );
                self.burst.open = None;
            }
        }
    }
}

impl Gate {
    /// Starts watching `sock`; call before it binds, so that no connection goes unseen.
    pub(crate) fn start(ctx: &zmq::Context, sock: &zmq::Socket, limits: ConnectionLimits) -> Result<Self> {
        use zmq::SocketEvent as E;
        let events =
            [E::ACCEPTED, E::DISCONNECTED, E::CLOSED, E::HANDSHAKE_FAILED_AUTH, E::HANDSHAKE_FAILED_PROTOCOL]
                .iter()
                .fold(0i32, |all, e| all | i32::from(e.to_raw()));
        sock.monitor(MONITOR, events).context("starting the socket monitor")?;
        let mon = ctx.socket(zmq::PAIR).context("creating the monitor's socket")?;
        // Unbounded on this side: a full pipe would block libzmq's I/O thread.
        mon.set_rcvhwm(0)?;
        mon.set_linger(0)?;
        mon.connect(MONITOR).context("connecting to the socket monitor")?;
        let tracker = Arc::new(Mutex::new(Tracker {
            limits,
            pending: HashMap::new(),
            established: HashMap::new(),
            closing: Vec::new(),
            burst: Burst::default(),
        }));
        let shared = Arc::clone(&tracker);
        let thread = std::thread::Builder::new().name("gate".into()).spawn(move || {
            let tick_every = Duration::from_millis(250);
            let mut next_tick = Instant::now() + tick_every;
            loop {
                match mon.poll(zmq::POLLIN, 100) {
                    Ok(_) => {}
                    Err(zmq::Error::EINTR) => continue,
                    Err(_) => return, // the context ended
                }
                loop {
                    let frames = match mon.recv_multipart(zmq::DONTWAIT) {
                        Ok(f) => f,
                        Err(zmq::Error::EAGAIN) | Err(zmq::Error::EINTR) => break,
                        Err(_) => return,
                    };
                    // v1 events: [u16 event, u32 value] (native byte order), then the endpoint.
                    let Some(head) = frames.first().filter(|f| f.len() == 6) else { continue };
                    let event = u16::from_ne_bytes([head[0], head[1]]);
                    let value = u32::from_ne_bytes([head[2], head[3], head[4], head[5]]);
                    lock(&shared).event(event, value);
                }
                let now = Instant::now();
                if now >= next_tick {
                    next_tick = now + tick_every;
                    lock(&shared).tick(now);
                }
            }
        })?;
        Ok(Self { tracker, _thread: thread })
    }

    /// Admits the connection of a request that starts a session, or refuses it (`Err`, the
    /// message for its `limit_exceeded` reply) when `max_connections` are served; a refused
    /// connection is closed shortly after.
    pub(crate) fn admit(&self, conn: Option<Conn>) -> Result<(), String> {
        let Some(conn) = conn else { return Ok(()) };
        let mut t = lock(&self.tracker);
        let fd = conn.fd();
        if t.established.get(&fd) == Some(&conn) {
            return Ok(());
        }
        if t.pending.get(&fd).is_some_and(|(c, _)| *c == conn) {
            t.pending.remove(&fd);
        }
        let max = t.limits.max_connections as usize;
        if t.established.len() >= max {
            t.established.retain(|_, c| c.alive());
        }
        if t.established.len() >= max {
            if !t.closing.iter().any(|(c, _)| *c == conn) {
                t.closing.push((conn, Instant::now()));
                t.refuse(Refusal::Full);
            }
            return Err(format!(
                "this server serves at most {max} connections at once (--max-connections) and has that \
                 many: try again later"
            ));
        }
        t.established.insert(fd, conn);
        Ok(())
    }
}

fn lock(t: &Mutex<Tracker>) -> MutexGuard<'_, Tracker> {
    // The tracker's state is consistent between calls; a panic elsewhere leaves it usable.
    t.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}
