//! A `junction serve` child for the length of a sweep (`--serve`): on a free loopback port,
//! waited for until it answers `hello`, stopped with SIGTERM (then SIGKILL) when dropped.

use anyhow::{bail, Context, Result};
use junction_client::Client;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// How long the server may take to answer its first `hello`.
const START_TIMEOUT: Duration = Duration::from_secs(20);

pub struct Server {
    child: Child,
    pub endpoint: String,
}

/// The `junction` binary: `$JUNCTION_BIN`, else beside this executable (the cargo target
/// folder), else on PATH.
pub fn junction_bin() -> Result<PathBuf> {
    if let Some(p) = std::env::var_os("JUNCTION_BIN") {
        let p = PathBuf::from(p);
        if !p.is_file() {
            bail!("JUNCTION_BIN={} is not a file", p.display());
        }
        return Ok(p);
    }
    let exe = std::env::current_exe().context("locating this executable")?;
    if let Some(dir) = exe.parent() {
        // target/release/, or target/release/deps/ for a test binary.
        for d in [dir, dir.parent().unwrap_or(dir)] {
            let p = d.join("junction");
            if p.is_file() {
                return Ok(p);
            }
        }
    }
    if let Some(path) = std::env::var_os("PATH") {
        for d in std::env::split_paths(&path) {
            let p = d.join("junction");
            if p.is_file() {
                return Ok(p);
            }
        }
    }
    bail!(
        "no `junction` binary found: build it (`cargo build --release -p junction`), put it on PATH, \
         or set JUNCTION_BIN"
    )
}

fn free_port() -> Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").context("finding a free loopback port")?;
    Ok(l.local_addr()?.port())
}

impl Server {
    /// Starts `junction serve --threads threads` and waits until it answers.
    pub fn start(threads: usize) -> Result<Self> {
        let bin = junction_bin()?;
        let endpoint = format!("tcp://127.0.0.1:{}", free_port()?);
        let child = Command::new(&bin)
            .args(["serve", "--endpoint", &endpoint, "--threads", &threads.to_string()])
            .args(["--log-level", "warn"])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?;
        let mut server = Self { child, endpoint };
        let t0 = Instant::now();
        loop {
            if let Some(status) = server.child.try_wait()? {
                bail!("`{} serve` exited at start ({status})", bin.display());
            }
            let answered = Client::connect(&server.endpoint, Duration::from_millis(500))
                .and_then(|mut c| c.hello().map(|_| ()))
                .is_ok();
            if answered {
                return Ok(server);
            }
            if t0.elapsed() > START_TIMEOUT {
                bail!(
                    "`{} serve` did not answer on {} within {START_TIMEOUT:?}",
                    bin.display(),
                    server.endpoint
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        // SIGTERM lets the server shut down cleanly; a kill if it does not within 5 s.
        let pid = self.child.id() as libc::pid_t;
        // SAFETY: kill(2) on our own child's pid, which has not been waited for yet.
        unsafe {
            libc::kill(pid, libc::SIGTERM);
        }
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(5) {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
