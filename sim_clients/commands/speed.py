"""``reguide-sim speed``: control steps per second of the episode client, renders included."""

from __future__ import annotations

import time


def add(sub) -> None:
    b = sub.add_parser("speed", help="control steps per second of the episode client, renders included")
    b.add_argument("--cell", default="A1")
    b.add_argument("--steps", type=int, default=2000)
    b.add_argument("--replan-steps", type=int, default=5)


def run(args) -> None:
    """Episodes through the proxy to the reference policy server until `--steps` control steps;
    prints wall-clock steps per second and steps per CPU-second of this (the client) process."""

    from proxy.procs import start_proxy, start_reference_upstream

    from ..cells import get_cell
    from ..env import TabletopEnv
    from ..episode import EpisodeConfig, run_episode

    cell = get_cell(args.cell)
    env = TabletopEnv(cell.task.layout)
    with start_reference_upstream() as upstream, start_proxy([upstream.url]) as proxy:
        config = EpisodeConfig(server=proxy.url, replan_steps=args.replan_steps, grounding=True,
                               max_steps=min(args.steps, 520))
        steps, trial, records = 0, 0, []
        wall, cpu = time.perf_counter(), time.process_time()
        while steps < args.steps:
            records.append(run_episode(config, cell, trial % 50, env))
            steps += records[-1]["steps"]
            trial += 1
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    sim = sum(r["sim_ms_per_step"] * r["steps"] for r in records) / steps
    print(
        f"{steps} control steps of cell {cell.name} in {len(records)} episodes, an observation every "
        f"{args.replan_steps} steps (two 224x224 renders and the oracle side channel each)"
    )
    print(f"  wall clock: {steps / wall:.0f} steps/s;  client CPU: {steps / cpu:.0f} steps per CPU-second (one core)")
    print(f"  physics and predicate alone: {sim:.2f} ms/step")
