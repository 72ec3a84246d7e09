"""The response latch: the action the stage has decided, as the shell keeps it on disk
(:mod:`companion.core.latch_store`) so that a restarted service never sends it again.

Its own module because two floors read it: the response stage makes and updates it, the core's
latch store writes and reads it, and neither needs the other's code for that.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields
from typing import Any, Final

from companion.errors import ConfigError
from companion.kinds import ACTION_KINDS, RESULTS

LATCH_VERSION: Final = 1


@dataclass(frozen=True)
class Latch:
    """The action the stage has decided, persisted by the shell so that a restarted service
    never sends it again.

    Attributes:
        t: s, when decided (the monotonic clock of that run). kind: the action latched.
        reason: its reason. acknowledged: the vehicle accepted the active kind.
        motors, trigger: what it was about. attempts: commands sent of the active kind.
        fallback: the fallback kind once sent ("" before). result: the last result reported.
        gave_up: denied or unacknowledged with nothing left to try.
        dry_run: decided in a dry run (nothing was sent).
    """

    t: float
    kind: str
    reason: str
    acknowledged: bool = False
    motors: tuple[int, ...] = ()
    trigger: str = "fault"
    attempts: int = 1
    fallback: str = ""
    result: str = ""
    gave_up: bool = False
    dry_run: bool = False

    def __post_init__(self) -> None:
        problems = []
        if isinstance(self.t, bool) or not (
            isinstance(self.t, float | int) and math.isfinite(self.t)
        ):
            problems.append(f"t must be a finite number, got {self.t!r}")
        if self.kind not in ACTION_KINDS:
            problems.append(f"kind must be one of {', '.join(ACTION_KINDS)}, got {self.kind!r}")
        if self.fallback not in ("", *ACTION_KINDS):
            problems.append(f"fallback must be empty or an action, got {self.fallback!r}")
        if self.result not in ("", *RESULTS):
            problems.append(f"result must be empty or one of {', '.join(RESULTS)}")
        if not (isinstance(self.attempts, int) and self.attempts >= 1):
            problems.append(f"attempts must be an integer >= 1, got {self.attempts!r}")
        if not all(isinstance(m, int) and not isinstance(m, bool) for m in self.motors):
            problems.append(f"motors must be integers, got {self.motors!r}")
        for name in ("reason", "trigger"):
            if not isinstance(getattr(self, name), str):
                problems.append(f"{name} must be a string")
        for name in ("acknowledged", "gave_up", "dry_run"):
            if not isinstance(getattr(self, name), bool):
                problems.append(f"{name} must be true or false")
        if problems:
            raise ConfigError(f"response latch: {'; '.join(problems)}")

    @property
    def active_kind(self) -> str:
        """The kind the latch now stands for (the fallback once sent)."""
        return self.fallback or self.kind

    def describe(self) -> str:
        state = "acknowledged" if self.acknowledged else "gave up" if self.gave_up else "sent"
        if self.dry_run:
            state = "dry run"
        return f"{self.active_kind} at {self.t:.2f} s ({state}): {self.reason}"

    def to_json(self) -> str:
        d: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self)}
        d["motors"] = list(self.motors)
        d["version"] = LATCH_VERSION
        return json.dumps(d, sort_keys=True) + "\n"

    @classmethod
    def from_json(cls, text: str) -> Latch:
        """The latch ``to_json`` wrote.

        Raises:
            ConfigError: not JSON, not an object, another version, a missing or unknown key,
                or a value of the wrong type (the message says which).
        """
        try:
            d = json.loads(text)
        except (json.JSONDecodeError, UnicodeDecodeError, TypeError) as exc:
            raise ConfigError(f"response latch: not JSON ({exc})") from exc
        if not isinstance(d, dict):
            raise ConfigError("response latch: not a JSON object")
        if d.pop("version", None) != LATCH_VERSION:
            raise ConfigError(f"response latch: version must be {LATCH_VERSION}")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"response latch: unknown keys {', '.join(unknown)}")
        missing = sorted(n for n in ("t", "kind", "reason") if n not in d)
        if missing:
            raise ConfigError(f"response latch: missing keys {', '.join(missing)}")
        if not isinstance(d.get("motors", []), list):
            raise ConfigError("response latch: motors must be a list")
        d["motors"] = tuple(d.get("motors", ()))
        return cls(**d)


ADVISORY_VERSION: Final = 1
ADVISORY_KEEP: Final = 16
"""The newest withheld faults an advisory record keeps (older ones are in the recordings)."""


@dataclass(frozen=True)
class AdvisoryFault:
    """A confirmed motor fault the response stage withheld because the policy is
    ``advisory``: what an operator must still hear about after the service restarts, since a
    fresh detector starts every motor at ``starting`` (issue 27, finding 6).

    It is a report, never a gate: it makes no run act and blocks no run from acting
    (docs/response.md, "The advisory record").

    Attributes:
        t: s, when withheld (the monotonic clock of that run). motors: the motors.
        reason: the judgement's line (which motor, which signal, which rule).
        time_utc: the wall clock when it was saved (the shell's, ISO 8601; "" unknown): ``t``
            means nothing to another run.
    """

    t: float
    motors: tuple[int, ...]
    reason: str
    time_utc: str = ""

    def __post_init__(self) -> None:
        if isinstance(self.t, bool) or not (
            isinstance(self.t, float | int) and math.isfinite(self.t)
        ):
            raise ConfigError(f"advisory record: t must be a finite number, got {self.t!r}")
        if not all(isinstance(m, int) and not isinstance(m, bool) for m in self.motors):
            raise ConfigError(f"advisory record: motors must be integers, got {self.motors!r}")
        if not (isinstance(self.reason, str) and isinstance(self.time_utc, str)):
            raise ConfigError("advisory record: reason and time_utc must be strings")

    def describe(self) -> str:
        when = self.time_utc or f"t={self.t:.2f} s"
        return f"{when}: {self.reason}"


def advisory_to_json(faults: tuple[AdvisoryFault, ...]) -> str:
    """The advisory record file's text: the newest :data:`ADVISORY_KEEP` faults."""
    kept = faults[-ADVISORY_KEEP:]
    items = [
        {"t": f.t, "motors": list(f.motors), "reason": f.reason, "time_utc": f.time_utc}
        for f in kept
    ]
    return json.dumps({"version": ADVISORY_VERSION, "faults": items}, sort_keys=True) + "\n"


def advisory_from_json(text: str) -> tuple[AdvisoryFault, ...]:
    """The faults :func:`advisory_to_json` wrote.

    Raises:
        ConfigError: not JSON, another version, or a fault that is not one (which).
    """
    try:
        d = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError) as exc:
        raise ConfigError(f"advisory record: not JSON ({exc})") from exc
    if not isinstance(d, dict) or d.get("version") != ADVISORY_VERSION:
        raise ConfigError(f"advisory record: an object of version {ADVISORY_VERSION} expected")
    items = d.get("faults")
    if not isinstance(items, list):
        raise ConfigError("advisory record: faults must be a list")
    out = []
    for item in items:
        if not isinstance(item, dict) or set(item) != {"t", "motors", "reason", "time_utc"}:
            raise ConfigError("advisory record: each fault has t, motors, reason, time_utc")
        if not isinstance(item["motors"], list):
            raise ConfigError("advisory record: motors must be a list")
        out.append(
            AdvisoryFault(item["t"], tuple(item["motors"]), item["reason"], item["time_utc"])
        )
    return tuple(out)
