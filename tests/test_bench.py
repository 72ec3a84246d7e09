"""``companion bench``: the ONNX graph, Algorithm 1's bookkeeping, the report, the RSS probe,
graceful degradation and clean errors. No assertion here depends on how fast anything runs:
the speed targets are the benchmark's business, not the tests'."""

from __future__ import annotations

import dataclasses
import io
import json
import subprocess
import sys
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
from conftest import require

from companion.bench.backends import BACKENDS, Backend
from companion.bench.report import targets
from companion.bench.rss import measure_rss
from companion.bench.suite import Row, bench_windows, run_backend
from companion.bench.timing import Timing, algorithm1, chunk_sizes
from companion.cli import main
from companion.model import Predictor, random_model, random_windows, reference
from companion.model.fixtures import fixture_path
from companion.util.progress import Progress, progress

# ----------------------------------------------------------------------------- ONNX graph

MODELS = [
    ("rnn", (72,), "linear"),
    ("rnn", (16, 24, 8), "selu"),
    ("nn", (32, 16), "linear"),
    ("nn", (5,), "selu"),
    ("lstm", (8, 8), "linear"),
    ("lstm", (12,), "selu"),
]


@pytest.mark.parametrize(("arch", "hidden", "out_act"), MODELS)
def test_onnx_graph_matches_reference(arch: str, hidden: tuple[int, ...], out_act: str) -> None:
    ort = require("onnxruntime", "onnxruntime is in the bench extra")
    from companion.bench.onnx_graph import build_onnx_model  # noqa: PLC0415 (needs onnx)

    model = random_model(
        cast(Any, arch), hidden, n_hist=4, seed=3, output_activation=cast(Any, out_act)
    )
    session = ort.InferenceSession(
        build_onnx_model(model).SerializeToString(), providers=["CPUExecutionProvider"]
    )
    for batch in (1, 7):  # the batch dimension is dynamic
        windows = random_windows(model, batch, seed=batch)
        got = session.run(None, {"windows": windows})[0]
        assert got.shape == (batch, 4)
        err = np.abs(got - reference.predict(model, windows)) / model.y_std
        assert float(np.max(err)) < 1e-5


def test_onnx_graph_of_the_shipped_fixture_matches_reference() -> None:
    ort = require("onnxruntime", "onnxruntime is in the bench extra")
    from companion.bench.onnx_graph import build_onnx_model  # noqa: PLC0415 (needs onnx)

    model = Predictor.from_file(fixture_path()).model
    session = ort.InferenceSession(
        build_onnx_model(model).SerializeToString(), providers=["CPUExecutionProvider"]
    )
    windows = random_windows(model, 4, seed=9)
    err = np.abs(session.run(None, {"windows": windows})[0] - reference.predict(model, windows))
    assert float(np.max(err / model.y_std)) < 1e-5


def test_onnx_graph_refuses_an_unknown_architecture() -> None:
    require("onnx", "onnx is in the bench extra")
    from companion.bench.onnx_graph import OnnxGraphError, build_onnx_model  # noqa: PLC0415

    model = dataclasses.replace(random_model("rnn", (4,)), arch=cast(Any, "gru"))
    with pytest.raises(OnnxGraphError, match="gru"):
        build_onnx_model(model)


# ----------------------------------------------------------------------------- Algorithm 1


def test_chunks_cover_every_call() -> None:
    for calls in (1, 7, 499, 500, 501, 10_000, 100_000, 123_457):
        sizes = chunk_sizes(calls)
        assert sum(sizes) == calls
        assert all(s > 0 for s in sizes)


def test_algorithm1_times_every_repetition_after_a_warmup() -> None:
    made: list[int] = []

    def runner(calls: int) -> int:
        made.append(calls)
        return calls * 2_000  # 2 us per call

    bar = Progress(0, quiet=True)
    timing = algorithm1(runner, 1_000, predictions_per_call=4, bar=bar)
    assert timing.repeats == 3
    assert timing.calls_per_repeat == 1_000
    assert sum(made) == timing.warmup_calls + 3 * 1_000
    assert bar.done == sum(made)
    assert timing.mean_us == pytest.approx(2.0)
    assert timing.best_us == pytest.approx(2.0)
    assert timing.calls_per_s == pytest.approx(500_000)
    assert timing.predictions_per_s == pytest.approx(2_000_000)
    assert timing.predictions_measured == 12_000


