"""Structured logs on the stdlib :mod:`logging` module: JSON lines or logfmt to stderr, which
journald takes under systemd (docs/recorder.md, "Logs").

The rule: **one line per state change, never one per sample.** The service logs a motor's
state when it changes (``ok -> warning``), an event when the Pipeline reports one, an action
and every command attempt and acknowledgement, start, stop, connections lost and regained, and
errors once per episode (the recorder's full disk, say). Per-sample values belong in the flight
recorder, never in the log: a 100 Hz stream of log lines would bury the one line that matters
and wear the SD card. :class:`StateLog` enforces it for the Pipeline's output, and bounds a
flapping motor to :data:`MAX_CHANGES_PER_S` lines a second (the suppressed changes are counted
in the next line; a fault and vehicle events are never suppressed).

Every line has ``ts`` (UTC wall time, ISO 8601 with milliseconds), ``level``, ``logger``,
``msg`` and the fields the caller gave. Under systemd (``$JOURNAL_STREAM`` names our stderr)
each line starts with the ``<N>`` syslog priority prefix that journald strips and turns into
the entry's priority, so ``journalctl -p warning`` works.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final, Literal, TextIO

from companion.detect.assessment import Assessment, Event
from companion.errors import ConfigError
from companion.kinds import ALARM_STATES
from companion.util.ratelimit import Burst

LogFormat = Literal["json", "logfmt"]
FORMATS: Final = ("json", "logfmt")
LEVELS: Final = ("debug", "info", "warning", "error", "critical")
#: A motor's state changes logged per second at most (a fault is always logged).
MAX_CHANGES_PER_S: Final = 5.0
#: The attribute of a LogRecord that carries the structured fields.
FIELDS_ATTR: Final = "fields"
_STANDARD: Final = ("ts", "level", "logger", "msg")
_SYSLOG_PRIORITY: Final = {
    logging.CRITICAL: 2,
    logging.ERROR: 3,
    logging.WARNING: 4,
    logging.INFO: 6,
    logging.DEBUG: 7,
}
_HANDLER_NAME: Final = "companion-structured"

Field = str | float | int | bool | None


def _value(v: object) -> Field:
    if v is None or isinstance(v, str | bool | int):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else repr(v)  # JSON has no NaN: "nan", "inf"
    return str(v)


class _Base(logging.Formatter):
    def __init__(self, *, priority_prefix: bool = False) -> None:
        super().__init__()
        self.priority_prefix = priority_prefix

    def items(self, record: logging.LogRecord) -> dict[str, Field]:
        ts = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
        out: dict[str, Field] = {
            "ts": f"{ts}.{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        fields = getattr(record, FIELDS_ATTR, None)
        if isinstance(fields, Mapping):
            for key, v in fields.items():
                # a field never overwrites the standard keys
                out[f"field_{key}" if key in _STANDARD else str(key)] = _value(v)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return out

    def prefix(self, record: logging.LogRecord) -> str:
        if not self.priority_prefix:
            return ""
        level = max((lv for lv in _SYSLOG_PRIORITY if lv <= record.levelno), default=10)
        return f"<{_SYSLOG_PRIORITY.get(level, 7)}>"


class JsonFormatter(_Base):
    """One JSON object per line (non-finite floats as the strings ``"nan"``, ``"inf"``)."""

    def format(self, record: logging.LogRecord) -> str:
        return self.prefix(record) + json.dumps(
            self.items(record), ensure_ascii=False, separators=(",", ":")
        )


class LogfmtFormatter(_Base):
    """``key=value`` pairs; values with spaces, quotes or ``=`` quoted, newlines escaped."""

    def format(self, record: logging.LogRecord) -> str:
        return self.prefix(record) + " ".join(
            f"{key}={_logfmt(v)}" for key, v in self.items(record).items()
        )


def _logfmt(v: Field) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    text = str(v)
    if text and not any(c in text for c in ' ="\\\n\r\t'):
        return text
    return json.dumps(text, ensure_ascii=False)  # quoted, with \" \\ \n escapes


def _journal_stream(stream: TextIO) -> bool:
    """Whether ``stream`` is the journal stream systemd named in ``$JOURNAL_STREAM``."""
    want = os.environ.get("JOURNAL_STREAM", "")
    try:
        st = os.fstat(stream.fileno())
    except (OSError, ValueError, AttributeError):  # a StringIO in tests, a closed stream
        return False
    return want == f"{st.st_dev}:{st.st_ino}"


def setup_logging(
    level: str | int = "info",
    fmt: LogFormat = "json",
    *,
    stream: TextIO | None = None,
    priority_prefix: bool | None = None,
) -> logging.Handler:
    """Send every log record (the root logger's) to ``stream`` as structured lines.

    Calling it again replaces the handler it installed before (idempotent).

    Args:
        level: ``debug``, ``info``, ``warning``, ``error``, ``critical`` or a logging level.
        fmt: ``json`` (JSON lines) or ``logfmt``.
        stream: where the lines go (default: ``sys.stderr``, which journald takes).
        priority_prefix: start lines with ``<N>`` for journald; default: when
            ``$JOURNAL_STREAM`` names the stream.

    Returns:
        The handler installed.

    Raises:
        ConfigError: an unknown level or format.
    """
    if isinstance(level, str):
        if level.lower() not in LEVELS:
            raise ConfigError(f"log level {level!r}: one of {', '.join(LEVELS)}")
        levelno = getattr(logging, level.upper())
    else:
        levelno = int(level)
    if fmt not in FORMATS:
        raise ConfigError(f"log format {fmt!r}: one of {', '.join(FORMATS)}")
    out = sys.stderr if stream is None else stream
    prefix = _journal_stream(out) if priority_prefix is None else priority_prefix
    handler = logging.StreamHandler(out)
    handler.set_name(_HANDLER_NAME)
    formatter = JsonFormatter if fmt == "json" else LogfmtFormatter
    handler.setFormatter(formatter(priority_prefix=prefix))
    root = logging.getLogger()
    for old in [h for h in root.handlers if h.get_name() == _HANDLER_NAME]:
        root.removeHandler(old)
        old.close()
    root.addHandler(handler)
    root.setLevel(levelno)
    return handler


def log_fields(logger: logging.Logger, level: int, msg: str, /, **fields: Any) -> None:
    """Log ``msg`` with structured ``fields`` (they become keys of the line)."""
    if logger.isEnabledFor(level):
        logger.log(level, msg, extra={FIELDS_ATTR: fields})


_EVENT_LEVEL: Final = {
    "fault": logging.ERROR,
    "common_cause": logging.ERROR,
    "ok": logging.INFO,
    "starting": logging.INFO,
}


def event_level(kind: str) -> int:
    """The log level of an event or a state entered: ``fault`` and ``common_cause`` error,
    ``ok`` and ``starting`` info, every other alarm or health event warning."""
    return _EVENT_LEVEL.get(kind, logging.WARNING)


def event_fields(e: Event) -> dict[str, Field]:
    """The fields of an event's log line (empty ones left out)."""
    out: dict[str, Field] = {"t": e.t, "motor": e.motor, "kind": e.kind}
    if e.signal:
        out["signal"] = e.signal
    if not math.isnan(e.value):
        out["value"] = e.value
    if not math.isnan(e.threshold):
        out["threshold"] = e.threshold
    if e.reason:
        out["reason"] = e.reason
    if e.motors:
        out["motors"] = ",".join(map(str, e.motors))
    if e.signals:
        out["signals"] = ",".join(e.signals)
    return out


def log_event(logger: logging.Logger, e: Event, /, **fields: Any) -> None:
    """One line for a Pipeline event (its :meth:`~companion.detect.stream.Event.describe` text)."""
    log_fields(
        logger, event_level(e.kind), e.describe(), event="event", **event_fields(e), **fields
    )


def log_state_change(
    logger: logging.Logger, t: float, motor: int, old: str, new: str, /, **fields: Any
) -> None:
    """One line for a motor's state change."""
    log_fields(
        logger,
        event_level(new),
        f"motor {motor}: {old} -> {new}",
        event="state",
        t=t,
        motor=motor,
        old=old,
        new=new,
        **fields,
    )


def log_action(logger: logging.Logger, kind: str, t: float, msg: str, /, **fields: Any) -> None:
    """One line for something the service did or tried: an action, a command attempt, its
    acknowledgement (error level: these are the lines an investigation starts from)."""
    log_fields(logger, logging.ERROR, msg, event="action", action=kind, t=t, **fields)


@dataclass
class _Motor:
    state: str = "starting"
    burst: Burst = field(default_factory=Burst)


@dataclass
class StateLog:
    """Turns the Pipeline's per-sample output into the log's few lines: call
    :meth:`assessment` with every Assessment; it logs each event and each change of a motor's
    state, once.

    Args:
        logger: where the lines go.
        max_per_s: a motor's state-change lines per second of sample time at most; beyond it
            changes are counted, and the count goes into that motor's next line as
            ``suppressed``. Faults and vehicle events are never suppressed.

    Attributes:
        lines: lines logged. suppressed: state changes not logged (flapping).
    """

    logger: logging.Logger
    max_per_s: float = MAX_CHANGES_PER_S
    lines: int = 0
    suppressed: int = 0
    _motors: dict[int, _Motor] = field(default_factory=dict)

    def _motor(self, i: int) -> _Motor:
        m = self._motors.get(i)
        if m is None:
            m = self._motors[i] = _Motor(burst=Burst(limit=self.max_per_s))
        return m

    def assessment(self, a: Assessment) -> None:
        """Log what changed with this assessment: its events (a motor entering an alarm state
        is its state-change line) and a change of this motor's state."""
        for e in a.events:
            if e.motor >= 0 and e.kind in ALARM_STATES:
                self._change(e.t, e.motor, e.kind, e)
            else:  # a vehicle or health event: always logged
                log_event(self.logger, e)
                self.lines += 1
        if a.state != self._motor(a.motor).state:
            self._change(a.t, a.motor, a.state, None)

    def _change(self, t: float, motor: int, new: str, e: Event | None) -> None:
        m = self._motor(motor)
        old, m.state = m.state, new
        if old == new:
            return
        if not m.burst.allow(t, force=new == "fault"):
            self.suppressed += 1
            return
        extra: dict[str, Field] = {}
        held = m.burst.take_held()
        if held:
            extra["suppressed"] = held
        if e is not None:
            extra.update(
                {k: v for k, v in event_fields(e).items() if k not in ("t", "motor", "kind")}
            )
            extra["detail"] = e.describe()
        log_state_change(self.logger, t, motor, old, new, **extra)
        self.lines += 1
