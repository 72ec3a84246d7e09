"""The live intake's blocks into a :class:`~companion.core.session.Session`: what the C path
decided (:class:`companion.detect.intake.Drained`) and what it says of itself (the throttle
source it chose, an overload) become the session's bookkeeping, events and actions. The service
(:mod:`companion.service.app`) and the virtual aircraft (:mod:`companion.sitl.virtual_aircraft`,
whose scenarios then run on the C path) both drain through here.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from companion import _rnn
from companion.detect.intake import Drained
from companion.respond.stage import Action

if TYPE_CHECKING:
    from companion.core.session import Session


def take_drained(
    session: Session, d: Drained, *, lag_limit_s: float, resume_s: float
) -> list[Action]:
    """``d`` through ``session``; the commands to carry out.

    In order: the throttle source the intake chose (``auto`` hearing an esc.RawCommand), an
    overload that began since the last block (an ``overloaded`` event, not monitoring), the
    decided inputs, and the overload's end (the session judges no silence for ``resume_s``).
    """
    st = d.status
    if st["source"] == _rnn.SRC_RAW:
        session.source_chosen(
            "raw_command", float(st["source_chosen_t"]), "an esc.RawCommand arrived"
        )
    overloads = int(st["overloads"])
    if overloads > session.intake_overloads:
        session.intake_overloads = overloads
        since = float(st["overload_since"])
        session.overload(since if math.isfinite(since) else session.t_bus, True,
                         float(st["overload_lag_s"]), lag_limit_s, resume_s)  # fmt: skip
    actions = session.decided(
        d.inputs,
        d.result,
        ignored_setpoints=d.ignored_setpoints,
        source_t=d.source_t,
        power_pct=d.power_pct,
    )
    if not st["overloaded"]:
        session.overload(float(st["overload_ended"]), False, 0.0, lag_limit_s, resume_s)
    return actions
