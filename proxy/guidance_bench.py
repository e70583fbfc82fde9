"""Benchmark of the guidance computation per replan on a scene of 10 entities (issue targets:
p99 at most 0.5 ms for ``delta-eef``, at most 1.0 ms for ``joint`` with its inverse
kinematics). It mines synthetic demonstrations for statistics, then times `observe` +
`on_chunk` of sessions whose policy heads for a habitual object, including the transports that
this starts and their hand-back, as the proxy runs them. An episode is 104 replans, as many as
a 520-step LIBERO episode at 5 actions a replan; the first replan of an episode (geometric
identities, the first transport) is also reported on its own.

``--profile joint`` runs the same sessions on `ARM`, a small six-joint arm (not a real robot's
model: the xArm6's comes with the robot client): the policy's chunks are joint targets, the
side channel carries the joint state, and every transport row is solved by inverse kinematics.

    python -m proxy.guidance_bench [--profile delta-eef|joint] [--replans N] [--beyond X1,X2,X3]

With ``--beyond`` the same sessions also run with the mechanisms beyond the paper switched on,
alternating with the paper's method episode by episode, and the difference of the p99 is printed.

It lives beside the core, not in it: it brings MuJoCo (the joint profile's arm), argparse and
the synthetic demonstrations, none of which the core imports.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from stats.mine import MiningConfig, mine
from stats.model import Clause
from stats.schema import Shape, Stats
from stats.synthetic import SyntheticTruth, make_demos

from .guidance.beyond import Beyond
from .guidance.engine import GuidanceConfig, GuidanceEngine
from .guidance.kinematics import Chain
from .guidance.profiles import DELTA_EEF, Joint, ProfileError
from .side_channel import Entity, SideChannel

BOX = Shape(0.04, (0.08, 0.04), 1.0)
IDENTITY = np.array([1.0, 0, 0, 0])

ARM = [((0, 0, 0.267), (0, 0, 1), (-3.1, 3.1)), ((0, 0, 0), (0, 1, 0), (-2.0, 2.0)),
       ((0.0535, 0, 0.2845), (0, 1, 0), (-3.9, 0.19)), ((0.0775, 0, -0.3425), (1, 0, 0), (-3.1, 3.1)),
       ((0, 0, 0), (0, 1, 0), (-1.69, 3.14)), ((0.076, 0, -0.097), (1, 0, 0), (-3.1, 3.1))]
"""A small six-joint arm, per link (offset from its parent [m], hinge axis, range [rad]), with
link lengths of the xArm6's order; its base sits at `ARM_BASE`, its tool site at `ARM_TOOL`."""
ARM_BASE, ARM_TOOL = (-0.4, -0.2, 0.0), (0.0, 0.0, -0.17)


def arm_xml(before: str = "") -> str:
    """`ARM` as MJCF, its joints j0..j5 and its tool site ``tcp``; `before`: bodies that come
    first in the model (so that the arm's joints need not start its coordinates)."""
    bodies, close = "", ""
    for k, (pos, axis, (lo, hi)) in enumerate(ARM):
        bodies += (f'<body name="link{k}" pos="{pos[0]} {pos[1]} {pos[2]}"><joint name="j{k}" type="hinge" '
                   f'axis="{axis[0]} {axis[1]} {axis[2]}" limited="true" range="{lo} {hi}"/>'
                   '<geom type="sphere" size="0.03"/>')
        close += "</body>"
    base = " ".join(str(v) for v in ARM_BASE)
    tool = f'<site name="tcp" pos="{ARM_TOOL[0]} {ARM_TOOL[1]} {ARM_TOOL[2]}"/>'
    return (f'<mujoco><compiler angle="radian"/><worldbody>{before}<body name="base" pos="{base}">'
            f'{bodies}{tool}{close}</body></worldbody></mujoco>')


def _scene(rng: np.random.Generator, entities: int, episode: str) -> SideChannel:
    objs = [Entity(f"box_{i}", "object", np.r_[rng.uniform(-0.3, 0.3, 2), 0.02], IDENTITY,
                   np.array([0.04, 0.02, 0.02]), "free", BOX) for i in range(entities - 1)]
    dish = Entity("dish_1", "fixture", np.array([0.2, 0.25, 0.006]), IDENTITY, np.array([0.08, 0.08, 0.006]),
                  "free", cls="dish")
    return SideChannel.of([0.0, -0.2, 0.25], IDENTITY, 0.08, objs + [dish], [Clause("box_0", "dish_1")], episode, 0)


EPISODE = 104


START = np.array([0.0, -0.27, -0.97, 0.0, 1.24, 0.0])
"""[rad] An elbow-up configuration of `ARM` that the inverse kinematics of the start pose begins from."""


