"""Launching ``junction serve`` as a child process.

:class:`Server` starts the server on a free endpoint (an ``ipc://`` socket in a private temporary
folder where the platform has them, else a free TCP port on 127.0.0.1), waits until it answers
``hello``, and stops it on :meth:`Server.close`, when the object is collected, at interpreter
exit, and — on Linux, through ``prctl(PR_SET_PDEATHSIG)`` — when the Python process dies.
The child runs in its own session, so a Ctrl-C meant for Python does not kill it.

The envs of this package use :func:`acquire_shared_server` when they are given no endpoint: one
launched server per process, shared by every env and stopped when the last of them closes.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from junction_gym.binary import find_binary
from junction_gym.client import Client
from junction_gym.errors import RequestTimeout, ServerGone, ServerStartError
from junction_gym.protocol import HelloInfo

__all__ = ["Server", "acquire_shared_server", "free_tcp_port", "release_shared_server"]

_PR_SET_PDEATHSIG = 1
_LOG_TAIL_LINES = 30
# Unix socket paths are limited to about 107 bytes.
_MAX_IPC_PATH = 100


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS's pick; for tests and
    benchmarks that need a ``tcp://`` endpoint, racing only other picks)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _death_signal_preexec() -> Callable[[], None] | None:
    """A ``preexec_fn`` that makes the child get SIGTERM when this process dies (Linux only)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    prctl.restype = ctypes.c_int
    parent = os.getpid()
    sig = int(signal.SIGTERM)

    def preexec() -> None:  # runs in the child between fork and exec: keep it minimal
        prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0)
        if os.getppid() != parent:  # the parent died before prctl took effect
            os._exit(1)

    return preexec


def _log_tail(path: Path) -> str:
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return "(no log)"
    if not lines:
        return "(the server wrote nothing)"
    return "\n".join(lines[-_LOG_TAIL_LINES:])


