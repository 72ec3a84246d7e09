"""The corrupted-input suite: truncations at 100+ offsets and random byte flips of each format
(ULog, tlog, CSV recording, input log) never produce a traceback: each replay gives a report
or a specific error naming the file, never an internal error."""

from __future__ import annotations

import random
from pathlib import Path

import jsonschema
import pytest
from test_replay import FIXTURE, SCHEMA, shared

from companion.replay.run import Options, replay_job

OFFSETS = 100
FLIPS = 40


def _check(path: Path) -> str:
    report = replay_job(str(path), Options())
    if "error" in report:
        assert not report["error"].startswith("internal error"), report["error"]
        assert str(path) in report["error"] or path.name in report["error"], report["error"]
        return "error"
    jsonschema.validate(report, SCHEMA)
    return "report"


def _sources(tmp_path: Path) -> dict[str, bytes]:
    from companion.cli import main  # noqa: PLC0415

    csv = tmp_path / "pred.csv"
    small_tlog = tmp_path / "small.tlog"
    small_tlog.write_bytes(FIXTURE.read_bytes()[:24_000])
    assert main(["replay", str(small_tlog), "--csv", str(csv), "--json", "-"]) in (0, 4)
    from test_replay import _live_run  # noqa: PLC0415

    inputs, _ = _live_run(tmp_path)
    lines = inputs.read_bytes().splitlines(keepends=True)
    return {
        "tlog": small_tlog.read_bytes(),
        "csv": csv.read_bytes()[:30_000],
        "input_log": b"".join(lines[:600]),
    }


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    return _sources(tmp_path_factory.mktemp("sources"))


@pytest.mark.parametrize("fmt", ["tlog", "csv", "input_log", "ulog"])
def test_truncations_never_trace_back(fmt: str, sources: dict[str, bytes], tmp_path: Path) -> None:
    data = shared("fmu_v5_empty_esc_status.ulg").read_bytes() if fmt == "ulog" else sources[fmt]
    rng = random.Random(fmt)
    cuts = sorted({0, 1, 7, 15, 16, 17, *(rng.randrange(len(data)) for _ in range(OFFSETS))})
    outcomes = []
    for k, cut in enumerate(cuts):
        p = tmp_path / f"cut{k}.{fmt}"
        p.write_bytes(data[:cut])
        outcomes.append(_check(p))
    assert len(cuts) >= OFFSETS
    assert "report" in outcomes, "a long enough prefix still replays"
    assert outcomes[0] == "error"  # the empty file


@pytest.mark.parametrize("fmt", ["tlog", "csv", "input_log", "ulog"])
def test_byte_flips_never_trace_back(fmt: str, sources: dict[str, bytes], tmp_path: Path) -> None:
    data = shared("fmu_v5_empty_esc_status.ulg").read_bytes() if fmt == "ulog" else sources[fmt]
    rng = random.Random(f"flip-{fmt}")
    for k in range(FLIPS):
        broken = bytearray(data)
        for _ in range(1 + k % 4):
            broken[rng.randrange(len(broken))] ^= 1 << rng.randrange(8)
        p = tmp_path / f"flip{k}.{fmt}"
        p.write_bytes(bytes(broken))
        _check(p)


def test_time_going_backwards_and_duplicates_are_named(tmp_path: Path) -> None:
    from companion.io.logs.tlog import ESC_STATUS, esc_status_payload, pack_frame, tlog_record  # noqa: PLC0415

    stamps = [1_000_000, 1_010_000, 1_010_000, 1_005_000, 1_020_000]
    out = b"".join(
        tlog_record(s, pack_frame(ESC_STATUS, esc_status_payload(k, 0, (4000,) * 4,
                                                                   (16.0,) * 4, (4.0,) * 4)))
        for k, s in enumerate(stamps)
    )  # fmt: skip
    p = tmp_path / "steps.tlog"
    p.write_bytes(out)
    report = replay_job(str(p), Options())
    assert "error" not in report
    joined = " ".join(report["warnings"])
    assert "backwards" in joined
    assert "duplicated" in joined