def _timed(backend_key: str, batch: int, us: float) -> Row:
    backend = next(b for b in BACKENDS if b.key == backend_key)
    ns = round(us * 1e3 * 100)
    return Row(backend, batch, "measured", timing=Timing(100, batch, (ns, ns, ns), 10))


def test_targets_are_computed_from_the_measured_rows() -> None:
    rows = [
        _timed("compiled_kernel", 1, 0.5),
        _timed("compiled", 1, 2.0),
        _timed("compiled", 4, 4.0),
        _timed("torch", 1, 100.0),
        _timed("thesis_kernel", 1, 4.0),
    ]
    by_name = {t.name: t for t in targets(rows, None, "RNN 1x72")}
    assert by_name["kernel alone, RNN 1x72, one window"].met is True
    assert by_name["kernel alone, RNN 1x72, one window"].value == pytest.approx(0.5)
    assert by_name["Python call, one motor (Predictor.predict)"].met is False
    assert by_name["Python call, 4-motor batch (Predictor.predict)"].met is True
    torch_1 = by_name["faster than torch eager per call, one window"]
    assert torch_1.value == pytest.approx(50.0)
    assert torch_1.met is True
    thesis_1 = by_name["faster than the thesis kernel, kernel alone, one window"]
    assert thesis_1.value == pytest.approx(8.0)
    assert thesis_1.met is False
    # what was not measured is said to be so, never passed or failed
    assert by_name["faster than ONNX Runtime per call, one window"].met is None
    assert by_name["Python call, one motor (Stream.push)"].verdict == "n/a"


# ----------------------------------------------------------------------------- the command


def _check_rows(doc: dict[str, Any], n: int, slow_n: int) -> None:
    measured = [r for r in doc["rows"] if r["status"] == "measured"]
    assert {r["key"] for r in measured} >= {"compiled", "compiled_kernel", "stream", "numpy"}
    for r in measured:
        assert r["calls_per_repeat"] == (min(n, slow_n) if r["slow"] else n)
        assert r["repeats"] == 3
        assert len(r["repeat_s"]) == 3
        assert r["predictions_measured"] == 3 * r["calls_per_repeat"] * r["batch"]
        for key in ("us_per_call_mean", "us_per_call_best", "predictions_per_s"):
            assert np.isfinite(r[key])
            assert r[key] > 0
        assert r["us_per_call_best"] <= r["us_per_call_mean"]
        assert r["predictions_per_s"] == pytest.approx(r["batch"] * r["calls_per_s"])
        assert r["max_err_std"] < 1e-4  # every backend runs the same weights


