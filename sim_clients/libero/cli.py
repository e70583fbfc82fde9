"""``reguide-libero``: the paper's LIBERO cells through ReGuide (run in ``make env-libero``'s environment).

    reguide-libero cells                        # the cells, their anchors and instructions
    reguide-libero make-cells                   # write and validate the cells' BDDL files and states
    reguide-libero run --server ws://HOST:PORT --cell A1 --trials 3
    reguide-libero bench --server ws://PROXY --bare-server ws://SERVER --out docs/results/libero-...
                         [--zero-server ws://DERIVING-PROXY]   # also openpi's keys alone
    reguide-libero record --cell O6 --demos 10 --out demos/O6.hdf5   # scripted demonstrations, LIBERO's layout
    reguide-libero speed                        # what a step costs under each render setting
    reguide-libero frames demos/*.hdf5 --out frames.npz   # frames to fit the proxy's segmenter on
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    from .cells import CELLS

    CELL_NAMES = tuple(CELLS)  # noqa: N806
    p = argparse.ArgumentParser(prog="reguide-libero", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("cells", help="list the cells")
    m = sub.add_parser("make-cells", help="write each composition cell's BDDL file and initial states, validated")
    m.add_argument("--cells", default="comp", help="comp (default), A, B, C, D or a comma list")
    m.add_argument("--trials", type=int, default=50)
    m.add_argument("--out", type=Path, default=None, help="folder (default: the package's cells/)")
    for name, what in (("run", "episodes of some cells against one server"),
                       ("bench", "bare and ReGuide on the same stored states, with the benchmark's report")):
        r = sub.add_parser(name, help=what)
        r.add_argument("--cells", default="all", help="all, orig, comp, A, B, C, D or a comma list")
        r.add_argument("--trials", type=int, default=50)
        r.add_argument("--replan-steps", type=int, default=5)
        r.add_argument("--max-steps", type=int, default=520)
        r.add_argument("--api-key", default=None)
        r.add_argument("--out", type=Path, required=name == "bench", default=None)
        r.add_argument("--diagnostic", choices=("habitual", "instructed"), default=None,
                       help="send the scripted check policy (sim_clients.libero.scripted) the boxes of the anchor "
                            "task's referents (habitual) or of the cell's (instructed)")
        r.add_argument("--no-multisampling", action="store_true",
                       help="render without multisampling: faster, but the images differ from LIBERO's")
        r.add_argument("--no-reflections", action="store_true",
                       help="render without reflections: faster, but the images differ from LIBERO's")
        if name == "run":
            r.add_argument("--server", required=True, help="ws://HOST:PORT of the proxy or a policy server")
            r.add_argument("--no-grounding", action="store_true", help="send no reguide/* keys (a bare run)")
        else:
            r.add_argument("--server", required=True, help="the proxy (ReGuide in front of the policy server)")
            r.add_argument("--bare-server", default=None, help="the policy server itself (method bare)")
            r.add_argument("--zero-server", default=None,
                           help="a proxy with --client libero-openpi: the same episodes sending only openpi's keys "
                                "(method reguide:zero, the side channel derived at the proxy)")
    d = sub.add_parser("record", help="scripted expert demonstrations of a task, in LIBERO's HDF5 layout")
    d.add_argument("--cell", required=True, choices=CELL_NAMES, metavar="CELL",
                   help="the task (an original task or a cell)")
    d.add_argument("--demos", type=int, default=10)
    d.add_argument("--images", action="store_true", help="also store the two cameras (128 px), as LIBERO does")
    d.add_argument("--out", type=Path, required=True, help="the .hdf5 file")
    f = sub.add_parser("frames", help="demonstration frames, labelled, for reguide-proxy fit-detector (--client)")
    f.add_argument("demos", type=Path, nargs="+", help="LIBERO-layout demonstration files (the statistics' own)")
    f.add_argument("--out", type=Path, required=True, help="the frames file (.npz)")
    f.add_argument("--client", default="libero-openpi", help="the client profile whose sent images to render")
    f.add_argument("--frames", type=int, default=8, help="frames of each demonstration, the first included")
    s = sub.add_parser("speed", help="steps per second of an episode's loop under each render setting")
    s.add_argument("--cell", default="O3", choices=CELL_NAMES, metavar="CELL")
    s.add_argument("--steps", type=int, default=50)
    s.add_argument("--out", type=Path, default=None, help="also write speed.json and report.md here")
    return p


def main(argv: list[str] | None = None) -> int:
    """Exit status 0; 2 for a usage error; 1 for what the world, a file or a server caused (a
    message). A bug is a traceback."""
    from perception.errors import GroundingError
    from proxy.errors import ProxyError
    from stats.errors import StatsError

    from ..errors import SimError, UsageError

    parser = build_parser()
    args = parser.parse_args(argv)
    from . import cells as C

    try:
        if args.command == "cells":
            for c in C.CELLS.values():
                print(f"{c.name:4} {c.axis:14} {c.anchor}\n     {c.instruction}")
            return 0
        if args.command == "make-cells":
            report = C.make_cells(C.select(args.cells), args.trials, args.out or C.CELL_DIR)
            print(json.dumps({k: (v[:5] + [f"... {len(v) - 5} more"] if len(v) > 5 else v) or "every state valid"
                              for k, v in report.items()}, indent=1))
            return 1 if any(v and v[-1].endswith("not written") for v in report.values()) else 0
        if args.command == "record":
            from .record import record

            kept = record(C.CELLS[args.cell], args.demos, args.out, images=args.images)
            print(f"{len(kept)} demonstrations -> {args.out}")
            return 0 if kept else 1
        if args.command == "frames":
            from proxy.derive.profile import load_profile

            from .appearance import write

            if args.frames < 1:
                raise UsageError("--frames must be at least 1")
            print(json.dumps(write(args.demos, args.out, load_profile(args.client), args.frames), indent=1))
            return 0
        if args.command == "speed":
            from .client import speed

            speed(C.CELLS[args.cell], args.steps, args.out)
            return 0
        from .client import BenchConfig, bench, run
        from .world import Render

        render = Render(multisamples=0 if args.no_multisampling else None, reflection=not args.no_reflections)
        cfg = BenchConfig(cells=C.select(args.cells), trials=args.trials, replan_steps=args.replan_steps,
                          max_steps=args.max_steps, api_key=args.api_key, out=args.out, render=render,
                          diagnostic=args.diagnostic)
        if args.command == "run":
            run(cfg, args.server, grounding=not args.no_grounding)
        else:
            routes = {"bare": (args.bare_server, False), "reguide": (args.server, True),
                      "reguide:zero": (args.zero_server, False)}
            bench(cfg, {m: route for m, route in routes.items() if route[0] is not None})
        return 0
    except UsageError as exc:
        parser.error(f"{args.command}: {exc}")
    except (SimError, ProxyError, StatsError, GroundingError, OSError) as exc:
        print(f"reguide-libero: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
