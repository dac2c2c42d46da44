"""The exceptions of the junction clients.

Three things can go wrong with a request, and each has its own exception:

* the server answered with an error reply: :class:`JunctionError`, carrying the protocol's
  stable ``code`` (one of :data:`ERROR_CODES`) and the server's ``message``;
* the server is known to be gone (the process this package launched has exited):
  :class:`ServerGone`;
* no reply came within the timeout: :class:`RequestTimeout` (a :class:`TimeoutError`).

A launched server that never became ready raises :class:`ServerStartError`.
"""

from __future__ import annotations

__all__ = [
    "ERROR_CODES",
    "JunctionError",
    "RequestTimeout",
    "ServerGone",
    "ServerStartError",
    "missing_extra",
]

ERROR_CODES: frozenset[str] = frozenset(
    {
        "malformed",
        "message_too_large",
        "unknown_command",
        "unsupported_version",
        "unknown_handle",
        "unknown_scenario",
        "bad_scenario",
        "bad_override",
        "bad_action",
        "episode_over",
        "limit_exceeded",
        "unauthorized",
        "internal",
    }
)
"""The stable error codes of the protocol (``error.code`` of an error reply)."""


class JunctionError(RuntimeError):
    """The server refused a request: ``code`` is the protocol's error code, ``message`` its text.

    ``cmd`` names the request that failed (``"make"``, ``"step"``, ...), when known.
    """

    code: str
    message: str
    cmd: str | None

    def __init__(self, code: str, message: str, cmd: str | None = None) -> None:
        self.code = code
        self.message = message
        self.cmd = cmd
        where = f" (in reply to {cmd!r})" if cmd else ""
        super().__init__(f"[{code}] {message}{where}")

    def __reduce__(self) -> tuple[type[JunctionError], tuple[str, str, str | None]]:
        return (type(self), (self.code, self.message, self.cmd))


class ServerGone(ConnectionError):
    """The server process has exited (or was never reachable); the request cannot be answered."""


class RequestTimeout(TimeoutError):
    """No reply came within the request's timeout."""


class ServerStartError(RuntimeError):
    """A launched ``junction serve`` exited or did not answer ``hello`` in time."""


def missing_extra(
    err: ModuleNotFoundError, module: str, extra: str, packages: tuple[str, ...], more: str = ""
) -> ModuleNotFoundError:
    """``err`` (an optional dependency's import failing) as an error that names the package
    extra installing it, when the missing module is one of ``packages`` (else ``err`` itself)."""
    top = (err.name or "").split(".")[0]
    if top not in packages:
        return err
    return ModuleNotFoundError(
        f"{module} needs {top!r}, which is not installed: pip install "
        f"'junction-gym[{extra}]'{more}",
        name=top,
    )
