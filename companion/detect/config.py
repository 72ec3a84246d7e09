"""The detector's parameters: which residuals it watches and how it decides.

Every parameter has its unit, range and default here, once: the default in
:class:`DetectorConfig`, the meaning, unit and range in :data:`DETECTOR_FIELDS` (a
:class:`~companion.config.spec.Spec` each, the type every params table uses). A calibration file
(:mod:`companion.detect.calibration`) stores the config it was made with, because thresholds
mean nothing without the smoothing and confirmation they were set for.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any, Final, Literal

from companion.config.spec import Spec, bind, range_text
from companion.detect.load import LoadModel
from companion.detect.thermal import ThermalModel
from companion.errors import ConfigError

Source = Literal["one_step", "free_run", "load", "thermal"]
Signal = Literal["rpm", "power", "temperature", "torque", "emf"]
SIGNAL_INDEX: Final[Mapping[str, int]] = {
    "rpm": 0,
    "power": 1,
    "temperature": 2,
    "torque": 0,
    "emf": 1,
}
"""Where a signal sits in its source's per-reading errors (``load`` has two: ``torque`` and
``emf``)."""
SOURCE_CODE: Final[Mapping[str, int]] = {"one_step": 0, "free_run": 1, "load": 2, "thermal": 3}
"""A channel's source, as the index of its per-reading errors (the oracle's ``_assess``, the
engine's ``CMP_SRC_*``)."""
LOAD_SIGNALS: Final = ("torque", "emf")
"""The signals of the ``load`` source, and only of it."""
THERMAL_SIGNAL: Final = "temperature"
"""The ``thermal`` source's one signal (its error sits where the model's E_T does)."""

STALL: Final = "stall"
"""The name a stopped motor's fault carries in place of a channel's
(``DetectorConfig.stall_rpm``)."""


@dataclass(frozen=True, slots=True)
class Channel:
    """One watched statistic: a residual, its prediction mode and its smoothing.

    Attributes:
        source: ``one_step`` (the history holds measurements: DESIGN.md's residual, sensitive
            to dynamic misbehaviour such as vibration) or ``free_run`` (the history holds the
            model's own rpm and current: a steady offset, such as a shorter blade drawing less
            power at the same throttle, is not absorbed by feeding the measurement back).
        signal: ``rpm``, ``power`` or ``temperature`` (the model's), ``torque`` or ``emf``
            (the ``load`` source's).
        n_filt: moving-average length in samples (1..1000).
        signed: smooth the signed error and compare ``|mean - bias|`` with the threshold
            (True), or smooth the magnitude ``E`` as the thesis does (False).
        common_mode: subtract the median of the other motors' smoothed errors (at least two
            of them must have one) before the bias. A climb, a descent or a gust changes every
            rotor's load alike, and a free-running model cannot see the inflow that causes it;
            a damaged propeller or a failing motor changes one. Ignored on a vehicle of fewer
            than three motors (a test stand), where nothing is common.

    The source ``load`` needs no model: the propeller's torque at the measured speed against a
    healthy one's (signal ``torque``) and the motor's back-EMF constant against its datasheet
    value (signal ``emf``), signed (:mod:`companion.detect.load`). The source ``thermal``
    neither: the ESC's temperature against a first-order model of its own losses, smoothed
    over seconds (signal ``temperature``, signed; :mod:`companion.detect.thermal`).
    """

    source: Source
    signal: Signal
    n_filt: int = 10
    signed: bool = False
    common_mode: bool = False

    @property
    def name(self) -> str:
        """``source.signal.n_filt``, e.g. ``one_step.power.150``."""
        return f"{self.source}.{self.signal}.{self.n_filt}"

    def check(self) -> None:
        if self.source not in ("one_step", "free_run", "load", "thermal"):
            raise ConfigError(
                f"channel source must be one_step, free_run, load or thermal, got {self.source!r}"
            )
        if self.signal not in SIGNAL_INDEX:
            raise ConfigError(
                f"channel signal must be rpm, power, temperature, torque or emf: {self.signal!r}"
            )
        if (self.source == "load") != (self.signal in LOAD_SIGNALS):
            raise ConfigError(
                f"channel {self.name}: the load source has the signals torque and emf, and "
                "they come only from the load source"
            )
        if self.source == "load" and not self.signed:
            raise ConfigError(f"channel {self.name}: a load channel is signed")
        if self.source == "thermal" and (self.signal != THERMAL_SIGNAL or not self.signed):
            raise ConfigError(
                f"channel {self.name}: the thermal source has one signal, temperature, signed"
            )
        if self.common_mode and not self.signed:
            raise ConfigError(f"channel {self.name}: common_mode needs a signed channel")
        if not 1 <= self.n_filt <= 1000:
            raise ConfigError(f"channel {self.name}: n_filt must be 1..1000, got {self.n_filt}")


