"""``reguide-sim observation``: write one cell's first observation as a client sending only
openpi's keys sends it (``run --no-grounding``), for ``reguide-proxy bench --observation``."""

from __future__ import annotations

from pathlib import Path

from ..errors import UsageError


def add(sub) -> None:
    o = sub.add_parser("observation", help="write a cell's first observation (openpi's keys only) to an .npz, for "
                                           "reguide-proxy bench --observation")
    o.add_argument("--cell", default="A1")
    o.add_argument("--trial", type=int, default=0)
    o.add_argument("--out", type=Path, required=True, metavar="FILE.npz")


def run(args) -> None:
    import numpy as np

    from ..cells import get_cell, initial_state
    from ..env import TabletopEnv
    from ..episode import IDLE_ACTION, observation
    from ..loop import IDLE_STEPS

    if args.trial < 0:
        raise UsageError("--trial must be at least 0")
    cell = get_cell(args.cell)
    env = TabletopEnv(cell.task.layout)
    env.reset(initial_state(cell, args.trial))
    for _ in range(IDLE_STEPS):
        env.step(IDLE_ACTION)
    obs = observation(env, cell, f"{cell.name}-{args.trial}", IDLE_STEPS, False)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **{k: np.asarray(v) for k, v in obs.items()})
    print(f"{args.out}: {', '.join(sorted(obs))} (cell {cell.name}, trial {args.trial})")
