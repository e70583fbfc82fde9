"""``reguide-sim run``: run episodes of a cell against an openpi server or the proxy."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def add(sub) -> None:
    e = sub.add_parser("run", help="run episodes of a cell against an openpi server or the proxy")
    e.add_argument("--server", required=True, help="ws://HOST:PORT")
    e.add_argument("--cell", required=True, help="cell name, axis letter or 'all'")
    e.add_argument(
        "--cells-file", type=Path, default=None, help="take the cells from this file (reguide-sim cells --file)"
    )
    e.add_argument("--trials", type=int, default=1)
    e.add_argument("--first-trial", type=int, default=0)
    e.add_argument("--replan-steps", type=int, default=5)
    e.add_argument("--max-steps", type=int, default=520)
    e.add_argument("--no-grounding", action="store_true", help="send no reguide/* keys (bare runs)")
    e.add_argument("--grounding", default="oracle", metavar="oracle|perception:SPEC",
                   help="where the reguide/* keys come from: the simulator (oracle) or the perception grounding "
                        "with detector SPEC (geometric, oracle-seg, grounding-dino:DIR, owlv2:DIR)")
    e.add_argument("--no-refine", action="store_true",
                   help="perception: register once from the agent view, no wrist refinement or arrival correction")
    e.add_argument("--api-key", default=None)
    e.add_argument("--out", type=Path, default=None, help="JSON lines file (default: stdout)")


def run(args) -> None:
    from ..cell_files import load
    from ..cells import select
    from ..env import TabletopEnv
    from ..episode import EpisodeConfig, grounding_source, run_episode

    cells = select(args.cell, load(args.cells_file) if args.cells_file else None)
    grounding = False if args.no_grounding else True if args.grounding == "oracle" else args.grounding
    grounding_source(grounding)   # a bad --grounding is refused before the first episode
    config = EpisodeConfig(server=args.server, replan_steps=args.replan_steps, grounding=grounding,
                           max_steps=args.max_steps, api_key=args.api_key,
                           refine=not args.no_refine)
    out = open(args.out, "w") if args.out else sys.stdout
    try:
        for cell in cells:
            env = TabletopEnv(cell.task.layout)
            wins = 0
            for trial in range(args.first_trial, args.first_trial + args.trials):
                record = run_episode(config, cell, trial, env)
                wins += record["success"]
                out.write(json.dumps(record) + "\n")
                out.flush()
            print(f"{cell.name}: {wins}/{args.trials} successes", file=sys.stderr)
    finally:
        if args.out:
            out.close()
