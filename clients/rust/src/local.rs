//! A `junction serve` child process on a free loopback port, for tests, examples and benchmarks.
//! It only runs the server binary; the simulator is not linked into this crate.

use crate::Client;
use std::io;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The server binary: `$JUNCTION_BIN`, else `junction` in the workspace's target folder
/// (`$CARGO_TARGET_DIR` or `target/`, release before debug), else beside the running executable
/// (or its parent folder, for a test binary in `deps/`), else on `PATH`.
pub fn find_binary() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("JUNCTION_BIN") {
        return Some(PathBuf::from(p));
    }
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let targets =
        std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from).into_iter().chain([workspace.join("target")]);
    let built = targets.flat_map(|t| [t.join("release/junction"), t.join("debug/junction")]);
    let exe = std::env::current_exe().ok();
    let beside = exe.iter().flat_map(|e| e.ancestors().skip(1).take(2)).map(|d| d.join("junction"));
    let path = std::env::var_os("PATH").unwrap_or_default();
    let on_path = std::env::split_paths(&path).map(|d| d.join("junction")).collect::<Vec<_>>();
    built.chain(beside).chain(on_path).find(|p| p.is_file())
}

/// A running server, killed when dropped.
pub struct LocalServer {
    child: Child,
    endpoint: String,
}

impl LocalServer {
    /// Starts `bin serve` on a free port with `threads` workers and waits (at most `ready_within`)
    /// until it answers `hello`.
    pub fn start(bin: &Path, threads: usize, ready_within: Duration) -> io::Result<Self> {
        // The port is free when probed; another process could take it before the server binds,
        // so a server that exits at once is retried on a new port.
        let mut last = None;
        for _ in 0..3 {
            let port = TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
            let endpoint = format!("tcp://127.0.0.1:{port}");
            let child = Command::new(bin)
                .args(["serve", "--endpoint", &endpoint, "--threads", &threads.to_string()])
                .args(["--log-level", "warn"])
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .spawn()?;
            let mut server = LocalServer { child, endpoint };
            match server.wait_ready(ready_within) {
                Ok(()) => return Ok(server),
                Err(e) => last = Some(e),
            }
        }
        Err(last.unwrap_or_else(|| io::Error::other("server did not start")))
    }

    fn wait_ready(&mut self, within: Duration) -> io::Result<()> {
        let deadline = Instant::now() + within;
        while Instant::now() < deadline {
            if let Some(status) = self.child.try_wait()? {
                return Err(io::Error::other(format!("server exited at start: {status}")));
            }
            let answered = Client::connect(&self.endpoint, Duration::from_millis(300))
                .and_then(|mut c| c.hello())
                .is_ok();
            if answered {
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        Err(io::Error::new(io::ErrorKind::TimedOut, format!("{} did not answer hello", self.endpoint)))
    }

    /// The endpoint the server listens on (what [`Client::connect`] takes).
    pub fn endpoint(&self) -> &str {
        &self.endpoint
    }

    /// The child's process id (to signal it from a test).
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Kills the server at once (SIGKILL) and reaps it: a server that vanishes mid-session.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for LocalServer {
    fn drop(&mut self) {
        self.kill();
    }
}
