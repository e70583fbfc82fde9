"""The commands of ``reguide-sim``, one module each: `add(sub)` declares its flags on the
subparsers, `run(args)` runs it. `sim_clients.cli` builds the parser from `MODULES` in order."""

from __future__ import annotations

from ..errors import UsageError

BACKBONES = ("vinn", "bc", "visuomotor", "habitual")
TRAINED = ("vinn", "bc", "visuomotor")
"""The backbones built from demonstrations; `habitual` is the diagnostic model of the
hypothesis (`backbones.habitual`), scripted on the simulator's state."""

MODULES = (
    "record",
    "cells",
    "run",
    "train_backbone",
    "serve_backbone",
    "bench",
    "backbone_speed",
    "backbone_probe",
    "compare",
    "fit_detector",
    "registration",
    "observation",
    "grounding",
    "speed",
)
"""The commands' modules, in the order ``reguide-sim --help`` lists them."""


def tasks_of(spec: str):
    from ..tasks import TRAIN, get_task

    return list(TRAIN.values()) if spec == "train" else [get_task(t.strip()) for t in spec.split(",")]


def need_checkpoint(args) -> None:
    if args.checkpoint is None and args.backbone != "habitual":
        raise UsageError(f"--checkpoint is needed for the {args.backbone} backbone (make one with train-backbone)")
