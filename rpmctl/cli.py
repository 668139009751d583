"""The rpmctl command line: one parser, ``main(argv) -> exit code``.

Exit codes: 0 ok, 1 runtime failure (a fault, hardware that does not answer), 2 usage or
configuration error (nothing moved).
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Optional

from . import __version__
from .errors import ConfigError, LogError, PlanningError, RpmctlError

log = logging.getLogger("rpmctl")

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # usage errors: exit 2 with the message, no traceback
        self.print_usage(sys.stderr)
        raise SystemExit(f"{self.prog}: error: {message}") from None


def _number_in(lo, hi, convert, what: str, unit: str = ""):
    """An argparse type: a number in [lo, hi], the message naming the range and its unit."""
    u = f" {unit}" if unit else ""

    def fmt(x) -> str:
        return str(x) if isinstance(x, int) else f"{x:g}"

    def parse(text: str):
        try:
            v = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what} (allowed {fmt(lo)}..{fmt(hi)}{u})") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{fmt(v)}{u} is outside the allowed range {fmt(lo)}..{fmt(hi)}{u}")
        return v

    parse.__name__ = what
    return parse


def _int_in(lo: int, hi: int):
    return _number_in(lo, hi, lambda t: int(t, 0), "an integer")


def _seconds(lo: float, hi: float):
    return _number_in(lo, hi, float, "a number of seconds", "s")


def _fault_spec(text: str) -> str:
    """``--fault``: checked when parsed (kind, time or cycle, keys and their ranges)."""
    from rpmctl_hal.sim.faults import FaultEvent

    try:
        FaultEvent.parse(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text


_fault_spec.__name__ = "fault spec"
FAULT_HELP = ("fault injection, e.g. drive_fault@500:node=2,code=0x2310 or loop_stall@1.0s:value=1.0 "
              "(repeatable; kinds: drive_fault, emcy_warning, heartbeat_loss, drop_tpdo, encoder_glitch, torque_limit, "
              "bus_error on the simulator; loop_stall, send_error on any bus)")


def _add_profile(p, sim=True):
    p.add_argument("--profile", metavar="P", help="robot profile YAML (default profiles/robot.yaml or $RPMCTL_PROFILE)")
    if sim:
        p.add_argument("--sim-build", metavar="B",
                       help="simulated build: a YAML file or a name in profiles/sim (default table1)")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="rpmctl", description="Control daemon for a redundantly actuated planar parallel manipulator.")
    ap.add_argument("--version", action="version", version=f"rpmctl {__version__}")
    ap.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("check", help="validate a profile and trajectory files; print a summary and the CAN bus load")
    _add_profile(p, sim=False)
    p.add_argument("files", nargs="*", metavar="FILE.yaml", help="trajectory, profile or simulated-build files")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("drives", help="commissioning: boot the network, print each drive")
    _add_profile(p)
    p.add_argument("--enable-test", action="store_true",
                   help="enable in torque mode at zero torque for 1 s, then disable")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("track", help="follow a trajectory file (on the simulator unless the profile says hardware)")
    _add_profile(p)
    p.add_argument("file", metavar="FILE", help="trajectory YAML, or a name in profiles/trajectories")
    p.add_argument("--output", metavar="run.mcap", help="MCAP log (default runs/track-<time>.mcap)")
    p.add_argument("--plot", metavar="errors.png", help="draw the X and Y tracking errors (the paper's Fig. 4)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--realtime", action="store_true", help="on the simulator: pace by the wall clock, not lockstep")
    p.add_argument("--live", nargs="?", const="8765", metavar="[HOST:]PORT",
                   help="publish the log's topics live over the Foxglove WebSocket protocol (default 127.0.0.1:8765)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC", type=_fault_spec, help=FAULT_HELP)
    p.add_argument("--standalone", action="store_true", help="never hand the job to a running daemon")
    p.add_argument("--socket", metavar="PATH", help="the daemon's control socket")
    p.add_argument("--wait-ready", type=_seconds(0, 3600), default=30.0, metavar="SECONDS",
                   help="with a daemon: wait this long for it to be ready (bus up, first estimate), 0..3600 (default 30)")
    p.add_argument("--no-progress", action="store_true")

    p = sub.add_parser("calibrate", help="drive the calibration path, identify the 12 parameters, validate")
    _add_profile(p)
    p.add_argument("--path", default="grid", metavar="NAME|FILE",
                   help="'grid' (recommended, default), 'paper' (the paper's circle) or a trajectory YAML with samples")
    p.add_argument("--validation", default="validation_circle", metavar="NAME|FILE",
                   help="validation path with samples (default: the paper's validation circle)")
    p.add_argument("--no-line-check", action="store_true",
                   help="on the simulator, skip tracking the paper's line with both profiles afterwards")
    p.add_argument("--output", metavar="calibrated.yaml", help="calibrated profile (default calibrated.yaml)")
    p.add_argument("--log", metavar="run.mcap", help="MCAP log of the collection (default runs/calibrate-<time>.mcap)")
    p.add_argument("--plot", metavar="FIG.png|DIR", help="the validation figure (the paper's Fig. 3): this file, or validation_joint_errors.png in this directory")
    p.add_argument("--json", action="store_true")
    p.add_argument("--datum", default="mean_length", metavar="SPEC",
                   help="what fixes the invisible scale: mean_length (default: the six link lengths average the "
                        "profile's), or a parameter held at its profile value (l_a1) or at a measured value (l_a1=243.5)")
    p.add_argument("--seed", type=_int_in(0, 2**32 - 1), default=1)
    p.add_argument("--maxiter", type=_int_in(1, 100_000), default=None,
                   help="DE generations, 1..100000 (default: the recommended settings)")
    p.add_argument("--paper-settings", action="store_true", help="DE exactly as the paper: N = 120, F 0.5, CR 0.8")
    p.add_argument("--standalone", action="store_true")
    p.add_argument("--socket", metavar="PATH")
    p.add_argument("--wait-ready", type=_seconds(0, 3600), default=30.0, metavar="SECONDS",
                   help="with a daemon: wait this long for it to be ready, 0..3600 (default 30)")
    p.add_argument("--no-progress", action="store_true")

    p = sub.add_parser("identify", help="identify the kinematic parameters from a calibration log or CSV, offline")
    _add_profile(p)
    p.add_argument("data", metavar="LOG.mcap|readings.csv")
    p.add_argument("--output", metavar="calibrated.yaml")
    p.add_argument("--json", action="store_true")
    p.add_argument("--datum", default="mean_length", metavar="SPEC", help="see rpmctl calibrate --help")
    p.add_argument("--seed", type=_int_in(0, 2**32 - 1), default=1)
    p.add_argument("--maxiter", type=_int_in(1, 100_000), default=None, help="DE generations, 1..100000")
    p.add_argument("--paper-settings", action="store_true")
    p.add_argument("--no-progress", action="store_true")

    p = sub.add_parser("replay", help="feed a recorded run through the estimator and controller again")
    _add_profile(p, sim=False)
    p.add_argument("log_file", metavar="LOG.mcap")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plot", metavar="out.png")

    p = sub.add_parser("plot", help="draw the tracking errors of one or more track logs on one figure (Fig. 4)")
    p.add_argument("logs", nargs="+", metavar="LOG.mcap", help="track logs; several are overlaid, aligned at the "
                                                               "start of the path (nominal vs calibrated)")
    p.add_argument("--label", action="append", metavar="TEXT", help="legend label per log, in order (repeatable)")
    p.add_argument("--output", metavar="fig.png", help="figure file (default: the first log's name .errors.png)")
    p.add_argument("--title", metavar="TEXT")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("serve", help="run as the system service: own the bus and the loop")
    p.add_argument("--config", metavar="FILE", help="service configuration (default: built-in simulator)")
    p.add_argument("--socket", metavar="PATH", help="control socket path (overrides the configuration)")

    p = sub.add_parser("sim", help="serve the simulated drives on a bus that crosses processes")
    _add_profile(p)
    p.add_argument("--listen", metavar="HOST:PORT",
                   help="socketcand-protocol server address (loopback; default 127.0.0.1:29536 unless --wire "
                        "is given alone)")
    p.add_argument("--wire", metavar="PATH",
                   help="serve the bus on this Unix socket, in binary frames, for python-can's interface "
                        "rpmctl-sim (profile bus: interface rpmctl-sim, channel PATH)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC")
    p.add_argument("--rt-priority", type=_int_in(0, 98), default=70, metavar="N",
                   help="SCHED_FIFO priority of the simulator's threads when permitted (0..98, default 70; "
                        "0: normal scheduling): the simulated drives stand in for hardware of their own")

    for name, text in (("status", "show the daemon's state"), ("enable", "enable the drives (hold position)"),
                       ("disable", "ramp to zero torque and disable"), ("stop", "stop the current job"),
                       ("estop", "quick stop now"), ("reset", "clear a fault")):
        p = sub.add_parser(name, help=text)
        p.add_argument("--socket", metavar="PATH")
        if name == "status":
            p.add_argument("--watch", nargs="?", const=1.0, type=_seconds(0.1, 3600), metavar="SECONDS",
                           help="refresh every SECONDS (default 1) until Ctrl-C")
        if name == "enable":
            p.add_argument("--wait-ready", type=_seconds(0, 3600), default=30.0, metavar="SECONDS",
                           help="wait this long for the daemon to be ready, 0..3600 (default 30)")
        p.add_argument("--json", action="store_true")
    return ap


# libraries whose INFO lines are chatter (canopen logs every SDO and NMT step): WARNING
# unless -vv asks for everything
CHATTY = ("canopen", "can")


# python-can's socketcand client (4.6) warns each time one TCP read ends inside a frame, which
# its buffer then completes: TCP's normal segmentation, many times a second at 1 kHz, no fault
_NOT_WARNINGS = {"can.interfaces.socketcand.socketcand": ("Got incomplete message => waiting for more data",)}


class _Demote(logging.Filter):
    """A library's WARNING that reports normal operation: logged as DEBUG (shown with -vv)."""

    def __init__(self, messages) -> None:
        super().__init__()
        self.messages = frozenset(messages)

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno == logging.WARNING and record.msg in self.messages:
            record.levelno, record.levelname = logging.DEBUG, "DEBUG"
            return logging.getLogger(record.name).isEnabledFor(logging.DEBUG)
        return True


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    for name in CHATTY:
        logging.getLogger(name).setLevel(logging.DEBUG if verbose >= 2 else logging.WARNING)
    for name, messages in _NOT_WARNINGS.items():
        logger = logging.getLogger(name)
        if not any(isinstance(f, _Demote) for f in logger.filters):
            logger.addFilter(_Demote(messages))


