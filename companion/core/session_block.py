"""A stretch of inputs through a :class:`~companion.core.session.Session` at once: the engine
decides the whole block in one call (:meth:`companion.detect.stream.Pipeline.run`) and the
session's bookkeeping is done on arrays, with exactly the outcome of calling
:meth:`Session.reading`, :meth:`Session.sample` and :meth:`Session.setpoint` one input at a
time (the tests hold the two together).

A block holds ESC readings, paired samples and set-points, in order, with no tick and no
vehicle state among them: the driver (replay; the live path next) cuts its records at those.
Where something must see each assessment as it happens (a response stage, the publisher's
interval peaks, an observer without :meth:`BlockObserver.block`) the block's assessments are
made and handed over one by one, in order, after the engine has decided them all (nothing the
engine decides depends on what they do). A recorder must see each input before its
assessment, so a session with one takes its inputs one at a time.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from companion.detect.engine import DECIDING, READING, SAMPLE, SETPOINT, SETPOINT_ELSEWHERE
from companion.detect.rules import command_lost, spinning
from companion.detect.stream import RunResult
from companion.errors import InputError
from companion.respond.stage import Action

if TYPE_CHECKING:
    from companion.core.session import Session


class BlockObserver(Protocol):
    """An observer that takes a block's readings as arrays (replay's report)."""

    def block(self, inputs: NDArray[np.void], result: RunResult) -> None: ...


def take_block(session: Session, inputs: NDArray[np.void], source: str) -> list[Action]:
    """``inputs`` (``INPUT_DTYPE``: readings, samples and set-points of ``source``) through
    ``session``; the commands to carry out (module docstring)."""
    if session.recorder is not None:
        raise InputError("a session with a recorder takes its inputs one at a time")
    kind = inputs["kind"]
    t = inputs["t"]
    is_read = (kind == READING) | (kind == SAMPLE)
    is_sp = (kind == SETPOINT) | (kind == SETPOINT_ELSEWHERE)
    if not np.all(is_read | is_sp):
        raise InputError("a block holds readings, samples and set-points only")
    if not len(inputs):
        return []
    # _seen, _bus, _esc: the newest stamps (NaN never counts: `t > newest` is false)
    if session.t_start is None:
        session.t_start = float(t[0])
    raw = source == "raw_command"
    _stamps(session, t, is_read, is_read | is_sp if raw else is_read)
    session.stats.readings += int(np.count_nonzero(is_read))
    n_sp = int(np.count_nonzero(is_sp))
    if n_sp and session.source is None and raw:
        session._choose("raw_command", float(t[np.argmax(is_sp)]), "an esc.RawCommand arrived")
    take = is_read.copy()
    if n_sp:
        if source == session.source:
            session.stats.setpoints += n_sp
            take |= is_sp
        else:
            session.stats.ignored_setpoints += n_sp
    pipeline = session.pipeline
    motor = inputs["motor"]
    bad = take & ~((motor >= 0) & (motor < session.n_motors))
    if bad.any():
        n_bad = int(np.count_nonzero(bad))
        session.stats.rejected += n_bad
        pipeline.rejected += n_bad
        take &= ~bad
    feed = inputs if take.all() else inputs[take]
    if n_sp:  # the source's clock says whether a set-point judges the timeouts
        wrong = kind == (SETPOINT_ELSEWHERE if raw else SETPOINT)
        if wrong.any():
            feed = inputs[take]  # a copy: the caller's records stay as they were
            sp = (feed["kind"] == SETPOINT) | (feed["kind"] == SETPOINT_ELSEWHERE)
            feed["kind"][sp] = SETPOINT if raw else SETPOINT_ELSEWHERE
    return _decided(session, feed, pipeline.run(feed, attribute=True))


def take_decided(
    session: Session,
    inputs: NDArray[np.void],
    result: RunResult,
    *,
    ignored_setpoints: int = 0,
    source_t: NDArray[np.float64] | None = None,
    power_pct: NDArray[np.int32] | None = None,
) -> list[Action]:
    """A stretch the live intake (``cext/cmp_intake.h``) has already decided, input by input
    as each arrived: ``inputs`` are what the engine took (readings and the chosen source's
    set-points, in order), ``result`` its assessments and events with ``event_ends``;
    ``ignored_setpoints`` the set-points of a source not chosen that it counted and dropped.
    The session's bookkeeping, the recorder (its ``block``, with each input's ``source_t``
    and ``power_pct``) and the response stage, exactly as :func:`take_block` after the
    engine's run. Returns the commands to carry out."""
    session.stats.ignored_setpoints += ignored_setpoints
    if not len(inputs):
        return []
    kind, t = inputs["kind"], inputs["t"]
    is_read = kind == READING
    if session.t_start is None:
        session.t_start = float(t[0])
    _stamps(session, t, is_read, np.ones(len(t), bool))
    n_read = int(np.count_nonzero(is_read))
    session.stats.readings += n_read
    session.stats.setpoints += len(inputs) - n_read
    recorder = session.recorder
    if recorder is not None:
        nan = np.full(len(inputs), np.nan)
        recorder.block(
            inputs,
            nan if source_t is None else source_t,
            np.full(len(inputs), -1, np.int32) if power_pct is None else power_pct,
            result.assessments,
        )
    return _decided(session, inputs, result, live=True)