DEFAULT_CHANNELS: Final = (
    Channel("free_run", "power", n_filt=50, signed=True, common_mode=True),
    Channel("free_run", "rpm", n_filt=50, signed=True, common_mode=True),
    Channel("one_step", "power", n_filt=50, signed=False),
    Channel("one_step", "power", n_filt=150, signed=False),
    Channel("one_step", "rpm", n_filt=5, signed=False),
    Channel("load", "torque", n_filt=10, signed=True, common_mode=True),
    Channel("load", "torque", n_filt=25, signed=True, common_mode=True),
    Channel("load", "torque", n_filt=150, signed=True, common_mode=True),
    Channel("load", "emf", n_filt=50, signed=True, common_mode=True),
    Channel("thermal", "temperature", n_filt=50, signed=True, common_mode=True),
)
"""Our detector: the free-running model's power and rpm against the other motors' (steady
offsets: a stopped motor, weakened magnets, worn bearings, blade damage), smoothed over 0.5 s,
and DESIGN.md's one-step E_P (dynamic misbehaviour: the vibration of a lost or broken
propeller) smoothed over 0.5 s and over 1.5 s: the short window is fast, the long one's
lower threshold catches what stays just below the short one's (measured on prop loss in
flight: 38 of 40 in 1.1 s at p95 with the short alone, 40 of 40 in 2.0 s with the long).

The one-step rpm error over 0.05 s (E_rpm, 5 readings) is the lost blade's fast signal: the
unbalanced rotor's rpm ripples from reading to reading, which a healthy rotor's never does
against a model that is handed the measured history (measured in closed-loop flight during
design, on seeds of its own: healthy 10 s maxima at most 0.023 in 2 hours, a lost blade
above twice that 0.17-0.38 s after onset in 8 of 8 runs, where the one-step E_P channels
took 2-35 s).

The load signature (:mod:`companion.detect.load`: the propeller's torque at its measured speed,
from the current, against the other motors') over 0.1 s and 1.5 s: the signal manoeuvres do
not disturb. Measured in closed-loop flight during design (seeds of their own, 8 healthy
flights of 5 min and one of each fault from 150 s): healthy largest values 0.14 (0.1 s) and
0.029 (1.5 s); after onset, median -0.15 for D2, -0.16 for D4, -0.11 for D3, -0.20 (swinging
from -0.84 to +0.45) for a lost blade, +0.16 for worn bearings, -0.03 for D1.
The short windows are the lost blade's: its shaking makes the measured rpm, and so the
acceleration term, swing from reading to reading, which 0.1 s follows and 0.25 s averages
(measured on 12 closed-loop lost blades: sustained beyond 0.25 within 0.14-0.21 s over 0.25 s);
the long one is the damaged blade's and the worn bearing's.

The back-EMF constant over 0.5 s (:mod:`companion.detect.load`, "The back-EMF constant"):
the motor's own magnets, which no propeller or manoeuvre moves. Measured during design
(closed loop, seeds of their own, 12 healthy runs of 300 s of random set-points and missions):
healthy largest 0.003, weakened magnets -0.091; its threshold is at least the airframe's KV
tolerance (``LoadModel.kv_tolerance``, 0.04).

The thermal signature over 0.5 s (:mod:`companion.detect.thermal`): each ESC's temperature
against a first-order model of its own losses, smoothed over 5 s inside the model, against the
other ESCs': blocked cooling or a failing ESC, which no other channel sees (the model's
temperature prediction restarts with the bounded free run every 0.3 s). Measured during
design (closed loop, seeds of their own): healthy largest 0.14 K in 36 motor-runs of 300 s, a
hot ESC 0.3-2.5 K by the end of its 60 s run (the benchmark: 28 of 30 confirmed)."""


