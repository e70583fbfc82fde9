"""reguide-robot: the xArm6 client (or its MuJoCo twin) against an openpi server or the proxy.

    reguide-robot check --robot xarm6 --ip 192.168.1.222 --base-camera SERIAL --wrist-camera SERIAL
    reguide-robot check --robot twin [--move]
    reguide-robot home  --robot twin
    reguide-robot run   --robot twin --server ws://127.0.0.1:8100 --cell R1 --layout 0
    reguide-robot run   --robot xarm6 --ip IP --base-camera S1 --wrist-camera S2 --server ws://GPU:8100 --prompt "..."
    reguide-robot record --robot twin --demos 50 --out twin/demos.csv   (then reguide-stats mine ... --actions pose)
    reguide-robot recover --robot xarm6 --ip IP          (after a controller error: the operator's step)
    reguide-robot model -o xarm6.xml                     (the arm for reguide-proxy --profile joint --robot-model)
    reguide-robot serve-scripted --port 8000             (a scripted reach, to check the chain)
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from .commands import MODULES
from .errors import RobotError, UsageError


def _commands() -> dict:
    """Each command's name and its module (`robot_client.commands`)."""
    mods = [importlib.import_module(f"robot_client.commands.{m}") for m in MODULES]
    return {m.__name__.rpartition(".")[2].replace("_", "-"): m for m in mods}


def _parser(commands: dict | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="reguide-robot", description="ReGuide's xArm6 client and its MuJoCo twin")
    p.add_argument("--log-level", default="INFO")
    sub = p.add_subparsers(dest="command", required=True)
    for module in (commands or _commands()).values():
        module.add(sub)
    return p


def main(argv=None) -> int:
    """Exit status 0; 2 for a usage error (argparse's, or flags that do not go together); 1 for
    what the robot, a file or the server caused (a message). A bug is a traceback."""
    from perception.errors import GroundingError
    from proxy.errors import ProxyError
    from stats.errors import StatsError

    commands = _commands()
    parser = _parser(commands)
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return commands[args.command].run(args)
    except UsageError as exc:
        parser.error(f"{args.command}: {exc}")
    except (RobotError, GroundingError, StatsError, ProxyError, OSError) as exc:
        print(f"reguide-robot {args.command}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
