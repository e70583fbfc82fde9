"""``reguide-sim registration``: the proxy's derived grounding (--client reguide-sim) of every cell's
first states, against the simulator."""

from __future__ import annotations

from pathlib import Path

from ..errors import UsageError


def add(sub) -> None:
    rg = sub.add_parser("registration", help="the proxy's derived grounding (--client reguide-sim) of every cell's "
                                             "first states, against the simulator")
    rg.add_argument("--stats", type=Path, required=True, help="the statistics the proxy runs with (its vocabulary)")
    rg.add_argument("--detector", type=Path, default=None, metavar="DIR", help="a fitted segmenter (default: the "
                                                                                 "preset's own)")
    rg.add_argument("--cells", default="all")
    rg.add_argument("--trials", type=int, default=10)
    rg.add_argument("--out", type=Path, required=True)


def run(args) -> None:
    from ..benchmark.registration import measure

    if args.trials < 1:
        raise UsageError("--trials must be at least 1")
    result = measure(args.stats, args.detector, args.cells, args.trials, args.out)
    print(f"report: {args.out / 'report.md'}; all: {result['summary']['all']}")
