"""``reguide-robot bench``: the robot protocol on the twin: cells x layouts, bare and ReGuide, a report."""

from __future__ import annotations

import sys
from pathlib import Path


def add(sub) -> None:
    n = sub.add_parser("bench", help="the robot protocol on the twin: cells x layouts, bare and ReGuide, a report")
    n.add_argument("--checkpoint", type=Path, default=None, help="the twin backbone (default: the scripted reach)")
    n.add_argument("--stats", type=Path, required=True, help="statistics mined from the twin's demonstrations")
    n.add_argument("--cells", default="all", help="all, train, recombined, unseen, or a comma list (T1,R3,...)")
    n.add_argument("--layouts", type=int, default=10)
    n.add_argument("--methods", default="bare,reguide",
                   help="comma list: bare, reguide, or reguide: with ablation and beyond-paper ids joined by + "
                        "(reguide:X1+X2+X3)")
    n.add_argument("--ticks", type=int, default=300)
    n.add_argument("--grounding", default="oracle", help="ReGuide's side channel: oracle or perception[:SPEC]")
    n.add_argument("--out", type=Path, required=True)


def run(args) -> int:
    from ..bench import RobotBenchConfig, run

    results = run(RobotBenchConfig(stats=args.stats, out=args.out, checkpoint=args.checkpoint, cells=args.cells,
                                   layouts=args.layouts,
                                   methods=tuple(args.methods.split(",")), ticks=args.ticks,
                                   grounding=args.grounding))
    for m, cells in results["methods"].items():
        won = sum(c["successes"] for c in cells.values())
        print(f"{m}: {won}/{sum(c['trials'] for c in cells.values())}", file=sys.stderr)
    print(f"report: {args.out / 'report.md'}", file=sys.stderr)
    return 0
