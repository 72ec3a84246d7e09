"""The benchmark's report: speed-ups, the targets, the text table and the JSON document.

Every number here is computed from the rows measured in the same run; the targets hold only
the limits, never an expected result.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from companion.bench.backends import BACKENDS
from companion.bench.rss import RssResult
from companion.bench.suite import Row

FORMAT = "companion-bench/1"
ESC_RATE_HZ = 100.0
RSS_LIMIT_MB = 60.0
# The thesis' own figures (section 5.3), printed for comparison; never used as results.
THESIS = {
    "i7_8750h_predictions_per_s": 12_000.0,
    "pi4b_predictions_per_s": 3_322.811,
    "pi4b_factor_over_100hz": 33.2,
    "macs_eq20_1x72": 29_520,
    "algorithm1_predictions": 100_000,
    "algorithm1_repeats": 3,
}


def find(rows: Sequence[Row], key: str, batch: int) -> Row | None:
    """The measured row of backend ``key`` at ``batch``, or None."""
    for row in rows:
        if row.backend.key == key and row.batch == batch and row.timing is not None:
            return row
    return None


def _mean_us(rows: Sequence[Row], key: str, batch: int) -> float | None:
    row = find(rows, key, batch)
    return None if row is None or row.timing is None else row.timing.mean_us


def compiled_speedup(rows: Sequence[Row], row: Row) -> float | None:
    """How many times faster the compiled predictor is than ``row``, like for like.

    Kernel-alone rows are held against the compiled kernel alone, Python-call rows against
    ``Predictor.predict``, each at the same batch size.
    """
    ref_key = "compiled_kernel" if row.backend.scope == "kernel alone" else "compiled"
    ref = _mean_us(rows, ref_key, row.batch)
    if ref is None or row.timing is None or ref <= 0:
        return None
    return row.timing.mean_us / ref


def factor_over_esc(row: Row) -> float | None:
    """Calls per second over the 100 Hz ESC rate: each call serves its motors one sample."""
    return None if row.timing is None else row.timing.calls_per_s / ESC_RATE_HZ


@dataclass(frozen=True, slots=True)
class Target:
    """One target of the issue and what this run measured against it.

    Attributes:
        name: what is measured.
        goal: the limit as text, e.g. "<= 1.0 us".
        value: the measured number (None when it could not be measured).
        unit: of ``value``.
        met: whether ``value`` meets the limit (None when not measured).
        detail: how the value was obtained, or why it is missing.
    """

    name: str
    goal: str
    value: float | None
    unit: str
    met: bool | None
    detail: str

    @property
    def verdict(self) -> str:
        return {True: "PASS", False: "FAIL", None: "n/a"}[self.met]

    def measured_text(self) -> str:
        if self.value is None:
            return "not measured"
        if self.unit == "x":
            return f"{self.value:.1f}x"
        if self.unit == "us":
            return f"{self.value:.3f} us"
        if self.unit == "MB":
            return f"{self.value:.1f} MB"
        if self.unit == "imported":
            return "imported" if self.value else "not imported"
        return f"{self.value:g} {self.unit}".strip()

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "goal": self.goal,
            "value": self.value,
            "unit": self.unit,
            "met": self.met,
            "detail": self.detail,
        }


def _why_missing(rows: Sequence[Row], key: str, batch: int) -> str:
    for row in rows:
        if row.backend.key == key and row.batch == batch:
            return f"{row.backend.label}: {row.status} {row.reason}".strip()
    return f"{key} not run"


def _time_target(rows: Sequence[Row], name: str, key: str, batch: int, limit: float) -> Target:
    value = _mean_us(rows, key, batch)
    detail = "mean of the 3 repetitions" if value is not None else _why_missing(rows, key, batch)
    return Target(
        name, f"<= {limit:g} us", value, "us", None if value is None else value <= limit, detail
    )


def _speed_target(
    rows: Sequence[Row], name: str, key: str, ref_key: str, batch: int, limit: float
) -> Target:
    theirs, ours = _mean_us(rows, key, batch), _mean_us(rows, ref_key, batch)
    if theirs is None or ours is None or ours <= 0:
        missing = key if theirs is None else ref_key
        return Target(name, f">= {limit:g}x", None, "x", None, _why_missing(rows, missing, batch))
    ratio = theirs / ours
    detail = f"{theirs:.3f} us / {ours:.3f} us per call"
    return Target(name, f">= {limit:g}x", ratio, "x", ratio >= limit, detail)


def targets(rows: Sequence[Row], rss: RssResult | None, model_label: str) -> list[Target]:
    """The issue's targets, each with the value this run measured."""
    out = [
        _time_target(rows, f"kernel alone, {model_label}, one window", "compiled_kernel", 1, 1.0),
        _time_target(rows, "Python call, one motor (Predictor.predict)", "compiled", 1, 1.5),
        _time_target(rows, "Python call, one motor (Stream.push)", "stream", 1, 1.5),
        _time_target(rows, "Python call, 4-motor batch (Predictor.predict)", "compiled", 4, 5.0),
    ]
    for batch, what in ((1, "one window"), (4, "4-motor batch")):
        out.append(
            _speed_target(
                rows, f"faster than torch eager per call, {what}", "torch", "compiled", batch, 20.0
            )
        )
    for batch, what in ((1, "one window"), (4, "4-motor batch")):
        out.append(
            _speed_target(
                rows,
                f"faster than ONNX Runtime per call, {what}",
                "onnxruntime",
                "compiled",
                batch,
                5.0,
            )
        )
    for batch, what in ((1, "one window"), (4, "4-motor batch")):
        out.append(
            _speed_target(
                rows,
                f"faster than the thesis kernel, kernel alone, {what}",
                "thesis_kernel",
                "compiled_kernel",
                batch,
                10.0,
            )
        )
    if rss is None:
        out.append(
            Target(
                "inference-only process peak RSS",
                f"< {RSS_LIMIT_MB:g} MB",
                None,
                "MB",
                None,
                "not run",
            )
        )
    elif not rss.ok:
        out.append(
            Target(
                "inference-only process peak RSS",
                f"< {RSS_LIMIT_MB:g} MB",
                None,
                "MB",
                None,
                f"the process failed: {rss.error}",
            )
        )
    else:
        floor = (
            f"; python + numpy alone: {rss.numpy_only_kib * 1024 / 1e6:.1f} MB"
            if rss.numpy_only_kib is not None
            else ""
        )
        out.append(
            Target(
                "inference-only process peak RSS",
                f"< {RSS_LIMIT_MB:g} MB",
                rss.maxrss_mb,
                "MB",
                rss.maxrss_mb < RSS_LIMIT_MB,
                f"{rss.source} {rss.maxrss_kib} KiB after {rss.iterations:,} predictions of "
                f"1 and 4 windows and {4 * rss.iterations:,} stream pushes{floor}",
            )
        )
        heavy = ", ".join(rss.heavy_modules) or "none"
        out.append(
            Target(
                "inference-only process imports no torch",
                "not imported",
                float(rss.torch_imported),
                "imported",
                not rss.torch_imported,
                f"heavy modules imported: {heavy}"
                + (" (BUG: companion.model imports torch)" if rss.torch_imported else ""),
            )
        )
    return out


