"""``companion demo``: the whole story in one command, on built-in defaults (docs/demo.md).

A simulated X500 takes off on the closed-loop simulator, a propeller breaks on one motor, the
onboard service (``companion run``'s, unchanged) finds it on the DroneCAN ESC telemetry and
commands the response through MAVSDK, the mock PX4 obeys, and the timeline says how fast and
how hard it came down. Nothing to install beyond the package: no broker, no PX4, no CAN
hardware.
"""

# ruff: noqa: PLC0415 (imports inside run() keep ``companion --help`` light)
from __future__ import annotations

import argparse
import asyncio
import logging
import sys
import warnings
from pathlib import Path
from typing import Any

from companion.errors import CompanionError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--fault",
        default="prop_loss",
        help="the injected condition (prop_loss, motor_stop, D2, D3, D4, "
        "magnet_weakening, ...) or none (default %(default)s)",
    )
    p.add_argument("--motor", type=int, default=1, help="the faulty motor, 0-3 (default 1)")
    p.add_argument(
        "--at",
        type=float,
        default=20.0,
        dest="at_s",
        help="s after power-on when the fault appears (default 20: cruising)",
    )
    p.add_argument(
        "--policy",
        default="parachute",
        help="advisory, land, terminate, parachute or graded (default parachute; the "
        "shipped params' advisory would only warn)",
    )
    p.add_argument(
        "--fallback",
        default="terminate",
        help="sent when the command is denied: none, land, terminate (default %(default)s)",
    )
    p.add_argument("--deny", help="the mock PX4 denies this command (terminate, parachute, land)")
    p.add_argument("--seed", type=int, default=0, help="wind, noise and timing (default 0)")
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="simulated seconds per second (default 1: real time). Whether this machine "
        "holds it is measured at the start (the simulator's lag behind its clock); a speed it "
        "does not hold is lowered to what it measured, saying so, or refused",
    )
    p.add_argument(
        "--altitude",
        type=float,
        default=30.0,
        dest="altitude_m",
        help="cruise height, m (default 30)",
    )
    p.add_argument(
        "--duration",
        type=float,
        dest="duration_s",
        help="the longest run, s (default: the fault + 12 s, a hot ESC's + 40 s, or 30 s)",
    )
    p.add_argument("--headless", action="store_true", help="no live view: the timeline at the end")
    p.add_argument(
        "--json", action="store_true", help="print the timeline as JSON (implies --headless)"
    )
    p.add_argument(
        "--record",
        type=Path,
        help="keep the service's recording (.flight) and timeline.json here",
    )
    p.add_argument(
        "--broker", help="also publish the status to this MQTT broker (mqtt://HOST:PORT)"
    )
    p.add_argument(
        "--embedded-broker",
        type=int,
        metavar="PORT",
        help="run an MQTT 3.1.1 broker (amqtt, the demo extra) on 127.0.0.1:PORT and "
        "publish to it, for `companion monitor --broker mqtt://127.0.0.1:PORT`",
    )
    p.add_argument(
        "--mavlink-port", type=int, help="the service's MAVLink UDP port (default: a free one)"
    )
    p.add_argument(
        "--log-level", default="error", help="the service's log level on stderr (default error)"
    )


def _options(args: argparse.Namespace) -> Any:
    from companion.demo.scenario import DemoError, DemoOptions

    broker = args.broker
    if args.embedded_broker is not None:
        if broker is not None:
            raise DemoError("--broker and --embedded-broker: choose one")
        broker = f"mqtt://127.0.0.1:{args.embedded_broker}"
    return DemoOptions(
        fault=args.fault,
        motor=args.motor,
        at_s=args.at_s,
        policy=args.policy,
        fallback=args.fallback,
        seed=args.seed,
        speed=args.speed,
        altitude_m=args.altitude_m,
        duration_s=args.duration_s,
        record=args.record,
        broker=broker,
        deny=args.deny,
        mavlink_port=args.mavlink_port,
    )


