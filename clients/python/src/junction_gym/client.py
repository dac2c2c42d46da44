"""A small client for ``junction serve``: one ZeroMQ DEALER socket; a request at a time, or
several in flight (:meth:`Client.send` / :meth:`Client.wait`, :meth:`Client.step_async` /
:meth:`Client.step_wait`).

Every request carries the protocol version and an ``id``; the reply with the same ``id`` is the
answer (a late reply to an earlier, timed-out request is dropped). Waiting is done in short
polls, so a request never hangs: it raises :class:`~junction_gym.errors.RequestTimeout` when the
timeout passes, and :class:`~junction_gym.errors.ServerGone` as soon as a watched server process
is seen to have exited. An error reply raises :class:`~junction_gym.errors.JunctionError`.

A client is not thread-safe; use one per thread (handles belong to the socket that made them).
"""

from __future__ import annotations

import enum
import itertools
import os
import time
from collections.abc import Mapping, Sequence
from typing import Any, Final, Literal, Protocol, cast

import msgpack
import numpy as np
import zmq
from numpy.typing import ArrayLike, NDArray
from zmq.utils.monitor import recv_monitor_message

from junction_gym.errors import JunctionError, RequestTimeout
from junction_gym.protocol import (
    AUTORESET_MODES,
    PROTOCOL_VERSION,
    AutoresetName,
    Batch,
    HelloInfo,
    MakeInfo,
    OverrideValue,
    ScenarioInfo,
    unpack,
)

__all__ = ["DEFAULT_TIMEOUT", "Client", "Liveness"]

DEFAULT_TIMEOUT = 60.0
"""Seconds a request waits for its reply unless told otherwise."""

_POLL_SLICE_MS = 200
_I32 = np.dtype("<i4")
_F32 = np.dtype("<f4")

# What the socket monitor reports about the handshake until one succeeds: a refusal becomes a
# clear error at once instead of a timeout (docs/security.md).
# (zmq.h's values: pyzmq names them only when built against libzmq 4.3 or later.)
_SUCCEEDED = int(getattr(zmq, "EVENT_HANDSHAKE_SUCCEEDED", 0x1000))
_FAILED_AUTH = int(getattr(zmq, "EVENT_HANDSHAKE_FAILED_AUTH", 0x4000))
_FAILED_PROTOCOL = int(getattr(zmq, "EVENT_HANDSHAKE_FAILED_PROTOCOL", 0x2000))
_FAILED_NO_DETAIL = int(getattr(zmq, "EVENT_HANDSHAKE_FAILED_NO_DETAIL", 0x0800))
_HANDSHAKE_EVENTS = _SUCCEEDED | _FAILED_AUTH | _FAILED_PROTOCOL | _FAILED_NO_DETAIL
_MECHANISM_MISMATCH = 0x11000002  # ZMQ_PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH
_MONITORS = itertools.count()


class _Default(enum.Enum):
    TOKEN = 0


DEFAULT: Final = _Default.TOKEN
"""Stands for "the client's own timeout" in a request's ``timeout`` argument."""

Timeout = float | None | Literal[_Default.TOKEN]


class Liveness(Protocol):
    """Something that can tell whether the server is still there (a launched :class:`Server`)."""

    def check_alive(self) -> None:
        """Raises :class:`ServerGone` if the server has exited."""


def _set_curve_keys(
    sock: zmq.Socket[Any],
    server_public: str | os.PathLike[str],
    client_secret: str | os.PathLike[str],
) -> None:
    """Makes ``sock`` a CURVE client of the server whose public certificate is given."""
    import zmq.auth

    if not zmq.has("curve"):
        raise ValueError("this pyzmq's libzmq has no CURVE support")
    server_key, _ = zmq.auth.load_certificate(os.fspath(server_public))
    public, secret = zmq.auth.load_certificate(os.fspath(client_secret))
    if secret is None:
        raise ValueError(
            f"{os.fspath(client_secret)!r} holds no secret-key (give the .key_secret file)"
        )
    sock.curve_serverkey = server_key
    sock.curve_publickey = public
    sock.curve_secretkey = secret


