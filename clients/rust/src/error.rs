//! The client's error type: the server's own refusals apart from what went wrong on the way.

use junction_protocol::ErrorCode;
use std::time::Duration;

/// Everything a request can end in besides its reply.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The server answered with an error reply; `code` is stable, `message` is for people.
    #[error("server refused the request ({code:?}): {message}")]
    Server {
        /// Stable: what a program branches on.
        code: ErrorCode,
        /// For people.
        message: String,
    },
    /// No reply within the client's timeout: the server is gone, stuck, or too slow. The
    /// client stays usable; a late reply to this request is recognised by its id and dropped.
    #[error("no reply within {after:?}")]
    Timeout {
        /// The client's timeout that ran out.
        after: Duration,
    },
    /// The socket failed (no peer to send to, connection lost, bad endpoint).
    #[error("transport: {0}")]
    Transport(#[source] zmq::Error),
    /// The connection could not be set up as asked (unreadable key files, no CURVE in libzmq).
    #[error("connection options: {0}")]
    Config(String),
    /// A reply that is not what the protocol says (undecodable, wrong frame count, arrays
    /// whose sizes disagree with their shapes).
    #[error("undecodable reply: {0}")]
    Decode(String),
}

impl Error {
    /// The server's error code, when the server refused the request.
    pub fn code(&self) -> Option<ErrorCode> {
        match self {
            Error::Server { code, .. } => Some(*code),
            _ => None,
        }
    }
}

impl From<zmq::Error> for Error {
    fn from(e: zmq::Error) -> Self {
        Error::Transport(e)
    }
}

impl From<rmp_serde::decode::Error> for Error {
    fn from(e: rmp_serde::decode::Error) -> Self {
        Error::Decode(e.to_string())
    }
}

/// A `Result` whose error is this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
