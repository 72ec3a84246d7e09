"""The flight recorder: every input of the Pipeline at full precision (from which replay
reproduces the run) and every assessment (the DESIGN.md CSV's rows: predictions, errors,
states), in one binary file per stretch of a power-on (:mod:`companion.io.logs.flight_log`,
``companion-input-log/2``; ``companion recording export`` turns it into the CSV and the text
input log). docs/recorder.md has the naming, rotation, retention and error rules in full.

One power-on (one service start) is one :class:`FlightRecorder`, writing files
``20261217T061500Z-000-5e554a4e.flight`` (UTC start, sequence number, boot id), a new one past
``rotate_mb``, the oldest deleted past ``keep_mb``.

- The live path hands it a block at a time (:meth:`FlightRecorder.block`: the engine's input
  and assessment records as they are, one ``writev``); the per-record methods write the same
  file (a chunk each, packed by hand: :mod:`companion.service.recorder_chunks`), so there is
  one format.
- Crash safety: every chunk is written whole to the OS before the call returns (no fsync), so
  ``kill -9`` loses at most the chunk being written, and the reader skips a torn last chunk.
- Errors: a full disk, a vanished directory or any other I/O error never reaches the caller.
  The file counts its errors, logs the first of an episode and its end, drops records while it
  fails and tries again at most once per ``retry_s``. A chunk that failed half-written is cut
  off before the next one, so a file never holds a torn chunk anywhere but at its end.
"""

from __future__ import annotations

import logging
import math
import os
import re
import struct
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from companion.detect.assessment import Assessment
from companion.detect.engine import ASSESSMENT_DTYPE, INPUT_DTYPE
from companion.io.logs import flight_log, input_log
from companion.io.logs.input_log import Scalar
from companion.kinds import STATES, RecorderState
from companion.service import recorder_chunks
from companion.service.logs import log_fields
from companion.service.recorder_chunks import CODES, RecorderError
from companion.service.recorder_files import LineFile, WriteGuard
from companion.telemetry import EscReading, Setpoint, VehicleState

log = logging.getLogger("companion.recorder")

MB: Final = 1_000_000
#: The recorder's file names: stamp, sequence number, boot id, extension.
#: (.csv and .inputs.jsonl: the pairs earlier versions wrote, which retention still counts)
NAME_PATTERN: Final = re.compile(
    r"(\d{8}T\d{6}Z)-(\d{3,})-([0-9a-z]+)\.(flight|csv|inputs\.jsonl)\Z"
)
SUFFIX: Final = ".flight"
#: Metadata keys the recorder writes itself.
OWN_KEYS: Final = ("format", "seq", "boot_id", "started_utc", "input_log")
_KEY: Final = re.compile(r"[A-Za-z_][A-Za-z0-9_.\-]*\Z")
__all__ = ["CODES", "NAME_PATTERN", "SUFFIX", "FlightRecorder", "RecorderError", "boot_id"]
_BOOT_ID: Final = Path("/proc/sys/kernel/random/boot_id")


def boot_id() -> str:
    """The first 8 hex digits of the kernel's boot id ("nobootid" where there is none)."""
    try:
        return _BOOT_ID.read_text().strip().replace("-", "")[:8].lower() or "nobootid"
    except OSError:
        return "nobootid"


def _check_metadata(metadata: Mapping[str, str | float]) -> dict[str, str | float]:
    out: dict[str, str | float] = {}
    for key, value in metadata.items():
        if not isinstance(key, str) or not _KEY.match(key):
            raise RecorderError(f"recorder metadata key {key!r}: letters, digits and _ . - only")
        if key in OWN_KEYS:
            raise RecorderError(f"recorder metadata key {key!r} is the recorder's own")
        if isinstance(value, bool) or not isinstance(value, str | int | float):
            raise RecorderError(
                f"recorder metadata {key!r}: a str, int or float, not {type(value).__name__}"
            )
        if isinstance(value, str) and ("\n" in value or "\r" in value or "\x00" in value):
            raise RecorderError(f"recorder metadata {key!r}: the value has a line break or NUL")
        out[key] = value
    return out


