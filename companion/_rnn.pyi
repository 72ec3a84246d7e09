"""Type stubs of the compiled kernels (cext/module.c)."""

from typing import Any

import numpy as np
from numpy.typing import NDArray

ARCH_RNN: int
ARCH_LSTM: int
ARCH_NN: int
ACT_LINEAR: int
ACT_SELU: int
ISA_AUTO: int
ISA_BASELINE: int
ISA_AVX2: int
ISA_AVX512: int

def isa_available(isa: int, /) -> bool: ...
def build_info() -> dict[str, Any]: ...

class Stream:
    n_motors: int
    input_filter: int
    max_gap_s: float
    closed_loop: int
    anchor_throttle: float
    anchor_period: int
    busy: bool
    def push(
        self,
        motor: int,
        t: float,
        throttle: float,
        rpm: float,
        voltage: float,
        current: float,
        temperature: float,
        /,
    ) -> tuple[float, float, float, float]: ...
    def push_many(
        self,
        motor: Any,
        t: Any,
        values: Any,
        out: Any,
        /,
    ) -> None: ...
    def reset(self, motor: int = -1, /) -> None: ...
    def ready(self, motor: int, /) -> bool: ...

class Kernel:
    isa: str
    macs_performed: int
    macs_eq20: int
    n_hist: int
    def __init__(
        self,
        arch: int,
        n_hist: int,
        hidden: tuple[int, ...],
        activation: int,
        output_activation: int,
        W_in: list[NDArray[np.float32]],
        W_rec: list[NDArray[np.float32]],
        b: list[NDArray[np.float32]],
        out_W: NDArray[np.float32],
        out_b: NDArray[np.float32],
        x_mean: NDArray[np.float32],
        x_std: NDArray[np.float32],
        y_mean: NDArray[np.float32],
        y_std: NDArray[np.float32],
        isa: int = ...,
    ) -> None: ...
    def predict(
        self, windows: Any, out: Any, standardized: bool = False, thesis: bool = False, /
    ) -> None: ...
    def time(self, windows: Any, out: Any, n_iter: int, thesis: bool = False, /) -> float: ...
    def stream(
        self,
        n_motors: int,
        input_filter: int,
        max_gap_s: float,
        closed_loop: int = 0,
        anchor_throttle: float = 0.1,
        anchor_period: int = 0,
    ) -> Stream: ...

EventTuple = tuple[float, int, int, int, float, float, int, int]
"""(t, motor, kind, signal, value, threshold, reason, motors)"""

class Engine:
    def __init__(
        self, kernel: Kernel, params: dict[str, object], channels: list[tuple[object, ...]]
    ) -> None: ...
    def reading(
        self,
        paired: bool,
        motor: int,
        t: float,
        throttle: float,
        age: float,
        rpm: float,
        voltage: float,
        current: float,
        temperature: float,
        error_count: int | None,
        flags: int,
        node: int,
        /,
    ) -> tuple[
        int,
        int,
        float,
        float,
        tuple[float, float, float, float],
        tuple[float, float, float, float],
        tuple[float, float, float],
        tuple[float, ...],
        list[EventTuple],
    ]: ...
    def setpoint(
        self, motor: int, t: float, throttle: float, timeouts: bool, /
    ) -> list[EventTuple]: ...
    def tick(self, t: float, /) -> list[EventTuple]: ...
    def resume(self, t: float, /) -> None: ...
    def run(
        self,
        inputs: Any,
        assessments: Any,
        stats: Any,
        event_ends: Any = None,
        deviations: Any = None,
        /,
    ) -> tuple[int, bytes]: ...
    def params(self) -> dict[str, object]: ...
    def channels(self) -> list[tuple[int, int, int, bool, bool, float, float]]: ...
    def fault_detail(self, motor: int, /) -> tuple[int, int, tuple[float, ...]] | None: ...
    def reading_period(self, motor: int, /) -> float: ...
    def states(self) -> list[tuple[int, int]]: ...
    def counters(self) -> dict[str, int]: ...

ENGINE_STATES: tuple[str, ...]
ENGINE_REASONS: tuple[str, ...]
ENGINE_EVENTS: dict[int, str]
ENGINE_PARAMS: tuple[str, ...]
ENGINE_LAYOUT: dict[str, tuple[int, dict[str, int]]]
SIG_NONE: int
SIG_STALL: int
IN_READING: int
IN_SAMPLE: int
IN_SETPOINT: int
IN_SETPOINT_ELSEWHERE: int
IN_TICK: int
INF_ERROR_COUNT: int
INF_CONFLICT: int
INF_NODE_CHANGED: int
INF_BAD_COUNT: int
ENGINE_MAX_MOTORS: int
AF_VALID: int
AF_LOST: int
AF_ENVELOPE: int
AF_ACTIVE: int
AF_HOLD: int
AF_SPINNING: int
AF_GAP: int
AF_ABSTAINED: int
AF_STALLED: int
ENGINE_RATE_READINGS: int

# cmp_can.h's DroneCAN part (cext/dronecan_module.c)

class Telemetry:
    def __init__(
        self,
        esc_to_motor: dict[int, int] | None = None,
        n_motors: int | None = None,
        command_node: int | None = None,
        esc_nodes: dict[int, int] | None = None,
        node_change_s: float = 3.0,
        transfer_timeout_s: float = 0.1,
        max_transfer_bytes: int = 64,
    ) -> None: ...
    def feed(
        self,
        frames: NDArray[np.void],
        times: NDArray[np.float64],
        inputs_out: NDArray[np.void],
        source_t_out: NDArray[np.float64],
        power_out: NDArray[np.int32],
        /,
    ) -> tuple[int, int]: ...
    def expire(self, t: float, /) -> None: ...
    def counts(self) -> dict[str, Any]: ...

DC_REASON_NAMES: tuple[str, ...]
CAN_FRAME_SIZE: int
TELEM_MAX_OUT: int

# CAN transports (cext/canio_module.c; companion/io/dronecan/c_transport.py)
def socketcan_setup(fd: int, /) -> None: ...
def socketcan_read(fd: int, frames_out: Any, drops_out: Any = None, /) -> int: ...

class ScdParser:
    def __init__(self) -> None: ...
    def feed(self, data: Any, frames_out: Any, /) -> int: ...
    def counts(self) -> dict[str, int]: ...

SOCKETCAN_BATCH: int
SOCKETCAN_RCVBUF: int
SCD_BUF: int
SCD_MIN_MSG: int

# the live intake (cext/intake_module.c; companion/detect/intake.py)
class Intake:
    def __init__(self, engine: Engine, config: dict[str, object], wake_fd: int = -1) -> None: ...
    def feed(self, frames: Any, now: float, /) -> None: ...
    def start(self, fd: int, transport: int, /) -> None: ...
    def stop(self) -> None: ...
    def drain(self, slots: Any, events: Any, /) -> tuple[int, int]: ...
    def status(self) -> dict[str, Any]: ...
    def counts(self) -> dict[str, Any]: ...
    def set_source(self, source: int, /) -> None: ...

INTAKE_SLOT_LAYOUT: tuple[int, dict[str, int]]
INTAKE_MAX_CHAN: int
SRC_AUTO: int
SRC_RAW: int
SRC_MAVLINK: int
TR_SOCKETCAN: int
TR_SOCKETCAND: int
