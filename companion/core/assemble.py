"""Built once for every caller: the model, the detector, the response stage and the latch from
the params, with the same checks for the live service, replay and the demo.

- :func:`assemble`: from a params file's :class:`~companion.config.params.Settings` (the live
  service, the virtual-time demo): :func:`check_against_calibration`, the Pipeline of the
  model and calibration the params name, the response stage of ``[response]`` and ``[safety]``
  holding the latch a previous run left in the state directory.
- :func:`build_pipeline` and :func:`build_stage`: the two parts on their own, for replay, which
  has no params file (its model and calibration come from the command line, its response
  settings from ``--what-if``, and a replayed log never inherits this machine's latch).

Every stage gets the same :func:`detector_response_time`, so that a replayed flight is graded
as the live one was. What runs them is :class:`companion.core.session.Session`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Final

from companion.config.airframe import AirframeSafety
from companion.config.params import Settings
from companion.config.response import ResponseSettings
from companion.core.latch_store import (
    LatchStoreError,
    advisory_path,
    latch_path,
    load_advisory,
    load_latch,
)
from companion.detect.calibration import calibration_path_for, load_calibration
from companion.detect.stream import Pipeline
from companion.errors import CompanionError, ConfigError
from companion.model.default import default_model_path
from companion.model.format import load_model
from companion.respond.latch import AdvisoryFault, Latch
from companion.respond.stage import ResponseStage

DETECTION_DELAY_S: Final = 0.25
"""s, fault onset to confirmation for the faults that drop a quadrotor at once: p95 0.22 s
for a stopped motor and 0.20 s for a lost propeller in the closed-loop detection benchmark
(docs/evaluation.md)."""
COMMAND_PATH_S: Final = 0.05
"""s, confirmation to the command on the wire: the service's own path (p99 in
docs/performance.md) with room for a retry's first attempt."""


def detector_response_time() -> float:
    """Fault onset to command (s), as the graded policy's parachute height assumes it: the one
    figure the live service, replay's ``--what-if`` and the demo give the response stage, so
    that a replayed flight is graded as the live one was.

    A slower fault (D3: p95 1.3 s) is not a reason to raise this: the stage adds the age of a
    fall already under way, read from the vertical speed, to this figure when it grades
    (companion/respond/policy.py), so a fault found late, in a fall, is graded on the fall's
    true age. The figure is the shipped detector's (docs/evaluation.md measures it), whatever
    model a caller runs: no other detector has been benchmarked yet, and a model of your own
    needs its own benchmark run before this can depend on it.
    """
    return DETECTION_DELAY_S + COMMAND_PATH_S


@dataclass(frozen=True)
class Assembly:
    """What a session of the params runs on (:func:`assemble`).

    Attributes:
        pipeline: the detector, fresh. stage: the response stage, holding ``previous_latch``.
        response: the ``[response]`` settings the stage was made with (dry run applied).
        model_path, calibration_path: the files, resolved.
        latch_file: where the latch is kept (the state directory's).
        previous_latch: the latch a previous run left there (None: none).
        advisory_file: where the advisory record is kept (beside the latch).
        previous_advisory: the confirmed faults previous advisory runs withheld (a report:
            the stage is not given them, so they neither act nor block).
        advisory_error: why the advisory record could not be read ("" when it could): the
            shell reports it and starts all the same.
    """

    pipeline: Pipeline
    stage: ResponseStage
    response: ResponseSettings
    model_path: Path
    calibration_path: Path
    latch_file: Path
    previous_latch: Latch | None
    advisory_file: Path | None = None
    previous_advisory: tuple[AdvisoryFault, ...] = ()
    advisory_error: str = ""


def build_pipeline(
    model: str | os.PathLike[str] | None,
    calibration: str | os.PathLike[str] | None,
    n_motors: int | None = None,
) -> Pipeline:
    """A fresh Pipeline over ``model`` and ``calibration`` (None: the shipped model, and the
    model's own calibration beside it) for ``n_motors`` motors (None or 0: the calibration's
    count, for a log that names none)."""
    if n_motors is not None and n_motors > 0:
        return Pipeline.from_files(model, calibration, n_motors=n_motors)
    return Pipeline.from_files(model, calibration)