class FlightRecorder:
    """The flight log of one power-on (module docstring).

    Args:
        directory: where the files go (created if missing).
        metadata: the header's ``metadata`` (and so the exported CSV's ``# key: value``
            lines): source, vehicle, model, ``model_fingerprint`` (also the header's own
            field), the configuration's fingerprint. Keys are identifiers; values str, int or
            float; :data:`OWN_KEYS` are the recorder's.
        rotate_mb: MB (10^6 bytes) of a file before the next one is started.
        keep_mb: MB of recorder files kept in ``directory``; the oldest beyond it are deleted
            (the current file never is).
        clock_wall: wall time (s since the epoch) for the file names.
        clock: monotonic time (s) for the retry interval.
        retry_s: s between attempts while the file fails.

    Raises:
        RecorderError: ``rotate_mb`` not > 0, ``keep_mb`` below ``rotate_mb``, ``retry_s`` not
            > 0, or metadata the files cannot hold. An unusable directory is not an error
            here: it is counted and retried like any other I/O error.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        *,
        metadata: Mapping[str, str | float],
        rotate_mb: float = 64,
        keep_mb: float = 2048,
        clock_wall: Callable[[], float] = time.time,
        clock: Callable[[], float] = time.monotonic,
        retry_s: float = 1.0,
    ) -> None:
        if not rotate_mb > 0 or not math.isfinite(rotate_mb):
            raise RecorderError(f"recorder rotate_mb {rotate_mb!r}: a size in MB, > 0")
        if not keep_mb >= rotate_mb or not math.isfinite(keep_mb):
            raise RecorderError(
                f"recorder keep_mb {keep_mb!r}: at least rotate_mb ({rotate_mb:g} MB)"
            )
        if not retry_s > 0:
            raise RecorderError(f"recorder retry_s {retry_s!r}: > 0 s")
        self.directory = Path(directory)
        self.metadata = _check_metadata(metadata)
        self.rotate_bytes = int(rotate_mb * MB)
        self.keep_bytes = int(keep_mb * MB)
        self.boot_id = boot_id()
        self.started_utc = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(clock_wall()))
        self.seq = self._first_seq()
        self.files: list[Path] = []
        """Every file started, in order (a file exists once written to)."""
        self.on_health: Callable[[bool, str], None] | None = None
        """Called when the recorder starts failing (True, what and why) and when it writes
        again (False, a summary): the service turns each into one STATUSTEXT. Set it with
        :meth:`watch_health`, which also reports a failure of the constructor's own opening."""
        self._failing = False
        self._guard = WriteGuard("flight log", clock, retry_s, self._health_changed)
        self._log: LineFile | None = None
        self._tried = False  # this file was attempted before
        self._closed_bytes = 0  # bytes of the files closed so far
        self._error_counts: dict[int, int] = {}
        self.rows = 0
        self.records = 0
        self.deleted = 0
        self.rejected = 0
        self.delete_errors = 0
        self._created = 0
        self._closed = False
        self._start_file()
        self._open()
        self._retention()

    # -- naming ---------------------------------------------------------------------------------

    def _stem(self, seq: int) -> str:
        return f"{self.started_utc}-{seq:03d}-{self.boot_id}"

    def _first_seq(self) -> int:
        """0, or one past the files a recorder of the same second and boot left."""
        try:
            names = [p.name for p in self.directory.iterdir()]
        except OSError:
            return 0
        seqs = [
            int(m.group(2))
            for m in map(NAME_PATTERN.match, names)
            if m and m.group(1) == self.started_utc and m.group(3) == self.boot_id
        ]
        return max(seqs, default=-1) + 1

    def _start_file(self) -> None:
        self.path = self.directory / (self._stem(self.seq) + SUFFIX)
        self.files.append(self.path)
        self._tried = False

    def _file_metadata(self) -> dict[str, str | float]:
        return {
            "source": "live",
            **self.metadata,
            "seq": self.seq,
            "boot_id": self.boot_id,
            "started_utc": self.started_utc,
        }

    def _open(self) -> bool:
        """Create this file if it is not open; False (counted) if it cannot be."""
        if self._log is not None:
            return True
        overwrite, self._tried = self._tried, True  # our own earlier, failed attempt
        header = flight_log.header_line(
            self._file_metadata(),
            str(self.metadata.get("model_fingerprint", "")),
            input_dtype=INPUT_DTYPE,
            assessment_dtype=ASSESSMENT_DTYPE,
            codes=CODES,
            states=STATES,
        )
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._log = LineFile(self.path, header, overwrite=overwrite)
            self._created += 1
        except OSError as exc:
            self._guard.failed(self.path, exc)
            return False
        return True

    # -- writing --------------------------------------------------------------------------------

    def block(
        self,
        inputs: NDArray[np.void],
        source_t: NDArray[np.float64],
        power_pct: NDArray[np.int32],
        assessments: NDArray[np.void],
    ) -> None:
        """A block of the live path, as one chunk (one ``writev``): what :meth:`reading`,
        :meth:`setpoint` and :meth:`assessment` would have recorded of it, the records as the
        engine holds them.

        Args:
            inputs: ``INPUT_DTYPE`` records, readings (``READING``) and set-points
                (``SETPOINT``, ``SETPOINT_ELSEWHERE``) in arrival order; a reading's flags
                carry its source check (``CONFLICT``, ``NODE_CHANGED_FLAG``).
            source_t: s, each input's source stamp (the interface's own).
            power_pct: each input's power rating (%; -1 for a set-point).
            assessments: ``ASSESSMENT_DTYPE``, one per reading of ``inputs``, in order.

        Raises:
            RecorderError: arrays of the wrong dtype or lengths, or an input of another kind
                (programming errors, raised at once). I/O errors are counted, never raised.
        """
        parts, n, m = recorder_chunks.block_parts(inputs, source_t, power_pct, assessments)
        if n and self._gate(n + m) and self._write(parts, n + m):
            self.records += n
            self.rows += m

    def assessment(self, a: Assessment, *, label: str = "", error_count: int | None = None) -> None:
        """One CSV row: the reading, its set-point and age, the predictions, errors and state.

        Args:
            a: the Pipeline's assessment.
            label: the propeller/fault condition in force ("" = unknown, live).
            error_count: the ESC's error counter; default: that of the newest reading of ESC
                ``a.motor`` given to :meth:`reading` (0 before any).
        """
        if not self._gate():
            return
        if error_count is None:
            error_count = self._error_counts.get(a.motor, 0)
        try:
            data = recorder_chunks.row(a, label, error_count)
        except (TypeError, ValueError, struct.error) as exc:  # this row only
            self._reject(exc)
            return
        if self._write(data):
            self.rows += 1

    def reading(self, r: EscReading) -> None:
        """An ESC reading (every field, both stamps, full precision)."""
        self._error_counts[r.motor] = int(r.error_count)
        self._one(recorder_chunks.reading, r)

    def setpoint(self, sp: Setpoint) -> None:
        """A set-point."""
        self._one(recorder_chunks.setpoint, sp)

    def vehicle(self, s: VehicleState) -> None:
        """A vehicle state (an input-log line of its own chunk)."""
        self._one(lambda v: recorder_chunks.lines(input_log.vehicle_line(v)), s)

    def record(self, kind: str, t: float, /, **fields: Scalar) -> None:
        """Anything else (an input-log line of its own chunk): events, actions, judgements,
        command attempts and acks, the service's start (configuration fingerprint, model,
        versions), the throttle source chosen.

        Args:
            kind: what it is; not ``esc``, ``sp``, ``veh`` (the typed records).
            t: s, on the Pipeline's clock.
            **fields: scalar values (str, float, int, bool, None); not ``k``.

        Raises:
            RecorderError: a reserved kind or field name, or a value that is not a scalar
                (programming errors, raised at once).
        """
        try:
            line = input_log.other_line(kind, t, fields)
        except (input_log.InputLogError, TypeError) as exc:
            raise RecorderError(f"recorder record {kind!r}: {exc}") from None
        if self._gate() and self._write(recorder_chunks.lines(line)):
            self.records += 1

    def _gate(self, count: int = 1) -> bool:
        """Whether to try writing now (a closed recorder or a failing file drops it)."""
        if not (self._closed or self._guard.failing):
            return True  # the common case, first: this runs three times per reading
        if self._closed:
            self._guard.drop(count)
            return False
        return self._guard.allowed(count)

    def _one(self, make: Callable[[Any], bytes], obj: object) -> None:
        if not self._gate():
            return
        try:
            data = make(obj)
        except (TypeError, ValueError, OverflowError, struct.error) as exc:  # this record only
            self._reject(exc)
            return
        if self._write(data):
            self.records += 1

    def _write(self, data: bytes | list[Any], count: int = 1) -> bool:
        """One chunk to the file (True), or counted as ``count`` records dropped (False)."""
        f = self._log
        if f is None:
            if not self._open():
                self._guard.drop(count - 1)  # the failed opening counted one
                return False
            f = self._log
            assert f is not None
        try:
            f.write(data)
        except OSError as exc:
            self._guard.failed(self.path, exc, count)
            return False
        if self._guard.failing:
            self._guard.succeeded(self.path)
        if f.size >= self.rotate_bytes:
            self._rotate()
        return True

    def _reject(self, exc: Exception) -> None:
        self.rejected += 1
        if self.rejected == 1:
            log_fields(
                log,
                logging.ERROR,
                f"recorder: a record refused ({exc}); counting the others silently",
                event="recorder_rejected",
            )

    # -- rotation and retention -----------------------------------------------------------------

    def _rotate(self) -> None:
        self._close_file()
        self.seq += 1
        self._start_file()
        self._open()
        self._retention()

    def _close_file(self) -> None:
        if self._log is not None:
            lf, self._log = self._log, None
            self._closed_bytes += lf.size
            lf.close()

    def _retention(self) -> None:
        """Delete the least recently written recordings beyond ``keep_mb`` (never the current
        file): a stem's files together (an old CSV and input-log pair, an export beside its
        file)."""
        try:
            entries = list(self.directory.iterdir())
        except OSError:
            return  # no directory yet: nothing to delete
        pairs: dict[str, list[tuple[Path, int, float]]] = {}
        for p in entries:
            m = NAME_PATTERN.match(p.name)
            if not m:
                continue
            try:
                st = p.stat()
            except OSError:
                continue
            stem = p.name[: m.end(3)]
            pairs.setdefault(stem, []).append((p, st.st_size, st.st_mtime))
        total = sum(size for files in pairs.values() for _, size, _ in files)
        current = self.path.name[: -len(SUFFIX)]
        oldest = sorted(
            (max(mtime for _, _, mtime in files), stem)
            for stem, files in pairs.items()
            if stem != current
        )
        for _, stem in oldest:
            if total <= self.keep_bytes:
                break
            for p, size, _ in pairs[stem]:
                try:
                    p.unlink()
                except FileNotFoundError:
                    pass
                except OSError as exc:
                    self.delete_errors += 1
                    if self.delete_errors == 1:
                        log_fields(
                            log,
                            logging.ERROR,
                            f"recorder: cannot delete an old recording ({exc.strerror or exc})",
                            event="recorder_error",
                            file=str(p),
                        )
                    continue
                total -= size
                self.deleted += 1

    # -- the rest -------------------------------------------------------------------------------

    def sync(self) -> None:
        """fsync the current file (blocking, never raises): what a power cut could otherwise
        lose. Safe to call from another thread: it opens the file by name."""
        for path in (self.path,):
            try:
                fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
            except OSError:
                continue
            try:
                os.fsync(fd)  # Linux: flushes the file's pages whichever descriptor wrote them
            except OSError:
                pass
            finally:
                os.close(fd)

    @property
    def stats(self) -> dict[str, int]:
        """Counters: ``rows`` (assessments: the CSV's rows), ``records`` (inputs and other
        records), ``bytes`` (written, the files' headers included), ``files`` (created),
        ``write_errors``, ``dropped`` (records and rows lost to errors), ``rejected`` (records
        the format could not hold), ``deleted`` (files removed by retention),
        ``delete_errors``."""
        return {
            "rows": self.rows,
            "records": self.records,
            "bytes": self._closed_bytes + (0 if self._log is None else self._log.size),
            "files": self._created,
            "write_errors": self._guard.errors,
            "dropped": self._guard.dropped,
            "rejected": self.rejected,
            "deleted": self.deleted,
            "delete_errors": self.delete_errors,
        }

    @property
    def health(self) -> dict[str, str | int | None]:
        """What the ground station is told (the MQTT status' ``health.recorder``): ``state``
        ``ok``, ``failing`` (a file cannot be written: ``reason`` and ``file`` say which and
        why) or ``closed``; ``bytes`` written, ``dropped`` records, ``write_errors``,
        ``rejected`` records, ``rows`` and ``records`` written (issue 27, finding 5)."""
        guard = self._failing_guard()
        stats = self.stats
        state: RecorderState = (
            "closed" if self._closed else "failing" if guard is not None else "ok"
        )
        return {
            "state": state,
            "reason": None if guard is None else f"cannot write the {guard.what}: {guard.reason}",
            "file": None if guard is None or guard.path is None else str(guard.path),
            "bytes": stats["bytes"],
            "dropped": stats["dropped"],
            "write_errors": stats["write_errors"],
            "rejected": stats["rejected"],
            "rows": stats["rows"],
            "records": stats["records"],
        }

    def _failing_guard(self) -> WriteGuard | None:
        return self._guard if self._guard.failing else None

    def watch_health(self, callback: Callable[[bool, str], None]) -> None:
        """Set :attr:`on_health`; if the recorder is failing already (the card was not
        writable at start) the callback hears it at once."""
        self.on_health = callback
        guard = self._failing_guard()
        if guard is not None:
            callback(True, self._failing_text(guard))

    @staticmethod
    def _failing_text(guard: WriteGuard) -> str:
        return f"recorder failing: cannot write the {guard.what}: {guard.reason}"

    def _health_changed(self) -> None:
        """One call of :attr:`on_health` per change of the recorder's health."""
        guard = self._failing_guard()
        failing = guard is not None
        if failing == self._failing:
            return
        self._failing = failing
        if self.on_health is None:
            return
        if guard is not None:
            self.on_health(True, self._failing_text(guard))
        else:
            s = self.stats
            self.on_health(
                False,
                f"recorder writing again ({s['dropped']} records lost, {s['write_errors']} errors)",
            )

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Close the current file (idempotent); records given afterwards are dropped and
        counted."""
        if not self._closed:
            self._close_file()
            self._closed = True

    def __enter__(self) -> FlightRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
