"""``reguide-sim backbone-probe``: the visuomotor backbone's closed-loop localisation probes: does it
follow a displaced object, does it correct an offset approach."""

from __future__ import annotations

from pathlib import Path

from ..errors import UsageError


def add(sub) -> None:
    pr = sub.add_parser("backbone-probe", help="the visuomotor backbone's closed-loop localisation probes: does it "
                                               "follow a displaced object, does it correct an offset approach")
    pr.add_argument("--checkpoint", type=Path, required=True)
    pr.add_argument("--cells", default="O1,O2,O3,O4,O5,O6,O7,O8")
    pr.add_argument("--trials", type=int, default=3, help="stored initial states per cell")
    pr.add_argument("--shift", type=float, default=0.02, help="displacement and offset [m]")
    pr.add_argument("--steps", type=int, default=10, help="control steps the policy runs after each")
    pr.add_argument("--reference", action="store_true",
                    help="also a row per cell for the demonstrator itself (what imitation should read)")


def run(args) -> None:
    """`backbones.probe` on each cell: a table of the follow and residual slopes."""
    from dataclasses import replace

    import torch

    from ..backbones.probe import HEADER, Reference, probe
    from ..backbones.visuomotor.model import load
    from ..backbones.visuomotor.policy import VisuomotorPolicy
    from ..cells import select
    from ..env import TabletopEnv

    if args.trials < 1 or args.steps < 1 or args.shift <= 0:
        raise UsageError("--trials and --steps must be at least 1 and --shift above 0")
    torch.set_num_threads(1)
    policy = VisuomotorPolicy(load(args.checkpoint), 10)
    print("follow: 1 goes where the object is, 0 where it habitually was; residual: 0 corrects an offset "
          f"approach, 1 ignores it ({args.trials} states, +-{args.shift * 100:.0f} cm, {args.steps} steps)")
    print(HEADER)
    for cell in select(args.cells):
        env = TabletopEnv(cell.task.layout)
        print(probe(policy, cell, args.trials, args.shift, args.steps, env=env).row(), flush=True)
        if args.reference:
            row = probe(Reference(env, cell), cell, args.trials, args.shift, args.steps, env=env)
            print(replace(row, cell=f"{cell.name} demonstrator").row(), flush=True)