# commands whose handlers live outside rpmctl.commands
HANDLERS = {"plot": ("rpmctl.plots", "cmd_plot")}


def _handler(command: str):
    import importlib

    module, name = HANDLERS.get(command, ("rpmctl.commands", "cmd_" + command))
    return getattr(importlib.import_module(module), name)


def _wants_json(argv: Optional[list[str]]) -> bool:
    return "--json" in (sys.argv[1:] if argv is None else argv)


def _report_error(command: str, kind: str, message: str, as_json: bool, field: Optional[str] = None,
                  heading: str = "", log_path: Optional[str] = None) -> None:
    """An error as the user asked for output: JSON on stdout with ``--json`` (the same exit
    code), else text on stderr; ``log_path``: the log that was opened and records the error."""
    if as_json:
        import json

        out = {"ok": False, "command": command, "error": message, "kind": kind, "field": field}
        if log_path:
            out["log"] = log_path
        print(json.dumps(out, indent=2))
    else:
        print(f"rpmctl {command}: {heading}{message}" + (f"\n(recorded in {log_path})" if log_path else ""),
              file=sys.stderr)


def _option_of(message: str) -> Optional[str]:
    """The option an argparse message is about: 'argument --fault: ...' -> '--fault'."""
    import re

    m = re.search(r"argument ([^:]+):", message)
    return m.group(1).split("/")[0] if m else None


