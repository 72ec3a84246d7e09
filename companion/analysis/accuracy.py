"""The thesis' accuracy study (4.3, 5.2, 5.4; Tables 4-7, Figures 25-26) in the simulator.

Every propeller (T, S1, S2 healthy; D1-D4 damaged) runs the thesis' accuracy inputs on the test
stand: the constant, ramp and step sets of :func:`companion.sim.profiles.accuracy_profiles`.
The model predicts each sample one step ahead exactly as the onboard stream does
(:func:`companion.model.reference.build_windows`, the model's own input filter), and the
normalized errors E_rpm, E_P, E_T (:func:`companion.detect.residuals.errors`) of every sample
are pooled per case (constant / ramp / step) and propeller over the case's profiles and the
seeds. A cell of the tables is max / mean / std of those unsmoothed per-sample errors, as
DESIGN.md says tables use. The flight case (Table 7) flies the X500 with flight-controller-
like missions (:func:`companion.sim.flight.flight_profile`) with the propeller on motor 0 and
the other three healthy; its errors are motor 0's.

For the figures, the report keeps one error series per (case, propeller): the case's first
profile and the first seed, smoothed by a trailing moving average of ``SMOOTH_N`` = 10 samples
(the detector's ``n_filt``), as the detector would see it.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
from numpy.typing import NDArray

from companion.detect.residuals import SIGNALS, errors, summary
from companion.model.reference import build_windows
from companion.sim.conditions import HEALTHY, PROPELLERS
from companion.sim.flight import flight_profile
from companion.sim.profiles import accuracy_profiles
from companion.sim.scenario import Mode, SimRecording, simulate_recordings

if TYPE_CHECKING:
    from companion.model.predictor import Predictor
    from companion.sim.log_profiles import ThrottleProfile

F64 = NDArray[np.float64]

BENCH_CASES: Final = ("constant", "ramp", "step")
"""The thesis' three input sets on the stand (Tables 4, 5, 6), by profile-name prefix."""
FLIGHT_CASE: Final = "flight"
CASES: Final = (*BENCH_CASES, FLIGHT_CASE)
THESIS_TABLE: Final = {"constant": 4, "ramp": 5, "step": 6, "flight": 7}
THESIS_FLIGHT_SET: Final = ("T", "D1", "D2", "D3", "D4")
"""The propellers the thesis flew (5.4); we fly S1 and S2 as well."""
SMOOTH_N: Final = 10
"""Moving-average length of the plotted series (DESIGN.md's ``n_filt``)."""
STATS: Final = ("max", "mean", "std")
SIGNAL_LABEL: Final = {"rpm": "rpm", "power": "power", "temperature": "temp"}

THESIS_MEAN_EP: Final = {
    "constant": (0.0115844, 0.0575010),
    "ramp": (0.080936, 0.131455),
    "step": (0.051949, 0.079839),
    "flight": (0.0217, 0.2084),
}
"""Mean E_P of T and D2 in the thesis' Tables 4-7 (for the comparison paragraph)."""

Progress = Callable[[int, int], None]
"""``progress(done, total)``: simulated samples done of all planned, cumulative."""


@dataclass(frozen=True)
class Job:
    """One simulation: a profile, its setting and seed, all propellers at once."""

    case: str
    profile: ThrottleProfile
    mode: Mode
    seed: int
    propellers: tuple[str, ...]


def plan(
    *,
    seeds: Sequence[int] = (0,),
    flight_seeds: Sequence[int] = (0, 1, 2),
    flight_duration_s: float = 60.0,
    propellers: Sequence[str] = PROPELLERS,
    flight_propellers: Sequence[str] = PROPELLERS,
) -> list[Job]:
    """The simulations the study runs, in order (bench cases first, then the flights)."""
    jobs: list[Job] = []
    sets = accuracy_profiles()
    for case in BENCH_CASES:
        for seed in seeds:
            for name, prof in sets.items():
                if name.startswith(case + "_"):
                    jobs.append(Job(case, prof, "bench", int(seed), tuple(propellers)))
    if flight_propellers:
        for seed in flight_seeds:
            prof = flight_profile(seed=int(seed), duration_s=float(flight_duration_s))
            jobs.append(Job(FLIGHT_CASE, prof, "vehicle", int(seed), tuple(flight_propellers)))
    return jobs


