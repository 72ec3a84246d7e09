"""Live-shaped streams for the engine's parity check (:mod:`companion.analysis.parity`): one
short simulated flight (:data:`BASE`) fed as the service feeds it (ESC readings, set-points,
ticks) and then as live streams fail: set-points on another clock, readings overtaken by
set-points, late set-points, set-points that stop, a clock stepping back, a silent motor,
conflicting sources, a node change, jumping error counters, NaN, infinite, negative and
impossible values, slow motors, a common cause and envelope excursions. Each is a
:class:`~companion.analysis.parity_inputs.Flight` of class ``live`` (:data:`LIVE`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Final

import numpy as np

from companion.analysis.parity_inputs import (
    TICK_S,
    Command,
    Flight,
    Input,
    Reading,
    Tick,
    stamp,
)
from companion.analysis.scenarios import Scenario, simulate_batch
from companion.kinds import CONFLICTING_SOURCES, NODE_CHANGED
from companion.telemetry import EscReading, Setpoint

BASE: Final = Scenario("random", "healthy", 9_100_000, 16.0)
"""The flight every live stream starts from: 16 s of random set-points on the X500, healthy
(a seed outside every suite); the detector is deciding from about 2 s."""
NODE0: Final = 20
"""The ESC nodes' ids: motor i reports from NODE0 + i."""


@dataclass(frozen=True, slots=True)
class Row:
    """One reading of the base flight and the set-point of its time."""

    t: float
    motor: int
    u: float
    rpm: float
    v: float
    a: float
    temp: float
    ec: int


def base_rows(scenario: Scenario = BASE) -> list[Row]:
    """The scenario's readings in time order (ties by motor)."""
    runs = simulate_batch([scenario], seed=scenario.seed)
    rows = []
    for r in runs:
        a = r.arrays
        ec = a.error_count if a.error_count is not None else np.zeros(len(a.t), np.int64)
        for t, u, x, e in zip(
            a.t.tolist(), a.throttle.tolist(), a.measured.tolist(), ec.tolist(), strict=True
        ):
            rpm, v, amps, temp = x
            rows.append(Row(t, r.motor, u, rpm, v, amps, temp, e))
    rows.sort(key=lambda r: (r.t, r.motor))
    return rows


def reading(r: Row, **changes: Any) -> Reading:
    """The row's ESC reading (fields of EscReading changed as asked)."""
    esc = EscReading(r.t, r.motor, r.rpm, r.v, r.a, r.temp, r.ec, 0, r.t, r.motor, NODE0 + r.motor)
    return Reading(replace(esc, **changes) if changes else esc)


def command(r: Row, *, t: float | None = None, u: float | None = None, esc: bool = True) -> Command:
    """The row's set-point (stamped ``t``, throttle ``u`` if given); ``esc``: on the ESCs'
    clock (RawCommand: the timeouts judged at it), else another's (MAVLink)."""
    t = r.t if t is None else t
    return Command(Setpoint(t, r.motor, r.u if u is None else u, t), esc)


Emit = Callable[[Row], list[Input]]


def stream(rows: Sequence[Row], emit: Emit) -> tuple[Input, ...]:
    """Each row's inputs (``emit``), and a tick at the newest stamp every :data:`TICK_S` of
    the rows' time, as the service's tick judges the bus's clock."""
    out: list[Input] = []
    next_tick = -math.inf
    for r in rows:
        xs = emit(r)
        out += xs
        if r.t >= next_tick and xs:
            out.append(Tick(stamp(xs[-1])))
            next_tick = r.t + TICK_S
    return tuple(out)


def _plain(r: Row) -> list[Input]:
    return [command(r), reading(r)]


def _between(r: Row, lo: float, hi: float, motor: int | None = None) -> bool:
    return lo <= r.t < hi and (motor is None or r.motor == motor)


