"""``companion train adapt``: bring a model and its calibration to a new airframe from a few
minutes of a known-healthy recording (:mod:`companion.detect.adapt` does the work).

``companion train adapt --help`` imports nothing heavy: NumPy, the predictor, the recording
readers and (with ``--fine-tune``) torch come in when the command runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from companion.errors import CompanionError

if TYPE_CHECKING:
    from companion.detect.adapt import AdaptResult
    from companion.detect.adapt_check import AdaptMotor, HealthCheck
    from companion.detect.calibration import Calibration
    from companion.detect.load import LoadModel
    from companion.detect.thermal import ThermalModel
    from companion.model.format import Model

DESCRIPTION = """\
Bring the shipped model (or --model) to a new airframe from a few minutes of a known-healthy
recording: by default recalibrate the detector's residual statistics (the per-channel biases:
the model's offset on this airframe) and thresholds; with --fine-tune also continue training
the network on the recording (small learning rate, a few epochs) and recalibrate the result.

The recording is checked first, and adapt REFUSES when the 'healthy' recording looks
anomalous against the model, so that a damaged propeller or a failing motor cannot be adapted
away silently. A new airframe shifts all motors alike; damage shifts one. Refused when:
  - one motor's median free-run power error is more than 0.07 (rpm: 0.010) from the other
    motors' (D2-D4 chipped blades, a lost propeller), or its one-step power error E_P is more
    than 1.4 times theirs (vibration);
  - every motor is grossly off: the common shift from the base bias is beyond 0.35 in power
    (rpm: 0.08): the model does not describe this airframe and needs retraining
    (companion train), which recalibration would only hide;
  - a motor confirms a fault against the base thresholds after the common shift is removed.
--force adapts anyway and records the overridden problems in the calibration. A single-motor
(bench, stand) recording cannot be compared across motors: only the last two checks apply (a
warning says so), and the last raises each base threshold by how far the stand's typical
level lies above the base's (a stand's supply and load move the level; a fault rises above
it). The mildest damage (D1) is within the healthy spread and passes.

Thresholds: the extreme-value law of each channel keeps the base calibration's shape (fitted
on hours: minutes cannot estimate a tail); its location and scale are fitted on the
recording. Each adapted threshold is then at most 5 x the recording's largest healthy value
of the statistic and at least the base threshold (minutes of data cannot justify a tighter
threshold than the hours behind the base). The report gives every threshold's ratio to that
maximum and warns when a channel is effectively off (threshold >= 1, beyond a stopped motor's
error, or more than 10 x the maximum). The fit needs 1,000 s of active motor time (above
idle, in the envelope), e.g. 4 motors x 4.5 min of flight.

A recording of fewer than 3 motors (a stand, one ESC) gives a calibration for that stand
(n_motors 1): the free-run channels are fitted without the common-mode step, which needs 3
motors. The detector refuses it on a vehicle, and the shipped calibration on a stand.

Recordings: the project's CSV recordings (companion dataset sim/bench, the onboard recorder;
every motor in the file) and PX4 logs (.ulg: esc_status paired with actuator_motors or
actuator_outputs, each ESC reading with the newest set-point at or before it)."""

EPILOG = """\
output (-o):
  PATH.json          the adapted calibration only; use it with the model it was made for
  PATH.npz           a copy of the model (with --fine-tune: the fine-tuned model) and
                     PATH.calibration.json beside it, where the detector looks by default

examples:
  companion train adapt hover.csv -o models/my-x8.npz
  companion train adapt flight1.ulg flight2.ulg -o my-x8.calibration.json --json report.json
  companion train adapt bench.csv --model models/my.npz --calibration base.calibration.json \\
      -o my-airframe.calibration.json
  companion train adapt flight.csv --fine-tune --epochs 5 --lr 1e-4 -o models/my-x8.npz
  companion train adapt flight.csv --force -o x8.npz   # adapt despite a refused check
  companion train adapt flight1.ulg flight2.ulg --load-model my-x8-load.toml -o my-x8.npz

