"""Record tests/fixtures/sim_flight.tlog: a pymavlink sender streams a simulated healthy
X500 flight over loopback UDP; a recorder on the other side stamps every datagram as it
arrives and writes it the way QGroundControl and MAVProxy do (8-byte big-endian microseconds,
then the frame).

What the sender sends, from system 1 (component 1) unless said:
- ESC_STATUS (291) at 100 Hz and ESC_INFO (290) at 10 Hz, MAVLink 2 (pymavlink's wheels lack
  both: the frames are packed by companion.io.logs.tlog.pack_frame with the upstream crc_extra);
- ACTUATOR_OUTPUT_STATUS (375) at 100 Hz (PWM 1000 + 1000 u), MAVLink 2, from pymavlink;
- SERVO_OUTPUT_RAW (36) at 10 Hz and HEARTBEAT at 1 Hz (armed, quadrotor) as MAVLink 1
  frames (old links mix them), EXTENDED_SYS_STATE (in air) at 2 Hz, GLOBAL_POSITION_INT
  (20 m) at 10 Hz;
- a ground station's HEARTBEAT from system 255 at 1 Hz (the reader must ignore it).

Usage: ``.venv/bin/python scripts/make_tlog_fixture.py [OUT] [--seconds 8]``. It takes about
as long as the flight (it paces in real time, so the arrival stamps are a real recorder's).
"""

from __future__ import annotations

import argparse
import os
import socket
import threading
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v10 import common as v1
from pymavlink.dialects.v20 import common as v2

from companion.analysis.scenarios import Scenario, simulate_batch
from companion.io.logs.tlog import (
    ESC_INFO,
    ESC_STATUS,
    esc_info_payload,
    esc_status_payload,
    pack_frame,
    tlog_record,
)


def record(sock: socket.socket, out: list[bytes], stop: threading.Event) -> None:
    sock.settimeout(0.2)
    while not stop.is_set():
        try:
            data = sock.recv(65535)
        except TimeoutError:
            continue
        out.append(tlog_record(time.time_ns() // 1000, data))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", type=Path, default=Path("tests/fixtures/sim_flight.tlog"))
    parser.add_argument("--seconds", type=float, default=8.0)
    args = parser.parse_args()
    run = simulate_batch([Scenario("flight", "healthy", 3, args.seconds + 2.0)])
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    port = rx.getsockname()[1]
    records: list[bytes] = []
    stop = threading.Event()
    thread = threading.Thread(target=record, args=(rx, records, stop), daemon=True)
    thread.start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav2 = v2.MAVLink(None, srcSystem=1, srcComponent=1)
    mav1 = v1.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = v2.MAVLink(None, srcSystem=255, srcComponent=190)
    seq = 0
    arrays = [r.arrays for r in run]
    start = 200  # skip the first 2 s (spool-up on the ground)
    n = min(len(a.t) for a in arrays)
    t0 = time.monotonic()
    for i in range(start, n):
        k = i - start
        due = t0 + k * 0.01
        time.sleep(max(0.0, due - time.monotonic()))
        boot_us = int(arrays[0].t[i] * 1e6)
        u = [float(a.throttle[i]) for a in arrays]
        meas = [a.measured[i] for a in arrays]
        frames: list[bytes] = []
        if k % 100 == 0:
            frames.append(v1.MAVLink_heartbeat_message(2, 12, 128 | 1, 0, 4, 3).pack(mav1))
            frames.append(v2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(gcs))
        if k % 50 == 0:
            frames.append(v2.MAVLink_extended_sys_state_message(0, 2).pack(mav2))
        if k % 10 == 0:
            frames.append(
                v2.MAVLink_global_position_int_message(
                    boot_us // 1000, 0, 0, 20000, 20000, 0, 0, 0, 0
                ).pack(mav2)
            )
            pwm = [int(1000 + 1000 * x) for x in u] + [900] * 4
            frames.append(
                v1.MAVLink_servo_output_raw_message(boot_us & 0xFFFFFFFF, 0, *pwm).pack(mav1)
            )
            temps = tuple(round(m[3] * 100) for m in meas)
            frames.append(pack_frame(ESC_INFO, esc_info_payload(boot_us, 0, 4, temps), seq=seq))
            seq += 1
        actuators = [1000.0 + 1000.0 * x for x in u] + [0.0] * 28
        frames.append(v2.MAVLink_actuator_output_status_message(boot_us, 4, actuators).pack(mav2))
        payload = esc_status_payload(
            boot_us, 0, tuple(round(m[0]) for m in meas),
            tuple(float(m[1]) for m in meas), tuple(float(m[2]) for m in meas),
        )  # fmt: skip
        frames.append(pack_frame(ESC_STATUS, payload, seq=seq))
        seq += 1
        for f in frames:
            tx.sendto(f, ("127.0.0.1", port))
    time.sleep(0.3)
    stop.set()
    thread.join()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(b"".join(records))
    print(f"wrote {args.out}: {len(records)} records, {sum(map(len, records))} bytes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