def _terminate(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM, then SIGKILL after 5 s."""
    if proc.poll() is not None:
        return
    with contextlib.suppress(OSError):
        proc.terminate()
    try:
        proc.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(OSError):
            proc.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=5.0)


@dataclass
class _Launch:
    """What a :class:`Server` must clean up; kept apart from it for its finalizer."""

    owner: int
    folder: str
    log: IO[bytes]
    proc: subprocess.Popen[bytes] | None = None


def _cleanup(launch: _Launch) -> None:
    """Stops the server and removes its folder, from the process that launched it only."""
    if os.getpid() != launch.owner:
        return  # a forked child inherited the object: the server is not its to stop
    if launch.proc is not None:
        _terminate(launch.proc)
    with contextlib.suppress(OSError):
        launch.log.close()
    shutil.rmtree(launch.folder, ignore_errors=True)


class Server:
    """A ``junction serve`` child process on its own endpoint.

    Args:
        binary: the ``junction`` executable (default: :func:`~junction_gym.find_binary`, i.e.
            ``$JUNCTION_BIN``, this project's cargo target folder, then ``PATH``).
        endpoint: where to bind (default: a fresh ``ipc://`` path in a private temporary folder
            on POSIX systems, else ``tcp://127.0.0.1:<free port>``).
        transport: ``"ipc"`` or ``"tcp"`` for the default endpoint (``None``: ipc where available).
        threads: ``--threads`` for the server (``None``: the server's default).
        log_level: ``--log-level`` for the server (``None``: the server's default).
        args: more command-line arguments for ``junction serve``.
        startup_timeout: seconds to wait for the first ``hello`` answer.
        env: the child's environment (default: this process's).

    The server's standard output and error go to :attr:`log_path`; the last lines of it are in
    the message of :class:`ServerStartError` and :class:`ServerGone`.

    Raises:
        BinaryNotFoundError: no ``junction`` executable was found (the message says what to do).
        ServerStartError: the server exited or did not answer ``hello`` in time.
    """

    binary: Path
    endpoint: str
    log_path: Path
    info: HelloInfo

    def __init__(
        self,
        *,
        binary: str | os.PathLike[str] | None = None,
        endpoint: str | None = None,
        transport: str | None = None,
        threads: int | None = None,
        log_level: str | None = None,
        args: Sequence[str] = (),
        startup_timeout: float = 30.0,
        env: dict[str, str] | None = None,
    ) -> None:
        self.binary = Path(binary) if binary is not None else find_binary()
        if transport not in (None, "ipc", "tcp"):
            raise ValueError(f"transport must be 'ipc' or 'tcp', not {transport!r}")
        self.endpoint = endpoint or ""
        folder = tempfile.mkdtemp(prefix="junction-")
        self.log_path = Path(folder) / "serve.log"
        log = open(self.log_path, "wb")  # noqa: SIM115 (closed by _cleanup)
        self._launch_state = _Launch(owner=os.getpid(), folder=folder, log=log)
        self._finalizer = weakref.finalize(self, _cleanup, self._launch_state)
        extra = [str(a) for a in args]
        if threads is not None:
            extra += ["--threads", str(int(threads))]
        if log_level is not None:
            extra += ["--log-level", str(log_level)]
        try:
            if endpoint is not None:
                self._launch(endpoint, extra, startup_timeout, env)
            else:
                self._launch_anywhere(transport, extra, startup_timeout, env)
        except BaseException:
            self.close()
            raise

    def _default_ipc(self) -> str | None:
        if os.name != "posix":
            return None
        path = os.path.join(self._launch_state.folder, "serve.sock")
        return f"ipc://{path}" if len(path) <= _MAX_IPC_PATH else None

    def _launch_anywhere(
        self, transport: str | None, extra: list[str], timeout: float, env: dict[str, str] | None
    ) -> None:
        ipc = self._default_ipc() if transport in (None, "ipc") else None
        if transport == "ipc" and ipc is None:
            raise ValueError("ipc endpoints are not available here (not POSIX, or TMPDIR too long)")
        if ipc is not None:
            try:
                self._launch(ipc, extra, timeout, env)
                return
            except ServerStartError:
                if transport == "ipc" or not self._exited_early():
                    raise
        # TCP on a port that was free a moment ago; another process may take it first, so try
        # a few ports before giving up.
        for attempt in range(3):
            try:
                self._launch(f"tcp://127.0.0.1:{free_tcp_port()}", extra, timeout, env)
                return
            except ServerStartError:
                if attempt == 2 or not self._exited_early():
                    raise

    @property
    def _proc(self) -> subprocess.Popen[bytes] | None:
        return self._launch_state.proc

    def _exited_early(self) -> bool:
        return self._proc is not None and self._proc.poll() is not None

    def _launch(
        self, endpoint: str, extra: list[str], timeout: float, env: dict[str, str] | None
    ) -> None:
        self.endpoint = endpoint
        command = [str(self.binary), "serve", "--endpoint", endpoint, *extra]
        log = self._launch_state.log
        log.write(f"$ {' '.join(command)}\n".encode())
        log.flush()
        try:
            # preexec_fn only calls prctl (see _death_signal_preexec).
            proc = subprocess.Popen(
                command,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
                start_new_session=True,
                preexec_fn=_death_signal_preexec(),
                close_fds=True,
            )
        except OSError as err:
            raise ServerStartError(f"cannot run {self.binary}: {err}") from err
        self._launch_state.proc = proc
        try:
            with Client(endpoint, timeout=timeout, watch=self, hello=False) as probe:
                self.info = probe.hello()
        except (ServerGone, RequestTimeout) as err:
            code = proc.poll()
            what = (
                f"exited with status {code}"
                if code is not None
                else f"did not answer hello within {timeout:g} s"
            )
            if code is None:
                _terminate(proc)
            raise ServerStartError(
                f"`{' '.join(command)}` {what}. Its output ({self.log_path}):\n"
                f"{_log_tail(self.log_path)}"
            ) from err

    # ------------------------------------------------------------------------------------------

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    @property
    def returncode(self) -> int | None:
        """The exit status once the server has exited, else ``None``."""
        return self._proc.poll() if self._proc is not None else None

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def check_alive(self) -> None:
        """Raises :class:`ServerGone` (with the end of the server's log) if it has exited."""
        if self._proc is None:
            raise ServerGone("the junction server was never started")
        code = self._proc.poll()
        if code is not None:
            raise ServerGone(
                f"the junction server at {self.endpoint} (pid {self._proc.pid}) has exited "
                f"with status {code}. The end of its output ({self.log_path}):\n"
                f"{_log_tail(self.log_path)}"
            )

    def client(self, *, timeout: float | None = 60.0, token: str | None = None) -> Client:
        """A new :class:`Client` connected to this server, which notices if the server dies."""
        self.check_alive()
        return Client(self.endpoint, timeout=timeout, token=token, watch=self)

    def close(self) -> None:
        """Stops the server (SIGTERM, then SIGKILL after 5 s) and removes its temporary folder."""
        self._finalizer()

    # A Server stands for one process: copies are the same server (Gymnasium deep-copies the
    # kwargs of a registered env, `server=` included), and it does not travel to other processes.
    def __copy__(self) -> Server:
        return self

    def __deepcopy__(self, memo: dict[int, object]) -> Server:
        return self

    def __reduce__(self) -> str:
        raise TypeError(
            "a junction_gym.Server cannot be pickled (it owns a child process): give the other "
            f"process endpoint={self.endpoint!r} instead"
        )

    def __enter__(self) -> Server:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "running" if self.running else f"exited ({self.returncode})"
        return f"Server({self.endpoint!r}, pid={self.pid}, {state})"


# ----------------------------------------------------------------------------------------------
# The process-wide server the envs use when they are given no endpoint.

_shared_lock = threading.Lock()
_shared: Server | None = None
_shared_users = 0
_shared_owner = -1


def acquire_shared_server() -> Server:
    """The process's shared launched server (started on first use); pair with a release."""
    global _shared, _shared_users, _shared_owner
    with _shared_lock:
        if _shared_owner != os.getpid():  # first use, or a forked child: start afresh
            _shared, _shared_users, _shared_owner = None, 0, os.getpid()
        if _shared is not None and not _shared.running:
            _shared.close()
            _shared, _shared_users = None, 0
        if _shared is None:
            _shared = Server()
        _shared_users += 1
        return _shared


def release_shared_server(server: Server) -> None:
    """Drops one use of the shared server; the last one stops it."""
    global _shared, _shared_users
    with _shared_lock:
        if server is not _shared or _shared_owner != os.getpid():
            return
        _shared_users -= 1
        if _shared_users <= 0:
            _shared, _shared_users = None, 0
            server.close()
