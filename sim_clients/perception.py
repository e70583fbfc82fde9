"""What the simulated world hands the perception grounding (`proxy.grounding`): a calibrated
RGB-D view rendered by MuJoCo, and the declared geometry of the scene's instances (from the
catalog's categories, as a user declares them: height, footprint and colour, never a pose)."""

from __future__ import annotations

import mujoco
import numpy as np

from proxy.grounding import Camera
from proxy.grounding.register import Declared

from .env import TabletopEnv
from .scene import Layout

RGBD_SIZE = 512
"""[px] The agent-view RGB-D image of the grounding appendix."""


def render_rgbd(env: TabletopEnv, camera: str = "agentview", size: int = RGBD_SIZE
                ) -> tuple[np.ndarray, np.ndarray, Camera]:
    """RGB (size, size, 3) uint8, z-depth (size, size) [m] and the camera, as rendered now."""
    vis = env.model.vis.global_
    vis.offwidth, vis.offheight = max(vis.offwidth, size), max(vis.offheight, size)
    renderer = mujoco.Renderer(env.model, size, size)
    try:
        renderer.update_scene(env.data, camera=camera)
        rgb = renderer.render()
        renderer.enable_depth_rendering()
        renderer.update_scene(env.data, camera=camera)
        depth = renderer.render()
    finally:
        renderer.close()
    return rgb, depth, Camera.from_mujoco(env.model, env.data, camera, size, size)


def declared(layout: Layout) -> list[Declared]:
    """Every instance of `layout` as its category declares it."""
    out = []
    for e in layout.entities:
        spec, half = e.spec, e.spec.half_extents
        if e.kind == "object":
            rgba = spec.rgba
        else:
            rgba = next((p.rgba for p in spec.parts if p.rgba is not None), None)
        footprint = tuple(sorted((2 * float(half[0]), 2 * float(half[1])), reverse=True))
        out.append(Declared(e.name, "object" if e.kind == "object" else "fixture", 2 * float(half[2]), footprint,
                            None if rgba is None else tuple(float(c) for c in rgba[:3]),
                            None if e.kind == "object" else e.type))
    return out


def picture(cell_name: str, trial: int, out) -> dict:
    """`reguide-sim grounding`: register one episode's first scene and draw it: the agent view
    with the matched segments outlined and named, and a top view of the estimated against the
    true positions. Writes ``registration.png`` and ``registration.json`` (the horizontal errors)
    into `out`; returns what the JSON holds."""
    import json
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from proxy.grounding.register import RegistrationError, register
    from proxy.grounding.scene import phrased, scene_segments

    from .cells import get_cell, initial_state

    cell = get_cell(cell_name)
    env = TabletopEnv(cell.task.layout)
    env.reset(initial_state(cell, trial))
    rgb, depth, cam = render_rgbd(env)
    decl = declared(cell.task.layout)
    plane, segs = scene_segments(rgb, depth, cam, decl)
    required = tuple(n for c in cell.task.clauses for n in (c.object, c.destination))
    try:
        reg = phrased(register(segs, plane, decl, required), decl, required, cell.instruction)
        failure = None
    except RegistrationError as exc:
        reg, failure = register(segs, plane, decl), str(exc)
    errors = {n: float(np.linalg.norm(r.pos[:2] - env.box(n)[0][:2])) for n, r in reg.items()}
    fig, (ax, top) = plt.subplots(1, 2, figsize=(13, 6.2))
    ax.imshow(rgb)
    for name, r in reg.items():
        s = segs[r.segment]
        v, u = np.divmod(s.pixels, rgb.shape[1])
        ax.scatter(u[::7], v[::7], s=0.3, alpha=0.35)
        ax.text(float(u.mean()), float(v.min()) - 4, name, fontsize=7, color="w",
                bbox={"facecolor": "k", "alpha": 0.5, "pad": 1})
    ax.set_title(f"{cell.name} trial {trial}: {len(reg)} of {len(decl)} instances registered", fontsize=9)
    ax.axis("off")
    for d in decl:
        true = env.box(d.name)[0]
        top.plot(true[0], true[1], "o", color="0.3", ms=5)
        if d.name in reg:
            est = reg[d.name].pos
            top.plot([true[0], est[0]], [true[1], est[1]], "r-", lw=1)
            top.plot(est[0], est[1], "rx", ms=6)
        top.text(true[0], true[1] + 0.012, f"{d.name}" + (f" {100 * errors[d.name]:.1f} cm" if d.name in errors else
                                                            " (not registered)"), fontsize=6, ha="center")
    top.set_aspect("equal")
    top.set_title("top view: true (dots) and estimated (crosses) positions [m]", fontsize=9)
    top.grid(alpha=0.3)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out / "registration.png", dpi=110)
    plt.close(fig)
    result = {"cell": cell.name, "trial": trial, "instruction": cell.instruction, "failure": failure,
              "horizontal_error_m": errors}
    (out / "registration.json").write_text(json.dumps(result, indent=1) + "\n")
    return result
