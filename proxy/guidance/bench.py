"""Benchmark of the guidance computation per replan on a scene of 10 entities (issue target:
p99 at most 0.5 ms). It mines synthetic demonstrations for statistics, then times
`observe` + `on_chunk` of sessions whose policy heads for a habitual object, including the
transports that this starts and their hand-back, as the proxy runs them. An episode is 104
replans, as many as a 520-step LIBERO episode at 5 actions a replan; the first replan of an
episode (geometric identities, the first transport) is also reported on its own."""

from __future__ import annotations

import time

import numpy as np

from stats.mine import MiningConfig, mine
from stats.schema import Stats
from stats.synthetic import SyntheticTruth, make_demos

from .engine import GuidanceConfig, GuidanceEngine
from .profiles import PROFILES

BOX = {"height": 0.04, "widths": [0.08, 0.04], "top_fill": 1.0}


def _scene(rng: np.random.Generator, entities: int) -> dict:
    objs = [{"name": f"box_{i}", "kind": "object", "pos": np.r_[rng.uniform(-0.3, 0.3, 2), 0.02],
             "quat": np.array([1.0, 0, 0, 0]), "half_extents": np.array([0.04, 0.02, 0.02]), "joint": "free",
             "shape": BOX} for i in range(entities - 1)]
    dish = {"name": "dish_1", "kind": "fixture", "pos": np.array([0.2, 0.25, 0.006]), "quat": np.array([1.0, 0, 0, 0]),
            "half_extents": np.array([0.08, 0.08, 0.006]), "joint": "free", "class": "dish"}
    return {"reguide/episode": "bench", "reguide/step": 0, "reguide/ee_pos": np.array([0.0, -0.2, 0.25]),
            "reguide/ee_quat": np.array([1.0, 0, 0, 0]), "reguide/gripper": np.array([0.08]),
            "reguide/entities": objs + [dish],
            "reguide/task": {"clauses": [{"object": "box_0", "destination": "dish_1", "relation": "on"}]}}


EPISODE = 104


def run(replans: int = 4160, entities: int = 10) -> dict:
    truth = SyntheticTruth()
    stats = Stats.from_json(mine(make_demos(30), MiningConfig(pos_scale=truth.pos_scale, rot_scale=truth.rot_scale)))
    profile = PROFILES["delta-eef"]
    rng = np.random.default_rng(0)
    times, first = [], []
    for episode in range(max(replans // EPISODE, 1)):
        side = _scene(rng, entities)
        side["reguide/episode"] = f"bench-{episode}"
        engine = GuidanceEngine(stats, GuidanceConfig(profile))
        ee = side["reguide/ee_pos"].copy()
        habitual = side["reguide/entities"][1]["pos"]
        for k in range(EPISODE):
            side["reguide/ee_pos"] = ee
            chunk = np.zeros((10, 7))
            chunk[:, :3] = np.clip((habitual + [0, 0, 0.05] - ee) / 10 / (engine.kappa_p * 0.05), -1, 1)
            start = time.perf_counter()
            d = engine.observe(side)
            if d.query:
                d = engine.on_chunk(chunk)
            times.append((time.perf_counter() - start) * 1e3)
            if k == 0:
                first.append(times[-1])
            ee = ee + engine.kappa_p * 0.05 * d.chunk[:5, :3].sum(axis=0)
    t = np.asarray(times)
    return {"replans": len(t), "entities": entities, "p50_ms": float(np.percentile(t, 50)),
            "p99_ms": float(np.percentile(t, 99)), "max_ms": float(t.max()),
            "first_p50_ms": float(np.percentile(first, 50)), "first_p99_ms": float(np.percentile(first, 99))}


def main() -> None:
    r = run()
    print(f"guidance per replan, {r['entities']} entities, {r['replans']} replans in episodes of {EPISODE}: "
          f"p50 {r['p50_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms, max {r['max_ms']:.3f} ms; "
          f"first replan of an episode: p50 {r['first_p50_ms']:.3f} ms, p99 {r['first_p99_ms']:.3f} ms")


if __name__ == "__main__":
    main()
