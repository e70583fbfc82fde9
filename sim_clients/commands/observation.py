"""``reguide-sim observation``: write one cell's first observation as a client sending only
openpi's keys sends it (``run --no-grounding``), or with the oracle side channel
(``--side-channel``, as ``run`` sends it), for ``reguide-proxy bench --observation``."""

from __future__ import annotations

from pathlib import Path

from ..errors import UsageError


def add(sub) -> None:
    o = sub.add_parser("observation", help="write a cell's first observation (openpi's keys only), as the wire "
                                           "carries it, for reguide-proxy bench --observation")
    o.add_argument("--cell", default="A1")
    o.add_argument("--trial", type=int, default=0)
    o.add_argument("--out", type=Path, required=True, metavar="FILE.msgpack")
    o.add_argument("--side-channel", action="store_true",
                   help="with the oracle side channel (reguide/*, from the simulator) as reguide-sim run sends it")


def run(args) -> None:
    from proxy import wire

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
    obs = observation(env, cell, f"{cell.name}-{args.trial}", IDLE_STEPS, args.side_channel)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(wire.packb(obs))
    print(f"{args.out}: {', '.join(sorted(obs))} (cell {cell.name}, trial {args.trial})")
