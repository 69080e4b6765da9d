"""`inf3dp` command line: a thin layer over the library (each subcommand lives in its stage's package).

Every subcommand module exposes ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``,
and keeps its top-level imports light so that ``inf3dp --help`` is fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import Cancelled, Inf3dpError
from .progress import install_sigint_cancel  # noqa: F401 - where the commands found it

# name -> module implementing it
SUBCOMMANDS: dict[str, str] = {
    "fields": "inf3dp_ros.fields.cli",
    "toolpath": "inf3dp_ros.toolpath.cli",
    "motion": "inf3dp_ros.motion.cli",
    "trajectory": "inf3dp_ros.robot.cli",
    "plan": "inf3dp_ros.pipeline_cli",
    "demo": "nodes.demo",
    "replay": "nodes.replay",
    "recover": "nodes.replay",
    "check": "nodes.replay",
    "call": "nodes.shell",
    "echo": "nodes.shell",
    "topics": "nodes.shell",
}


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="inf3dp",
        description="INF-3DP multi-axis 3D printing planner: fields -> toolpath -> motion -> robot trajectory.",
    )
    parser.add_argument("--version", action="version", version=f"inf3dp_ros {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, modname in SUBCOMMANDS.items():
        mod = importlib.import_module(modname)
        add = getattr(mod, f"add_{name}_arguments", None) or mod.add_arguments
        runner = getattr(mod, f"run_{name}", None) or mod.run
        helptext = getattr(mod, f"HELP_{name.upper()}", None) or getattr(mod, "HELP", "")
        p = sub.add_parser(name, help=helptext, description=helptext)
        add(p)
        p.set_defaults(_run=runner)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except Cancelled as e:
        print(f"inf3dp: {e}; files already written are kept", file=sys.stderr)
        return 130
    except Inf3dpError as e:
        print(f"inf3dp: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("inf3dp: interrupted; files already written are kept", file=sys.stderr)
        return 130
    except OSError as e:  # a disk that fills up, a directory removed under a running stage...
        where = f" ({e.filename})" if getattr(e, "filename", None) else ""
        print(f"inf3dp: error: {e.strerror or e}{where}; files already written are kept", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