def build_stage(
    response: ResponseSettings,
    airframe: AirframeSafety,
    n_motors: int,
    *,
    latch: Latch | None = None,
) -> ResponseStage:
    """The response stage of ``response`` and ``airframe`` for ``n_motors`` motors, graded
    with :func:`detector_response_time`.

    Raises:
        ConfigError: the parachute policy on an airframe without a canopy, a motor count
            outside 1..16.
    """
    return ResponseStage(
        response,
        airframe,
        n_motors=n_motors,
        response_time_s=detector_response_time(),
        latch=latch,
    )


def assemble(
    settings: Settings, *, dry_run: bool = False, pipeline: Pipeline | None = None
) -> Assembly:
    """The Pipeline, the response stage and the latch of ``settings``, checked.

    Args:
        dry_run: decide and report, never send (overrides ``[response] dry_run``).
        pipeline: a fresh Pipeline to use instead of loading the params' (the demo's tests);
            the params are checked against their model and calibration all the same.

    Raises:
        ConfigError: the params disagree with their model or calibration
            (:func:`check_against_calibration`), or the response stage refuses them.
        CompanionError: the model, the calibration or the latch file cannot be read.
    """
    model_path, calibration_path = check_against_calibration(settings)
    n = settings.vehicle.n_motors
    if pipeline is None:
        pipeline = build_pipeline(model_path, calibration_path, n)
    response = settings.response
    if dry_run and not response.dry_run:
        response = replace(response, dry_run=True)
    latch_file = latch_path(settings.state_directory)
    previous = load_latch(latch_file)
    stage = build_stage(response, settings.safety, n, latch=previous)
    advisory_file = advisory_path(settings.state_directory)
    advisory: tuple[AdvisoryFault, ...] = ()
    advisory_error = ""
    try:
        advisory = load_advisory(advisory_file)
    except LatchStoreError as exc:
        advisory_error = str(exc)
    return Assembly(
        pipeline=pipeline,
        stage=stage,
        response=response,
        model_path=model_path,
        calibration_path=calibration_path,
        latch_file=latch_file,
        previous_latch=previous,
        advisory_file=advisory_file,
        previous_advisory=advisory,
        advisory_error=advisory_error,
    )


def check_against_calibration(settings: Settings) -> tuple[Path, Path]:
    """Hold the settings against the model and calibration they name (the shipped ones by
    default): the calibration must be readable and made for that model, for as many motors as
    ``vehicle.n_motors``, and with the ``mavlink`` throttle source (or ``auto``, which may fall
    back to it) the requested output rate must fit two outputs in the calibration's set-point
    timeout.

    Returns:
        (model path, calibration path), resolved.

    Raises:
        ConfigError: naming the params file and the model or calibration file.
    """
    p = settings.path
    try:
        model_path = settings.model.model or default_model_path()
        cal_path = settings.model.calibration or calibration_path_for(model_path)
        cal = load_calibration(cal_path)
        cal.check_model(load_model(model_path), str(cal_path))
    except CompanionError as exc:
        raise ConfigError(f"{p}: [model]: {exc}") from exc
    n_cal = cal.config.n_motors
    v = settings.vehicle
    if v.n_motors != n_cal:
        raise ConfigError(
            f"{p}: vehicle.n_motors = {v.n_motors}, but the calibration {cal_path} is for "
            f"{n_cal} motors: use a calibration made for this vehicle"
        )
    for name, values in (
        ("vehicle.motor_order", v.motor_order),
        ("vehicle.spin", v.spin),
        ("can.esc_to_motor", settings.can.esc_to_motor),
        ("throttle.output_channels", settings.throttle.output_channels),
    ):
        if len(values) != n_cal:
            raise ConfigError(
                f"{p}: {name} has {len(values)} entries, the calibration {cal_path} is for "
                f"{n_cal} motors"
            )
    # Two outputs per timeout at least: at one, a single late or lost message would leave the
    # readings paired with a stale command (command_lost) and the motors unmonitored.
    timeout = cal.config.setpoint_timeout_s
    th = settings.throttle
    if th.source != "raw_command" and th.rate_hz * timeout < 2.0:
        raise ConfigError(
            f"{p}: throttle.rate_hz = {th.rate_hz:g} Hz is too slow for the calibration's "
            f"set-point timeout of {timeout:g} s (a reading with an older set-point is "
            f"command_lost): it must be at least {2.0 / timeout:g} Hz, two outputs per timeout"
        )
    return Path(model_path), Path(cal_path)
