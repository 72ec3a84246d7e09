"""The diagnosis rules (companion/detect/diagnosis.py) and their scoring."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pytest

from companion.analysis.diagnosis_score import diagnosis_score, diagnosis_table, true_thrust_loss
from companion.detect.config import DEFAULT_CHANNELS, STALL
from companion.detect.diagnosis import (
    UNDIAGNOSED,
    Diagnosis,
    diagnose,
    loss_from_torque,
    thrust_loss,
)
from companion.respond.policy import from_detector

NAMES = [c.name for c in DEFAULT_CHANNELS]
TAUS = [0.77, 0.09, 0.18, 0.13, 0.05, 0.3, 0.2, 0.06, 0.04, 0.33]


def _devs(**kw: float) -> list[float]:
    """Per channel deviations, NaN unless given (keys: the channel names, dots as '_')."""
    return [kw.get(n.replace(".", "_"), math.nan) for n in NAMES]


def test_stall_is_a_stopped_motor() -> None:
    d = diagnose(DEFAULT_CHANNELS, STALL, -1, _devs(), TAUS)
    assert (d.kind, d.thrust_loss_pct) == ("stopped_motor", 100.0)


def test_ripple_is_a_lost_blade() -> None:
    d = diagnose(
        DEFAULT_CHANNELS,
        "one_step.rpm.5",
        1,
        _devs(one_step_rpm_5=0.2, free_run_rpm_50=0.1, free_run_power_50=-0.2),
        TAUS,
    )
    assert d.kind == "lost_blade"
    assert 0.0 < d.thrust_loss_pct <= 100.0


def test_a_louder_damage_is_scored_as_its_blade_damage() -> None:
    truth = true_thrust_loss("D2*4")
    assert truth == pytest.approx(4.0 * true_thrust_loss("D2"))
    vs = [
        _V("D2*4", True, 10.0, {"companion": 10.4}, "blade_damage", truth - 3.0),
        _V("D2*4", True, 10.0, {"companion": 10.2}, "lost_blade", truth + 1.0),
    ]
    row = diagnosis_score(vs)["conditions"]["D2*4"]
    assert row["correct"] == 0.5
    assert row["true_thrust_loss_pct"] == pytest.approx(truth)
    assert row["severity_error_max"] == pytest.approx(3.0)


@pytest.mark.parametrize(
    ("rpm", "power", "kind"),
    [
        (0.01, -0.05, "blade_damage"),  # unloaded a little
        (0.10, -0.30, "lost_blade"),  # unloaded a lot
        (0.03, 0.05, "weakened_magnets"),
        (-0.01, 0.08, "bearing_wear"),
        (-0.05, -0.2, "unknown"),
    ],
)
def test_the_signs_of_the_free_run_tell_the_motor_classes(
    rpm: float, power: float, kind: str
) -> None:
    d = diagnose(
        DEFAULT_CHANNELS,
        "free_run.power.50",
        1 if power > 0 else -1,
        _devs(free_run_rpm_50=rpm, free_run_power_50=power),
        TAUS,
    )
    assert d.kind == kind, d


def test_the_confirming_side_decides_where_its_own_value_is_missing() -> None:
    # free_run.rpm confirmed above; the power error is down: blade damage or lost blade
    d = diagnose(DEFAULT_CHANNELS, "free_run.rpm.50", 1, _devs(free_run_power_50=-0.02), TAUS)
    assert d.kind == "blade_damage"
    # and below with power up: bearing wear
    d = diagnose(DEFAULT_CHANNELS, "free_run.rpm.50", -1, _devs(free_run_power_50=0.05), TAUS)
    assert d.kind == "bearing_wear"


@pytest.mark.parametrize(
    ("signal", "side", "devs", "kind"),
    [
        # D2 on the long window: 16 % less torque at its speed, a blade shortened
        ("load.torque.150", -1, {"load_torque_150": -0.16}, "blade_damage"),
        # half the torque: a lost blade, even without the ripple
        ("load.torque.10", -1, {"load_torque_10": -0.5, "load_torque_150": -0.1}, "lost_blade"),
        # the ripple says lost blade whatever the load's sign at that reading
        ("load.torque.10", 1, {"load_torque_10": 0.4, "one_step_rpm_5": 0.2}, "lost_blade"),
        # slowing far faster than its drag, the rpm falling against the model: braked
        (
            "load.torque.10",
            1,
            {"load_torque_10": 6.6, "free_run_rpm_50": -0.1, "one_step_rpm_5": 0.7},
            "stopped_motor",
        ),
        # the short window swinging beyond its own threshold: a shaking rotor
        ("load.torque.25", -1, {"load_torque_10": -0.45, "load_torque_25": -0.3}, "lost_blade"),
        # ... downwards: a step of friction (worn bearings at spool-up) swings it upwards
        ("load.torque.10", 1, {"load_torque_10": 0.5}, "bearing_wear"),
        # braked far beyond its drag on the short window, confirmed by the ripple
        (
            "one_step.rpm.5",
            1,
            {
                "one_step_rpm_5": 0.6,
                "load_torque_10": 4.5,
                "load_torque_150": 0.3,
                "free_run_rpm_50": -0.12,
            },
            "stopped_motor",
        ),
        # more torque at its speed: friction
        ("load.torque.150", 1, {"load_torque_150": 0.16}, "bearing_wear"),
        # ... unless the free run has rpm and power both up: a higher KV
        (
            "free_run.rpm.50",
            1,
            {"load_torque_150": 0.03, "free_run_rpm_50": 0.1, "free_run_power_50": 0.02},
            "weakened_magnets",
        ),
        # another channel confirmed: the longest defined load window decides
        (
            "one_step.power.150",
            1,
            {"one_step_power_150": 0.2, "load_torque_10": 0.05, "load_torque_150": -0.15},
            "blade_damage",
        ),
    ],
)
def test_the_load_signature_decides_where_it_has_a_value(
    signal: str, side: int, devs: dict[str, float], kind: str
) -> None:
    d = diagnose(DEFAULT_CHANNELS, signal, side, _devs(**devs), TAUS)
    assert d.kind == kind, d
    assert "load.torque" in d.basis or kind in ("weakened_magnets", "lost_blade", "stopped_motor")
    if kind == "lost_blade":
        assert d.thrust_loss_pct == 50.0


def test_severity_from_the_load_follows_the_blade_scaling() -> None:
    # the simulator's D2: one blade 10 mm shorter on a 127 mm radius; torque and thrust
    # coefficients the blades' mean of (117/127)^5 and ^4
    share = 117.0 / 127.0
    dq = 0.5 * (1 + share**5) - 1.0
    true_loss = 100.0 * (1.0 - 0.5 * (1 + share**4))
    assert loss_from_torque(dq) == pytest.approx(true_loss, abs=1.5)
    d = diagnose(DEFAULT_CHANNELS, "load.torque.150", -1, _devs(load_torque_150=dq), TAUS)
    assert d.thrust_loss_pct == pytest.approx(loss_from_torque(dq))
    assert loss_from_torque(0.1) == 0.0
    assert loss_from_torque(-1.2) == 100.0
    assert math.isnan(loss_from_torque(math.nan))


def test_thrust_loss_follows_the_blade_scaling() -> None:
    # a rotor at the predicted rpm drawing (0.8^5) of the power: the blade kept 80 % of its
    # span; its thrust coefficient 0.8^4 (the free run shows 0.6 of the offset)
    dp = (0.8**5 - 1.0) * 0.6
    assert thrust_loss(0.0, dp) == pytest.approx(100 * (1 - 0.8**4), abs=1e-9)
    assert thrust_loss(0.0, 0.1) == 0.0  # more torque: no loss of thrust
    assert math.isnan(thrust_loss(math.nan, -0.1))


@dataclass
class _V:
    condition: str
    faulty: bool
    onset_t: float | None
    fault_t: dict[str, float | None] = field(default_factory=dict)
    diagnosis: str = ""
    thrust_loss_pct: float | None = None


def test_confusion_matrix_counts_detections_after_onset_only() -> None:
    loss = true_thrust_loss("prop_loss")
    assert loss == pytest.approx(50.0)
    vs = [
        _V("prop_loss", True, 10.0, {"companion": 10.2}, "lost_blade", loss + 4.0),
        _V("prop_loss", True, 10.0, {"companion": 10.3}, "blade_damage", loss - 10.0),
        _V("prop_loss", True, 10.0, {"companion": 9.0}, "lost_blade", loss),  # before onset
        _V("prop_loss", True, 10.0, {"companion": None}),  # missed
        _V("motor_stop", True, 5.0, {"companion": 5.2}, "stopped_motor", 100.0),
        _V("healthy", False, None, {"companion": None}),
    ]
    s = diagnosis_score(vs)
    row = s["conditions"]["prop_loss"]
    assert row["detected"] == 2
    assert row["counts"]["lost_blade"] == 1
    assert row["correct"] == 0.5
    assert row["severity_error_max"] == pytest.approx(10.0)
    assert s["correct"] == pytest.approx(2 / 3)
    table = diagnosis_table(s)
    assert "| prop_loss | 2 |" in table
    assert "67 %" in table


@pytest.mark.parametrize(
    ("rpm", "power", "kind"),
    [
        (0.1, -0.2, "lost_blade"),  # unloaded and rippling
        (-0.3, -0.5, "stopped_motor"),  # a rotor losing its drive: rpm falling fast
        (0.05, 0.06, "weakened_magnets"),  # a ripple does not overrule the signs
    ],
)
def test_a_ripple_is_read_with_the_signs(rpm: float, power: float, kind: str) -> None:
    devs = _devs(one_step_rpm_5=0.3, free_run_rpm_50=rpm, free_run_power_50=power)
    assert diagnose(DEFAULT_CHANNELS, "one_step.rpm.5", 1, devs, TAUS).kind == kind


@pytest.mark.parametrize(
    ("signal", "side", "devs", "kind"),
    [
        # the motor's own constant below the others': weakened magnets, whatever the load says
        ("load.emf.50", -1, {"load_emf_50": -0.09, "load_torque_150": 0.02}, "weakened_magnets"),
        ("load.torque.150", 1, {"load_emf_50": -0.09, "load_torque_150": 0.09}, "weakened_magnets"),
        # within its threshold it says nothing: the torque's rule
        ("load.torque.150", 1, {"load_emf_50": -0.01, "load_torque_150": 0.16}, "bearing_wear"),
        # a shaking rotor moves it too: the lost blade's rule comes first
        (
            "load.emf.50",
            1,
            {"load_emf_50": 0.05, "load_torque_10": -0.5, "load_torque_150": -0.3},
            "lost_blade",
        ),
        # above, alone: slower than its drive, which no rule names
        ("load.emf.50", 1, {"load_emf_50": 0.06, "load_torque_150": 0.01}, "unknown"),
    ],
)
def test_the_back_emf_constant_names_weakened_magnets(
    signal: str, side: int, devs: dict[str, float], kind: str
) -> None:
    d = diagnose(DEFAULT_CHANNELS, signal, side, _devs(**devs), TAUS)
    assert d.kind == kind, d
    if kind in ("weakened_magnets", "unknown"):
        assert "back-EMF" in d.basis


def test_one_diagnosis_from_the_detector_to_the_response() -> None:
    """Issue 26: the response stage's view of a fault is the detector's record with its verdict
    on controllability added, not a second class; the reports' JSON of it is unchanged."""
    found = diagnose(DEFAULT_CHANNELS, STALL, -1, _devs(), TAUS)
    assert found.controllable is None  # the detector never judges it
    judged = from_detector(found.kind, found.thrust_loss_pct, 4)
    assert type(judged) is Diagnosis
    assert (judged.kind, judged.thrust_loss_pct, judged.controllable) == (
        "stopped_motor",
        100.0,
        False,
    )
    assert from_detector("stopped_motor", 100.0, 6).controllable is True
    assert from_detector("blade_damage", 12.0, 4).controllable is True
    assert from_detector("lost_blade", 50.0, 4).controllable is None
    assert from_detector("", math.nan, 4) is UNDIAGNOSED
    assert found.to_json() == {
        "diagnosis": "stopped_motor",
        "thrust_loss_pct": 100.0,
        "basis": "stopped while commanded to turn",
    }
