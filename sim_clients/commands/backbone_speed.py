"""``reguide-sim backbone-speed``: the visuomotor backbone's figures: inference per chunk on one core,
checkpoint size, training time."""

from __future__ import annotations

import json
import time
from pathlib import Path


def add(sub) -> None:
    q = sub.add_parser(
        "backbone-speed",
        help="the visuomotor backbone's figures: inference per chunk on one core, checkpoint size, training time",
    )
    q.add_argument("--checkpoint", type=Path, required=True)
    q.add_argument("--queries", type=int, default=200)
    q.add_argument("--cell", default="O1", help="cell whose rendered observations are fed")


def run(args) -> None:
    """Inference per chunk of the visuomotor backbone on one core, over rendered observations
    of a cell's stored initial states; checkpoint size; training time from its history."""
    import numpy as np
    import torch

    from ..backbones.visuomotor.model import WEIGHTS, load
    from ..backbones.visuomotor.policy import VisuomotorPolicy
    from ..cells import get_cell, initial_state
    from ..env import TabletopEnv
    from ..episode import observation

    torch.set_num_threads(1)
    net = load(args.checkpoint)
    policy = VisuomotorPolicy(net, net.config.horizon)
    cell = get_cell(args.cell)
    env = TabletopEnv(cell.task.layout)
    observations = []
    for trial in range(10):
        env.reset(initial_state(cell, trial))
        observations.append(observation(env, cell, "speed", 0, grounding=False))
    for obs in observations:  # warm-up
        policy.infer(obs)
    times = []
    for k in range(args.queries):
        t = time.perf_counter()
        policy.infer(observations[k % len(observations)])
        times.append((time.perf_counter() - t) * 1e3)
    history_path = args.checkpoint / "history.json"
    history = json.loads(history_path.read_text()) if history_path.exists() else []
    params = sum(p.numel() for p in net.parameters())
    print(
        f"inference per chunk of {net.config.horizon} on one core: median {np.median(times):.2f} ms, "
        f"p99 {np.percentile(times, 99):.2f} ms ({args.queries} queries, {net.config.image_size} px)"
    )
    print(
        f"checkpoint: {(args.checkpoint / WEIGHTS).stat().st_size / 1e6:.1f} MB of weights, "
        f"{params / 1e6:.2f} M parameters"
    )
    if history:
        print(
            f"training: {len(history)} epochs in {sum(h['seconds'] for h in history) / 60:.1f} min "
            f"({np.median([h['samples_per_s'] for h in history]):.0f} samples/s median), last validation L1 "
            f"{history[-1]['val_loss']}"
        )
