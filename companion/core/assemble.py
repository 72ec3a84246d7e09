"""Built once for every caller: the model, the detector, the response stage and the latch from
the params, with the same checks for the live service, replay and the demo."""

from __future__ import annotations

from pathlib import Path

from companion.config.params import Settings
from companion.detect.calibration import calibration_path_for, load_calibration
from companion.errors import CompanionError, ConfigError
from companion.model.default import default_model_path
from companion.model.format import load_model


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
