//! Sessions: what the server knows about each connected peer apart from its handles — the
//! connection its requests come on, its authorisation, when it was last heard from, and whether
//! it reads its replies.
//!
//! A disconnect is never learnt from an event queue (libzmq's socket monitor is one, and a
//! queue can overflow while the server is busy). Instead each session remembers the socket its
//! requests arrive on, by file descriptor *and* inode, and a sweep checks that this socket
//! still exists: libzmq closes a connection's socket when its peer leaves, fails a ZMTP
//! heartbeat or breaks a limit, and a descriptor number reused by a later connection names a
//! different inode. So every vanished peer is found by the next sweep, however many vanish at
//! once and however busy the server was.

use std::collections::HashMap;
use std::time::{Duration, Instant};

/// The kernel socket a connection's requests arrive on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Conn {
    fd: i32,
    dev: u64,
    ino: u64,
}

impl Conn {
    /// The socket behind `fd`, as it is now.
    pub(crate) fn of_fd(fd: i32) -> Option<Conn> {
        if fd < 0 {
            return None;
        }
        // SAFETY: fstat only writes into the zeroed struct it is given.
        let mut st: libc::stat = unsafe { std::mem::zeroed() };
        if unsafe { libc::fstat(fd, &mut st) } != 0 {
            return None;
        }
        if st.st_mode & libc::S_IFMT != libc::S_IFSOCK {
            return None;
        }
        Some(Conn { fd, dev: st.st_dev, ino: st.st_ino })
    }

    /// The descriptor libzmq holds the connection's socket by.
    pub(crate) fn fd(&self) -> i32 {
        self.fd
    }

    /// Whether this connection's socket still exists (its descriptor names the same inode).
    pub(crate) fn alive(&self) -> bool {
        Conn::of_fd(self.fd) == Some(*self)
    }

    /// Shuts the connection down (libzmq then closes it, and drops what it queued for it);
    /// nothing when its descriptor names another socket by now.
    pub(crate) fn shut_down(&self) {
        if self.alive() {
            // SAFETY: shutdown takes no pointers; the descriptor is libzmq's, still this socket.
            unsafe { libc::shutdown(self.fd, libc::SHUT_RDWR) };
        }
    }
}

pub(crate) struct Session {
    /// `None` when libzmq did not say which socket the requests came on.
    conn: Option<Conn>,
    pub(crate) last_seen: Instant,
    /// The peer gave the right token in `hello` on this connection.
    pub(crate) authorized: bool,
    /// The CURVE public key (Z85) this connection authenticated with.
    pub(crate) user: Option<String>,
    /// The peer's send queue was found full; its replies are dropped until one fits again.
    pub(crate) deaf: bool,
    /// The slow-reader warning was logged for this peer (once per peer).
    pub(crate) warned: bool,
}

impl Session {
    /// Shuts its connection down (see [`Conn::shut_down`]).
    pub(crate) fn shut_down(&self) {
        if let Some(c) = &self.conn {
            c.shut_down();
        }
    }

    pub(crate) fn new(conn: Option<Conn>, user: Option<String>) -> Self {
        Self { conn, last_seen: Instant::now(), authorized: false, user, deaf: false, warned: false }
    }
}

/// How a request's connection relates to what the server knew of its routing id.
#[derive(Debug, PartialEq, Eq)]
pub(crate) enum Arrival {
    New,
    Known,
    /// The routing id is known from another connection, which is therefore gone (libzmq
    /// refuses a second live connection with an id in use): its session was replaced.
    Replaced,
}

pub(crate) struct Sessions {
    peers: HashMap<Vec<u8>, Session>,
    idle_timeout: Option<Duration>,
}

impl Sessions {
    pub(crate) fn new(idle_timeout: Option<Duration>) -> Self {
        Self { peers: HashMap::new(), idle_timeout }
    }

    /// Records a request from `peer` on `conn`.
    pub(crate) fn arrive(&mut self, peer: &[u8], conn: Option<Conn>, user: Option<String>) -> Arrival {
        match self.peers.get_mut(peer) {
            Some(s) if s.conn == conn && s.user == user => {
                s.last_seen = Instant::now();
                Arrival::Known
            }
            Some(s) => {
                *s = Session::new(conn, user);
                Arrival::Replaced
            }
            None => {
                self.peers.insert(peer.to_vec(), Session::new(conn, user));
                Arrival::New
            }
        }
    }

    pub(crate) fn get_mut(&mut self, peer: &[u8]) -> Option<&mut Session> {
        self.peers.get_mut(peer)
    }

    pub(crate) fn remove(&mut self, peer: &[u8]) {
        self.peers.remove(peer);
    }

    pub(crate) fn len(&self) -> usize {
        self.peers.len()
    }

    /// Ends the sessions whose connection is gone and those silent for longer than the idle
    /// timeout, except those with a request in flight (`running`: its reply is not sent yet);
    /// returns their peers (disconnected, idle) for their handles to be freed.
    pub(crate) fn sweep(
        &mut self,
        now: Instant,
        running: impl Fn(&[u8]) -> bool,
    ) -> (Vec<Vec<u8>>, Vec<Vec<u8>>) {
        let (mut gone, mut idle) = (Vec::new(), Vec::new());
        let limit = self.idle_timeout;
        self.peers.retain(|peer, s| {
            if s.conn.is_some_and(|c| !c.alive()) {
                gone.push(peer.clone());
                return false;
            }
            if limit.is_some_and(|l| now.saturating_duration_since(s.last_seen) > l) && !running(peer) {
                idle.push(peer.clone());
                return false;
            }
            true
        });
        // A burst of short connections must not leave the map at its peak size.
        if self.peers.capacity() > 4 * self.peers.len() + 64 {
            self.peers.shrink_to(2 * self.peers.len());
        }
        (gone, idle)
    }
}