@dataclass(frozen=True, slots=True)
class DetectorConfig:
    """How the per-motor state machine decides. Times in seconds, rates per hour. The range
    of each field is in :data:`DETECTOR_FIELDS`, which ``__post_init__`` checks against.

    Attributes:
        channels: the statistics watched; a fault is any one confirmed.
        confirm_samples: a fault is confirmed after this many consecutive samples above a
            threshold (1..1000; default 10 = 0.1 s at 100 Hz).
        free_run_horizon: the free run restarts from measurements every this many samples
            (0 = never; else more than the model's n_hist; default 30 = 0.3 s). A model run
            on its own outputs can wander into a state it never saw in training (in the
            simulator: the inflow of a climb, which it cannot see, drove the free-running rpm
            10 % off within 0.4 s, on some motors and not others) and stay there; restarting
            bounds how long any such error lasts. 0.3 s is several motor time constants, so a
            steady offset still shows (about 60 % of it, measured: docs/evaluation.md).
        spool_up_s: grace after a motor (re)starts predicting, rises above idle or comes back
            into the envelope (0..10 s; default 0.5 s).
        idle_throttle: below it the residuals are undefined (DESIGN.md: 0.1).
        rpm_floor, power_floor_w: the smallest denominators of the watched statistics (rpm,
            W; defaults 1,000 rpm and 50 W, about half an X500 motor's hover power).
            DESIGN.md's floors (300 rpm, 2 W) keep the thesis' per-sample errors finite; a
            statistic that must stay below a threshold for hours needs more: near idle a
            motor draws a few watts, and the same watt of sensor noise that is 1 % at hover
            would be 50 % there, and a braking motor's power passes through zero. The
            per-sample errors reported alongside keep DESIGN's floors.
        telemetry_timeout_s: no reading for longer than this is ``telemetry_lost`` (0.1 s);
            another motor's smoothed value older than this never votes in the common mode.
        setpoint_timeout_s: a reading paired with a set-point older than this is
            ``command_lost`` (> 0; default 0.05 s: five periods of a 100 Hz command stream,
            and PX4 sends DroneCAN RawCommand faster than that). Pairing a reading with a
            stale command would compare the motor with a throttle it no longer receives.
        not_monitoring_s: a motor whose throttle is at or above idle (or, without a fresh
            set-point, whose rpm is at least ``rpm_floor``) and that has not been in a
            deciding state for this long is ``not_monitoring`` (> ``spool_up_s``; default
            3 s, about 1 s more than the warm-up: n_hist + 1 samples, the grace and the
            longest smoothing window).
        common_cause_window_s: faults confirmed on at least ceil(n/2) + 1 motors within this
            window (s; default 1 s) are reported as one ``common_cause`` event: a battery, bus
            or telemetry failure, not that many motor faults at once.
        clock_step_s: an input more than this far (s) behind the newest time seen is a clock
            step: the pipeline re-anchors its time base and reports ``time_step`` (default
            0.25 s: far beyond a late-arriving frame, and short enough that a stepped clock
            costs one warm-up, not blindness).
        stall_throttle, stall_rpm: a motor commanded at or above ``stall_throttle`` (default
            0.2) for longer than ``spool_up_s`` whose rpm stays below ``stall_rpm`` (default
            1,000 rpm; 0 turns the rule off) for ``confirm_samples`` readings has stopped: a
            fault (channel ``stall``), judged with no model and so also outside the envelope.
            A failing motor's command rises to saturation within about 0.1 s in closed loop
            (docs/evaluation.md), beyond the model's throttle envelope, where the channels
            abstain; a stopped rotor is physics the model is not needed for. The healthy X500
            at 0.2 throttle or more spins at 1,943 rpm at least (10-readings maxima over 3
            simulated hours, on a quarter-charged battery and on the 16 V stand): half of that,
            rounded down. ``companion train calibrate`` and ``adapt`` check it against the
            airframe's own healthy data.
        envelope_margin: fraction of each envelope range allowed beyond it (0..0.5).
        error_jump: this many error-counter increments within ``error_window_s`` make the
            readings ``sensor_invalid`` (>= 1; default 5 in 1 s).
        error_window_s: see ``error_jump``.
        rpm_range, voltage_range, current_range, temperature_range: physically possible
            readings (rpm, V, A, degC); outside them a reading is ``sensor_invalid``.
        target_false_faults_per_hour: what calibration sets thresholds for, per vehicle
            (default 1e-3: one confirmed false fault per 1,000 flight hours).
        n_motors: motors per vehicle, to share the target rate among them.
        block_s: calibration block length (s) for the extreme-value fit.
        load: the airframe's motor, ESC and propeller constants the ``load`` channels read
            (:class:`companion.detect.load.LoadModel`; default the X500's).
        torque_smoothing: the torque channels' windows take the mean of each reading's
            torque error and the ones before it, this many in all (1..10; default 4): their
            window then telescopes to the rotor's mean speed over its last readings against
            that over its first, not to two single readings, which a shaking rotor moves
            (:mod:`companion.detect.load`, "A shaking rotor"). 1 is the plain window; a
            calibration written without the key was fitted with 1 and keeps it.
        thermal: the ESC's thermal constants the ``thermal`` channels read
            (:class:`companion.detect.thermal.ThermalModel`; default the simulated X500's).
    """

    channels: tuple[Channel, ...] = DEFAULT_CHANNELS
    confirm_samples: int = 10
    free_run_horizon: int = 30
    spool_up_s: float = 0.5
    idle_throttle: float = 0.1
    rpm_floor: float = 1000.0
    power_floor_w: float = 50.0
    telemetry_timeout_s: float = 0.1
    setpoint_timeout_s: float = 0.05
    not_monitoring_s: float = 3.0
    common_cause_window_s: float = 1.0
    clock_step_s: float = 0.25
    stall_throttle: float = 0.2
    stall_rpm: float = 1000.0
    envelope_margin: float = 0.02
    error_jump: int = 5
    error_window_s: float = 1.0
    rpm_range: tuple[float, float] = (0.0, 60_000.0)
    voltage_range: tuple[float, float] = (1.0, 60.0)
    current_range: tuple[float, float] = (-200.0, 400.0)
    temperature_range: tuple[float, float] = (-40.0, 150.0)
    target_false_faults_per_hour: float = 1e-3
    n_motors: int = 4
    block_s: float = 10.0
    load: LoadModel = field(default_factory=LoadModel)
    torque_smoothing: int = 4
    thermal: ThermalModel = field(default_factory=ThermalModel)
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.channels:
            raise ConfigError("the detector needs at least one channel")
        for c in self.channels:
            c.check()
        names = [c.name for c in self.channels]
        if len(set(names)) != len(names):
            raise ConfigError(f"duplicate channels: {names}")
        for key, spec in DETECTOR_FIELDS.items():
            value = getattr(self, key)
            if spec.kind in ("int", "float") and not spec.admits(value):
                raise ConfigError(
                    f"detector config: {key} = {value!r} is outside {range_text(spec)}"
                )
        if not self.not_monitoring_s > self.spool_up_s:
            raise ConfigError(
                f"detector config: not_monitoring_s ({self.not_monitoring_s:g} s) must be "
                f"longer than spool_up_s ({self.spool_up_s:g} s)"
            )
        if not self.idle_throttle <= self.stall_throttle:
            raise ConfigError(
                f"detector config: stall_throttle ({self.stall_throttle:g}) must be at least "
                f"idle_throttle ({self.idle_throttle:g})"
            )

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"] = [asdict(c) for c in self.channels]
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> DetectorConfig:
        try:
            kw = dict(d)
            kw["channels"] = tuple(Channel(**c) for c in kw.get("channels", ()))
            if isinstance(kw.get("load"), Mapping):
                kw["load"] = LoadModel(**kw["load"])
            if isinstance(kw.get("thermal"), Mapping):
                kw["thermal"] = ThermalModel(**kw["thermal"])
            # its thresholds were fitted to the windows it was written with: before the key,
            # the plain ones
            kw.setdefault("torque_smoothing", 1)
            for key in ("rpm_range", "voltage_range", "current_range", "temperature_range"):
                if key in kw:
                    kw[key] = tuple(float(v) for v in kw[key])
            return cls(**kw)
        except TypeError as exc:
            raise ConfigError(f"detector config: {exc}") from exc


