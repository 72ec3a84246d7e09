"""The DroneCAN rig: end to end through ``companion dataset rig``, the pairing of commands and
readings, Ctrl-C and cancellation, real time, and agreement with ``companion dataset sim``.

Virtual-time runs never sleep; the real-time ones are a fraction of a second each.
"""

from __future__ import annotations

import asyncio
import itertools
import math
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from numpy.typing import NDArray

from companion.cli import main
from companion.dataset import rig
from companion.dataset.rig import RigConfig, RigError, run_rig, run_rig_async
from companion.io.dronecan import (
    CMD_MAX,
    Decoder,
    RawCommand,
    encode_raw_command,
    feed_message,
    frame_to_message,
)
from companion.io.dronecan.can_bus import open_bus
from companion.io.logs.recording import read_recording
from companion.sim import profiles
from companion.sim.scenario import simulate_recordings
from companion.sitl.esc_nodes import EscNodeConfig, VirtualClock

_names = itertools.count()
FIELDS = ("rpm", "voltage", "current", "temperature")


def channel() -> str:
    return f"test-rig-{next(_names)}"


def body(path: Path) -> list[str]:
    """The rows of a recording (its metadata names a private bus channel per run)."""
    return [line for line in path.read_text().splitlines() if not line.startswith("#")]


def test_dataset_rig_end_to_end_in_virtual_time(tmp_path: Path) -> None:
    args = ["dataset", "rig", "--profile", "constant:0.5", "--duration", "3"]
    args += ["--nodes", "20,21", "--conditions", "T,D2", "--seed", "1", "--quiet"]
    assert main([*args, "-o", str(tmp_path / "a")]) == 0
    (path,) = (tmp_path / "a").iterdir()
    assert path.name == "constant_0.5_rig_T-D2_s1.csv"
    rec = read_recording(path)
    meta = rec.metadata
    assert meta["source"] == "DroneCAN rig"
    assert str(meta["can"]).startswith("virtual:")
    assert (meta["node_ids"], meta["profile"], meta["seed"], meta["clock"]) == (
        "20,21",
        "constant_0.5",
        1.0,
        "virtual",
    )
    assert rec.motors == (0, 1)
    for motor, label in ((0, "T"), (1, "D2")):
        rows = rec.motor(motor)
        assert 295 <= len(rows) <= 300  # 3 s at 100 Hz, a frame lost now and then
        assert set(rows["label"]) == {label}
        assert set(rows["throttle"]) == {
            round(round(0.5 * CMD_MAX) / CMD_MAX, 6)
        }  # 6 decimals in the file
        t = rows["t"]
        assert 0.0 <= t[0] < 0.011
        assert t[-1] < 3.0
        assert np.all(np.diff(t) > 0)
        assert rows["rpm"][-100:].mean() == pytest.approx(6170, rel=0.05)  # 0.5 on 16 V
    # the same seed gives the same recording
    assert main([*args, "-o", str(tmp_path / "b")]) == 0
    assert body(path) == body(tmp_path / "b" / path.name)


def test_the_throttle_column_is_the_newest_command_at_or_before_the_reading(
    tmp_path: Path,
) -> None:
    profile = profiles.random_profile(4, 3.0)  # a new set-point at every sample
    config = RigConfig(nodes=(EscNodeConfig(20), EscNodeConfig(21, 1)), seed=2)
    result = run_rig(profile, config, tmp_path / "r.csv")
    rec = read_recording(tmp_path / "r.csv")
    assert result.rows == len(rec)
    sent = np.round(np.round(profile.throttle[:, 0] * CMD_MAX) / CMD_MAX, 6)
    # commands go out at t0 + k / 100 in virtual time: sample k is in force until k + 1
    k = np.floor((rec["t"] - profile.t[0]) * profile.rate_hz + 1e-9).astype(int)
    np.testing.assert_array_equal(rec["throttle"], sent[k])
    assert len(np.unique(rec["throttle"])) > 100


def _raw_commands(bus: can.BusABC) -> list[tuple[int, ...]]:
    decoder, out = Decoder(), []
    while (msg := bus.recv(0.0)) is not None:
        tr = feed_message(decoder, msg)
        if tr is not None and isinstance(tr.message, RawCommand):
            out.append(tr.message.cmd)
    return out