def total_samples(jobs: Sequence[Job]) -> int:
    """Progress units of ``jobs``: profile samples simulated."""
    return sum(job.profile.n_samples for job in jobs)


def motor_errors(predictor: Predictor, rows: Mapping[str, NDArray[Any]]) -> tuple[F64, F64, F64]:
    """One-step predictions of one motor's rows and their normalized errors.

    Args:
        predictor: the model.
        rows: a motor's columns of a recording (t, throttle, rpm, voltage, current,
            temperature).

    Returns:
        t (W,) of each predicted sample, its throttle (W,) and the errors (W, 3) of rpm,
        power, temperature (NaN below idle).
    """
    model = predictor.model
    t = np.asarray(rows["t"], np.float64)
    u = np.asarray(rows["throttle"], np.float64)
    measured = np.column_stack(
        [np.asarray(rows[k], np.float64) for k in ("rpm", "voltage", "current", "temperature")]
    )
    windows, targets, idx = build_windows(
        t,
        u,
        measured,
        model.n_hist,
        input_filter=model.input_filter,
        max_gap_s=3.0 * model.sample_period_s,
    )
    if len(idx) == 0:
        return np.zeros(0), np.zeros(0), np.zeros((0, 3))
    predicted = predictor.predict(windows)
    return t[idx], u[idx], errors(predicted, targets, u[idx])


def smooth(values: F64, n: int = SMOOTH_N) -> F64:
    """Trailing mean of the last ``n`` rows of (N, k) ``values``; NaN where any is undefined
    or fewer than ``n`` rows precede (the detector's filter, DESIGN.md ``n_filt``)."""
    x = np.asarray(values, np.float64)
    ok = np.isfinite(x)
    c = np.cumsum(np.where(ok, x, 0.0), axis=0)
    k = np.cumsum(ok, axis=0)
    pad_c = np.vstack([np.zeros((1, *x.shape[1:])), c])
    pad_k = np.vstack([np.zeros((1, *x.shape[1:]), np.int64), k])
    out = np.full(x.shape, np.nan)
    if len(x) >= n:
        sums = pad_c[n:] - pad_c[:-n]
        counts = pad_k[n:] - pad_k[:-n]
        with np.errstate(invalid="ignore"):
            out[n - 1 :] = np.where(counts == n, sums / n, np.nan)
    return out


@dataclass(frozen=True)
class Series:
    """The smoothed error series of one (case, propeller) for the figures."""

    profile: str
    seed: int
    t: F64
    """Seconds from the profile's start, of each predicted sample."""
    values: F64
    """(N, 3) E_rpm, E_P, E_T smoothed by a ``SMOOTH_N``-sample trailing mean."""