# ----------------------------------------------------------------------------- JSON


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else x


def row_json(rows: Sequence[Row], row: Row) -> dict[str, Any]:
    """One row as JSON: what was run, how many calls, and every derived number."""
    out: dict[str, Any] = {
        "key": row.backend.key,
        "label": row.backend.label,
        "scope": row.backend.scope,
        "batch": row.batch,
        "slow": row.backend.slow,
        "status": row.status,
        "reason": row.reason,
        "note": row.backend.note,
    }
    t = row.timing
    if t is not None:
        out.update(
            {
                "calls_per_repeat": t.calls_per_repeat,
                "repeats": t.repeats,
                "warmup_calls": t.warmup_calls,
                "predictions_per_call": t.predictions_per_call,
                "predictions_measured": t.predictions_measured,
                "repeat_s": [ns / 1e9 for ns in t.repeat_ns],
                "us_per_call_each": list(t.per_call_us),
                "us_per_call_mean": t.mean_us,
                "us_per_call_best": t.best_us,
                "calls_per_s": _finite(t.calls_per_s),
                "predictions_per_s": _finite(t.predictions_per_s),
                "factor_over_100hz": _finite(factor_over_esc(row)),
                "compiled_speedup": _finite(compiled_speedup(rows, row)),
                "max_err_std": row.max_err_std,
            }
        )
    return out


def report_json(
    *,
    command: str,
    machine: dict[str, Any],
    model: dict[str, Any],
    settings: dict[str, Any],
    rows: Sequence[Row],
    rss: RssResult | None,
) -> dict[str, Any]:
    """The whole report as one JSON-ready document."""
    return {
        "format": FORMAT,
        "command": command,
        "machine": machine,
        "model": model,
        "settings": settings,
        "rows": [row_json(rows, r) for r in rows],
        "rss": None if rss is None else rss.to_json(),
        "targets": [t.to_json() for t in targets(rows, rss, model["label"])],
        "thesis": THESIS,
    }


# ----------------------------------------------------------------------------- text


def _us(x: float) -> str:
    return f"{x:.3f}" if x < 10 else f"{x:.2f}" if x < 100 else f"{x:.1f}"


def _table(header: list[str], body: list[list[str]], right: set[int]) -> list[str]:
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]

    def line(cells: list[str]) -> str:
        return "  ".join(
            c.rjust(w) if i in right else c.ljust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        ).rstrip()

    return [line(header), line(["-" * w for w in widths]), *(line(r) for r in body)]