def run(args: argparse.Namespace) -> int:
    from companion.demo import timeline
    from companion.demo.scenario import check_options, run_demo
    from companion.service.logs import setup_logging

    options = _options(args)
    check_options(options)
    setup_logging(args.log_level, "logfmt", stream=sys.stderr)
    headless = args.headless or args.json or not sys.stdout.isatty()
    view = None
    if not headless:
        from companion.demo.live import LiveView

        view = LiveView()

    def on_speed(decision: Any) -> None:
        # at once, on stderr (the live view keeps it above the display): the run starts over
        print(f"companion demo: {decision.message}", file=sys.stderr, flush=True)

    async def main() -> dict[str, Any]:
        async with _embedded_broker(args.embedded_broker):
            return await run_demo(
                options, on_tick=view.update if view is not None else None, on_speed=on_speed
            )

    try:
        summary = asyncio.run(main())
    finally:
        if view is not None:
            view.close()
    if options.record is not None:
        (options.record / "timeline.json").write_text(timeline.dumps(summary) + "\n")
    if args.json:
        print(timeline.dumps(summary))
    else:
        print(timeline.text(summary))
        if options.record is not None:
            print(f"recording and timeline.json: {options.record}")
    return 0


BROKER_SHUTDOWN_S = 3.0
"""How long the embedded broker may take to stop once the run is over."""


class _embedded_broker:  # noqa: N801 (used as a context manager, like a function)
    """amqtt on 127.0.0.1:``port`` for the run (nothing when ``port`` is None)."""

    def __init__(self, port: int | None) -> None:
        self.port = port
        self.broker: Any = None

    async def __aenter__(self) -> None:
        if self.port is None:
            return
        try:
            with warnings.catch_warnings():  # amqtt's passlib imports crypt (deprecated in 3.11)
                warnings.simplefilter("ignore", DeprecationWarning)
                from amqtt.broker import Broker  # type: ignore[import-untyped,import-not-found,unused-ignore]
        except ImportError:
            raise CompanionError(
                "--embedded-broker needs amqtt (pip install amqtt; MQTT 3.1.1), or use --broker "
                "with a mosquitto of your own"
            ) from None
        # amqtt >= 0.11's own plugin section (its older "auth"/entry-point form is deprecated):
        # anonymous clients on loopback only, no $SYS chatter
        config = {
            "listeners": {"default": {"type": "tcp", "bind": f"127.0.0.1:{self.port}"}},
            "plugins": {
                "amqtt.plugins.authentication.AnonymousAuthPlugin": {"allow_anonymous": True}
            },
        }
        with warnings.catch_warnings():  # the plugins import passlib, which imports crypt
            warnings.simplefilter("ignore", DeprecationWarning)
            self.broker = Broker(config)
        try:
            await self.broker.start()
        except Exception as exc:  # amqtt raises its own BrokerError or OSError for a busy port
            raise CompanionError(
                f"--embedded-broker {self.port}: cannot listen on 127.0.0.1:{self.port}: {exc}"
            ) from exc
        logging.getLogger("companion.demo").warning(
            "embedded MQTT broker on mqtt://127.0.0.1:%d", self.port
        )

    async def __aexit__(self, *exc: object) -> None:
        if self.broker is None:
            return
        # amqtt's shutdown waits for every QoS 1 delivery in flight, 5 s each, to a monitor
        # that may be slow or gone: measured, a demo with two monitors attached stayed up for
        # 47 minutes after its timeline. The run is over; the broker gets a few seconds.
        log = logging.getLogger("companion.demo")
        try:
            await asyncio.wait_for(self.broker.shutdown(), BROKER_SHUTDOWN_S)
        except asyncio.CancelledError:
            task = asyncio.current_task()
            if task is not None and task.cancelling():
                raise  # the run itself is being cancelled (Ctrl-C): not ours to swallow
            log.warning("embedded MQTT broker: its shutdown was cancelled; stopped anyway")
        except TimeoutError:
            log.warning(
                "embedded MQTT broker: deliveries still pending after %.0f s; stopped anyway",
                BROKER_SHUTDOWN_S,
            )
        except Exception as e:  # amqtt's own errors at shutdown: the run is already over
            log.warning("embedded MQTT broker: shutdown failed (%s); stopped anyway", e)
