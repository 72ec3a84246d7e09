"""The fault-injection campaign (issue 27, deliverable 7), every scenario at one seed: every
failure mode x every flight phase, healthy and with each real fault striking motor 2 during
it (companion.campaign; the full size, 20 seeds, is ``companion evaluate faults``, its table
in docs/evaluation.md).

Each run is the real chain in virtual time: DroneCAN frames from simulated ESC nodes through
the TelemetryDecoder, the Session, the shipped Pipeline and the response stage, the mock PX4's
MAVLink bytes through the service's source gate, the MQTT outbox into the ground station's
state, the flight recorder. The targets: no false action and no false fault anywhere; every
real fault confirmed (and acted on where a command can get through) where the mode leaves it
observable; the blindness named where it does not; at most one state STATUSTEXT per kind a
second; no kept MQTT event lost, all in order.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path

import pytest

from companion.campaign.modes import FAULT_MOTOR, FAULTS, MODES
from companion.campaign.phases import PHASES
from companion.campaign.report import Row, judge, summarise, table
from companion.campaign.runner import (
    Run,
    Scenario,
    run_campaign,
    run_from_json,
    run_to_json,
    scenarios,
)
from companion.campaign.world import AT, FAULT_DELAY_S, World
from companion.detect.stream import Pipeline

SEED = 1


@pytest.fixture(scope="module")
def campaign() -> tuple[list[Run], dict[str, Row]]:
    cells = scenarios(list(PHASES), list(MODES), [None, *FAULTS])
    runs = list(run_campaign(cells, [SEED], jobs=os.cpu_count() or 2))
    return runs, summarise(runs)


def test_the_campaign_is_large_enough() -> None:
    # issue 27: at least 15 failure modes beside the control, 5 phases, 3 real faults
    assert len([m for m in MODES if m != "none"]) >= 15
    assert set(PHASES) == {"climb", "cruise", "descent", "hover", "landing"}
    assert set(FAULTS) == {"motor_stop", "prop_loss", "D2"}


@pytest.mark.parametrize("mode", list(MODES))
def test_every_scenario_meets_the_targets(
    campaign: tuple[list[Run], dict[str, Row]], mode: str
) -> None:
    _, rows = campaign
    row = rows[mode]
    assert row.runs == len(PHASES) * (1 + len(FAULTS))
    assert row.problems == [], "\n".join(row.problems)
    assert row.false_actions == 0
    assert row.false_faults == 0
    if not MODES[mode].blind:
        assert row.detected == row.fault_runs


def test_the_control_flies_with_a_fresh_vehicle_state_and_acts_on_every_fault(
    campaign: tuple[list[Run], dict[str, Row]],
) -> None:
    runs, rows = campaign
    control = [r for r in runs if r.scenario.mode == "none"]
    # the MAVLink path works: the state the stage judges is fresh, so a fault is acted on,
    # the mock PX4 accepts the command; in the last metres of a landing the parachute is
    # refused by its interlock (below its safe height), and said
    assert all(not r.outcome.kinds.get("vehicle_stale") for r in control)
    row = rows["none"]
    assert row.fault_runs == len(PHASES) * len(FAULTS)
    assert row.acted == (len(PHASES) - 1) * len(FAULTS)
    assert sum(row.blocked.values()) == len(FAULTS)
    for r in control:
        if r.scenario.fault is not None and r.scenario.phase != "landing":
            assert r.outcome.results[-1] == "accepted", r.outcome.results
        elif r.scenario.fault is not None:
            assert "below_min_height" in r.outcome.blocked[0][1]


def test_the_judge_catches_what_it_is_for(campaign: tuple[list[Run], dict[str, Row]]) -> None:
    # planted: a healthy run with an action, a fault run that missed, a dropped kept event
    runs, _ = campaign
    healthy = copy.deepcopy(
        next(r for r in runs if r.scenario.mode == "none" and r.scenario.fault is None)
    )
    faulty = copy.deepcopy(
        next(r for r in runs if r.scenario.mode == "none" and r.scenario.fault == "D2")
    )
    healthy.outcome.actions.append(("parachute", "fault", (1,), 0.5))
    assert judge(healthy).false_action
    faulty.outcome.faults[:] = [(3, 0.4)]
    v = judge(faulty)
    assert v.false_fault
    assert not v.detected
    assert v.problems
    faulty.outcome.mqtt_dropped["fault"] = 1
    assert any("MQTT dropped" in p for p in judge(faulty).problems)
    healthy.outcome.statustext_peak["rate_too_low"] = 3
    assert any("STATUSTEXT" in p for p in judge(healthy).problems)


def test_the_table_has_a_row_per_mode(campaign: tuple[list[Run], dict[str, Row]]) -> None:
    _, rows = campaign
    text = table(rows, 1)
    for mode in MODES:
        assert f"| {mode} | 1 |" in text


def test_the_runs_file_gives_the_same_table(campaign: tuple[list[Run], dict[str, Row]]) -> None:
    runs, rows = campaign
    back = [run_from_json(run_to_json(r)) for r in runs]
    assert back == runs
    assert table(summarise(back), 1) == table(rows, 1)


def test_a_scenario_is_deterministic_whatever_the_jobs(
    campaign: tuple[list[Run], dict[str, Row]],
) -> None:
    # the same cells again, one at a time (the fixture ran them two at a time): the same outcomes
    runs, _ = campaign
    cells = scenarios(["descent"], ["stall 0.2 s", "silent ESC"], [None, "prop_loss"])
    again = {r.scenario: r.outcome for r in run_campaign(cells, [SEED], jobs=1)}
    before = {r.scenario: r.outcome for r in runs if r.scenario in again}
    assert before.keys() == again.keys()
    for key, out in again.items():
        assert out.actions == before[key].actions
        assert out.faults == before[key].faults
        assert out.kinds == before[key].kinds


def test_the_operators_picture_after_a_60_s_broker_outage(tmp_path: Path) -> None:
    """Issue 27's target: with the broker down 60 s during a flight that has a fault, the
    ground station shows the fault, the action and its ack after reconnect, in order."""
    world = World(PHASES["hover"], SEED, Pipeline.from_files(), tmp_path)
    world.sim.run(AT - 1e-6)
    world.forked("outage")
    world.broker.down(AT, AT + 60.0)
    seen_during: list[int] = []
    world.sim.clock.call_at(AT + 59.0, lambda: seen_during.append(len(world.broker.fleet.alerts)))
    out = world.run(AT + 61.0, "D2", FAULT_MOTOR)
    assert seen_during == [0], "nothing reaches the ground while the broker is down"
    faults = [t for m, t in out.faults if m == FAULT_MOTOR]
    assert faults
    assert faults[0] >= FAULT_DELAY_S
    alerts = out.alerts
    fault_i = next(i for i, a in enumerate(alerts) if a.startswith(f"motor {FAULT_MOTOR}: fault"))
    decided_i = next(i for i, a in enumerate(alerts) if "parachute (attempt 1): decided" in a)
    acked_i = next(i for i, a in enumerate(alerts) if "parachute (attempt 1): accepted" in a)
    assert fault_i < decided_i < acked_i, alerts
    assert out.mqtt_order_ok
    assert not any(
        "MQTT" in p
        for p in judge(Run(Scenario("hover", "broker down", "D2"), SEED, out, 0.0)).problems
    )
    world.sim.close()
