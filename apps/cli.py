"""``pcaflow`` command line: one subcommand a module, one library call a subcommand.

Errors a user can cause (:class:`pcaflow.errors.PcaflowError`) are printed as one line
``pcaflow: error: ...`` with exit status 2, never as a traceback. Options with a range that
argparse cannot express (:data:`POSITIVE_OPTIONS`) are checked before a command starts, so
their error comes before anything the command prints. SIGINT, SIGTERM and SIGHUP stop a run
with every temporary output removed (:mod:`pcaflow.atomic`) and exit status 128 + signal.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys

from pcaflow import __version__
from pcaflow.atomic import Terminated, install_signal_handlers
from pcaflow.errors import ConfigError, PcaflowError, one_line

#: Options (argparse dest -> flag) every command that has them needs positive.
POSITIVE_OPTIONS = {"chunk_events": "--chunk-events"}

#: subcommand -> module in pcaflow.apps that defines ``add_parser(subparsers)`` and ``run(args)``.
COMMANDS = {
    "info": "cmd_info",
    "convert": "cmd_convert",
    "simulate": "cmd_simulate",
    "flow": "cmd_flow",
    "flow-eval": "cmd_flow_eval",
    "vo": "cmd_vo",
    "vo-eval": "cmd_vo_eval",
    "eval": "cmd_eval",
    "demo": "cmd_demo",
    "bench": "cmd_bench",
    "batch": "cmd_batch",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pcaflow",
        description="Event-camera toolkit: PCA event-based optical flow with lifetimes, and "
                    "visual odometry on that flow. Run 'pcaflow <command> --help' for the "
                    "options of each command.",
    )
    parser.add_argument("--version", action="version", version=f"pcaflow {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="<command>", required=True)
    for name, module in COMMANDS.items():
        importlib.import_module(f"pcaflow.apps.{module}").add_parser(sub)
    return parser


def check_options(args) -> None:
    """ConfigError for an option out of its range (see :data:`POSITIVE_OPTIONS`)."""
    for dest, flag in POSITIVE_OPTIONS.items():
        value = getattr(args, dest, None)
        if value is not None and value <= 0:
            raise ConfigError(f"{flag} must be a positive integer, got {value}")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    install_signal_handlers()
    try:
        check_options(args)
        return int(args.run(args) or 0)
    except PcaflowError as exc:
        print(f"pcaflow: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pcaflow: interrupted (no partial output was left under a final name)",
              file=sys.stderr)
        return 128 + signal.SIGINT
    except Terminated as exc:
        print(f"pcaflow: terminated by {signal.Signals(exc.signum).name} (no partial output was "
              f"left under a final name)", file=sys.stderr)
        return 128 + exc.signum
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