DETECTOR_FIELDS: Final[Mapping[str, Spec]] = bind(
    DetectorConfig,
    {
        "channels": Spec(
            "object",
            "the statistics watched (Channel, each checked by Channel.check); a fault is any one "
            "confirmed; at least one, no two alike",
        ),
        "confirm_samples": Spec(
            "int",
            "a fault is confirmed after this many consecutive samples above a threshold",
            unit="samples",
            low=1,
            high=1000,
        ),
        "free_run_horizon": Spec(
            "int",
            "the free run restarts from measurements every this many samples; 0 = never",
            unit="samples",
            low=0,
            high=100_000,
        ),
        "spool_up_s": Spec(
            "float",
            "grace after a motor (re)starts predicting, rises above idle or comes back into the "
            "envelope",
            unit="s",
            low=0.0,
            high=10.0,
        ),
        "idle_throttle": Spec(
            "float", "below it the residuals are undefined", low=0.0, high=1.0, high_open=True
        ),
        "rpm_floor": Spec(
            "float",
            "the smallest rpm denominator of the watched statistics",
            unit="rpm",
            low=0.0,
            low_open=True,
        ),
        "power_floor_w": Spec(
            "float",
            "the smallest power denominator of the watched statistics",
            unit="W",
            low=0.0,
            low_open=True,
        ),
        "telemetry_timeout_s": Spec(
            "float",
            "no reading for longer than this is telemetry_lost",
            unit="s",
            low=0.0,
            low_open=True,
        ),
        "setpoint_timeout_s": Spec(
            "float",
            "a reading paired with a set-point older than this is command_lost",
            unit="s",
            low=0.0,
            low_open=True,
        ),
        "not_monitoring_s": Spec(
            "float",
            "a spinning motor not in a deciding state for this long is not_monitoring; longer "
            "than spool_up_s",
            unit="s",
            low=0.0,
            low_open=True,
        ),
        "common_cause_window_s": Spec(
            "float",
            "faults on most motors within this window are one common_cause event",
            unit="s",
            low=0.0,
        ),
        "clock_step_s": Spec(
            "float",
            "an input this far behind the newest time seen is a clock step",
            unit="s",
            low=0.0,
            low_open=True,
        ),
        "stall_throttle": Spec(
            "float",
            "a motor commanded at least this high whose rpm stays below stall_rpm has stopped; "
            "at least idle_throttle",
            low=0.0,
            high=1.0,
        ),
        "stall_rpm": Spec(
            "float",
            "below it a motor commanded at stall_throttle or more has stopped; 0 = off",
            unit="rpm",
            low=0.0,
            high=60_000.0,
        ),
        "envelope_margin": Spec(
            "float", "fraction of each envelope range allowed beyond it", low=0.0, high=0.5
        ),
        "error_jump": Spec(
            "int",
            "this many error-counter increments within error_window_s make the readings "
            "sensor_invalid",
            low=1,
        ),
        "error_window_s": Spec("float", "see error_jump", unit="s", low=0.0, low_open=True),
        "rpm_range": Spec("floats", "physically possible readings (low, high)", unit="rpm"),
        "voltage_range": Spec("floats", "physically possible readings (low, high)", unit="V"),
        "current_range": Spec("floats", "physically possible readings (low, high)", unit="A"),
        "temperature_range": Spec(
            "floats", "physically possible readings (low, high)", unit="degC"
        ),
        "target_false_faults_per_hour": Spec(
            "float",
            "the rate of confirmed false faults per vehicle that calibration sets thresholds for",
            unit="1/h",
            low=0.0,
            high=1.0,
            low_open=True,
            high_open=True,
        ),
        "n_motors": Spec(
            "int", "motors per vehicle, to share the target rate among them", low=1, high=16
        ),
        "block_s": Spec(
            "float",
            "calibration block length for the extreme-value fit",
            unit="s",
            low=0.0,
            low_open=True,
        ),
        "load": Spec("object", "the motor, ESC and propeller constants (LoadModel checks them)"),
        "torque_smoothing": Spec(
            "int",
            "the torque channels' windows take the mean of this many readings' errors",
            unit="readings",
            low=1,
            high=10,
        ),
        "thermal": Spec("object", "the ESC's thermal constants (ThermalModel checks them)"),
        "extra": Spec("object", "anything else the calibration file carries, kept as written"),
    },
)
"""Every :class:`DetectorConfig` field's meaning, unit and range, the one statement of what
``__post_init__`` accepts (the rules between fields, and the channels', are its own). There is no
``[detector]`` table in the params file: these come from the calibration file only."""