@dataclass
class AccuracyReport:
    """The study's results; :meth:`to_json` holds all of it, :meth:`markdown` the tables."""

    stats: dict[str, dict[str, dict[str, dict[str, float]]]]
    """case -> propeller -> signal (rpm, power, temperature) -> max, mean, std."""
    samples: dict[str, dict[str, int]]
    """case -> propeller -> samples with a defined error pooled into the cell."""
    series: dict[str, dict[str, Series]]
    profiles: dict[str, list[dict[str, Any]]]
    """case -> profiles run: name, samples, duration_s."""
    model: dict[str, Any]
    seeds: tuple[int, ...]
    flight_seeds: tuple[int, ...]
    flight_duration_s: float
    wall_time_s: float
    command: str | None = None
    notes: list[str] = field(default_factory=list)

    def cases(self) -> list[str]:
        return [c for c in CASES if c in self.stats]

    def to_json(self) -> dict[str, Any]:
        """Everything, JSON-serializable (NaN as null); series rounded to 5 digits."""
        out: dict[str, Any] = {
            "study": "thesis 4.3 / 5.2 / 5.4 accuracy (Tables 4-7), simulated",
            "command": self.command,
            "model": self.model,
            "seeds": list(self.seeds),
            "flight_seeds": list(self.flight_seeds),
            "flight_duration_s": self.flight_duration_s,
            "wall_time_s": self.wall_time_s,
            "signals": list(SIGNALS),
            "errors": "unsmoothed per-sample normalized errors, thesis eqs. 15-17 (DESIGN.md)",
            "cases": {
                case: {
                    "thesis_table": THESIS_TABLE[case],
                    "mode": "vehicle" if case == FLIGHT_CASE else "bench",
                    "profiles": self.profiles.get(case, []),
                    "propellers": {
                        prop: {"samples": self.samples[case][prop], "errors": cells}
                        for prop, cells in self.stats[case].items()
                    },
                }
                for case in self.cases()
            },
            "series": {
                "smoothing": f"trailing mean of {SMOOTH_N} samples",
                "cases": {
                    case: {
                        prop: {
                            "profile": s.profile,
                            "seed": s.seed,
                            "t": _rounded(s.t),
                            **{sig: _rounded(s.values[:, j]) for j, sig in enumerate(SIGNALS)},
                        }
                        for prop, s in by_prop.items()
                    }
                    for case, by_prop in self.series.items()
                },
            },
            "comparison": self.comparison(),
            "notes": list(self.notes),
        }
        cleaned: dict[str, Any] = _clean(out)
        return cleaned

    def comparison(self) -> dict[str, Any]:
        """Per case: damaged propellers whose mean exceeds T's max, per signal; the ratio of
        every propeller's mean to T's; whether D2 and D3 exceed T in max, mean and std of
        every signal (the thesis' finding in 5.2); the thesis' D2/T ratio of mean E_P."""
        out: dict[str, Any] = {}
        for case in self.cases():
            cells = self.stats[case]
            if "T" not in cells:
                continue
            ref = cells["T"]
            above: dict[str, list[str]] = {}
            ratio: dict[str, dict[str, float]] = {}
            for sig in SIGNALS:
                above[sig] = [
                    p for p in cells if p not in HEALTHY and cells[p][sig]["mean"] > ref[sig]["max"]
                ]
                ratio[sig] = {p: _ratio(cells[p][sig]["mean"], ref[sig]["mean"]) for p in cells}
            exceed = {
                p: [
                    f"{SIGNAL_LABEL[sig]} {stat}"
                    for sig in SIGNALS
                    for stat in STATS
                    if not cells[p][sig][stat] > ref[sig][stat]
                ]
                for p in ("D2", "D3")
                if p in cells
            }
            t_mean, d2_mean = THESIS_MEAN_EP[case]
            out[case] = {
                "damaged_mean_above_T_max": above,
                "mean_ratio_to_T": ratio,
                "not_above_T": exceed,
                "thesis_D2_over_T_mean_power": d2_mean / t_mean,
            }
        return out

    def markdown(self) -> str:
        """The tables in the thesis' layout (rows signal x propeller; max, mean, std) and a
        short comparison generated from the numbers."""
        lines: list[str] = []
        m = self.model
        lines.append(
            f"Model `{_display_path(m.get('path'))}` (sha256 `{m.get('sha256')}`, "
            f"{m.get('arch')} {'x'.join(str(h) for h in m.get('hidden', []))}, input filter "
            f"{m.get('input_filter')}, trained: {m.get('trained')}). Bench seeds "
            f"{_list(self.seeds)}; flight seeds {_list(self.flight_seeds)} of "
            f"{self.flight_duration_s:g} s each. Wall time {self.wall_time_s:.1f} s."
        )
        if self.command:
            lines += ["", "```sh", self.command, "```"]
        lines += [
            "",
            "Cells are max / mean / std of the unsmoothed per-sample normalized errors (thesis "
            "eqs. 15-17, DESIGN.md guards; samples below idle throttle excluded), pooled over "
            "the case's profiles and seeds; `samples` is how many were pooled.",
        ]
        comp = self.comparison()
        for case in self.cases():
            lines += ["", self._case_heading(case), ""]
            lines += self._table(case)
            if case in comp:
                lines += ["", self._paragraph(case, comp[case])]
        for note in self.notes:
            lines += ["", note]
        return "\n".join(lines) + "\n"

    def _case_heading(self, case: str) -> str:
        names = ", ".join(dict.fromkeys(p["name"] for p in self.profiles.get(case, [])))
        if case == FLIGHT_CASE:
            extra = [p for p in self.stats[case] if p not in THESIS_FLIGHT_SET]
            added = f" ({', '.join(extra)} flown too; the thesis flew T, D1-D4)" if extra else ""
            return (
                f"### Flight (thesis Table 7): X500, the propeller on motor 0, T on the others; "
                f"flight-controller-like missions ({names}), seeds {_list(self.flight_seeds)}"
                f"{added}"
            )
        return (
            f"### {case.capitalize()} inputs (thesis Table {THESIS_TABLE[case]}): test stand, "
            f"profiles {names}; seeds {_list(self.seeds)}"
        )

    def _table(self, case: str) -> list[str]:
        rows = [
            "| signal | propeller | max | mean | std | samples |",
            "| --- | --- | ---: | ---: | ---: | ---: |",
        ]
        for sig in SIGNALS:
            for prop, cells in self.stats[case].items():
                c = cells[sig]
                rows.append(
                    f"| {SIGNAL_LABEL[sig]} | {prop} | {_fmt(c['max'])} | {_fmt(c['mean'])} | "
                    f"{_fmt(c['std'])} | {self.samples[case][prop]:,} |"
                )
        return rows

    def _paragraph(self, case: str, comp: Mapping[str, Any]) -> str:
        parts: list[str] = []
        above = comp["damaged_mean_above_T_max"]
        found = [f"{SIGNAL_LABEL[s]}: {', '.join(v)}" for s, v in above.items() if v]
        parts.append(
            "Damaged propellers whose mean exceeds T's max (separable by a plain threshold): "
            + ("; ".join(found) if found else "none")
            + "."
        )
        ratio = comp["mean_ratio_to_T"]["power"]
        parts.append(
            "Mean E_P relative to T: "
            + ", ".join(f"{p} {_fmt_ratio(r)}" for p, r in ratio.items() if p != "T")
            + f" (thesis D2/T: {comp['thesis_D2_over_T_mean_power']:.1f})."
        )
        for p, missing in comp["not_above_T"].items():
            if missing:
                parts.append(f"{p} is not above T in {', '.join(missing)}.")
            else:
                parts.append(
                    f"{p} is above T in max, mean and std of every signal (as in the thesis)."
                )
        return " ".join(parts)