def test_ctrl_c_stops_the_motors_and_keeps_the_recording(tmp_path: Path) -> None:
    name = channel()
    monitor = open_bus(f"virtual:{name}")  # hears everything the rig sends
    profile = profiles.constant_profile(0.6, 5.0)
    calls = [0]

    def interrupt(_done: int) -> None:  # Ctrl-C two seconds in
        calls[0] += 1
        if calls[0] == 2:
            raise KeyboardInterrupt

    config = RigConfig(nodes=(EscNodeConfig(20),), can=f"virtual:{name}")
    result = run_rig(profile, config, tmp_path / "r.csv", progress=interrupt)
    commands = _raw_commands(monitor)
    monitor.shutdown()
    assert result.interrupted
    assert commands[-3:] == [(0,), (0,), (0,)]
    assert set(commands[:-3]) == {(round(0.6 * CMD_MAX),)}
    assert len(commands) == 201 + 3  # samples 0 to 200: the clock ran up to 2.0 s inclusive
    rec = read_recording(tmp_path / "r.csv")
    assert rec.skipped == 0
    assert 195 <= len(rec) <= 201
    assert rec["t"][-1] < 2.01


def test_ctrl_c_in_the_command_returns_130_and_keeps_the_rows(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    class Interrupted(VirtualClock):
        def run_until(self, t_end: float, *, max_events: int = 10_000_000) -> None:
            super().run_until(min(t_end, 1.5), max_events=max_events)
            if t_end > 1.5:
                raise KeyboardInterrupt

    monkeypatch.setattr(rig, "VirtualClock", Interrupted)
    args = ["dataset", "rig", "--profile", "constant:0.3", "--duration", "4", "--nodes", "20"]
    assert main([*args, "-o", str(tmp_path), "--quiet"]) == 130
    assert "zero commands sent" in capsys.readouterr().err
    (path,) = tmp_path.iterdir()
    rec = read_recording(path)
    assert 140 <= len(rec) <= 150  # 1.5 s
    assert rec.skipped == 0


def test_cancelling_a_real_time_run_keeps_a_readable_recording(tmp_path: Path) -> None:
    profile = profiles.constant_profile(0.4, 5.0)
    config = RigConfig(nodes=(EscNodeConfig(20),), clock="wall")
    path = tmp_path / "r.csv"

    async def run() -> rig.RigResult:
        task = asyncio.create_task(run_rig_async(profile, config, path))
        loop = asyncio.get_running_loop()
        deadline = loop.time() + 3.0
        # cancel once some rows are on disk (bounded: the run itself lasts 5 s)
        while not path.exists() or len(path.read_bytes().splitlines()) < 30:
            assert loop.time() < deadline
            await asyncio.sleep(0.01)
        task.cancel()
        return await task

    result = asyncio.run(run())
    assert result.interrupted
    rec = read_recording(path)
    assert rec.skipped == 0
    assert len(rec) == result.rows
    assert 10 <= len(rec) < 400
    assert result.commands >= 3  # the zero commands at least


def test_a_short_real_time_run(tmp_path: Path) -> None:
    args = ["dataset", "rig", "--profile", "constant:0.4", "--duration", "0.5", "--nodes", "20"]
    assert main([*args, "--clock", "wall", "-o", str(tmp_path), "--quiet"]) == 0
    (path,) = tmp_path.iterdir()
    rec = read_recording(path)
    assert rec.metadata["clock"] == "wall"
    assert 35 <= len(rec) <= 51  # 50 at 100 Hz, a loaded machine may lose a few
    assert np.all(np.diff(rec["t"]) > 0)
    assert rec["t"][0] >= 0.0
    assert rec["t"][-1] < 0.5
    assert set(rec["throttle"]) == {round(round(0.4 * CMD_MAX) / CMD_MAX, 6)}


def test_another_commander_on_the_bus_aborts_the_run(tmp_path: Path) -> None:
    name = channel()
    profile = profiles.constant_profile(0.2, 3.0)
    config = RigConfig(nodes=(EscNodeConfig(20),), clock="wall", can=f"virtual:{name}")

    async def run() -> None:
        flight_controller = open_bus(f"virtual:{name}")
        rig = asyncio.create_task(run_rig_async(profile, config, tmp_path / "r.csv"))
        try:
            for tid in range(100):  # bounded: the rig aborts within a few of these
                if rig.done():
                    break
                frames = encode_raw_command(RawCommand((100,)), node_id=1, transfer_id=tid)
                flight_controller.send(frame_to_message(frames[0]))
                await asyncio.sleep(0.01)
            await rig
        finally:
            flight_controller.shutdown()

    with pytest.raises(RigError, match="another node"):
        asyncio.run(run())
    assert read_recording(tmp_path / "r.csv").skipped == 0


def test_hardware_needs_yes_and_a_bus(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    args = ["dataset", "rig", "--can", "socketcan:nocan7", "--nodes", "20", "-o", str(tmp_path)]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "REAL motors" in err
    assert "--yes" in err
    assert main([*args, "--yes", "--quiet"]) == 1
    assert "ip link set nocan7 up" in capsys.readouterr().err
    assert main([*args, "--yes", "--clock", "virtual"]) == 1
    assert "real time" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("extra", "says"),
    [
        (["--conditions", "T,T,T"], "one per node"),
        (["--conditions", "X9"], "unknown 'X9'"),
        (["--nodes", "20,20"], "differ"),
        (["--esc-index", "0,0,1,2"], "share an ESC index"),
        (["--slice", "5:2"], "A < B"),
    ],
)
def test_bad_arguments_say_why(
    extra: list[str], says: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["dataset", "rig", "-o", str(tmp_path), *extra]) == 1
    assert says in capsys.readouterr().err


# -- agreement with companion dataset sim ------------------------------------------------------


def steady_stats(columns: dict[str, NDArray[Any]], settle_s: float = 1.0) -> dict[str, Any]:
    """Per field: the mean over the steady rows (throttle unchanged for ``settle_s``), and the
    standard deviation about each steady stretch's own mean, pooled (the noise, ripple and
    vibration, not the spread between throttle levels)."""
    t, u = columns["t"], columns["throttle"]
    change = np.r_[True, np.abs(np.diff(u)) > 1e-6]
    segment = np.cumsum(change)
    since = t - t[change][segment - 1]
    keep = since >= settle_s
    out: dict[str, Any] = {"rows": int(keep.sum())}
    for name in FIELDS:
        x, seg = columns[name][keep], segment[keep]
        means = np.bincount(seg, x) / np.maximum(np.bincount(seg), 1)
        out[name] = (float(x.mean()), float((x - means[seg]).std()))
    return out


def test_rig_and_simulator_agree_statistically(tmp_path: Path) -> None:
    # seconds 60-120 of the training profile, a healthy and a damaged propeller, seed 0
    profile = profiles.training_profile(seed=0).window(60.0, 119.995)
    conditions = ["T", "D2"]
    sim = simulate_recordings(profile, conditions, mode="bench", seed=0)
    nodes = tuple(EscNodeConfig(20 + i, esc_index=i, condition=c) for i, c in enumerate(conditions))
    run_rig(profile, RigConfig(nodes=nodes, seed=0), tmp_path / "rig.csv")
    rig = read_recording(tmp_path / "rig.csv")
    table = {}
    for i in range(len(conditions)):
        a = steady_stats(sim[i].motor(0))
        b = steady_stats(rig.motor(i).columns)
        assert min(a["rows"], b["rows"]) > 3000  # most of the minute is steady
        for name in FIELDS:
            (mean_a, sd_a), (mean_b, sd_b) = a[name], b[name]
            table[conditions[i], name] = (mean_b / mean_a - 1, sd_b / sd_a - 1)
    worst_mean = max(abs(m) for m, _ in table.values())
    worst_sd = max(abs(s) for _, s in table.values())
    assert worst_mean < 0.02, table
    assert worst_sd < 0.10, table
    # and the comparison can tell conditions apart: the damaged propeller's current varies
    # several times more than the healthy one's
    t_sd = steady_stats(rig.motor(0).columns)["current"][1]
    d2_sd = steady_stats(sim[1].motor(0))["current"][1]
    assert not math.isclose(t_sd, d2_sd, rel_tol=0.10)


def test_a_condition_that_appears_mid_run_is_labelled_from_its_onset(tmp_path: Path) -> None:
    args = ["dataset", "rig", "--profile", "constant:0.5", "--duration", "2", "--nodes", "20"]
    args += ["--conditions", "D2", "--onset", "1", "-o", str(tmp_path), "--quiet"]
    assert main(args) == 0
    (path,) = tmp_path.iterdir()
    rec = read_recording(path)
    assert rec.metadata["fault_onset_s"] == 1.0
    labels, t = rec["label"], rec["t"]
    assert set(labels[t < 0.99]) == {"T"}
    assert set(labels[t > 1.01]) == {"D2"}
    # the damaged propeller shakes the current measurement once it is on
    assert rec["current"][t > 1.5].std() > 2 * rec["current"][(t > 0.5) & (t < 0.99)].std()
