"""The C kernels against the NumPy reference and the detector engine against the Python
Pipeline, outside Python: natively under ASan + UBSan (built with gcc, and again with clang), and
cross-compiled for the Raspberry Pi (aarch64) and run under qemu. All go through
scripts/c_tests.sh on golden files written here by tests/golden/make_golden.py (the kernels) and
tests/golden/make_engine_golden.py (the engine).

A missing clang, cross compiler or qemu skips (with how to install it) on a developer's machine, but
fails when CI=true: the Pi build must never drop out of CI silently.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from conftest import require_tool

from companion import _rnn
from companion.detect import engine as eng
from companion.model import random_model, random_windows

# tests/golden is a script directory, not a package: import make_golden from it directly
sys.path.insert(0, str(Path(__file__).resolve().parent / "golden"))
import make_engine_golden
import make_golden

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "c_tests.sh"
SUMMARY = re.compile(r"^== (\w+): exit (\d+), (\d+) passed, (\d+) failed, \d+ s$", re.MULTILINE)
INSTALL = {
    "bash": "apt-get install bash",
    "gcc": "apt-get install gcc",
    "clang": "apt-get install clang",
    "aarch64-linux-gnu-gcc": "apt-get install gcc-aarch64-linux-gnu libc6-dev-arm64-cross",
    "qemu-aarch64": "apt-get install qemu-user",
}
# load, 8 error paths, auto, 2 per forward pass and 2 per stream at the very least
MIN_PASSED_PER_FILE = 14
# load, the flight, the thresholds, the filter, 16 error paths, 9 per forward pass (one ISA)
MIN_ENGINE_PASSED_PER_FILE = 29
LABELS = {"--native": "native_asan", "--clang": "clang_asan", "--aarch64": "aarch64_qemu"}


@dataclass(frozen=True)
class Golden:
    """The golden files of both programs, in one directory."""

    kernels: list[Path]
    engine: list[Path]


def require_tools(*tools: str) -> None:
    """Skip (or fail, under CI=true) naming each missing tool and how to install it."""
    for tool in tools:
        require_tool(shutil.which(tool) is not None, tool, f"install it with: {INSTALL[tool]}")


@pytest.fixture(scope="module")
def golden_files(tmp_path_factory: pytest.TempPathFactory) -> Golden:
    d = tmp_path_factory.mktemp("golden")
    return Golden(make_golden.write_all(d), make_engine_golden.write_all(d))


def _summary(out: str, label: str) -> tuple[int, int]:
    """Passed and failed of one program's run, from the script's "== LABEL: ..." line."""
    found = [m for m in SUMMARY.finditer(out) if m.group(1) == label]
    assert len(found) == 1, f"no (or more than one) summary of {label}:\n{out[-6000:]}"
    exit_code, passed, failed = (int(found[0].group(k)) for k in (2, 3, 4))
    assert exit_code == 0, f"{label} exited {exit_code}"
    return passed, failed


def run_c_tests(mode: str, golden: Golden, build_dir: Path) -> str:
    """Run the script in one mode; assert both programs passed and return the output."""
    proc = subprocess.run(
        ["bash", str(SCRIPT), mode, "--build-dir", str(build_dir), str(golden.kernels[0].parent)],
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"c_tests.sh {mode}: exit {proc.returncode}\n{out[-6000:]}"
    label = LABELS[mode]
    passed, failed = _summary(proc.stdout, label)
    assert failed == 0, out[-6000:]
    assert passed >= MIN_PASSED_PER_FILE * len(golden.kernels), f"only {passed} checks passed"
    for path in golden.kernels:
        assert f"PASS {path.name} load: ok" in proc.stdout, f"{path.name} was not checked"
    for check in ("stream filter=10", "stream filter=0", "thesis standardized", "physical"):
        assert re.search(rf"^PASS \S+ .*{check}", proc.stdout, re.MULTILINE), check

    passed, failed = _summary(proc.stdout, f"{label}_engine")
    assert failed == 0, out[-6000:]
    assert passed >= MIN_ENGINE_PASSED_PER_FILE * len(golden.engine), f"only {passed} passed"
    for path in golden.engine:
        name = re.escape(path.name)
        for check in (
            "load: ok",
            "thresholds: every statistic",
            r"baseline decisions: \d+ readings, \d+ events",
            "baseline predictions",
            "baseline statistics and deviations",
            r"baseline chunks of 1 \(cmp_engine_step\)",
            r"baseline chunks of 7 \(cmp_engine_step_ex\)",
            "baseline event buffer of",
            "error: NULL model",
            "error: step_ex with a motor out of range",
            "error: buffer misaligned",
            "error: 22 of 22 configs out of range",
            r"error: reading \d+ of motor -1 -> motor index out of range",
            r"error: input \d+ of kind 5",
            r"event buffer of \d+ \(one input may need",
        ):
            assert re.search(rf"^PASS {name} {check}", proc.stdout, re.MULTILINE), (path, check)
    return proc.stdout


def test_golden_set_covers_the_brief() -> None:
    cases = make_golden.default_cases()
    shapes = {(c.arch, len(c.hidden), c.hidden[0]) for c in cases}
    assert shapes == {
        (a, n, w) for a in ("rnn", "lstm", "nn") for n, w in ((1, 48), (1, 72), (2, 72), (6, 128))
    }
    for arch in ("rnn", "lstm", "nn"):
        assert {c.output_activation for c in cases if c.arch == arch} == {"linear", "selu"}


def test_golden_file_framing(tmp_path: Path) -> None:
    model = random_model("rnn", (16,), n_hist=3)
    windows = random_windows(model, 4)
    samples = make_golden.make_samples(0)
    p = make_golden.write_golden(tmp_path / "g.gold", model, windows, samples)
    data = p.read_bytes()
    assert data.startswith(make_golden.MAGIC)
    assert data.endswith(make_golden.END_MAGIC)
    assert make_golden.SAMPLE_DTYPE.itemsize == 32
    with pytest.raises(ValueError, match="windows must be"):
        make_golden.write_golden(tmp_path / "bad.gold", model, windows[:, :2], samples)


def test_engine_golden_flight_covers_the_brief() -> None:
    """Several motors, readings paired in the engine and already, set-points on both clocks,
    ticks, NaN readings, a clock step back and a conflicting source in; a fault confirmed, a
    silent motor, a common cause and every state out (the shipped model's case)."""
    case = make_engine_golden.default_cases()[0]
    predictor, cal, inputs = make_engine_golden.case_setup(case)
    kinds = set(inputs["kind"].tolist())
    assert kinds == {eng.READING, eng.SAMPLE, eng.SETPOINT, eng.SETPOINT_ELSEWHERE, eng.TICK}
    assert 2000 <= len(inputs) <= 20000
    readings = (inputs["kind"] == eng.READING) | (inputs["kind"] == eng.SAMPLE)
    assert len(set(inputs["motor"][readings].tolist())) == make_engine_golden.N_MOTORS
    assert np.isnan(inputs["rpm"][readings]).any()
    assert (np.diff(inputs["t"]) < -cal.config.clock_step_s).sum() == 1
    assert (inputs["flags"] & eng.CONFLICT).any()
    assert (inputs["flags"] & eng.NODE_CHANGED_FLAG).any()
    exp = make_engine_golden.expected(predictor, cal, inputs)
    names = {**dict(enumerate(_rnn.ENGINE_STATES)), **_rnn.ENGINE_EVENTS}
    events = {names[int(k)] for k in exp.events["kind"]}
    assert events >= {
        "warning",
        "fault",
        "telemetry_lost",
        "sensor_invalid",
        "command_lost",
        "out_of_envelope",
        "not_monitoring",
        "time_step",
        "rate_too_low",
        "rate_mismatch",
        "node_changed",
        "envelope_asymmetry",
        "common_cause",
    }, events
    assert set(exp.assessments["state"].tolist()) == set(range(len(_rnn.ENGINE_STATES))) - {
        _rnn.ENGINE_STATES.index("telemetry_lost")  # a state entered between readings only
    }
    flags = exp.assessments["flags"]
    for bit in (eng.VALID, eng.LOST, eng.IN_ENVELOPE, eng.ACTIVE, eng.HOLD, eng.SPINNING):
        assert (flags & bit).any(), bit
        assert not (flags & bit).all(), bit
    for bit in (eng.GAP, eng.ABSTAINED, eng.STALLED):
        assert (flags & bit).any(), bit
    assert np.isfinite(exp.deviations).any()
    assert exp.event_ends[-1] == len(exp.events)
    conflict = _rnn.ENGINE_REASONS.index("conflicting_sources")
    assert (exp.assessments["reason"] == conflict).any()
    assert exp.counters["time_steps"] == 1
    assert exp.counters["late_setpoints"] == 1
    assert sum(d is not None for d in exp.details) >= 4
    assert make_engine_golden.smallest_margin(exp.stats, cal.thresholds) >= (
        make_engine_golden.MARGIN
    )


def test_engine_golden_file_framing(tmp_path: Path) -> None:
    case = make_engine_golden.default_cases()[1]
    predictor, cal, inputs = make_engine_golden.case_setup(case)
    inputs = inputs[:3000]
    p = make_engine_golden.write_engine_golden(tmp_path / "e.egold", predictor, cal, inputs)
    data = p.read_bytes()
    assert data.startswith(make_engine_golden.MAGIC)
    assert data.endswith(make_engine_golden.END_MAGIC)
    assert make_engine_golden.INPUT_RECORD.itemsize == 80
    assert make_engine_golden.ASSESSMENT_RECORD.itemsize == 132
    assert make_engine_golden.EVENT_RECORD.itemsize == 48
    # the records are the C structs' fields in order (their sizes: ENGINE_LAYOUT)
    for name, record in (
        ("input", make_engine_golden.INPUT_RECORD),
        ("assessment", make_engine_golden.ASSESSMENT_RECORD),
        ("event", make_engine_golden.EVENT_RECORD),
    ):
        size, offsets = _rnn.ENGINE_LAYOUT[name]
        fields = record.fields
        assert fields is not None
        assert size == -(-record.itemsize // 8) * 8  # the struct's, padded to its doubles
        assert {n: f[1] for n, f in fields.items()} == offsets
    # a threshold on a statistic is refused: the states could depend on rounding
    stats = make_engine_golden.expected(predictor, cal, inputs).stats
    taus = list(cal.thresholds)
    c = int(np.argmax(np.isfinite(stats).sum(axis=0)))
    taus[c] = float(stats[np.isfinite(stats[:, c]), c][10])
    on = make_engine_golden.calibration(predictor.model, taus, cal.bias)
    with pytest.raises(ValueError, match="from its threshold"):
        make_engine_golden.write_engine_golden(tmp_path / "bad.egold", predictor, on, inputs)
    assert math.isfinite(make_engine_golden.smallest_margin(stats, cal.thresholds))


@pytest.mark.slow
def test_native_asan_ubsan(golden_files: Golden, tmp_path: Path) -> None:
    require_tools("bash", "gcc")
    run_c_tests("--native", golden_files, tmp_path)


@pytest.mark.slow
def test_clang_asan_ubsan(golden_files: Golden, tmp_path: Path) -> None:
    require_tools("bash", "clang")
    out = run_c_tests("--clang", golden_files, tmp_path)
    assert "clang version" in out
    # the x86-64 build carries every forward pass; this CPU's best ones must have been checked
    assert re.search(r"^isa: baseline 1, avx2 [01], avx512 [01]$", out, re.MULTILINE), out[-2000:]


@pytest.mark.slow
def test_aarch64_under_qemu(golden_files: Golden, tmp_path: Path) -> None:
    require_tools("bash", "aarch64-linux-gnu-gcc", "qemu-aarch64")
    out = run_c_tests("--aarch64", golden_files, tmp_path)
    assert "PASS aarch64: avx2 and avx512 unavailable" in out
    assert "isa: baseline 1, avx2 0, avx512 0" in out
    for path in golden_files.engine:
        assert f"SKIP {path.name} avx2: not available here" in out