def _display_path(path: str | None) -> str:
    """``path`` relative to the working directory when it lies beneath it."""
    if path is None:
        return "(no file)"
    p = Path(path)
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)


def _ratio(a: float, b: float) -> float:
    return a / b if math.isfinite(a) and math.isfinite(b) and b > 0 else float("nan")


def _fmt(x: float) -> str:
    if not math.isfinite(x):
        return "-"
    return np.format_float_positional(x, precision=4, unique=False, fractional=False, trim="-")


def _fmt_ratio(x: float) -> str:
    return f"x{x:.2f}" if math.isfinite(x) else "-"


def _list(xs: Sequence[int]) -> str:
    return ",".join(str(x) for x in xs) if xs else "none"


def _rounded(x: F64) -> list[float | None]:
    return [None if not math.isfinite(v) else float(f"{v:.5g}") for v in np.asarray(x).tolist()]


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def model_info(predictor: Predictor, path: Path | None) -> dict[str, Any]:
    """What identifies the model: its file and sha256, shape, filter and provenance."""
    m = predictor.model
    prov = dict(m.provenance)
    keep = ("trained", "trained_at", "git_revision", "dataset_sha256", "best_val_loss", "seed")
    return {
        "path": None if path is None else str(path),
        "sha256": None if path is None or not path.is_file() else file_sha256(path),
        "arch": m.arch,
        "hidden": list(m.hidden),
        "n_hist": m.n_hist,
        "input_filter": m.input_filter,
        "isa": predictor.isa,
        "trained": prov.get("trained"),
        "provenance": {k: prov[k] for k in keep if k in prov},
    }


