"""``reguide-sim``: record demonstrations, list composition cells, run episodes.

    reguide-sim record --tasks train --demos 50 --out demos.hdf5 [--images]
    reguide-sim cells [--json] [--write-states] [--file my_cells.json]
    reguide-sim run --server ws://HOST:PORT --cell NAME --trials K --replan-steps H [--no-grounding]
    reguide-sim speed [--cell A1] [--steps 2000] [--replan-steps 5]
    reguide-sim train-backbone --backbone vinn --demos 50 --out vinn.npz
    reguide-sim train-backbone --backbone visuomotor --demos 50 --out visuomotor/ [--resume] [--device cuda]
    reguide-sim serve-backbone --backbone vinn --checkpoint vinn.npz --chunk 10 --port 8000
    reguide-sim bench --backbone habitual --stats stats.json --trials 20   (the diagnostic: no checkpoint)
    reguide-sim backbone-speed --checkpoint visuomotor/ [--queries 200]
    reguide-sim backbone-probe --checkpoint visuomotor/ [--cells O4,O7]   (does it go where the object is?)
    reguide-sim compare RUN_A RUN_B [-o comparison.md]   (two bench folders, episode by episode)
    reguide-sim fit-detector DEMOS --out DIR   (the segmenter the proxy's --client derivation registers with)
    reguide-sim registration --stats STATS --out DIR   (that derivation's grounding of every cell's first states)
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .commands import MODULES
from .errors import SimError, UsageError


def _commands() -> dict:
    """Each command's name and its module (`sim_clients.commands`)."""
    mods = [importlib.import_module(f"sim_clients.commands.{m}") for m in MODULES]
    return {m.__name__.rpartition(".")[2].replace("_", "-"): m for m in mods}


def _parser(commands: dict | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="reguide-sim", description="ReGuide's MuJoCo benchmark world")
    sub = p.add_subparsers(dest="command", required=True)
    for module in (commands or _commands()).values():
        module.add(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Exit status 0; 2 for a usage error (argparse's, or flags that do not go together); 1 for
    an error a user or the world caused (a message). A bug is a traceback, never a message."""
    from perception.errors import GroundingError
    from proxy.errors import ProxyError
    from stats.errors import StatsError

    commands = _commands()
    parser = _parser(commands)
    args = parser.parse_args(argv)
    try:
        commands[args.command].run(args)
    except UsageError as exc:
        parser.error(f"{args.command}: {exc}")
    except (SimError, StatsError, ProxyError, GroundingError, OSError) as exc:
        print(f"reguide-sim: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