def test_tiny_run_writes_json_and_prints_the_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bench.json"
    assert main(["bench", "--n", "200", "--slow-n", "50", "--quiet", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["format"] == "companion-bench/1"
    assert set(doc) >= {"command", "machine", "model", "settings", "rows", "rss", "targets"}
    assert doc["command"] == f"companion bench --n 200 --slow-n 50 --json {out} --quiet"
    assert doc["machine"]["cores"] >= 1
    assert doc["machine"]["isa_used"] in {"baseline", "avx2", "avx512"}
    assert set(doc["machine"]["build"]) >= {"compiler", "flags"}
    assert doc["model"]["macs_eq20"] == 29_520
    assert doc["model"]["macs_performed"] == 23_184
    assert doc["model"]["trained"] is False
    _check_rows(doc, 200, 50)
    assert doc["rss"]["ok"] is True
    assert all(t["met"] in (True, False, None) for t in doc["targets"])
    text = capsys.readouterr().out
    assert "compiled predictor" in text
    assert "targets (measured in this run)" in text
    assert "3 x 50 *" in text  # the slow rows say how many calls they measured


def test_missing_backends_are_listed_not_raised(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # None in sys.modules makes `import torch` raise ImportError, as if not installed
    for name in ("torch", "onnxruntime"):
        monkeypatch.setitem(sys.modules, name, None)
    assert main(["bench", "--n", "100", "--slow-n", "20", "--quiet", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    status = {(r["key"], r["batch"]): r["status"] for r in doc["rows"]}
    for key in ("torch", "onnxruntime"):
        assert status[(key, 1)] == "not installed"
        assert status[(key, 4)] == "not installed"
    _check_rows(doc, 100, 20)
    verdicts = {t["name"]: t["met"] for t in doc["targets"]}
    assert verdicts["faster than torch eager per call, one window"] is None


def test_a_model_the_thesis_kernel_cannot_run_is_reported() -> None:
    predictor = Predictor(random_model("rnn", (8, 8)))
    thesis = next(b for b in BACKENDS if b.key == "thesis_kernel")
    rows = run_backend(thesis, predictor, bench_windows(predictor), n=10, slow_n=10, quiet=True)
    assert [r.status for r in rows] == ["unavailable", "unavailable"]
    assert "single-layer RNN" in rows[0].reason


def test_a_failing_third_party_backend_is_reported() -> None:
    def broken(predictor: Predictor) -> Any:
        raise RuntimeError("no session for you")

    backend: Backend = dataclasses.replace(BACKENDS[0], setup=broken, third_party=True)
    predictor = Predictor(random_model("rnn", (8,)))
    rows = run_backend(backend, predictor, bench_windows(predictor), n=10, slow_n=10, quiet=True)
    assert {r.status for r in rows} == {"failed"}
    assert "no session for you" in rows[0].reason


def test_missing_model_file_is_one_clean_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "missing.npz"
    assert main(["bench", "--model", str(missing), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [f"companion bench: error: model file not found: {missing}"]


def test_bad_model_file_is_one_clean_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    assert main(["bench", "--model", str(bad), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith(f"companion bench: error: {bad}: cannot read the model file")


def test_inference_process_stays_free_of_torch() -> None:
    rss = measure_rss(fixture_path(), iterations=500)
    assert rss.ok, rss.error
    assert not rss.torch_imported
    assert rss.maxrss_kib > 0
    assert rss.numpy_only_kib is not None
    assert rss.numpy_only_kib > 0


# ----------------------------------------------------------------------------- progress


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_progress_redraws_in_place_on_a_terminal() -> None:
    out, clock = io.StringIO(), _Clock()
    with Progress(10, "work", stream=out, tty=True, clock=clock) as bar:
        for _ in range(10):
            clock.now += 0.05
            bar.update()
    text = out.getvalue()
    assert "\n" not in text[:-1]  # one line, redrawn with carriage returns
    assert text.endswith("\n")
    assert text.count("\r") > 2
    assert "10/10" in text.rsplit("\r", 1)[-1]


def test_progress_prints_plain_lines_when_not_a_terminal() -> None:
    out, clock = io.StringIO(), _Clock()
    with Progress(100, "work", stream=out, tty=False, clock=clock, plain_interval_s=10) as bar:
        for _ in range(100):
            clock.now += 0.5
            bar.update()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    assert 2 <= len(lines) <= 6  # occasional lines, not one per update
    assert "100/100" in lines[-1]


def test_progress_quiet_prints_nothing() -> None:
    out = io.StringIO()
    items = list(progress(range(5), "work", quiet=True, stream=out))
    assert items == [0, 1, 2, 3, 4]
    assert out.getvalue() == ""


def test_progress_wraps_an_iterable() -> None:
    out = io.StringIO()
    assert list(progress(iter("abc"), "letters", total=3, stream=out)) == ["a", "b", "c"]
    assert "3/3" in out.getvalue()


def test_progress_fits_the_terminal_width() -> None:
    out = io.StringIO()
    with Progress(10, "a very long label " * 10, stream=out, tty=True, columns=60) as bar:
        bar.update(10)
    for line in out.getvalue().replace("\n", "").split("\r"):
        assert len(line) <= 59
    assert "10/10" in out.getvalue()


def test_the_parser_and_the_body_do_not_import_each_other() -> None:
    """command (the parser, light) and runner (the body) share companion.bench.options only."""
    code = (
        "import sys, companion.bench.command\n"
        "light = 'numpy' not in sys.modules and 'companion.bench.runner' not in sys.modules\n"
        "del sys.modules['companion.bench.command']\n"
        "import companion.bench.runner\n"
        "print(light, 'companion.bench.command' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "False"]
