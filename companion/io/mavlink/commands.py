"""The pure parts of the MAVLink adapter: commands, STATUSTEXT chunks, outputs, PX4 parameters.

No I/O and no MAVSDK import here, so the rules can be tested (and read) on their own;
``companion.io.mavlink.link`` carries them out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from companion.kinds import POLICIES

#: MAV_SEVERITY by name (STATUSTEXT severity).
SEVERITIES: dict[str, int] = {
    "emergency": 0,
    "alert": 1,
    "critical": 2,
    "error": 3,
    "warning": 4,
    "notice": 5,
    "info": 6,
    "debug": 7,
}

#: STATUSTEXT carries 50 characters per message.
STATUSTEXT_CHARS = 50

#: PX4's magic value that opens the flight-termination circuit breaker.
CBRK_FLIGHTTERM_DISABLED = 121212

#: The PX4 parameters :func:`policy_warnings` judges; the service reads these at start.
PX4_POLICY_PARAMS: tuple[str, ...] = ("CBRK_FLIGHTTERM", "COM_PARACHUTE")

#: MAV_RESULT -> (result, name).
_MAV_RESULTS: dict[int, tuple[str, str]] = {
    0: ("accepted", "MAV_RESULT_ACCEPTED"),
    1: ("denied", "MAV_RESULT_TEMPORARILY_REJECTED"),
    2: ("denied", "MAV_RESULT_DENIED"),
    3: ("denied", "MAV_RESULT_UNSUPPORTED"),
    4: ("failed", "MAV_RESULT_FAILED"),
    5: ("failed", "MAV_RESULT_IN_PROGRESS"),
    6: ("failed", "MAV_RESULT_CANCELLED"),
}


def mav_result(code: int) -> tuple[str, str]:
    """(result, detail) of a COMMAND_ACK's MAV_RESULT."""
    result, name = _MAV_RESULTS.get(code, ("failed", f"MAV_RESULT {code} (unknown)"))
    return result, f"{name} ({code})"


def action_result(name: str) -> str:
    """The result of a MAVSDK ``ActionResult`` name (the Action plugin's outcome)."""
    if name == "SUCCESS":
        return "accepted"
    if name.startswith("COMMAND_DENIED") or name == "UNSUPPORTED":
        return "denied"
    if name == "TIMEOUT":
        return "timeout"
    if name in ("NO_SYSTEM", "CONNECTION_ERROR"):
        return "not_connected"
    return "failed"


def statustext_chunks(text: str, message_id: int) -> list[tuple[str, int, int]]:
    """Split ``text`` into STATUSTEXT chunks: (text, id, chunk_seq).

    MAVLink 2: a text that fits one message goes with ``id`` 0; a longer one is sent as chunks
    of 50 characters sharing a non-zero ``id``, numbered from 0; the chunk shorter than 50
    characters ends the text, so a text of an exact multiple of 50 gets an empty last chunk.
    Characters outside printable ASCII are replaced by ``?`` (the field is a C char array and
    ground stations decode it as ASCII).

    Args:
        text: the message.
        message_id: the id for a multi-chunk text, 1..65535.
    """
    clean = "".join(c if " " <= c <= "~" else "?" for c in text)
    if len(clean) <= STATUSTEXT_CHARS:
        return [(clean, 0, 0)]
    parts = [clean[i : i + STATUSTEXT_CHARS] for i in range(0, len(clean), STATUSTEXT_CHARS)]
    if len(parts[-1]) == STATUSTEXT_CHARS:
        parts.append("")
    # chunk_seq is a uint8: a text past 256 chunks (12.8 kB) is cut there.
    return [(p, message_id, seq) for seq, p in enumerate(parts[:256])]


def map_outputs(
    active: int,
    raw: Sequence[float],
    channels: Sequence[int],
    output_range: tuple[float, float],
) -> tuple[float, ...]:
    """Per-motor throttle in [0, 1] from ACTUATOR_OUTPUT_STATUS values.

    Args:
        active: the message's ``active`` count (channels beyond it are missing).
        raw: the ``actuator`` array.
        channels: the array index of each motor.
        output_range: raw (min, max) that maps to (0, 1); values outside are clipped.

    Returns:
        One value per motor; NaN for a missing channel or a NaN output (PX4: motor stopped).
    """
    lo, hi = output_range
    span = hi - lo
    out: list[float] = []
    for ch in channels:
        if ch < 0 or ch >= active or ch >= len(raw):
            out.append(math.nan)
            continue
        x = float(raw[ch])
        if math.isnan(x):
            out.append(math.nan)
            continue
        out.append(min(1.0, max(0.0, (x - lo) / span)))
    return tuple(out)


