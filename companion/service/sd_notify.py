"""systemd's notification protocol without a dependency: one AF_UNIX datagram of
``KEY=value`` lines to ``$NOTIFY_SOCKET`` (sd_notify(3)).

The unit is ``Type=notify`` with ``WatchdogSec=``: the service sends :func:`ready` once it
is monitoring, :func:`watchdog` from the event loop itself at least every half of
:func:`watchdog_interval` (so a stalled loop stops the pings and systemd restarts the
service), :func:`status` with a short line for ``systemctl status``, and :func:`stopping` on
the way out. Without ``$NOTIFY_SOCKET`` (not under systemd, in tests) every call is a no-op
that returns False. A socket that is gone or refuses is never an error: the service must not
stop because its supervisor went away; such failures are counted in
:attr:`Notifier.failures`.

``$NOTIFY_SOCKET`` is a filesystem path (``/run/systemd/notify``) or, starting with ``@``, a
name in Linux's abstract namespace. Other forms (``vsock:``) are not supported and count as
failures.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping
from typing import Final

#: Bytes of one notification at most (a datagram; systemd reads up to its page-sized buffer).
MAX_MESSAGE: Final = 4096


def _address(value: str) -> str | None:
    """The socket address of a ``$NOTIFY_SOCKET`` value (None: unsupported)."""
    if value.startswith("@"):
        return "\0" + value[1:]  # the abstract namespace: a leading NUL, no file
    if value.startswith("/"):
        return value
    return None


class Notifier:
    """A connection to ``$NOTIFY_SOCKET`` (or the socket named), opened on first use.

    Args:
        socket_path: the ``$NOTIFY_SOCKET`` value; default: the environment's at construction.

    Attributes:
        sent: notifications delivered. failures: notifications that could not be.
    """

    def __init__(self, socket_path: str | None = None) -> None:
        self.socket_path = os.environ.get("NOTIFY_SOCKET") if socket_path is None else socket_path
        self.sent = 0
        self.failures = 0
        self._sock: socket.socket | None = None

    @property
    def enabled(self) -> bool:
        """Whether there is a socket to notify."""
        return bool(self.socket_path)

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=value`` lines as one datagram.

        Returns:
            True if sent; False without a socket or when sending failed (counted).
        """
        if not self.socket_path:
            return False
        address = _address(self.socket_path)
        data = "\n".join(assignments).encode()
        if address is None or len(data) > MAX_MESSAGE:
            self.failures += 1
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(data, address)
        except OSError:  # no listener (ECONNREFUSED), no file (ENOENT), a full queue (EAGAIN)
            self.failures += 1
            self.close()  # reconnect next time: systemd may have re-created the socket
            return False
        self.sent += 1
        return True

    def ready(self, status_text: str | None = None) -> bool:
        """READY=1: start-up is complete (with a status line if given)."""
        extra = () if status_text is None else (_status(status_text),)
        return self.notify("READY=1", *extra)

    def watchdog(self) -> bool:
        """WATCHDOG=1: the keep-alive ping."""
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        """STATUS=...: one line for ``systemctl status`` (line breaks become spaces)."""
        return self.notify(_status(text))

    def stopping(self) -> bool:
        """STOPPING=1: shutdown has begun."""
        return self.notify("STOPPING=1")

    def close(self) -> None:
        """Close the socket (idempotent; the next notification opens another)."""
        if self._sock is not None:
            sock, self._sock = self._sock, None
            sock.close()


def _status(text: str) -> str:
    return "STATUS=" + " ".join(text.splitlines())


def watchdog_interval(environ: Mapping[str, str] | None = None) -> float | None:
    """The watchdog timeout systemd set for this process, in seconds.

    ``$WATCHDOG_USEC`` is the timeout in microseconds; ``$WATCHDOG_PID``, when set, names the
    process it is meant for (a child that inherited the environment must not ping).

    Args:
        environ: the environment (default: ``os.environ``).

    Returns:
        Seconds, or None: no watchdog (unset, not a positive integer, or another process's).
    """
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC", "")
    pid = env.get("WATCHDOG_PID", "")
    if not usec.isdigit() or int(usec) <= 0:
        return None
    if pid and (not pid.isdigit() or int(pid) != os.getpid()):
        return None
    return int(usec) / 1e6


_default: Notifier | None = None


def _notifier() -> Notifier:
    """The module's Notifier, remade when ``$NOTIFY_SOCKET`` changes."""
    global _default  # noqa: PLW0603 (one socket per process, like libsystemd's)
    want = os.environ.get("NOTIFY_SOCKET")
    if _default is None or _default.socket_path != want:
        if _default is not None:
            _default.close()
        _default = Notifier(want)
    return _default


def notify(*assignments: str) -> bool:
    """Send ``KEY=value`` lines to ``$NOTIFY_SOCKET`` (:meth:`Notifier.notify`)."""
    return _notifier().notify(*assignments)


def ready(status_text: str | None = None) -> bool:
    """READY=1 (:meth:`Notifier.ready`)."""
    return _notifier().ready(status_text)


def watchdog() -> bool:
    """WATCHDOG=1 (:meth:`Notifier.watchdog`)."""
    return _notifier().watchdog()


def status(text: str) -> bool:
    """STATUS=text (:meth:`Notifier.status`)."""
    return _notifier().status(text)


def stopping() -> bool:
    """STOPPING=1 (:meth:`Notifier.stopping`)."""
    return _notifier().stopping()
