"""The failure modes of the campaign: what each breaks (from the onset, ``world.AT``), whether a
real fault stays observable through it, and what names the blindness when it does not.

A mode is a function of the :class:`~companion.campaign.world.World` that sets its failure up
(before the onset: the world's clock is at the fork). ``evidence`` lists what must be reported
after the onset for the run to count as "named" (an event kind, ``reason:<reason>`` of a
motor event, ``recorder_failing``, ``vehicle_stale``, ``mqtt_kept``): never silence.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mav2

from companion.sitl.esc_nodes import EscNodeConfig
from companion.sitl.virtual_link import VEHICLE_ADDRESS

if TYPE_CHECKING:
    from companion.campaign.world import World

FAULT_MOTOR = 2
"""The motor a real fault strikes; the failure modes that concern one motor take 0, 1 or 3."""
SPOOF_ADDRESS = ("127.0.0.1", 14999)
"""Another sender on the companion's MAVLink port (not the vehicle's address)."""


@dataclass(frozen=True)
class Mode:
    """One failure mode.

    Attributes:
        name: as in the tables. what: one line.
        apply: sets the failure up on a world forked just before the onset.
        blind: "" when a real fault on :data:`FAULT_MOTOR` stays observable; otherwise why not.
        evidence: what must be reported after the onset (module docstring), healthy or not.
        after_s: how long the run goes on after the onset (s).
        acts: False when no action can be sent whatever is found (MAVLink down): a
            detection is then counted without its action.
    """

    name: str
    what: str
    apply: Callable[[World], None]
    blind: str = ""
    evidence: tuple[str, ...] = ()
    after_s: float = 4.0
    acts: bool = True


def _nothing(w: World) -> None:
    pass


def _stall(seconds: float) -> Callable[[World], None]:
    def apply(w: World) -> None:
        w.sim.stall(w.at, seconds)

    return apply


def _silent_esc(w: World) -> None:
    w.sim.clock.call_at(w.at, w.sim.nodes[1].stop)


def _all_silent(w: World) -> None:
    def stop_all() -> None:
        for node in w.sim.nodes:
            node.stop()

    w.sim.clock.call_at(w.at, stop_all)


def _duplicate_index(w: World) -> None:
    w.sim.add_node(EscNodeConfig(30, 0), w.at, seed=w.seed + 1000)


def _duplicate_node_id(w: World) -> None:
    w.sim.add_node(EscNodeConfig(21, 1), w.at, seed=w.seed + 2000)


def _rogue(w: World) -> None:
    w.sim.rogue(40, 3, w.at)


def _spoof(w: World) -> None:
    """Another address speaks as the vehicle (its system and component id) at 10 Hz: disarmed,
    and falling at 15 m/s."""
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)

    def send() -> None:
        now = w.sim.clock.now()
        hb = mav.heartbeat_encode(
            mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_PX4, 0, 0, mav2.MAV_STATE_STANDBY
        )
        pos = mav.global_position_int_encode(int(now * 1000), 0, 0, 0, 30_000, 0, 0, 1500, 0)
        w.link.inject(SPOOF_ADDRESS, hb.pack(mav) + pos.pack(mav))
        w.sim.clock.call_at(now + 0.1, send)

    w.sim.clock.call_at(w.at, send)


def _clock_step(offset: float) -> Callable[[World], None]:
    """The wall clock steps (NTP): the kernel's receive stamps move, the reader's monotonic
    time does not. (The records' own clock cannot step on the live path, where the reader
    and the loop share the monotonic clock; a log whose clock steps is replay's: the
    Pipeline's time_step, tests/test_core_hardening.py.)"""

    def apply(w: World) -> None:
        w.sim.step_clock(w.at, offset)

    return apply


def _setpoints_lost(w: World) -> None:
    def lose() -> None:
        w.sim.commands_enabled = False

    w.sim.clock.call_at(w.at, lose)


def _rate(keep_every: int) -> Callable[[World], None]:
    def apply(w: World) -> None:
        w.sim.decimate(set(range(w.sim.n_motors)), keep_every, w.at)

    return apply


def _broker_down(w: World) -> None:
    w.broker.down(w.at, w.at + 8.0)


def _mavlink_down(w: World) -> None:
    w.link.down(w.at)


def _full_disk(w: World) -> None:
    w.full_disk_at(w.at)


def _garbage_frames(w: World) -> None:
    def on() -> None:
        w.sim.garbage_per_tick = 20  # 2,000 random frames a second beside the real ones

    w.sim.clock.call_at(w.at, on)


def _garbage_datagrams(w: World) -> None:
    rng = random.Random(w.seed)

    def send() -> None:
        now = w.sim.clock.now()
        for addr in (VEHICLE_ADDRESS, SPOOF_ADDRESS):
            w.link.inject(addr, bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 280))))
        w.sim.clock.call_at(now + 0.02, send)

    w.sim.clock.call_at(w.at, send)


