"""A real mosquitto for the tests: a generated config on a free loopback port, started, stopped,
killed and restarted on the same port (tests/test_mqtt.py).

CI installs mosquitto and openssl (.ci/run); on a developer's machine without them the tests
skip (conftest.require_tool). Only 127.0.0.1 is ever used.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import require_tool

MOSQUITTO = Path("/usr/sbin/mosquitto")
READY_TIMEOUT_S = 10.0


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def accepts(port: int) -> bool:
    """True when something accepts a TCP connection on 127.0.0.1:port."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


@dataclass(frozen=True, slots=True)
class TlsFiles:
    """A test CA, a server certificate for 127.0.0.1 signed by it, a client pair, and a second
    CA that signed nothing of ours (to show verification is real)."""

    ca: Path
    server_cert: Path
    server_key: Path
    client_cert: Path
    client_key: Path
    other_ca: Path


def make_tls(directory: Path) -> TlsFiles:
    """Generate the certificates with ``openssl`` (short-lived, RSA 2048)."""
    require_tool(shutil.which("openssl") is not None, "openssl", "apt-get install openssl")
    d = directory
    d.mkdir(parents=True, exist_ok=True)

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=60)

    for name in ("ca", "other-ca"):
        run(
            "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2",
            "-keyout", f"{name}.key", "-out", f"{name}.crt", "-subj", f"/CN=companion test {name}",
        )  # fmt: skip
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    for name, subject in (("server", "/CN=127.0.0.1"), ("client", "/CN=companion-client")):
        run(
            "req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key",
            "-out", f"{name}.csr", "-subj", subject,
        )  # fmt: skip
        extra = ["-extfile", "san.ext"] if name == "server" else []
        run(
            "x509", "-req", "-in", f"{name}.csr", "-CA", "ca.crt", "-CAkey", "ca.key",
            "-CAcreateserial", "-days", "2", "-out", f"{name}.crt", *extra,
        )  # fmt: skip
    return TlsFiles(
        d / "ca.crt", d / "server.crt", d / "server.key", d / "client.crt", d / "client.key",
        d / "other-ca.crt",
    )  # fmt: skip


class Mosquitto:
    """One broker process on 127.0.0.1:``port`` with a config written into ``directory``.

    Args:
        directory: holds mosquitto.conf, the log, the password file and the persistence db.
        users: name -> password; when given, anonymous clients are refused.
        tls: serve TLS with these files (``require_client_cert`` asks for a client pair).
        persistence: keep sessions, queued QoS 1 messages and retained messages in a db that
            is saved after every change, so they survive ``kill`` (SIGKILL) and ``start``.
    """

    def __init__(
        self,
        directory: Path,
        *,
        users: dict[str, str] | None = None,
        tls: TlsFiles | None = None,
        require_client_cert: bool = False,
        persistence: bool = False,
    ) -> None:
        require_tool(MOSQUITTO.exists(), "mosquitto", "apt-get install mosquitto")
        self.directory = directory
        directory.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.log = directory / "mosquitto.log"
        self.conf = directory / "mosquitto.conf"
        lines = [
            f"listener {self.port} 127.0.0.1",
            # started as root here, mosquitto would switch to the 'mosquitto' user and then be
            # unable to read the test's files
            *(["user root"] if os.geteuid() == 0 else []),
            f"log_dest file {self.log}",
            "log_type all",
            "connection_messages true",
        ]
        if users:
            pw = directory / "passwords"
            pw.write_text("")
            for name, password in users.items():
                subprocess.run(
                    ["mosquitto_passwd", "-b", str(pw), name, password],
                    check=True,
                    capture_output=True,
                    timeout=30,
                )
            lines += ["allow_anonymous false", f"password_file {pw}"]
        else:
            lines += ["allow_anonymous true"]
        if tls is not None:
            lines += [
                f"cafile {tls.ca}",
                f"certfile {tls.server_cert}",
                f"keyfile {tls.server_key}",
                f"require_certificate {'true' if require_client_cert else 'false'}",
            ]
        if persistence:
            lines += [
                "persistence true",
                f"persistence_location {directory}/",
                "autosave_on_changes true",
                "autosave_interval 1",
            ]
        self.conf.write_text("\n".join(lines) + "\n")
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"mqtt://127.0.0.1:{self.port}"

    def start(self) -> None:
        """Start the broker and wait until it accepts connections (bounded)."""
        assert self.proc is None or self.proc.poll() is not None, "already running"
        self.proc = subprocess.Popen(
            [str(MOSQUITTO), "-c", str(self.conf)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not accepts(self.port):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.kill()
                log = self.log.read_text() if self.log.exists() else "(no log)"
                raise RuntimeError(f"mosquitto on port {self.port} did not start:\n{log}")
            time.sleep(0.01)

    def kill(self) -> None:
        """SIGKILL: no goodbye to any client, nothing saved beyond the autosaves."""
        self._signal(signal.SIGKILL)

    def stop(self) -> None:
        """SIGTERM: a clean stop."""
        self._signal(signal.SIGTERM)

    def restart(self) -> None:
        self.kill()
        self.start()

    def _signal(self, sig: signal.Signals) -> None:
        proc = self.proc
        if proc is None or proc.poll() is not None:
            return
        proc.send_signal(sig)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)

    def log_text(self) -> str:
        return self.log.read_text() if self.log.exists() else ""

    def wait_log(self, needle: str, timeout_s: float = 5.0) -> bool:
        """True once ``needle`` appears in the broker's log (bounded wait)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if needle in self.log_text():
                return True
            time.sleep(0.02)
        return False


MosquittoFactory = Callable[..., Mosquitto]


@pytest.fixture(name="mosquitto_factory")
def fixture_mosquitto_factory(tmp_path: Path) -> Iterator[MosquittoFactory]:
    """Make and start brokers (keyword arguments of :class:`Mosquitto`); all are killed at the
    end of the test."""
    made: list[Mosquitto] = []

    def make(**kw: object) -> Mosquitto:
        broker = Mosquitto(tmp_path / f"broker{len(made)}", **kw)  # type: ignore[arg-type]
        made.append(broker)
        broker.start()
        return broker

    yield make
    for broker in made:
        broker.kill()


@pytest.fixture(name="mosquitto")
def fixture_mosquitto(mosquitto_factory: MosquittoFactory) -> Mosquitto:
    """A plain anonymous broker on a free loopback port."""
    return mosquitto_factory()
