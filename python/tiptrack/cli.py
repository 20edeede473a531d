"""The ``tiptrack`` command line. Each subcommand lives in ``tiptrack.commands.<name>``."""

from __future__ import annotations

import argparse
import importlib
import sys

# Subcommands, in the order `tiptrack --help` lists them.
COMMANDS = ["demo", "simulate", "replay", "evaluate", "montecarlo", "sweep", "bench", "convert", "calibrate", "dropout", "serve", "soak", "view", "config"]


def package_version() -> str:
    """The installed distribution's version; the extension's own if the package metadata is absent
    (e.g. run from a source tree on PYTHONPATH)."""
    from importlib import metadata

    try:
        return metadata.version("tiptrack")
    except metadata.PackageNotFoundError:
        import tiptrack

        return str(getattr(tiptrack, "__version__", "unknown"))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tiptrack", description="Surgical instrument tip tracking by asynchronous sensor fusion.")
    p.add_argument("--version", action="version", version=f"tiptrack {package_version()}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"tiptrack.commands.{name}").register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except BrokenPipeError:
        return 0
    except Exception as e:  # noqa: BLE001 - one clear line for users, the type says which error
        from tiptrack import TiptrackError

        # OSError: a port in use, a file that cannot be written: the user's to fix, not a bug.
        if isinstance(e, (TiptrackError, OSError, ValueError)):
            print(f"tiptrack {args.command}: {type(e).__name__}: {e}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