def _fmt(value: float | None) -> str:
    if value is None:
        return "unknown"
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


def policy_warnings(policy: str, params: Mapping[str, float | None]) -> list[str]:
    """Plain sentences on whether ``policy`` can act, given PX4's parameters.

    What PX4 does (Commander, v1.14-v1.16; docs/mavlink.md has the sources): it accepts
    MAV_CMD_DO_FLIGHTTERMINATION (param1 = 1) whenever the vehicle is armed and denies it when
    disarmed; CBRK_FLIGHTTERM is not consulted for that command. CBRK_FLIGHTTERM = 121212
    (PX4's default) disables the termination that PX4's own failure detector (attitude limits,
    external ATS) would trigger, and on old PX4 releases with an IO co-processor it also kept
    the IO from terminating. On entering termination PX4 itself sends MAV_CMD_DO_PARACHUTE to a
    MAVLink parachute (component 161) and moves the outputs to their failsafe values (a PWM
    parachute on an output whose failsafe value releases it). COM_PARACHUTE = 1 makes PX4
    require a healthy MAVLink parachute before arming. A DO_PARACHUTE that this companion sends to
    component 161 is answered by the parachute itself, if the MAVLink routing delivers it.

    Args:
        policy: ``advisory``, ``land``, ``terminate``, ``parachute`` or ``graded``.
        params: values read from the vehicle; None where a parameter could not be read.

    Returns:
        Sentences to log and show; empty when nothing stands in the way that PX4's
        parameters can tell.
    """
    if policy == "advisory":
        return []
    warnings: list[str] = []
    uses_terminate = policy in ("terminate", "graded")
    uses_parachute = policy in ("parachute", "graded")
    cbrk = params.get("CBRK_FLIGHTTERM")
    chute = params.get("COM_PARACHUTE")
    if uses_terminate:
        if cbrk is None:
            warnings.append(
                f"policy {policy}: CBRK_FLIGHTTERM could not be read; PX4 releases since v1.14 "
                "accept MAV_CMD_DO_FLIGHTTERMINATION whatever its value, older ones with an IO "
                "co-processor may not: check on the bench that termination is acknowledged."
            )
        elif int(cbrk) == CBRK_FLIGHTTERM_DISABLED:
            warnings.append(
                f"policy {policy}: CBRK_FLIGHTTERM is 121212 (PX4's default): PX4 v1.14 and later "
                "still accept this companion's MAV_CMD_DO_FLIGHTTERMINATION while armed, but its "
                "own failure detector will not terminate, and old releases with an IO "
                "co-processor ignored termination with this breaker set; confirm on the bench."
            )
    if uses_parachute:
        if chute is None:
            warnings.append(
                f"policy {policy}: COM_PARACHUTE could not be read; whether PX4 checks for a "
                "MAVLink parachute before arming is unknown."
            )
        elif int(chute) == 0:
            warnings.append(
                f"policy {policy}: COM_PARACHUTE is 0: PX4 does not require a healthy MAVLink "
                "parachute (component 161) to arm, so a missing or unpowered parachute is not "
                "caught before flight; MAV_CMD_DO_PARACHUTE is acknowledged only by the parachute "
                "itself (check the MAVLink routing reaches it)."
            )
    if policy == "parachute" and cbrk is not None and int(cbrk) != CBRK_FLIGHTTERM_DISABLED:
        warnings.append(
            f"policy parachute: CBRK_FLIGHTTERM is {_fmt(cbrk)} (breaker closed): PX4's own "
            "failure detector may terminate the flight too (and then sends the parachute "
            "release itself); that is independent of this companion."
        )
    if policy not in POLICIES:
        warnings.append(f"policy {policy!r} is not one this service knows; no check was made.")
    return warnings
