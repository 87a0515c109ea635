"""``rt-controller``: the TwinCAT-like ADS target with the 2 ms loop on a simulated plant.

    rt-controller --machine FILE --plant FILE [--bind 127.0.0.1] [--port 48898] [--net-id ID]

Settings come from ``RT_*`` environment variables (:mod:`rt_controller.settings`); the options
here override them. Runs until SIGTERM or Ctrl-C; exit code 0 after a clean stop, 1 when a child
failed, 2 for bad settings or files.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, version
from types import FrameType

from rt_controller.settings import build_settings
from rt_controller.supervisor import Supervisor
from shared.errors import ConfigError
from shared.logs import configure_logging


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rt-controller",
        description="ADS target running the 2 ms contour-error loop on a simulated plant",
    )
    p.add_argument("--machine", help="machine file (TOML) or shipped name, env RT_MACHINE_FILE")
    p.add_argument("--plant", help="plant file (TOML) or shipped name, env RT_PLANT_FILE")
    p.add_argument("--bind", help="IP address of the ADS server (127.0.0.1)")
    p.add_argument("--port", type=int, help="ADS TCP port (48898)")
    p.add_argument("--net-id", help="AMS NetId (default: the bind address + .1.1)")
    p.add_argument("--cpu", type=int, help="core for the loop process (-1: the last one)")
    p.add_argument("--spin-us", type=float, help="busy-wait before each deadline, µs (200)")
    p.add_argument("--sched-priority", type=int, help="SCHED_FIFO priority, 0 = off (80)")
    p.add_argument("--watchdog-s", type=float, help="default client watchdog, s (1.0)")
    p.add_argument("--log-level", help="logging level (INFO)")
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    return p


def _version() -> str:
    try:
        return version("contour-twin")
    except PackageNotFoundError:  # pragma: no cover - a checkout without install
        return "unknown"


def _stop_before_start(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(0)


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point of ``rt-controller``."""
    # Until the supervisor takes over the signals nothing exists that needs cleaning up: a
    # SIGTERM or Ctrl-C while loading the files is a plain, successful stop.
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, _stop_before_start)
    args = _parser().parse_args(argv)
    configure_logging(args.log_level or "INFO")
    try:
        settings = build_settings(
            machine_file=args.machine,
            plant_file=args.plant,
            bind_host=args.bind,
            tcp_port=args.port,
            ams_net_id=args.net_id,
            cpu_core=args.cpu,
            spin_us=args.spin_us,
            sched_priority=args.sched_priority,
            watchdog_s=args.watchdog_s,
            log_level=args.log_level,
        )
    except ConfigError as exc:
        logging.getLogger("rt_controller").error("rt-controller: %s", exc)
        return 2
    return Supervisor(settings).run()


if __name__ == "__main__":
    sys.exit(main())
