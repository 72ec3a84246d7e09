"""The C kernels against the NumPy reference, outside Python: natively under ASan + UBSan (built
with gcc, and again with clang), and cross-compiled for the Raspberry Pi (aarch64) and run under
qemu. All go through scripts/c_tests.sh on golden files written here by tests/golden/make_golden.py.

A missing clang, cross compiler or qemu skips (with how to install it) on a developer's machine, but
fails when CI=true: the Pi build must never drop out of CI silently.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import require_tool

from companion.model import random_model, random_windows

# tests/golden is a script directory, not a package: import make_golden from it directly
sys.path.insert(0, str(Path(__file__).resolve().parent / "golden"))
import make_golden

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "c_tests.sh"
SUMMARY = re.compile(r"^(\d+) passed, (\d+) failed$", re.MULTILINE)
INSTALL = {
    "bash": "apt-get install bash",
    "gcc": "apt-get install gcc",
    "clang": "apt-get install clang",
    "aarch64-linux-gnu-gcc": "apt-get install gcc-aarch64-linux-gnu libc6-dev-arm64-cross",
    "qemu-aarch64": "apt-get install qemu-user",
}
# load, 8 error paths, auto, 2 per forward pass and 2 per stream at the very least
MIN_PASSED_PER_FILE = 14


def require_tools(*tools: str) -> None:
    """Skip (or fail, under CI=true) naming each missing tool and how to install it."""
    for tool in tools:
        require_tool(shutil.which(tool) is not None, tool, f"install it with: {INSTALL[tool]}")


@pytest.fixture(scope="module")
def golden_files(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    return make_golden.write_all(tmp_path_factory.mktemp("golden"))


def run_c_tests(mode: str, golden: list[Path], build_dir: Path) -> str:
    """Run the script in one mode; assert it passed and return its output."""
    proc = subprocess.run(
        ["bash", str(SCRIPT), mode, "--build-dir", str(build_dir), str(golden[0].parent)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"c_tests.sh {mode}: exit {proc.returncode}\n{out[-6000:]}"
    summaries = SUMMARY.findall(proc.stdout)
    assert summaries, f"no 'N passed, N failed' line:\n{out[-6000:]}"
    passed, failed = (int(n) for n in summaries[-1])
    assert failed == 0, out[-6000:]
    assert passed >= MIN_PASSED_PER_FILE * len(golden), f"only {passed} checks passed"
    for path in golden:
        assert f"PASS {path.name} load: ok" in proc.stdout, f"{path.name} was not checked"
    for check in ("stream filter=10", "stream filter=0", "thesis standardized", "physical"):
        assert re.search(rf"^PASS \S+ .*{check}", proc.stdout, re.MULTILINE), check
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


@pytest.mark.slow
def test_native_asan_ubsan(golden_files: list[Path], tmp_path: Path) -> None:
    require_tools("bash", "gcc")
    run_c_tests("--native", golden_files, tmp_path)


@pytest.mark.slow
def test_clang_asan_ubsan(golden_files: list[Path], tmp_path: Path) -> None:
    require_tools("bash", "clang")
    out = run_c_tests("--clang", golden_files, tmp_path)
    assert "clang version" in out
    # the x86-64 build carries every forward pass; this CPU's best ones must have been checked
    assert re.search(r"^isa: baseline 1, avx2 [01], avx512 [01]$", out, re.MULTILINE), out[-2000:]


@pytest.mark.slow
def test_aarch64_under_qemu(golden_files: list[Path], tmp_path: Path) -> None:
    require_tools("bash", "aarch64-linux-gnu-gcc", "qemu-aarch64")
    out = run_c_tests("--aarch64", golden_files, tmp_path)
    assert "PASS aarch64: avx2 and avx512 unavailable" in out
    assert "isa: baseline 1, avx2 0, avx512 0" in out