def run_accuracy(
    predictor: Predictor,
    *,
    seeds: Sequence[int] = (0,),
    flight_seeds: Sequence[int] = (0, 1, 2),
    flight_duration_s: float = 60.0,
    propellers: Sequence[str] = PROPELLERS,
    flight_propellers: Sequence[str] = PROPELLERS,
    model_path: Path | None = None,
    progress: Progress | None = None,
) -> AccuracyReport:
    """Run the study (see the module's docstring).

    Args:
        predictor: the model under test.
        seeds: bench seeds (each runs every constant, ramp and step profile).
        flight_seeds: one mission each; empty skips the flight case.
        flight_duration_s: each mission's length (s).
        propellers: the bench propellers (default all seven).
        flight_propellers: the propellers flown on motor 0 (default all seven; the thesis
            flew T and D1-D4); empty skips the flight case.
        model_path: the model's file, for the report (path and sha256).
        progress: ``progress(done, total)`` in simulated samples.
    """
    start = time.perf_counter()
    jobs = plan(
        seeds=seeds,
        flight_seeds=flight_seeds,
        flight_duration_s=flight_duration_s,
        propellers=propellers,
        flight_propellers=flight_propellers,
    )
    total = total_samples(jobs)
    done = 0
    pooled: dict[str, dict[str, list[F64]]] = {}
    series: dict[str, dict[str, Series]] = {}
    profiles: dict[str, list[dict[str, Any]]] = {}
    for job in jobs:
        base = done

        def tick(k: int, _n: int, base: int = base) -> None:
            if progress is not None:
                progress(base + k, total)

        recs = simulate_recordings(
            job.profile,
            job.propellers,
            mode=job.mode,
            seed=job.seed,
            faulty_motor=0,
            progress=tick,
        )
        done = base + job.profile.n_samples
        if progress is not None:
            progress(done, total)
        profiles.setdefault(job.case, []).append(
            {
                "name": job.profile.name,
                "seed": job.seed,
                "samples": job.profile.n_samples,
                "duration_s": job.profile.n_samples / job.profile.rate_hz,
            }
        )
        t0 = float(job.profile.t[0])
        for prop, rec in zip(job.propellers, recs, strict=True):
            t, _u, err = motor_errors(predictor, _rows(rec))
            pooled.setdefault(job.case, {}).setdefault(prop, []).append(err)
            if prop not in series.setdefault(job.case, {}):
                series[job.case][prop] = Series(job.profile.name, job.seed, t - t0, smooth(err))
    stats: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    samples: dict[str, dict[str, int]] = {}
    for case in CASES:
        if case not in pooled:
            continue
        for prop, parts in pooled[case].items():
            e = np.concatenate(parts) if parts else np.zeros((0, 3))
            stats.setdefault(case, {})[prop] = {
                sig: summary(e[:, j]) for j, sig in enumerate(SIGNALS)
            }
            samples.setdefault(case, {})[prop] = int(np.isfinite(e[:, 1]).sum())
    return AccuracyReport(
        stats=stats,
        samples=samples,
        series=series,
        profiles=profiles,
        model=model_info(predictor, model_path),
        seeds=tuple(int(s) for s in seeds),
        flight_seeds=tuple(int(s) for s in flight_seeds) if flight_propellers else (),
        flight_duration_s=float(flight_duration_s),
        wall_time_s=time.perf_counter() - start,
    )


def _rows(rec: SimRecording) -> dict[str, NDArray[Any]]:
    """Motor 0's rows (the bench's only motor; the flown propeller's motor in flight)."""
    return rec.motor(0)