def _burst(w: World) -> None:
    w.sim.burst(w.at, 50_000, seed=w.seed)


MODES: dict[str, Mode] = {
    m.name: m
    for m in (
        Mode("none", "nothing fails (the control)", _nothing),
        Mode("stall 0.05 s", "the service stops for 0.05 s (SIGSTOP, a GC pause)", _stall(0.05)),
        Mode("stall 0.2 s", "the service stops for 0.2 s", _stall(0.2)),
        Mode("stall 0.45 s", "the service stops for 0.45 s", _stall(0.45)),
        Mode("stall 1 s", "the service stops for 1 s", _stall(1.0), evidence=("service_stall",)),
        Mode(
            "stall 3 s",
            "the service stops for 3 s",
            _stall(3.0),
            evidence=("service_stall",),
            after_s=6.0,
        ),
        Mode(
            "silent ESC",
            "motor 1's ESC stops reporting; its motor spins on",
            _silent_esc,
            evidence=("telemetry_lost",),
        ),
        Mode(
            "all ESCs silent",
            "every ESC stops reporting (the bus, the ESCs' supply)",
            _all_silent,
            blind="no ESC reports: nothing to compare",
            evidence=("bus_silent",),
        ),
        Mode(
            "duplicate ESC index",
            "a second node (30) reports ESC index 0 too",
            _duplicate_index,
            evidence=("reason:conflicting_sources",),
        ),
        Mode(
            "duplicate node id",
            "a second device with motor 1's node id (21) reports ESC 1",
            _duplicate_node_id,
            evidence=("reason:conflicting_sources",),
        ),
        Mode(
            "rogue node",
            "node 40 reports ESC 3 with impossible values",
            _rogue,
            evidence=("reason:conflicting_sources",),
        ),
        Mode(
            "spoofed vehicle",
            "another address says the vehicle is disarmed and falling",
            _spoof,
            evidence=("mavlink_refused",),
        ),
        Mode(
            "wall clock +5 s",
            "the wall clock steps 5 s ahead (the kernel's CAN stamps move)",
            _clock_step(5.0),
        ),
        Mode(
            "set-points lost",
            "the flight controller's esc.RawCommand stops",
            _setpoints_lost,
            blind="no set-point: no prediction, no stall rule",
            evidence=("command_lost",),
        ),
        Mode("telemetry 50 Hz", "every ESC reports at 50 Hz", _rate(2)),
        Mode(
            "telemetry 25 Hz",
            "every ESC reports at 25 Hz",
            _rate(4),
            blind="readings too far apart for the model (issue 30's model-free check)",
            evidence=("reason:rate_too_low",),
        ),
        Mode(
            "broker down",
            "the MQTT broker is unreachable for 8 s",
            _broker_down,
            evidence=("mqtt_kept",),
            after_s=9.0,
        ),
        Mode(
            "MAVLink down",
            "the flight controller's link is gone for good",
            _mavlink_down,
            evidence=("vehicle_stale",),
            acts=False,
        ),
        Mode(
            "full disk",
            "every write to the disk fails (recorder, MQTT spool)",
            _full_disk,
            evidence=("recorder_failing",),
        ),
        Mode("garbage frames", "2,000 random CAN frames a second", _garbage_frames),
        Mode(
            "garbage datagrams",
            "random bytes to the MAVLink port, 100 a second",
            _garbage_datagrams,
            evidence=("mavlink_refused",),
        ),
        Mode("burst of 50,000 frames", "50,000 random frames at one instant", _burst),
    )
}
"""Every failure mode, by name."""

FAULTS: tuple[str, ...] = ("motor_stop", "prop_loss", "D2")
"""The real faults occurring during each failure mode (``companion.sim.conditions``)."""
