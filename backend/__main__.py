"""`python -m backend serve|db|token|clips`: the service's commands without the agent's
imports (the same commands as `ubp2 serve|db|token|clips`)."""

from __future__ import annotations

import argparse
import sys

from backend.cli import ServiceCommandError, add_commands


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m backend")
    add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return int(args.run(args))
    except ServiceCommandError as exc:
        print(f"error: {exc}", file=sys.stderr)  # noqa: T201
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