the load channels (the propeller's torque from the current) read the airframe's motor KV,
winding resistance, no-load current, ESC efficiency, rotor-plus-propeller inertia and the
propeller's power coefficient and diameter: give yours with --load-model (a copy of
params/x500_load.toml, edited). A wrong constant does not shift every motor alike: it reads
differently at different loads, and motors carry different loads. The KV is measured on the
recording (the motors' back-EMF against the load model's) and used where it differs by 0.5 %
or more (the report says so); the rest is not: in the benchmark's adaptation study (another
airframe, docs/evaluation.md) the X500's constants gave 10.8 false faults per hour, with the
KV measured 2 in 10 hours, with the airframe's own constants none. The same file may hold a
[thermal] table, the ESCs' thermal constants the thermal channel's model reads (loss share,
thermal resistance, heat capacity: params/x500_load.toml); without one the X500's stay"""


class AdaptCommandError(CompanionError):
    """Arguments or inputs ``companion train adapt`` cannot use (the message says why)."""


def _positive(kind: type[int] | type[float]) -> Any:
    def parse(text: str) -> int | float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
        return value

    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``companion train adapt``."""
    parser.description = DESCRIPTION
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument(
        "recordings",
        nargs="+",
        type=Path,
        metavar="RECORDING",
        help="known-healthy recordings of the new airframe (.csv, .ulg)",
    )
    parser.add_argument(
        "-o",
        "--output",
        required=True,
        type=Path,
        metavar="PATH",
        help="the calibration to write (.json), or a model (.npz) with its calibration beside",
    )
    parser.add_argument(
        "--model", type=Path, metavar="M", help="the model to adapt (default: the shipped one)"
    )
    parser.add_argument(
        "--calibration",
        type=Path,
        metavar="BASE",
        help="the calibration to adapt (default: the model's own, MODEL.calibration.json)",
    )
    parser.add_argument(
        "--load-model",
        type=Path,
        metavar="TOML",
        help="the airframe's motor, ESC and propeller constants for the load channels (a [load] "
        "table) and optionally its ESCs' thermal constants (a [thermal] table); "
        "params/x500_load.toml shows every key; default: the base calibration's",
    )
    parser.add_argument(
        "--force", action="store_true", help="adapt even when the healthy check refuses"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.add_argument("--json", type=Path, metavar="REPORT", help="also write the report")
    tune = parser.add_argument_group("fine-tuning (needs torch: pip install 'companion[train]')")
    tune.add_argument(
        "--fine-tune", action="store_true", help="continue training the network on the recording"
    )
    tune.add_argument(
        "--epochs", type=_positive(int), default=5, metavar="N", help="epochs (default 5)"
    )
    tune.add_argument(
        "--lr", type=_positive(float), default=1e-4, metavar="X", help="learning rate (1e-4)"
    )
    tune.add_argument("--quiet", action="store_true", help="no progress bar")


def _constants(path: Path, name: str, cls: Any, *, required: bool) -> Any:
    """The ``[name]`` table of a TOML file as ``cls`` (a dataclass of float constants); None
    when the table is absent and not ``required``."""
    import tomllib  # noqa: PLC0415

    try:
        table = tomllib.loads(path.read_text()).get(name)
    except FileNotFoundError:
        raise AdaptCommandError(f"--load-model {path}: no such file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise AdaptCommandError(f"--load-model {path}: not a TOML file ({exc})") from None
    if table is None and not required:
        return None
    if not isinstance(table, dict):
        raise AdaptCommandError(f"--load-model {path}: no [{name}] table")
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise AdaptCommandError(
            f"--load-model {path}: unknown key(s) in [{name}] {', '.join(unknown)}; known: "
            f"{', '.join(known)}"
        )
    bad = [k for k, v in table.items() if isinstance(v, bool) or not isinstance(v, int | float)]
    if bad:
        raise AdaptCommandError(f"--load-model {path}: {', '.join(bad)} must be numbers")
    try:
        return cls(**{k: float(v) for k, v in table.items()})
    except CompanionError as exc:
        raise AdaptCommandError(f"--load-model {path}: {exc}") from None


def load_model_file(path: Path) -> LoadModel:
    """The ``[load]`` table of a TOML file as the load channels' constants.

    Raises:
        AdaptCommandError: no such file, not TOML, no ``[load]`` table, an unknown key (the
            message lists the known ones) or a value the constants refuse.
    """
    from companion.detect.load import LoadModel  # noqa: PLC0415

    model: LoadModel = _constants(path, "load", LoadModel, required=True)
    return model


def thermal_model_file(path: Path) -> ThermalModel | None:
    """The optional ``[thermal]`` table of the same file as the thermal channel's ESC constants
    (None without one: the base calibration's stay).

    Raises:
        AdaptCommandError: as :func:`load_model_file`, for the ``[thermal]`` table.
    """
    from companion.detect.thermal import ThermalModel  # noqa: PLC0415

    model: ThermalModel | None = _constants(path, "thermal", ThermalModel, required=False)
    return model


# -- recordings ----------------------------------------------------------------------------------


def load_motors(paths: list[Path]) -> list[AdaptMotor]:
    """Every motor of every recording (CSV recordings and PX4 .ulg logs).

    Raises:
        AdaptCommandError: a missing file or one with no motor data.
        RecordingError, LogError: the file cannot be read (the message names it).
    """
    motors: list[AdaptMotor] = []
    for p in paths:
        if not p.is_file():
            raise AdaptCommandError(f"{p}: no such recording")
        found = _ulog_motors(p) if p.suffix.lower() == ".ulg" else _csv_motors(p)
        if not found:
            raise AdaptCommandError(f"{p}: holds no motor samples")
        motors += found
    names = [p.name for p in paths]
    if len(set(names)) != len(names):
        raise AdaptCommandError(f"two recordings with the same name: {', '.join(names)}")
    return motors


def _csv_motors(p: Path) -> list[AdaptMotor]:
    from companion.detect.adapt_check import AdaptMotor  # noqa: PLC0415
    from companion.detect.arrays import MotorArrays  # noqa: PLC0415
    from companion.io.logs.recording import read_recording  # noqa: PLC0415

    rec = read_recording(p)
    return [
        AdaptMotor(p.name, m, MotorArrays.from_columns(rec.motor(m).columns)) for m in rec.motors
    ]


def _ulog_motors(p: Path) -> list[AdaptMotor]:
    import numpy as np  # noqa: PLC0415

    from companion.detect.adapt_check import AdaptMotor  # noqa: PLC0415
    from companion.detect.arrays import MotorArrays  # noqa: PLC0415
    from companion.io.logs.ulog import read_ulog  # noqa: PLC0415

    log = read_ulog(p)
    esc = log.esc_status()
    if esc is None:
        raise AdaptCommandError(f"{p}: no ESC telemetry (esc_status) in the log")
    thr = log.motor_throttle()
    out: list[AdaptMotor] = []
    for i in range(esc.esc_count):
        fn = esc.actuator_function[i] if esc.actuator_function else 101 + i
        motor = fn - 101  # PX4: output function 101 = motor 1
        if motor not in thr.channels:
            continue
        col = thr.channels.index(motor)
        k = np.searchsorted(thr.t, esc.t, side="right") - 1  # the newest set-point at or before
        keep = (k >= 0) & esc.online[:, i]
        measured = np.column_stack(
            [a[keep, i] for a in (esc.rpm, esc.voltage, esc.current, esc.temperature)]
        )
        arrays = MotorArrays(
            esc.t[keep], thr.throttle[k[keep], col], measured, esc.error_count[keep, i]
        )
        if len(arrays):
            out.append(AdaptMotor(p.name, motor, arrays))
    return out


# -- fine-tuning ---------------------------------------------------------------------------------


def fine_tune(
    model: Model,
    motors: list[AdaptMotor],
    output: Path,
    *,
    epochs: int,
    lr: float,
    quiet: bool = False,
) -> tuple[Model, dict[str, Any]]:
    """Continue training ``model`` on windows of ``motors``; write the checked file.

    The windows are cut as the onboard predictor forms them; the last 20 % of each motor's
    windows (in time) validate. Standardization and envelope stay the model's. The file is
    written by :func:`companion.train.export.export` (reloaded and checked against torch).

    Returns:
        The written model (as loaded back) and what the training did.

    Raises:
        AdaptCommandError: torch is missing, or too few windows.
    """
    if importlib.util.find_spec("torch") is None:
        raise AdaptCommandError("--fine-tune needs torch: pip install 'companion[train]'")
    import hashlib  # noqa: PLC0415

    import numpy as np  # noqa: PLC0415

    from companion.detect.calibration import model_fingerprint  # noqa: PLC0415
    from companion.model.reference import build_windows  # noqa: PLC0415
    from companion.train.config import TrainConfig  # noqa: PLC0415
    from companion.train.data import Standardization, TrainingData, standardize  # noqa: PLC0415
    from companion.train.export import export  # noqa: PLC0415
    from companion.train.fit import evaluate, fit  # noqa: PLC0415
    from companion.train.torch_nets import PredictionNet  # noqa: PLC0415

    parts: dict[str, list[Any]] = {"xt": [], "yt": [], "xv": [], "yv": []}
    for m in motors:
        a = m.arrays
        w, y, _ = build_windows(a.t, a.throttle, a.measured, model.n_hist, model.input_filter)
        cut = int(len(w) * 0.8)
        parts["xt"].append(w[:cut])
        parts["yt"].append(y[:cut])
        parts["xv"].append(w[cut:])
        parts["yv"].append(y[cut:])
    xt, yt = np.concatenate(parts["xt"]), np.concatenate(parts["yt"])
    xv, yv = np.concatenate(parts["xv"]), np.concatenate(parts["yv"])
    if len(xt) < 128 or len(xv) < 32:
        raise AdaptCommandError(
            f"--fine-tune: {len(xt) + len(xv)} windows in the recording(s), too few to train on"
        )
    stats = Standardization(model.x_mean, model.x_std, model.y_mean, model.y_std)
    x_train, y_train = standardize(xt, yt, stats)
    x_val, y_val = standardize(xv, yv, stats)
    sha = hashlib.sha256(x_train.tobytes() + x_val.tobytes()).hexdigest()
    names = tuple(sorted({m.label for m in motors}))
    data = TrainingData(
        x_train=x_train,
        y_train=y_train,
        x_val=x_val,
        y_val=y_val,
        stats=stats,
        envelope=dict(model.envelope),
        n_hist=model.n_hist,
        input_filter=model.input_filter,
        dataset_sha256=sha,
        train_recordings=names,
        val_recordings=names,
        windows_total=len(xt) + len(xv),
    )
    import torch  # noqa: PLC0415

    before = evaluate(PredictionNet(model).eval(), torch.from_numpy(x_val), torch.from_numpy(y_val))
    config = TrainConfig(
        arch=model.arch, hidden=tuple(model.hidden), epochs=epochs, patience=epochs, lr=lr
    )
    result = fit(data, config, quiet=quiet, label="fine-tune", initial=model)
    info = {
        "from_model_sha256": model_fingerprint(model),
        "recordings": sorted({m.recording for m in motors}),
        "windows_train": len(x_train),
        "windows_val": len(x_val),
        "validation": "the last 20 % of each motor's windows",
        "val_loss_before": before,
        "val_loss_after": result.best_val_loss,
        "epochs_run": result.epochs_run,
        "best_epoch": result.best_epoch,
        "lr": lr,
        "seconds": round(result.seconds, 1),
    }
    meta = {**dict(model.provenance), "fine_tuned": info}
    exported = export(output, result, data, meta)
    info["parity_max_abs_std"] = exported.parity_max_abs
    return exported.model, info


# -- the command ---------------------------------------------------------------------------------


def _outputs(args: argparse.Namespace) -> tuple[Path | None, Path]:
    """(model to write or None, calibration to write)."""
    from companion.detect.calibration import calibration_path_for  # noqa: PLC0415

    out = Path(args.output)
    if out.suffix == ".npz":
        targets: tuple[Path | None, Path] = (out, calibration_path_for(out))
    elif out.suffix == ".json":
        if args.fine_tune:
            raise AdaptCommandError(
                f"-o {out}: --fine-tune writes a model: give -o MODEL.npz (its calibration "
                "goes beside it)"
            )
        targets = (None, out)
    else:
        raise AdaptCommandError(f"-o {out}: expected a calibration .json or a model .npz")
    for p in targets:
        if p is not None and p.exists() and not args.overwrite:
            raise AdaptCommandError(f"{p}: exists (pass --overwrite to replace it)")
    return targets


def run(args: argparse.Namespace) -> int:
    """Adapt, write, report.

    Returns:
        0 once the calibration (and model) are written.

    Raises:
        AdaptCommandError, AdaptRefused, CalibrationError, ModelError, RecordingError,
        LogError, TrainError: the message says what and why.
    """
    t0 = time.monotonic()
    model_out, cal_out = _outputs(args)
    for p in args.recordings:
        if not Path(p).is_file():
            raise AdaptCommandError(f"{p}: no such recording")
    if args.fine_tune and importlib.util.find_spec("torch") is None:
        raise AdaptCommandError("--fine-tune needs torch: pip install 'companion[train]'")
    from companion.detect.adapt import adapt  # noqa: PLC0415
    from companion.detect.adapt_check import healthy_check  # noqa: PLC0415
    from companion.detect.calibration import calibration_path_for, load_calibration  # noqa: PLC0415
    from companion.model.default import default_model_path  # noqa: PLC0415
    from companion.model.predictor import Predictor  # noqa: PLC0415

    model_path = Path(args.model) if args.model is not None else default_model_path()
    predictor = Predictor.from_file(model_path)
    base_path = Path(args.calibration) if args.calibration else calibration_path_for(model_path)
    if args.calibration is None and not base_path.is_file():
        raise AdaptCommandError(
            f"{model_path} has no calibration beside it ({base_path.name}): pass the one to "
            "adapt with --calibration BASE"
        )
    base = load_calibration(base_path)
    config = None
    if args.load_model is not None:
        config = dataclasses.replace(base.config, load=load_model_file(args.load_model))
        thermal = thermal_model_file(args.load_model)
        if thermal is not None:
            config = dataclasses.replace(config, thermal=thermal)
    motors = load_motors(list(args.recordings))
    check = healthy_check(predictor, motors, base)
    result = adapt(
        predictor,
        motors,
        base,
        force=args.force,
        base_file=str(base_path),
        check=check,
        config=config,
    )
    tuned: dict[str, Any] | None = None
    if args.fine_tune:
        assert model_out is not None
        new_model, tuned = fine_tune(
            predictor.model, motors, model_out, epochs=args.epochs, lr=args.lr, quiet=args.quiet
        )
        result = adapt(
            Predictor(new_model),
            motors,
            base,
            force=True,
            base_file=str(base_path),
            check=check,
            config=config,
        )
        result = _with_overridden(result, args.force, tuned)
    elif model_out is not None:
        shutil.copyfile(model_path, model_out)
    result.calibration.save(cal_out)
    seconds = time.monotonic() - t0
    lines = report_lines(result, check, model_path, base_path, model_out, cal_out, tuned, seconds)
    print("\n".join(lines))
    if args.json is not None:
        report = {
            "model": str(model_path),
            "base_calibration": str(base_path),
            "wrote": [str(p) for p in (model_out, cal_out) if p is not None],
            "calibration": result.calibration.to_json(),
            "fine_tuned": tuned,
            "seconds": round(seconds, 2),
        }
        Path(args.json).write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    return 0


def _with_overridden(result: AdaptResult, force: bool, tuned: dict[str, Any]) -> AdaptResult:
    """The fine-tuned recalibration ran with force=True (the check was passed, or forced,
    before training): record only what the user overrode, and the training."""
    from dataclasses import replace  # noqa: PLC0415

    overridden = result.check.problems if force else ()
    cal = result.calibration
    data = {**dict(cal.data), "overridden": list(overridden), "fine_tuned": tuned}
    return replace(result, calibration=replace(cal, data=data), overridden=tuple(overridden))


def report_lines(
    result: AdaptResult,
    check: HealthCheck,
    model_path: Path,
    base_path: Path,
    model_out: Path | None,
    cal_out: Path,
    tuned: dict[str, Any] | None,
    seconds: float,
) -> list[str]:
    """The printed report: the check per motor, the channels before and after, what was
    written."""
    base: Calibration = result.base
    new = result.calibration
    lines = [f"adapted {base_path} ({model_path.name}) on {result.motor_minutes:.1f} motor-minutes"]
    lines.append("healthy check:")
    for mc in check.motors:
        devs = ", ".join(
            f"{k} {v:+.4f}" if k.startswith("free_run") else f"{k} x{v:.2f}"
            for k, v in mc.deviation.items()
            if math.isfinite(v)
        )
        verdict = "ok" if mc.ok else "REFUSED" + (" (forced)" if result.overridden else "")
        lines.append(
            f"  {mc.recording} motor {mc.motor}: {verdict}; {mc.active_s / 60:.1f} active min"
            + (f"; from the others: {devs}" if devs else "")
        )
    for p in check.problems:
        lines.append(f"  problem: {p}")
    for w in check.warnings:
        lines.append(f"  warning: {w}")
    if new.config.n_motors != base.config.n_motors:
        lines.append(
            f"for {new.config.n_motors} motor(s) (the base: {base.config.n_motors}): a stand's "
            "calibration"
        )
    lines.append(
        "channel              bias before -> after    threshold before -> after"
        "   x observed max   (fit; full fit)"
    )
    old_of = {c.name: c for c in base.channels}
    for ch in new.channels:
        old = old_of.get(ch.name)
        rec = result.channel_report.get(ch.name, {})
        ratio = rec.get("ratio_to_observed_max")
        flags = [
            flag
            for key, flag in (
                ("capped", f"capped at {rec.get('cap') or 0:.4g}"),
                ("floored_by_base", "base floor"),
                ("effectively_off", "EFFECTIVELY OFF"),
            )
            if rec.get(key)
        ]
        if rec.get("method") == "full_fit":
            flags.insert(0, "full fit: no base shape")
        before = f"{old.bias:+.4f}" if old is not None else "   -   "
        tau_before = f"{old.threshold:.4g}" if old is not None else "-"
        full = rec.get("threshold_full_fit", math.nan)
        lines.append(
            f"  {ch.name:18s} {before} -> {ch.bias:+.4f}      {tau_before} -> {ch.threshold:.4g}"
            f"   {'-' if ratio is None else f'{ratio:.2f}'} x {ch.observed_max:.4g}"
            f"   ({result.threshold_fit[ch.name]:.4g}; {full:.4g})"
            + (f"  [{', '.join(flags)}]" if flags else "")
        )
    for note in result.notes:
        lines.append(f"  warning: {note}")
    if tuned is not None:
        lines.append(
            f"fine-tuned {tuned['epochs_run']} epoch(s) on {tuned['windows_train']:,} windows: "
            f"validation loss {tuned['val_loss_before']:.5f} -> {tuned['val_loss_after']:.5f}"
        )
        if tuned["val_loss_after"] > tuned["val_loss_before"]:
            lines.append("  warning: fine-tuning made the validation loss worse; lower --lr")
    wrote = [str(p) for p in (model_out, cal_out) if p is not None]
    lines.append(f"wrote {' and '.join(wrote)} in {seconds:.1f} s")
    return lines