def main(argv: Optional[list[str]] = None) -> int:
    parser = build_parser()
    as_json = _wants_json(argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        if exc.code not in (0, None):
            if isinstance(exc.code, str):
                if as_json:
                    words = [a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")]
                    _report_error(words[0] if words else "(usage)", "usage", exc.code.split("error: ", 1)[-1], True, _option_of(exc.code))
                else:
                    print(exc.code, file=sys.stderr)
            return EXIT_USAGE
        return EXIT_OK
    _setup_logging(args.verbose)
    as_json = bool(getattr(args, "json", False))
    handler = _handler(args.command)
    cmd = args.command
    try:
        return int(handler(args) or 0)
    except ConfigError as err:
        _report_error(cmd, "configuration", str(err), as_json, err.field, "configuration error:\n",
                      getattr(err, "log", None))
        return EXIT_USAGE
    except PlanningError as err:
        _report_error(cmd, "planning", str(err), as_json, err.field, "trajectory rejected before any motion:\n")
        return EXIT_USAGE
    except LogError as err:
        _report_error(cmd, "input", str(err), as_json, None, "input file not usable:\n")
        return EXIT_USAGE
    except RpmctlError as err:
        _report_error(cmd, "runtime", str(err), as_json)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        _report_error(cmd, "interrupted", "interrupted", as_json)
        return 130
    except Exception as err:  # HAL errors and the unexpected: a message, exit 1
        from rpmctl_hal.errors import HalConfigError, HalError

        if isinstance(err, HalConfigError):
            _report_error(cmd, "configuration", str(err), as_json, getattr(err, "field", None), "configuration error:\n",
                          getattr(err, "log", None))
            return EXIT_USAGE
        if isinstance(err, HalError):
            _report_error(cmd, "hardware", str(err), as_json, None, "hardware: ", getattr(err, "log", None))
            return EXIT_FAILURE
        raise


if __name__ == "__main__":
    sys.exit(main())