def overtaken(rows: Sequence[Row]) -> tuple[Input, ...]:
    """Each motor's set-points handed over two periods ahead of its readings (a busy loop:
    the reading pairs with a set-point kept from before the newest)."""
    by_motor: dict[int, list[Row]] = {}
    for r in rows:
        by_motor.setdefault(r.motor, []).append(r)
    index = {id(r): k for mine in by_motor.values() for k, r in enumerate(mine)}

    def emit(r: Row) -> list[Input]:
        mine, k = by_motor[r.motor], index[id(r)]
        ahead = [command(x) for x in mine[k + 2 : k + 3]]
        first = [command(x) for x in mine[:2]] if k == 0 else []
        return [*first, *ahead, reading(r)]

    return stream(rows, emit)


def clock_step(rows: Sequence[Row]) -> tuple[Input, ...]:
    """The stamps step back 2 s at 8 s (beyond ``clock_step_s``: re-anchored) and 0.1 s more
    at 12 s (within it: late frames)."""

    def emit(r: Row) -> list[Input]:
        shift = 2.1 if r.t >= 12.0 else 2.0 if r.t >= 8.0 else 0.0
        s = replace(r, t=r.t - shift)
        return [command(s), reading(s)]

    return stream(rows, emit)


def conflicting(rows: Sequence[Row]) -> tuple[Input, ...]:
    """Motor 1's ESC index claimed by a second node for 1 s from 6 s: both nodes' readings
    flagged ``conflicting_sources``, the other's 1 ms later and 30 % faster."""

    def emit(r: Row) -> list[Input]:
        if not _between(r, 6.0, 7.0, 1):
            return _plain(r)
        other = reading(
            replace(r, t=r.t + 0.001, rpm=r.rpm * 1.3), node=99, source_check=CONFLICTING_SOURCES
        )
        return [command(r), reading(r, source_check=CONFLICTING_SOURCES), other]

    return stream(rows, emit)


def node_changed(rows: Sequence[Row]) -> tuple[Input, ...]:
    """Motor 0's ESC reports from node 40 from 9 s (an ESC rebooted onto a new node id)."""
    seen = [False]

    def emit(r: Row) -> list[Input]:
        if r.motor != 0 or r.t < 9.0:
            return _plain(r)
        check = "" if seen[0] else NODE_CHANGED
        seen[0] = True
        return [command(r), reading(r, node=40, source_check=check)]

    return stream(rows, emit)


def error_counts(rows: Sequence[Row]) -> tuple[Input, ...]:
    """Motor 3's error counter jumps by 10 at 6 s; motor 2's wraps at 2^32 at 9 s
    (4294967290, then counting from 0) and reads -5 from 12 s."""

    def ec(r: Row) -> int:
        if r.motor == 3 and r.t >= 6.0:
            return r.ec + 10
        if r.motor == 2 and r.t >= 12.0:
            return -5
        if r.motor == 2 and 9.0 <= r.t < 9.05:
            return 2**32 - 6
        return r.ec

    return stream(rows, lambda r: [command(r), reading(r, error_count=ec(r))])


def bad_values(rows: Sequence[Row]) -> tuple[Input, ...]:
    """Motor 1's readings with NaN rpm at 5 s, an infinite voltage at 6 s, negative rpm at
    7 s, 500 degC at 8 s, -1000 A at 9 s, a NaN stamp at 11 s; its set-points NaN at 10 s and
    1.5 at 12 s; motor 2's rpm infinite at 13 s and its stamp infinite at 14 s."""
    changes: tuple[tuple[float, float, int, dict[str, float]], ...] = (
        (5.0, 5.03, 1, {"rpm": math.nan}),
        (6.0, 6.02, 1, {"voltage": math.inf}),
        (7.0, 7.05, 1, {"rpm": -500.0}),
        (8.0, 8.03, 1, {"temperature": 500.0}),
        (9.0, 9.02, 1, {"current": -1000.0}),
        (11.0, 11.01, 1, {"t": math.nan}),
        (13.0, 13.02, 2, {"rpm": math.inf}),
        (14.0, 14.01, 2, {"t": math.inf}),
    )

    def emit(r: Row) -> list[Input]:
        u = math.nan if _between(r, 10.0, 10.03, 1) else 1.5 if _between(r, 12, 12.03, 1) else None
        fields: dict[str, float] = {}
        for lo, hi, m, what in changes:
            if _between(r, lo, hi, m):
                fields.update(what)
        return [command(r, u=u), reading(r, **fields)]

    return stream(rows, emit)