class _Arm:
    """The joint bench's arm state: joints, and the side channel they give."""

    def __init__(self, profile: Joint, side: SideChannel) -> None:
        self.profile = profile
        res = profile.chain.ik(side.ee_pos, np.eye(3), START)
        assert res.ok, "the bench's start pose is out of the arm's reach"
        self.q = res.q

    def show(self, side: SideChannel) -> SideChannel:
        pos, rot = self.profile.chain.fk(self.q)
        w = Rotation.from_matrix(rot).as_quat()  # x, y, z, w
        return replace(side, ee_pos=pos, ee_quat=np.r_[w[3], w[:3]], joints=self.q)


def run(replans: int = 4160, entities: int = 10, profile: str = "delta-eef", beyond: str | None = None) -> dict:
    """The timings of the paper's method; with `beyond` (ids of `guidance.beyond`), also those
    of the method with them switched on, episode by episode in turn on the same scenes, so that
    both see the same machine's noise (``beyond``: that method's figures)."""
    truth = SyntheticTruth()
    stats = Stats.from_json(mine(make_demos(30), MiningConfig(pos_scale=truth.pos_scale, rot_scale=truth.rot_scale)))
    joint = Joint(Chain(mujoco.MjModel.from_xml_string(arm_xml()), "tcp")) if profile == "joint" else None
    configs = {"paper": GuidanceConfig(profile=joint or DELTA_EEF)}
    if beyond:
        configs["beyond"] = GuidanceConfig(profile=joint or DELTA_EEF, beyond=Beyond.parse(beyond))
    rng = np.random.default_rng(0)
    timed = {name: ([], [], [0]) for name in configs}   # per replan, first replans, pass-through count
    for episode in range(max(replans // EPISODE, 1)):
        side = _scene(rng, entities, f"bench-{episode}")
        for name, config in configs.items():
            _episode(GuidanceEngine(stats, config), side, joint, *timed[name])
    out = {name: _figures(*t) | {"profile": profile, "entities": entities} for name, t in timed.items()}
    return out["paper"] | ({"beyond": out["beyond"]} if beyond else {})


def _episode(engine: GuidanceEngine, side: SideChannel, joint: Joint | None, times: list, first: list,
             passthrough: list) -> None:
    """One session whose policy heads for the habitual box_1, timed replan by replan."""
    arm = _Arm(joint, side) if joint else None
    ee = side.ee_pos.copy()
    habitual = side.entities["box_1"].pos
    for k in range(EPISODE):
        if arm:
            side = arm.show(side)
            ee = side.ee_pos
        else:
            side = replace(side, ee_pos=ee)
        chunk = np.zeros((10, 7))
        chunk[:, :3] = np.clip((habitual + [0, 0, 0.05] - ee) / 10 / (engine.kappa_p * 0.05), -1, 1)
        if arm:  # the same motion as joint targets (out of reach: the arm holds)
            chunk[:, :3] *= engine.kappa_p * 0.05
            try:
                chunk = joint.from_delta(chunk, side)
            except ProfileError:
                chunk = np.tile(np.r_[arm.q, 0.0], (10, 1))
        keys = side.to_wire()   # what the proxy hands the engine: the observation's keys, parsed inside
        start = time.perf_counter()
        d = engine.observe(keys)
        if d.query:
            d = engine.on_chunk(chunk)
        times.append((time.perf_counter() - start) * 1e3)
        passthrough[0] += d.info["mode"] == "passthrough"
        if k == 0:
            first.append(times[-1])
        if arm:
            arm.q = d.chunk[4, :6]
        else:
            ee = ee + engine.kappa_p * 0.05 * d.chunk[:5, :3].sum(axis=0)


def _figures(times: list, first: list, passthrough: list) -> dict:
    t = np.asarray(times)
    return {"replans": len(t), "p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)),
            "max_ms": float(t.max()), "first_p50_ms": float(np.percentile(first, 50)),
            "first_p99_ms": float(np.percentile(first, 99)), "passthrough": passthrough[0]}


def _line(name: str, r: dict) -> str:
    return (f"guidance per replan, {name}, profile {r['profile']}, {r['entities']} entities, {r['replans']} replans in "
            f"episodes of {EPISODE}: p50 {r['p50_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms, max {r['max_ms']:.3f} ms; "
            f"first replan of an episode: p50 {r['first_p50_ms']:.3f} ms, p99 {r['first_p99_ms']:.3f} ms; "
            f"{r['passthrough']} pass-through decisions")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--profile", choices=("delta-eef", "joint"), default="delta-eef")
    p.add_argument("--replans", type=int, default=4160)
    p.add_argument("--beyond", metavar="IDS", help="also time the method with these mechanisms beyond the paper "
                                                   "(e.g. X1,X2,X3), alternating with the paper's episode by episode")
    a = p.parse_args()
    r = run(a.replans, profile=a.profile, beyond=a.beyond)
    print(_line("the paper's method", r))
    if a.beyond:
        b = r["beyond"]
        print(_line(f"with {a.beyond}", b))
        print(f"p99 with {a.beyond} minus the paper's: {b['p99_ms'] - r['p99_ms']:+.3f} ms "
              f"(p50 {b['p50_ms'] - r['p50_ms']:+.3f} ms)")


if __name__ == "__main__":
    main()