def _decided(
    session: Session, feed: NDArray[np.void], result: RunResult, *, live: bool = False
) -> list[Action]:
    """The bookkeeping after the engine: the counts, the observer, the events, the newest
    assessments; one by one where something must see each assessment as it happens. ``live``
    (the intake's blocks, up to 100 a second on a Pi): a block with no event and nothing
    pending in the stage tells the stage only each motor's newest assessment, the same
    outcome in fewer calls (replay keeps the live loop's very calls: tests/test_session.py)."""
    one_by_one = (
        session.stage is not None
        or bool(session.peaks)
        or (session.observer is not None and not hasattr(session.observer, "block"))
    )
    quiet = (
        live
        and not result.events
        and (session.stage is None or not session.stage.pending())
        and (session.observer is None or hasattr(session.observer, "block"))
    )
    if one_by_one and not quiet:
        return _one_by_one(session, feed, result)
    _count(session, feed, result)
    if quiet:
        # no event and nothing pending: each assessment only sets its motor's state in the
        # stage and its interval's peaks, so the newest of each motor and the peaks on arrays
        # leave both exactly as one by one (tests/test_session_block.py)
        for peaks in session.peaks.values():
            peaks.add_block(result.assessments, result.stats)
    observer = session.observer
    if observer is not None:
        observer.block(feed, result)  # type: ignore[attr-defined]
    for e in result.events:
        session._event(e)
    return _keep_latest(session, feed, result)


def _stamps(
    session: Session, t: NDArray[np.float64], esc: NDArray[np.bool_], bus: NDArray[np.bool_]
) -> None:
    """The session's newest stamps after ``t`` (``esc``: the readings, ``bus``: the inputs on
    the bus' clock), as :meth:`Session._seen`, ``_bus`` and ``_esc`` leave them one by one: on
    arrays, unless the records' clock steps back within the block (a replayed log), where the
    one-by-one rule (the clocks follow the step) is applied input by input."""
    step = session._clock_step
    ahead = np.fmax.accumulate(np.r_[session.t_newest, t])[:-1]
    if not np.any(t < ahead - step):
        session.t_newest = _newest(session.t_newest, t)
        session.t_bus = _newest(session.t_bus, t[bus])
        session.t_esc = _newest(session.t_esc, t[esc])
        return
    for x, on_bus, is_esc in zip(t.tolist(), bus.tolist(), esc.tolist(), strict=True):
        session._seen(x)
        if on_bus:
            session._bus(x)
        if is_esc:
            session._esc(x)


def _newest(current: float, t: NDArray[np.float64]) -> float:
    if not len(t):
        return current
    top = float(np.fmax.reduce(t))
    return top if top > current else current


def _count(session: Session, feed: NDArray[np.void], result: RunResult) -> None:
    """The monitored fraction's counts (:meth:`Session._assessed`), on arrays."""
    a = result.assessments
    if not len(a):
        return
    u, age = a["throttle"], a["age"]
    rows = np.flatnonzero((feed["kind"] == READING) | (feed["kind"] == SAMPLE))
    rpm = feed["rpm"][rows]
    lost = command_lost(u, age, session._setpoint_timeout)
    spins = spinning(u, rpm, lost, session.idle, session._rpm_floor)
    motor = a["motor"]
    n = session.n_motors
    spun = np.bincount(motor[spins], minlength=n)
    decided = np.bincount(motor[spins & DECIDING[a["state"]]], minlength=n)
    for m in range(n):
        session.stats.spinning_samples[m] += int(spun[m])
        session.stats.deciding_samples[m] += int(decided[m])


def _keep_latest(session: Session, feed: NDArray[np.void], result: RunResult) -> list[Action]:
    """Each motor's newest assessment, as :meth:`Session._assessed` keeps it, and told to the
    stage (a block with no event: :func:`_decided`). The commands to carry out (none)."""
    last = {int(m): k for k, m in enumerate(result.assessments["motor"].tolist())}
    actions: list[Action] = []
    for a in session.pipeline.assessments(feed, result, sorted(last.values())):
        session.latest[a.motor] = a
        if session.stage is not None:
            actions += session._handle(session.stage.assess(a))
    return actions


def _one_by_one(session: Session, feed: NDArray[np.void], result: RunResult) -> list[Action]:
    """Each input's assessment and events, in order, as the one-at-a-time calls make them."""
    ends = result.event_ends
    assert ends is not None  # asked for: attribute=True
    assessments = iter(session.pipeline.assessments(feed, result))
    events = result.events
    actions: list[Action] = []
    stage = session.stage
    lo = 0
    for k, kind in enumerate(feed["kind"].tolist()):
        hi = int(ends[k])
        if kind in (READING, SAMPLE):
            # a block with a recorder is the live intake's, recorded whole (take_decided)
            actions += session._assessed(next(assessments), recorded=True)
        elif hi > lo:  # a set-point's events (the telemetry timeouts at its time)
            mine = events[lo:hi]
            for e in mine:
                session._event(e)
            if stage is not None:
                actions += session._handle(stage.events(float(feed["t"][k]), mine))
        lo = hi
    return actions