def common_cause(rows: Sequence[Row]) -> tuple[Input, ...]:
    """Motors 0, 1 and 2 stop together at 8 s (200 rpm while commanded to turn): three
    stalls confirmed within the window, one common cause."""

    def emit(r: Row) -> list[Input]:
        stopped = r.motor < 3 and r.t >= 8.0
        return _plain(replace(r, rpm=200.0) if stopped else r)

    return stream(rows, emit)


def envelope(rows: Sequence[Row]) -> tuple[Input, ...]:
    """Motor 2 commanded to 0.95 (beyond the envelope) for 1 s from 6 s while the others are
    inside (an envelope asymmetry); every motor at 25 V (valid, outside the envelope) for
    0.5 s from 10 s."""

    def emit(r: Row) -> list[Input]:
        u = 0.95 if _between(r, 6.0, 7.0, 2) else None
        s = replace(r, v=25.0) if _between(r, 10.0, 10.5) else r
        return [command(s, u=u), reading(s)]

    return stream(rows, emit)


def _late(r: Row) -> list[Input]:
    if round(r.t * 100) % 7:
        return _plain(r)
    return [command(r), command(r, t=r.t - 0.02, u=min(1.0, r.u + 0.1)), reading(r)]


def _slow(rows: Sequence[Row]) -> list[Row]:
    """Motor 3 at 25 Hz (every 4th reading), motor 2 at 50 Hz (every 2nd)."""
    count = [0] * 4
    out = []
    for r in rows:
        k = count[r.motor]
        count[r.motor] += 1
        if (r.motor == 3 and k % 4) or (r.motor == 2 and k % 2):
            continue
        out.append(r)
    return out


def _streams(rows: Sequence[Row]) -> dict[str, Callable[[], tuple[Input, ...]]]:
    def elsewhere(r: Row) -> list[Input]:  # MAVLink's, stamped on arrival 2 ms before
        return [command(r, t=r.t - 0.002, esc=False), reading(r)]

    def stopping(r: Row) -> list[Input]:  # motor 0's set-points stop for 5 s from 5 s
        return [reading(r)] if _between(r, 5.0, 10.0, 0) else _plain(r)

    def silent(r: Row) -> list[Input]:  # motor 2 silent for 1.5 s from 7 s
        return [command(r)] if _between(r, 7.0, 8.5, 2) else _plain(r)

    return {
        "esc_clock": lambda: stream(rows, _plain),
        "elsewhere": lambda: stream(rows, elsewhere),
        "overtaken": lambda: overtaken(rows),
        "late_setpoints": lambda: stream(rows, _late),
        "setpoints_stop": lambda: stream(rows, stopping),
        "clock_step": lambda: clock_step(rows),
        "silent_motor": lambda: stream(rows, silent),
        "conflicting_sources": lambda: conflicting(rows),
        "node_changed": lambda: node_changed(rows),
        "error_counts": lambda: error_counts(rows),
        "bad_values": lambda: bad_values(rows),
        "slow_motors": lambda: stream(_slow(rows), _plain),
        "common_cause": lambda: common_cause(rows),
        "envelope": lambda: envelope(rows),
    }


LIVE: Final = (
    "esc_clock",
    "elsewhere",
    "overtaken",
    "late_setpoints",
    "setpoints_stop",
    "clock_step",
    "silent_motor",
    "conflicting_sources",
    "node_changed",
    "error_counts",
    "bad_values",
    "slow_motors",
    "common_cause",
    "envelope",
)
"""The live streams, by name."""


def live_flights(names: Sequence[str] = LIVE, rows: Sequence[Row] | None = None) -> list[Flight]:
    """The live streams named (of :data:`LIVE`) over ``rows`` (default: the base flight's)."""
    rows = base_rows() if rows is None else rows
    makers = _streams(rows)
    unknown = [n for n in names if n not in makers]
    if unknown:
        raise ValueError(f"unknown live streams {unknown}; known: {', '.join(LIVE)}")
    return [Flight(f"live_{n}", "live", 4, makers[n]()) for n in names]