def rows_table(rows: Sequence[Row]) -> list[str]:
    """The measurements as aligned text lines."""
    header = [
        "backend",
        "scope",
        "batch",
        "calls measured",
        "us/call",
        "best",
        "predictions/s",
        "compiled is",
        "x 100 Hz",
        "max err",
    ]
    body: list[list[str]] = []
    for row in rows:
        t = row.timing
        name = row.backend.label
        if t is None:
            body.append(
                [
                    name,
                    row.backend.scope,
                    row.batch_label,
                    f"{row.status}: {row.reason}" if row.reason else row.status,
                    "",
                    "",
                    "",
                    "",
                    "",
                    "",
                ]
            )
            continue
        speed = compiled_speedup(rows, row)
        factor = factor_over_esc(row)
        body.append(
            [
                name,
                row.backend.scope,
                row.batch_label,
                f"{t.repeats} x {t.calls_per_repeat:,}" + (" *" if row.backend.slow else ""),
                _us(t.mean_us),
                _us(t.best_us),
                f"{t.predictions_per_s:,.0f}",
                "" if speed is None else f"{speed:.1f}x",
                "" if factor is None else f"{factor:,.0f}",
                "" if row.max_err_std is None else f"{row.max_err_std:.0e}",
            ]
        )
    return _table(header, body, right={4, 5, 6, 7, 8, 9})


def render_text(doc: dict[str, Any], rows: Sequence[Row], rss: RssResult | None) -> str:
    """The human-readable report: header, table, legend, targets."""
    m, mod, s = doc["machine"], doc["model"], doc["settings"]
    versions = ", ".join(f"{k} {v or 'not installed'}" for k, v in m["versions"].items())
    build = m["build"]
    env = ", ".join(f"{k}={v}" for k, v in m["env"].items()) or "none set"
    lines = [
        "companion bench: the thesis' Algorithm 1 (calls timed back to back with "
        f"time.perf_counter_ns, {s['repeats']} repetitions)",
        "",
        f"command   {doc['command']}",
        f"machine   {m['cpu']}, {m['cores']} cores ({m['cores_usable']} usable), "
        f"load average {' '.join(map(str, m['load_average']))}",
        f"          {m['platform']}, Python {m['python']}",
        f"kernel    ISA {m['isa_used']} (available: {', '.join(m['isa_available'])}); "
        f"compiler {build.get('compiler')}, flags {build.get('flags')}, "
        f"native {'yes' if build.get('native') else 'no'}",
        f"build     companion._rnn sha256 {m['kernel_module']['sha256']}, source "
        f"{m['source_revision'] or 'unknown'}",
        f"versions  {versions}",
        f"env       {env}",
        f"threads   torch eager: torch.set_num_threads({s['torch_threads']}); ONNX Runtime: "
        f"intra_op_num_threads={s['ort_threads']}, inter_op_num_threads={s['ort_threads']}",
        f"model     {mod['path']}",
        f"          {mod['label']}, n_hist {mod['n_hist']}; {mod['weights']}",
        f"MACs      {mod['macs_performed']:,} performed per prediction; "
        f"{mod['macs_eq20']:,} by the thesis' eq. 20 (it counts the output layer at every step "
        "and the zero initial state)",
        f"calls     {s['n']:,} per repetition; slow backends (*) {s['slow_calls']:,} "
        f"(min of --n and --slow-n)",
        "",
        *rows_table(rows),
        "",
        "us/call: mean of the repetitions (best: the fastest one). predictions/s: windows per "
        "call times calls/s.",
        "compiled is: how many times faster the compiled predictor is than the row, like for "
        "like (kernel alone",
        "  against the compiled kernel alone, Python call against Predictor.predict), same batch.",
        "x 100 Hz: calls/s over the ESC's 100 Hz; a 4-motor batch call serves all four motors "
        "for one sample.",
        "max err: largest |prediction - NumPy reference| / y_std: every row runs the same weights.",
        "",
        "how each backend runs:",
    ]
    seen: set[str] = set()
    for backend in BACKENDS:
        if backend.key not in seen and any(r.backend.key == backend.key for r in rows):
            seen.add(backend.key)
            lines.append(f"  {backend.label} ({backend.scope}): {backend.note}")
    th = doc["thesis"]
    lines += [
        "",
        f"thesis (sec. 5.3, other machines): {th['i7_8750h_predictions_per_s']:,.0f} "
        f"predictions/s on an i7-8750H; {th['pi4b_predictions_per_s']:,.0f}/s on a Raspberry "
        f"Pi 4B, a factor of {th['pi4b_factor_over_100hz']} over 100 Hz.",
        "",
        "targets (measured in this run):",
    ]
    tgt = targets(rows, rss, mod["label"])
    body = [[t.name, t.goal, t.measured_text(), t.verdict, t.detail] for t in tgt]
    lines += [
        "  " + line for line in _table(["target", "goal", "measured", "", "how"], body, right={2})
    ]
    return "\n".join(lines) + "\n"