class Client:
    """Talks to one ``junction serve`` at ``endpoint`` (``tcp://host:port`` or ``ipc://path``).

    Args:
        endpoint: the server's ZeroMQ endpoint.
        timeout: seconds each request waits for its reply (``None``: no limit, which still
            notices a watched server's death).
        token: the shared secret for servers that require one: sent as the password of ZeroMQ's
            PLAIN mechanism, so the server checks it in the handshake, before any request
            (in ``hello`` instead when ``curve`` is given: CURVE's handshake has no password).
            A server that refuses it raises :class:`JunctionError` ``unauthorized`` at once.
        watch: a launched server to check while waiting, so that its death raises
            :class:`ServerGone` at once instead of a timeout.
        hello: send ``hello`` now (checks the protocol version and the token); the answer is
            :attr:`info`.
        context: the ZeroMQ context (default: the process-wide ``zmq.Context.instance()``).
        curve: CURVE encryption and authentication (docs/security.md): the paths of the
            server's public certificate (``server.key``) and of this client's secret one
            (``client.key_secret``), as ``junction keygen`` writes them.
    """

    endpoint: str
    timeout: float | None
    info: HelloInfo | None

    def __init__(
        self,
        endpoint: str,
        *,
        timeout: float | None = DEFAULT_TIMEOUT,
        token: str | None = None,
        watch: Liveness | None = None,
        hello: bool = True,
        context: zmq.Context[Any] | None = None,
        curve: tuple[str | os.PathLike[str], str | os.PathLike[str]] | None = None,
    ) -> None:
        self.endpoint = endpoint
        self.timeout = timeout
        self.info = None
        # Over CURVE the token goes in hello; otherwise it is the PLAIN password.
        self._token = token if curve is not None else None
        self._mechanism = "CURVE" if curve is not None else "PLAIN" if token is not None else "NULL"
        self._handshake_failures = 0
        self._monitor: zmq.Socket[Any] | None = None
        self._watch = watch
        self._ids = itertools.count(1)
        # Requests sent and not yet waited for (id -> command), and replies to them that
        # arrived while another reply was awaited.
        self._pending: dict[int, str] = {}
        self._early: dict[int, dict[str, Any]] = {}
        # Handles of the continuous variant made by this client: their actions go as float32.
        self._continuous: set[int] = set()
        self._socket: zmq.Socket[Any] | None = None
        # One packer per client (a client is used by one thread): no packer made per request.
        self._pack = msgpack.Packer(use_bin_type=True).pack
        ctx = context if context is not None else zmq.Context.instance()
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        # Replies are waited for by a blocking recv in slices of at most this many ms (one call
        # into libzmq per reply, not a poll and then a recv).
        sock.setsockopt(zmq.RCVTIMEO, _POLL_SLICE_MS)
        self._rcvtimeo = _POLL_SLICE_MS
        try:
            if curve is not None:
                _set_curve_keys(sock, curve[0], curve[1])
            elif token is not None:
                sock.plain_username = b"junction-gym"
                sock.plain_password = token.encode()
            # As get_monitor_socket does, but with the monitor's pipe unbounded: libzmq's I/O
            # thread (shared by the process's clients) would block on a full one.
            where = f"inproc://junction-gym.monitor.{os.getpid()}.{next(_MONITORS)}"
            sock.monitor(where, _HANDSHAKE_EVENTS)
            mon = ctx.socket(zmq.PAIR)
            mon.setsockopt(zmq.LINGER, 0)
            mon.setsockopt(zmq.RCVHWM, 0)
            mon.connect(where)
            self._monitor = mon
        except BaseException:
            sock.close(linger=0)
            raise
        self._socket = sock
        try:
            sock.connect(endpoint)
        except zmq.ZMQError as err:
            self.close()
            raise ValueError(f"cannot connect to {endpoint!r}: {err}") from err
        if hello:
            try:
                self.hello()
            except BaseException:
                self.close()
                raise

    # ------------------------------------------------------------------------------------------
    # plumbing

    @property
    def closed(self) -> bool:
        return self._socket is None

    def request(
        self, cmd: str, fields: Mapping[str, Any] | None = None, *, timeout: Timeout = DEFAULT
    ) -> dict[str, Any]:
        """Sends ``{"cmd": cmd, "v": 1, "id": n, **fields}`` and returns the ``ok`` reply.

        Raises:
            JunctionError: the server answered with an error reply.
            RequestTimeout: no reply within ``timeout`` seconds (default: :attr:`timeout`).
            ServerGone: the watched server process has exited.
        """
        return self.wait(self.send(cmd, fields, timeout=timeout), timeout=timeout)

    def send(
        self, cmd: str, fields: Mapping[str, Any] | None = None, *, timeout: Timeout = DEFAULT
    ) -> int:
        """Sends a request without waiting for its reply; returns its ``id`` for :meth:`wait`.

        Several requests may be in flight at once (the server answers them in order); this is
        how a trainer keeps the server busy while it works on the previous batch.
        """
        sock = self._live_socket()
        wait = self.timeout if timeout is DEFAULT else timeout
        request_id = next(self._ids)
        message: dict[str, Any] = {"cmd": cmd, "v": PROTOCOL_VERSION, "id": request_id}
        if fields:
            message.update(fields)
        deadline = None if wait is None else time.monotonic() + wait
        self._send(sock, self._pack(message), cmd, deadline)
        self._pending[request_id] = cmd
        return request_id

    def wait(self, request_id: int, *, timeout: Timeout = DEFAULT) -> dict[str, Any]:
        """The ``ok`` reply to the request :meth:`send` returned ``request_id`` for.

        Replies to other requests in flight that arrive first are kept for their own
        :meth:`wait`. Raises as :meth:`request` does; after a timeout the request is forgotten
        (a late reply to it is dropped).
        """
        cmd = self._pending.get(request_id)
        if cmd is None:
            raise ValueError(f"no request {request_id} is waiting for its reply")
        try:
            reply = self._early.pop(request_id, None)
            if reply is None:
                reply = self._await(request_id, cmd, timeout)
        finally:
            del self._pending[request_id]
        if reply.get("ok") is True:
            return reply
        error = reply.get("error")
        if isinstance(error, Mapping):
            raise JunctionError(str(error.get("code")), str(error.get("message")), cmd)
        raise JunctionError(
            "malformed", f"the server's reply has neither ok nor error: {reply}", cmd
        )

    def _live_socket(self) -> zmq.Socket[Any]:
        sock = self._socket
        if sock is None:
            raise RuntimeError("this junction client is closed")
        return sock

    def _await(self, request_id: int, cmd: str, timeout: Timeout) -> dict[str, Any]:
        sock = self._live_socket()
        wait = self.timeout if timeout is DEFAULT else timeout
        deadline = None if wait is None else time.monotonic() + wait
        while True:
            frame = self._receive(sock, cmd, deadline, wait)
            if self._monitor is not None:
                self._stop_monitor()  # a reply came: the handshake succeeded
            try:
                reply = unpack(frame)
            except ValueError as err:
                raise JunctionError(
                    "malformed", f"undecodable reply from the server: {err}", cmd
                ) from err
            reply_id = reply.get("id")
            if reply_id is None or reply_id == request_id:
                return reply
            if reply_id in self._pending:
                self._early[reply_id] = reply  # another request in flight: keep it for its wait
            # else: a late answer to an earlier request that timed out

    def _send(self, sock: zmq.Socket[Any], frame: bytes, cmd: str, deadline: float | None) -> None:
        while True:
            try:
                sock.send(frame, flags=zmq.NOBLOCK, copy=True)
                return
            except zmq.Again:
                # The outgoing queue is full (no server has ever connected): wait a little.
                self._check_watch()
                self._check_handshake(cmd)
                if deadline is not None and time.monotonic() >= deadline:
                    raise RequestTimeout(
                        f"could not send {cmd!r} to {self.endpoint}: nothing is accepting there"
                    ) from None
                time.sleep(0.01)

    def _receive(
        self, sock: zmq.Socket[Any], cmd: str, deadline: float | None, wait: float | None
    ) -> bytes:
        while True:
            if deadline is None:
                slice_ms = _POLL_SLICE_MS
            else:
                left = deadline - time.monotonic()
                if left <= 0:
                    self._check_watch()
                    self._check_handshake(cmd)
                    hint = "is it running, and reachable there?"
                    if self._handshake_failures:
                        hint = (
                            f"it closed {self._handshake_failures} handshakes: it may need a "
                            "token or CURVE keys this client does not give"
                        )
                    raise RequestTimeout(
                        f"no reply to {cmd!r} from the junction server at {self.endpoint} "
                        f"within {wait:g} s ({hint})"
                    )
                slice_ms = min(_POLL_SLICE_MS, max(1, int(left * 1000) + 1))
            if slice_ms != self._rcvtimeo:
                sock.setsockopt(zmq.RCVTIMEO, slice_ms)
                self._rcvtimeo = slice_ms
            try:
                return cast(bytes, sock.recv(copy=True))
            except zmq.Again:
                self._check_watch()
                self._check_handshake(cmd)

    def _check_watch(self) -> None:
        if self._watch is not None:
            self._watch.check_alive()

    def _check_handshake(self, cmd: str) -> None:
        """Raises ``unauthorized`` if the server refused this client's handshake; stops
        watching once a handshake succeeded."""
        mon = self._monitor
        if mon is None:
            return
        while True:
            try:
                event = recv_monitor_message(mon, flags=zmq.NOBLOCK)
            except zmq.Again:
                return
            kind, value = int(event["event"]), int(event["value"])
            if kind == _SUCCEEDED:
                self._stop_monitor()
                return
            if kind == _FAILED_AUTH:
                what = {
                    "PLAIN": "the token is wrong",
                    "CURVE": "this client's CURVE key is not authorised there",
                }.get(self._mechanism, "this client gave no credentials")
                raise JunctionError(
                    "unauthorized",
                    f"the server at {self.endpoint} refused this client in the handshake "
                    f"(ZAP status {value}): {what}",
                    cmd,
                )
            if kind == _FAILED_PROTOCOL and value == _MECHANISM_MISMATCH:
                given = {
                    "PLAIN": "a token",
                    "CURVE": "CURVE keys",
                }.get(self._mechanism, "neither a token nor CURVE keys")
                raise JunctionError(
                    "unauthorized",
                    f"the server at {self.endpoint} uses another security mechanism than this "
                    f"client, which gives {given}: give the token (token=) or the keys (curve=) "
                    "the server requires, or neither if it requires none",
                    cmd,
                )
            self._handshake_failures += 1

    def _stop_monitor(self) -> None:
        mon, self._monitor = self._monitor, None
        if mon is not None:
            sock = self._socket
            if sock is not None:
                sock.disable_monitor()
            mon.close(linger=0)

    def close(self) -> None:
        """Closes the socket (the server drops nothing by itself: close handles first)."""
        self._stop_monitor()
        sock, self._socket = self._socket, None
        self._pending.clear()
        self._early.clear()
        if sock is not None:
            sock.close(linger=0)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self.closed else "open"
        return f"Client({self.endpoint!r}, {state})"

    # ------------------------------------------------------------------------------------------
    # commands

    def hello(self, *, timeout: Timeout = DEFAULT) -> HelloInfo:
        """Checks the protocol version (and the token); returns and keeps the server's answer.

        The token travels in ``hello`` only over CURVE; otherwise the handshake carried it."""
        fields: dict[str, Any] = {"client": "junction-gym"}
        if self._token is not None:
            fields["token"] = self._token
        reply = self.request("hello", fields, timeout=timeout)
        info = HelloInfo.from_reply(reply)
        if info.protocol != PROTOCOL_VERSION:
            raise JunctionError(
                "unsupported_version",
                f"the server speaks protocol {info.protocol}; "
                f"this client speaks {PROTOCOL_VERSION}",
                "hello",
            )
        self.info = info
        return info

    def scenarios(self) -> list[ScenarioInfo]:
        """The server's built-in scenarios."""
        reply = self.request("scenarios")
        return [
            ScenarioInfo(
                name=str(s["name"]),
                description=str(s["description"]),
                agents=tuple(str(a) for a in s["agents"]),
            )
            for s in reply["scenarios"]
        ]

    def make(
        self,
        scenario: str | None = None,
        *,
        toml: str | None = None,
        overrides: Mapping[str, OverrideValue] | None = None,
        num_envs: int = 1,
        seed: int = 0,
        autoreset: AutoresetName = "next-step",
    ) -> MakeInfo:
        """Makes ``num_envs`` envs of a built-in ``scenario`` or an inline ``toml`` scenario."""
        if (scenario is None) == (toml is None):
            raise ValueError(
                "give exactly one of scenario= (a built-in name) and toml= (the named Gymnasium "
                "ids such as junction/TJunctionLeft-v0 set scenario=; give toml= to "
                "junction/Junction-v0, or make the TOML extend the scenario)"
            )
        if autoreset not in AUTORESET_MODES:
            raise ValueError(f"autoreset must be one of {AUTORESET_MODES}, not {autoreset!r}")
        fields: dict[str, Any] = {
            "num_envs": int(num_envs),
            "seed": int(seed),
            "autoreset": autoreset,
        }
        if scenario is not None:
            fields["scenario"] = scenario
        if toml is not None:
            fields["toml"] = toml
        if overrides:
            fields["overrides"] = plain_overrides(overrides)
        made = MakeInfo.from_reply(self.request("make", fields))
        if made.spec.continuous:
            self._continuous.add(made.handle)
        return made

    def reset(
        self,
        handle: int,
        *,
        seed: int | None = None,
        seeds: Sequence[int] | None = None,
        options: Mapping[str, OverrideValue] | None = None,
        envs: Sequence[int] | None = None,
    ) -> Batch:
        """Starts new episodes: all envs, or only ``envs`` (the others report unchanged).

        ``seed``: env i gets ``seed + i``; ``seeds``: one per env (or per env in ``envs``);
        neither: each env continues its own seed sequence. ``options`` are scenario overrides
        for the coming episodes.
        """
        fields: dict[str, Any] = {"handle": int(handle)}
        if seed is not None:
            fields["seed"] = int(seed)
        if seeds is not None:
            fields["seeds"] = [int(s) for s in seeds]
        if options:
            fields["options"] = plain_overrides(options)
        if envs is not None:
            fields["envs"] = [int(i) for i in envs]
        return Batch.from_reply(self.request("reset", fields))

    def step(self, handle: int, actions: ArrayLike) -> Batch:
        """One step of every env: ``actions`` ``[num_envs, num_agents]`` (sent as int32 bytes,
        or as float32 bytes for a handle of the continuous variant this client made)."""
        return self.step_wait(self.step_async(handle, actions))

    def step_async(self, handle: int, actions: ArrayLike) -> int:
        """Sends a step without waiting (see :meth:`send`); :meth:`step_wait` gets its batch."""
        dtype = _F32 if int(handle) in self._continuous else _I32
        raw = np.asarray(actions, dtype=dtype).tobytes()  # C order, whatever the input's layout
        return self.send("step", {"handle": int(handle), "actions": raw})

    def step_wait(self, request_id: int, *, timeout: Timeout = DEFAULT) -> Batch:
        """The batch of the step :meth:`step_async` returned ``request_id`` for."""
        return Batch.from_reply(self.wait(request_id, timeout=timeout))

    def render(
        self,
        handle: int,
        env: int = 0,
        *,
        width: int | None = None,
        height: int | None = None,
    ) -> NDArray[np.uint8]:
        """Draws env ``env`` of a handle as it is now: ``[height, width, 3]`` uint8 RGB.

        The array is a read-only view on the reply's bytes (no per-pixel conversion). The size
        defaults to the server's (600 × 400).
        """
        fields: dict[str, Any] = {"handle": int(handle), "env": int(env)}
        if width is not None:
            fields["width"] = int(width)
        if height is not None:
            fields["height"] = int(height)
        reply = self.request("render", fields)
        w, h = int(reply["width"]), int(reply["height"])
        frame: NDArray[np.uint8] = np.frombuffer(reply["rgb"], dtype=np.uint8).reshape(h, w, 3)
        return frame

    def close_handle(self, handle: int, *, timeout: Timeout = DEFAULT) -> None:
        """Frees a handle's envs on the server."""
        self.request("close", {"handle": int(handle)}, timeout=timeout)
        self._continuous.discard(int(handle))


def plain_overrides(overrides: Mapping[str, OverrideValue]) -> dict[str, Any]:
    """Overrides as MessagePack-ready values (numpy scalars become Python ones)."""
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        out[str(key)] = _plain(value)
    return out


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"override value {value!r} is not a bool, int, float, str or list of them")
