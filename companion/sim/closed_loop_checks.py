"""The closed-loop vehicle's checks against the physics, for docs/simulator.md.

``python -m companion.sim.closed_loop_checks [--plots docs/img]`` prints the tables of the
page's closed-loop section and, with ``--plots``, draws its figures. Every number comes from
a run here; nothing is typed in.

1. Hover throttle at a full and a half-charged battery against the static rotor map at the
   voltage the battery holds under load.
2. Attitude: a 10 degree roll kick and a 30 degree yaw set-point step in hover, against the
   PX4 default angle gains (MC_ROLL_P 6.5, MC_YAW_P 2.8 1/s).
3. Half a propeller (``prop_loss``) and D2 on motor 0 appearing in hover: the damaged motor's
   throttle against its diagonal partner's (motor 1, the same spin), the tilt, heading and
   altitude transient.
4. A stopped motor (``motor_stop``): what the PX4-shaped cascade makes of a quadrotor on
   three rotors, against the relaxed hover of Mueller and D'Andrea.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.sim.closed_loop import ClosedLoop, ClosedLoopResult, fly
from companion.sim.control import ControllerGains
from companion.sim.flight import simulate_flight
from companion.sim.mission import Leg, Mission, Noise, random_mission
from companion.sim.vehicle import Airframe, G, thrust_map
from companion.sim.vehicle_params import X500

F64 = NDArray[np.float64]
ONSET_S = 20.0
HOVER_M = 10.0


def hover_mission(hold_s: float = 60.0) -> Mission:
    """Take off to 10 m and hold, calm air, no sensor noise, no trims."""
    return Mission(
        name="hover",
        takeoff_altitude_m=HOVER_M,
        legs=(Leg("hover", hold_s, HOVER_M),),
        noise=Noise(gyro_rad_s=0.0, velocity_m_s=0.0),
        trims=False,
    )


def hover_throttle() -> list[dict[str, float]]:
    rows = []
    for soc in (1.0, 0.5):
        params = replace(X500, battery=replace(X500.battery, initial_soc=soc))
        r = fly([hover_mission()], [["T"] * 4], 20.0, params=params, seeds=[0])
        w = _window(r, 15.0, 20.0)
        u = float(r.motors.throttle[w, 0].mean())
        v = float(r.motors.voltage[w, 0, 0].mean())
        ideal = thrust_map(X500, round(v, 2)).throttle_for(X500.mass_kg * G / 4)
        rows.append({"soc": soc, "voltage_v": v, "throttle": u, "map_throttle": ideal})
    return rows


def _window(r: ClosedLoopResult, a: float, b: float) -> NDArray[np.bool_]:
    t = r.motors.t[:, 0, 0]
    out: NDArray[np.bool_] = (t >= a) & (t < b)
    return out


def attitude_steps() -> dict[str, Any]:
    """Roll kick and yaw step in hover: time series and their figures of merit."""
    gains = ControllerGains()
    out: dict[str, Any] = {}
    for axis, size in (("roll", 10.0), ("yaw", 30.0)):
        loop = ClosedLoop([hover_mission()], [["T"] * 4], duration_s=40.0, seeds=[0])
        for _ in range(2000):
            loop.step()
        if axis == "roll":
            loop.att[0, 0] += math.radians(size)
        else:
            loop.traj.yaw_sp = loop.traj.yaw_sp + math.radians(size)
        ref = loop.traj.yaw_sp[0] if axis == "yaw" else 0.0
        err = []
        for _ in range(300):
            loop.step()
            angle = loop.att[0, 0] if axis == "roll" else loop.att[0, 2]
            err.append(math.degrees(angle - ref))
        e = np.array(err)
        e = e if axis == "roll" else -e  # both decay from +size
        t = (np.arange(e.size) + 1) * loop.dt
        p = gains.att_p if axis == "roll" else gains.yaw_p
        settled = np.abs(e) < 0.1 * size
        after = np.flatnonzero(~settled)
        t10 = float(t[after[-1] + 1]) if after.size and after[-1] + 1 < t.size else float(t[0])
        out[axis] = {
            "size_deg": size,
            "t": t,
            "error_deg": e,
            "gain_1_s": p,
            "ideal_t10_s": math.log(10.0) / p,
            "t10_s": t10,
            "overshoot_pct": float(max(0.0, -e.min()) / size * 100.0),
        }
    return out


def faults() -> ClosedLoopResult:
    """Hover at 10 m; at 20 s motor 0 gets half a propeller, a stop, D2 (and one healthy)."""
    conds = [["T"] * 4, ["prop_loss", "T", "T", "T"], ["motor_stop", "T", "T", "T"]]
    conds.append(["D2", "T", "T", "T"])
    onset = np.full((4, 4), np.nan)
    onset[1:, 0] = ONSET_S
    return fly([hover_mission()] * 4, conds, 35.0, onset_s=onset, seeds=[0] * 4)


def damage_table(r: ClosedLoopResult) -> list[dict[str, Any]]:
    before, after = _window(r, 15.0, ONSET_S), _window(r, 30.0, 35.0)
    trans = _window(r, ONSET_S, ONSET_S + 5.0)
    rows = []
    for v, name in enumerate(("T", "prop_loss", "motor_stop", "D2")):
        u = r.motors.throttle[:, v]
        crashed = float(r.crashed_at_s[v])
        end = trans if math.isnan(crashed) else _window(r, ONSET_S, crashed)
        yaw = np.degrees(r.attitude[end, v, 2] - r.attitude[before, v, 2].mean())
        rows.append(
            {
                "condition": name,
                "u_damaged_before": float(u[before, 0].mean()),
                "u_partner_before": float(u[before, 1].mean()),
                "u_damaged_after": float(u[after, 0].mean()) if math.isnan(crashed) else None,
                "u_partner_after": float(u[after, 1].mean()) if math.isnan(crashed) else None,
                "u_others_after": float(u[after, 2:].mean()) if math.isnan(crashed) else None,
                "peak_tilt_deg": float(np.degrees(np.abs(r.attitude[end, v, :2])).max()),
                "peak_yaw_deg": float(np.abs(yaw).max()),
                "peak_yaw_rate_rad_s": float(np.abs(r.rates[end, v, 2]).max()),
                "altitude_dip_m": float(HOVER_M - r.altitude[end, v].min()),
                "crashed_after_s": None if math.isnan(crashed) else crashed - ONSET_S,
            }
        )
    return rows


def relaxed_hover_yaw_rate() -> float:
    """The yaw rate (rad/s) at which a quadrotor on two opposed rotors of one spin, carrying
    the weight, turns when yaw is let go (Mueller and D'Andrea's relaxed hover): their
    reaction torque against the rotors' in-plane drag (the model's only yaw damping)."""
    tmap = thrust_map(X500)
    af = Airframe()
    pos = np.asarray(X500.rotor_positions_m)
    damping = af.linear_drag_n_s_m / 4 * float(np.sum(pos**2))
    return tmap.yaw_moment_m * X500.mass_kg * G / damping


def open_against_closed(seed: int = 70_003, duration_s: float = 60.0) -> dict[str, Any]:
    """One random mission with D2 on motor 0 from 30 s, flown open and closed loop."""
    from companion.sim.physics import simulate  # noqa: PLC0415

    mission = random_mission(seed, duration_s)
    onset = np.full((1, 4), np.nan)
    onset[0, 0] = 30.0
    table = [["D2", "T", "T", "T"]]
    closed = fly([mission], table, duration_s, onset_s=onset, seeds=[seed])
    ol = simulate_flight(mission, duration_s, seed=seed)
    state = simulate(
        X500, ol.throttle[:, None, :], table, onset_s=onset, axial_speed=ol.inflow[:, None, :]
    )
    return {
        "t": closed.motors.t[:, 0, 0],
        "closed_u": closed.motors.throttle[:, 0, 0],
        "open_u": ol.throttle,
        "closed_thrust": closed.motors.thrust[:, 0, 0],
        "open_thrust": state.thrust[:, 0, 0],
        "closed_alt": closed.altitude[:, 0],
        "open_alt": ol.altitude,
    }


def plot_all(
    out: Path, steps: dict[str, Any], r: ClosedLoopResult, cmp: dict[str, Any]
) -> list[Path]:
    from companion.sim.plots import _pyplot  # noqa: PLC0415 (matplotlib on demand)

    plt = _pyplot()
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
    for ax, axis in zip(axes, ("roll", "yaw"), strict=True):
        s = steps[axis]
        ax.plot(s["t"], s["error_deg"], label="closed loop")
        ax.plot(s["t"], s["size_deg"] * np.exp(-s["gain_1_s"] * s["t"]), "--", label="ideal P loop")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set(
            title=f"{axis}: {s['size_deg']:g} deg error, MC_{axis.upper()}_P {s['gain_1_s']:g}",
            xlabel="s",
            ylabel="deg",
        )
        ax.legend()
    fig.tight_layout()
    paths.append(out / "sim_closed_loop_steps.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    t = r.motors.t[:, 0, 0]
    for v, name, stem in (
        (1, "half a propeller (prop_loss)", "blade_loss"),
        (2, "a stopped motor (motor_stop)", "rotor_loss"),
    ):
        show = (t > ONSET_S - 2) & (t < ONSET_S + (8 if v == 1 else 3))
        fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
        for m in range(4):
            axes[0].plot(
                t[show],
                r.motors.throttle[show, v, m],
                label=f"motor {m}"
                + (" (damaged)" if m == 0 else " (diagonal partner)" if m == 1 else ""),
            )
        axes[0].set(
            ylabel="throttle",
            title=f"motor 0 loses {name} at {ONSET_S:g} s, hover at {HOVER_M:g} m",
        )
        axes[0].legend(fontsize=8, ncol=2)
        for k, lab in enumerate(("roll", "pitch", "yaw")):
            axes[1].plot(t[show], np.degrees(r.attitude[show, v, k]), label=lab)
        axes[1].set(ylabel="deg")
        axes[1].legend(fontsize=8)
        axes[2].plot(t[show], r.altitude[show, v], label="altitude (m)")
        axes[2].plot(t[show], r.rates[show, v, 2], label="yaw rate (rad/s)")
        axes[2].set(xlabel="s")
        axes[2].legend(fontsize=8)
        fig.tight_layout()
        paths.append(out / f"sim_closed_loop_{stem}.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    fig, axes = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    axes[0].plot(cmp["t"], cmp["open_u"][:, 0], label="open loop: set-point for an ideal rotor")
    axes[0].plot(cmp["t"], cmp["closed_u"], label="closed loop: the controller answers D2")
    axes[0].axvline(30.0, color="k", lw=0.5)
    axes[0].set(ylabel="motor 0 throttle", title="a random mission, D2 on motor 0 from 30 s")
    axes[0].legend(fontsize=8)
    axes[1].plot(cmp["t"], cmp["open_thrust"], label="open loop")
    axes[1].plot(cmp["t"], cmp["closed_thrust"], label="closed loop")
    axes[1].set(ylabel="motor 0 thrust (N)", xlabel="s")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "sim_closed_loop_open_vs_closed.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def _row(*cells: object) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _after(row: dict[str, Any]) -> str:
    if row["u_damaged_after"] is None:
        return "-"
    return " / ".join(
        f"{row[k]:.3f}" for k in ("u_damaged_after", "u_partner_after", "u_others_after")
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--plots", type=Path, default=None, help="write the figures here")
    args = parser.parse_args(argv)
    print(_row("battery", "V under load", "closed-loop hover throttle", "static map at that V"))
    print(_row("---", "---:", "---:", "---:"))
    for h in hover_throttle():
        v, u, ideal = h["voltage_v"], h["throttle"], h["map_throttle"]
        print(_row(f"{h['soc']:.0%}", f"{v:.2f}", f"{u:.3f}", f"{ideal:.3f}"))
    steps = attitude_steps()
    print()
    print(
        _row(
            "step",
            "gain (1/s)",
            "ideal P loop: 10 % left after (s)",
            "closed loop: within 10 % after (s)",
            "overshoot",
        )
    )
    print(_row("---", "---:", "---:", "---:", "---:"))
    for axis, st in steps.items():
        print(
            _row(
                f"{axis} {st['size_deg']:g} deg",
                f"{st['gain_1_s']:g}",
                f"{st['ideal_t10_s']:.2f}",
                f"{st['t10_s']:.2f}",
                f"{st['overshoot_pct']:.0f} %",
            )
        )
    r = faults()
    print()
    print(
        _row(
            "motor 0",
            "u0 / u1 before",
            "u0 / u1 / u2,3 after",
            "peak tilt (deg)",
            "peak heading change (deg)",
            "peak yaw rate (rad/s)",
            "altitude dip (m)",
            "crash after (s)",
        )
    )
    print(_row("---", "---", "---", "---:", "---:", "---:", "---:", "---:"))
    for row in damage_table(r):
        crash = row["crashed_after_s"]
        print(
            _row(
                row["condition"],
                f"{row['u_damaged_before']:.3f} / {row['u_partner_before']:.3f}",
                _after(row),
                f"{row['peak_tilt_deg']:.1f}",
                f"{row['peak_yaw_deg']:.1f}",
                f"{row['peak_yaw_rate_rad_s']:.2f}",
                f"{row['altitude_dip_m']:.2f}",
                "-" if crash is None else f"{crash:.2f}",
            )
        )
    rate = relaxed_hover_yaw_rate()
    print(f"\nrelaxed-hover yaw rate of this airframe on two rotors: {rate:.1f} rad/s")
    if args.plots is not None:
        for p in plot_all(args.plots, steps, r, open_against_closed()):
            print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
