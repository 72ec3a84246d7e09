"""The backends ``companion bench`` compares, each on the same weights and the same windows.

A backend turns a batch of windows into a :data:`~companion.bench.timing.Runner` (calls timed
back to back) and a one-off prediction (to check it computes what the NumPy reference does).
"Python call" backends are timed around a bare loop of whole calls, array in and array out;
"kernel alone" backends by the C timer inside ``Predictor.time_kernel``, no Python at all.
torch and ONNX Runtime run on one thread, as the compiled predictor does, so the comparison
is per call and per core. A backend whose package is missing is reported, never an error.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from companion.bench.timing import Runner
from companion.model import reference
from companion.model.format import Model
from companion.model.predictor import Predictor

F32 = NDArray[np.float32]
Scope = Literal["python call", "kernel alone"]
TORCH_THREADS = 1
ORT_THREADS = 1


class BackendUnavailableError(Exception):
    """This backend cannot run here; the message says why (e.g. "not installed")."""


@dataclass(frozen=True, slots=True)
class Prepared:
    """A backend made ready for one batch of windows."""

    run: Runner
    predict: Callable[[], NDArray[Any]]


Prepare = Callable[[F32], Prepared]


@dataclass(frozen=True, slots=True)
class Backend:
    """One row family of the table.

    Attributes:
        key: short stable name (JSON).
        label: what the table calls it.
        scope: what the time covers.
        slow: whether it runs min(n, slow_n) calls rather than n.
        batches: the batch sizes it is timed at.
        note: how it is run (threads, dtype), printed under the table.
        setup: builds the backend once; raises BackendUnavailableError.
        third_party: an optional package runs it; any failure of it is reported in the
            table rather than stopping the benchmark.
    """

    key: str
    label: str
    scope: Scope
    slow: bool
    batches: tuple[int, ...]
    note: str
    setup: Callable[[Predictor], Prepare]
    third_party: bool = False


def loop_runner(fn: Callable[[Any], object], arg: Any) -> Runner:
    """A runner of ``fn(arg)`` back to back: nothing but the calls inside the timer."""

    def run(calls: int) -> int:
        f, a, r = fn, arg, range(calls)
        start = time.perf_counter_ns()
        for _ in r:
            f(a)
        return time.perf_counter_ns() - start

    return run


def _compiled(predictor: Predictor) -> Prepare:
    def prepare(windows: F32) -> Prepared:
        return Prepared(loop_runner(predictor.predict, windows), lambda: predictor.predict(windows))

    return prepare


def _kernel_runner(predictor: Predictor, windows: F32, *, thesis: bool) -> Runner:
    def run(calls: int) -> int:
        return round(predictor.time_kernel(windows, calls, thesis=thesis) * 1e9)

    return run


def _compiled_kernel(predictor: Predictor) -> Prepare:
    def prepare(windows: F32) -> Prepared:
        return Prepared(
            _kernel_runner(predictor, windows, thesis=False), lambda: predictor.predict(windows)
        )

    return prepare


def _check_thesis(predictor: Predictor) -> None:
    if not predictor.supports_thesis:
        model = predictor.model
        raise BackendUnavailableError(
            f"the thesis kernel runs a single-layer RNN only; this model is "
            f"{model.arch} {'x'.join(map(str, model.hidden))}"
        )


def _thesis_kernel(predictor: Predictor) -> Prepare:
    _check_thesis(predictor)

    def prepare(windows: F32) -> Prepared:
        return Prepared(
            _kernel_runner(predictor, windows, thesis=True),
            lambda: predictor.predict_thesis(windows),
        )

    return prepare


def _thesis_call(predictor: Predictor) -> Prepare:
    _check_thesis(predictor)

    def prepare(windows: F32) -> Prepared:
        return Prepared(
            loop_runner(predictor.predict_thesis, windows),
            lambda: predictor.predict_thesis(windows),
        )

    return prepare


def stream_reading(model: Model) -> tuple[float, float, float, float, float]:
    """A steady reading (throttle, rpm, voltage, current, temperature): the training mean."""
    m = [float(v) for v in model.x_mean]
    return m[0], m[2], m[3], m[4], m[5]


def _stream(predictor: Predictor) -> Prepare:
    model = predictor.model
    period = model.sample_period_s
    u, rpm, volt, amp, temp = stream_reading(model)

    def prepare(windows: F32) -> Prepared:
        del windows  # a push takes one reading, not a window
        stream = predictor.stream(1)
        last_t = [0.0]

        def run(calls: int) -> int:
            # the times are made before the clock starts: only the pushes are timed
            t0 = last_t[0]
            times = [t0 + period * (i + 1) for i in range(calls)]
            push = stream.push
            start = time.perf_counter_ns()
            for t in times:
                push(0, t, u, rpm, volt, amp, temp)
            elapsed = time.perf_counter_ns() - start
            last_t[0] = times[-1]
            return elapsed

        def predict() -> NDArray[Any]:
            run(model.n_hist + 2)  # enough history for a prediction
            t = last_t[0] + period
            last_t[0] = t
            return np.array([stream.push(0, t, u, rpm, volt, amp, temp)])

        return Prepared(run, predict)

    return prepare


def steady_window(model: Model) -> F32:
    """The window a stream of :func:`stream_reading` at the sample period forms."""
    u, rpm, volt, amp, temp = stream_reading(model)
    row = [u, model.sample_period_s, rpm, volt, amp, temp]
    return np.ascontiguousarray(np.tile(np.array(row, np.float32), (1, model.n_hist, 1)))


def _numpy(predictor: Predictor) -> Prepare:
    model = predictor.model

    def prepare(windows: F32) -> Prepared:
        def call(w: F32) -> NDArray[np.float64]:
            return reference.predict(model, w)

        return Prepared(loop_runner(call, windows), lambda: call(windows))

    return prepare


def _torch(predictor: Predictor) -> Prepare:
    try:
        # imported here: torch is optional and takes seconds to load
        import torch  # noqa: PLC0415

        from companion.train.torch_nets import PhysicalPredictor  # noqa: PLC0415
    except ImportError as exc:
        raise BackendUnavailableError(f"not installed ({exc.name or 'torch'})") from None
    net = PhysicalPredictor(predictor.model).eval()

    def call(w: F32) -> NDArray[np.float32]:
        out: NDArray[np.float32] = net(torch.from_numpy(w)).numpy()
        return out

    def prepare(windows: F32) -> Prepared:
        inner = loop_runner(call, windows)

        def run(calls: int) -> int:
            # one thread while timing, and the caller's setting back afterwards: the thread
            # count is process-wide. no_grad once around the loop, outside the timed calls.
            threads = torch.get_num_threads()
            torch.set_num_threads(TORCH_THREADS)
            try:
                with torch.no_grad():
                    return inner(calls)
            finally:
                torch.set_num_threads(threads)

        def predict() -> NDArray[np.float32]:
            with torch.no_grad():
                return call(windows)

        return Prepared(run, predict)

    return prepare


def _onnxruntime(predictor: Predictor) -> Prepare:
    try:
        # imported here: onnx and onnxruntime are optional (the bench extra)
        import onnxruntime as ort  # noqa: PLC0415

        from companion.bench.onnx_graph import INPUT_NAME, build_onnx_model  # noqa: PLC0415
    except ImportError as exc:
        raise BackendUnavailableError(f"not installed ({exc.name or 'onnxruntime'})") from None
    options = ort.SessionOptions()
    options.intra_op_num_threads = ORT_THREADS
    options.inter_op_num_threads = ORT_THREADS
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    session = ort.InferenceSession(
        build_onnx_model(predictor.model).SerializeToString(),
        options,
        providers=["CPUExecutionProvider"],
    )
    run_session = session.run

    def call(feed: dict[str, F32]) -> Any:
        return run_session(None, feed)[0]

    def prepare(windows: F32) -> Prepared:
        feed = {INPUT_NAME: windows}
        return Prepared(loop_runner(call, feed), lambda: np.asarray(call(feed)))

    return prepare


BOTH = (1, 4)
BACKENDS: tuple[Backend, ...] = (
    Backend(
        "compiled",
        "compiled predictor",
        "python call",
        False,
        BOTH,
        "Predictor.predict: array in, new array out",
        _compiled,
    ),
    Backend(
        "compiled_kernel",
        "compiled kernel",
        "kernel alone",
        False,
        BOTH,
        "Predictor.time_kernel: the C loop timed inside C",
        _compiled_kernel,
    ),
    Backend(
        "stream",
        "compiled stream push",
        "python call",
        False,
        (1,),
        "Stream.push for one motor: one reading in, one prediction out",
        _stream,
    ),
    Backend(
        "thesis_kernel",
        "thesis kernel (Alg. 2)",
        "kernel alone",
        True,
        BOTH,
        "time_kernel(thesis=True): the thesis' Algorithm 2, same flags",
        _thesis_kernel,
    ),
    Backend(
        "thesis",
        "thesis kernel (Alg. 2)",
        "python call",
        True,
        BOTH,
        "Predictor.predict_thesis",
        _thesis_call,
    ),
    Backend(
        "numpy",
        "NumPy reference",
        "python call",
        True,
        BOTH,
        "companion.model.reference.predict, float64",
        _numpy,
    ),
    Backend(
        "torch",
        "torch eager",
        "python call",
        True,
        BOTH,
        f"PhysicalPredictor under torch.no_grad(), torch.set_num_threads({TORCH_THREADS})",
        _torch,
        third_party=True,
    ),
    Backend(
        "onnxruntime",
        "ONNX Runtime",
        "python call",
        False,
        BOTH,
        f"graph from companion.bench.onnx_graph, CPUExecutionProvider, "
        f"intra_op_num_threads={ORT_THREADS}, inter_op_num_threads={ORT_THREADS}",
        _onnxruntime,
        third_party=True,
    ),
)
