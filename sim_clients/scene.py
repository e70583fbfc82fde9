"""Scenes built in code with `mujoco.MjSpec`: a host surface, entities, the hand, two cameras.

A `Layout` says which entities a scene holds (by name, type or class) in which host style; it
compiles once into a model (cached), and each episode only sets poses: movable entities have
free joints (qpos), static fixtures are mocap bodies (mocap_pos/quat). Rendering is set for
speed (no shadows, no multisampling).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import mujoco

from . import hand
from .catalog import FIXTURES, OBJECTS, FixtureClass, ObjectType, Part
from .errors import UnknownName

IMAGE_SIZE = 224


@dataclass(frozen=True)
class HostStyle:
    """How a host scene looks: surface and surroundings, and static decorations (distractors)."""

    name: str
    surface_rgba: tuple[float, float, float, float]
    floor_rgba: tuple[float, float, float, float]
    wall_rgba: tuple[float, float, float, float]
    checker: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    decorations: tuple[Part, ...] = ()
    light: float = 0.7


HOSTS: dict[str, HostStyle] = {h.name: h for h in (
    HostStyle("kitchen_table", (0.62, 0.45, 0.28, 1), (0.3, 0.3, 0.32, 1), (0.85, 0.85, 0.8, 1),
              decorations=(Part("box", (0.04, 0.04, 0.12), (0.4, 0.32, 0.12), rgba=(0.2, 0.3, 0.6, 1)),)),
    HostStyle("living_room_table", (0.25, 0.17, 0.12, 1), (0.55, 0.2, 0.2, 1), (0.75, 0.8, 0.7, 1),
              checker=((0.3, 0.22, 0.16), (0.22, 0.15, 0.1)),
              decorations=(Part("cylinder", (0.05, 0.1), (-0.42, 0.3, 0.1), rgba=(0.2, 0.6, 0.3, 1)),
                           Part("sphere", (0.05,), (-0.42, 0.3, 0.25), rgba=(0.9, 0.8, 0.2, 1)))),
    HostStyle("kitchen_counter", (0.82, 0.82, 0.84, 1), (0.15, 0.15, 0.18, 1), (0.6, 0.65, 0.75, 1),
              checker=((0.85, 0.85, 0.87), (0.75, 0.75, 0.78)),
              decorations=(Part("box", (0.45, 0.01, 0.2), (0.0, 0.45, 0.2), rgba=(0.9, 0.9, 0.95, 1)),
                           Part("box", (0.06, 0.06, 0.03), (0.42, -0.3, 0.03), rgba=(0.9, 0.1, 0.1, 1)))),
)}
"""Host scenes (3) that look different to a camera."""


@dataclass(frozen=True)
class Entity:
    """A named thing in a layout: `kind` object (an `OBJECTS` type) or fixture (a `FIXTURES` class)."""

    name: str
    kind: str
    type: str

    @property
    def spec(self) -> ObjectType | FixtureClass:
        return OBJECTS[self.type] if self.kind == "object" else FIXTURES[self.type]

    @property
    def movable(self) -> bool:
        return self.kind == "object" or FIXTURES[self.type].movable


@dataclass(frozen=True)
class Layout:
    """Which entities are in a scene, in which host style. Hashable: models are cached by it."""

    host: str
    entities: tuple[Entity, ...]

    def entity(self, name: str) -> Entity:
        for e in self.entities:
            if e.name == name:
                return e
        raise UnknownName(f"no entity {name!r} in this scene; it has {', '.join(e.name for e in self.entities)}")


def _add_parts(body: mujoco.MjsBody, parts: tuple[Part, ...], rgba, prefix: str, density: float | None = None) -> None:
    for i, p in enumerate(parts):
        g = body.add_geom(name=f"{prefix}/g{i}", pos=list(p.pos), rgba=list(p.rgba or rgba))
        g.quat = [math.cos(p.yaw / 2), 0, 0, math.sin(p.yaw / 2)]
        if p.kind == "box":
            g.type, g.size = mujoco.mjtGeom.mjGEOM_BOX, list(p.size)
        elif p.kind == "cylinder":
            g.type, g.size = mujoco.mjtGeom.mjGEOM_CYLINDER, [p.size[0], p.size[1], 0]
        else:
            g.type, g.size = mujoco.mjtGeom.mjGEOM_SPHERE, [p.size[0], 0, 0]
        if not p.collide:
            g.contype = g.conaffinity = 0
        if density is not None:
            g.density = density
        g.friction = [1.0, 0.01, 0.001]


def _volume(parts: tuple[Part, ...]) -> float:
    v = 0.0
    for p in parts:
        if not p.collide:
            continue
        if p.kind == "box":
            v += 8 * p.size[0] * p.size[1] * p.size[2]
        elif p.kind == "cylinder":
            v += math.pi * p.size[0] ** 2 * 2 * p.size[1]
        else:
            v += 4 / 3 * math.pi * p.size[0] ** 3
    return v


def build_spec(layout: Layout) -> mujoco.MjSpec:
    """The MjSpec of a layout, with every entity at the origin (poses are set per episode)."""
    style = HOSTS[layout.host]
    spec = mujoco.MjSpec()
    spec.modelname = f"reguide_{layout.host}"
    spec.compiler.degree = False  # every angle in this code is in radians
    spec.option.timestep = hand.TIMESTEP
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.global_.offwidth = IMAGE_SIZE
    spec.visual.global_.offheight = IMAGE_SIZE
    spec.visual.headlight.ambient = [0.3, 0.3, 0.3]
    spec.visual.headlight.diffuse = [style.light] * 3
    spec.stat.extent = 1.0
    world = spec.worldbody

    if style.checker is not None:
        spec.add_texture(
            name="surface",
            type=mujoco.mjtTexture.mjTEXTURE_2D,
            builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
            rgb1=list(style.checker[0]),
            rgb2=list(style.checker[1]),
            width=64,
            height=64,
        )
        mat = spec.add_material(name="surface", texrepeat=[6, 6])
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "surface"
    floor = world.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.1], pos=[0, 0, -0.75], rgba=list(style.floor_rgba)
    )
    floor.contype = floor.conaffinity = 0
    wall = world.add_geom(
        name="wall",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[1.5, 0.02, 1.0],
        pos=[0, 0.9, 0.2],
        rgba=list(style.wall_rgba),
    )
    wall.contype = wall.conaffinity = 0
    surface = world.add_geom(
        name="surface",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.55, 0.45, 0.02],
        pos=[0, 0, -0.02],
        rgba=list(style.surface_rgba),
    )
    surface.friction = [1.0, 0.01, 0.001]
    if style.checker is not None:
        surface.material = "surface"
    deco = world.add_body(name="decorations")
    _add_parts(deco, style.decorations, (0.5, 0.5, 0.5, 1), "deco")
    world.add_light(name="key", pos=[0.3, -0.6, 1.5], dir=[-0.2, 0.5, -1], diffuse=[0.5, 0.5, 0.5], castshadow=False)
    cam = world.add_camera(name="agentview", pos=[0.0, -0.8, 0.7])
    cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    cam.alt.xyaxes = [1, 0, 0, 0, 0.6, 0.8]
    cam.fovy = 55

    for e in layout.entities:
        spec_e = e.spec
        body = world.add_body(name=e.name)
        if e.movable:
            body.add_freejoint(name=f"{e.name}/joint")
            density = spec_e.mass / max(_volume(spec_e.parts), 1e-6)
        else:
            body.mocap = True
            density = None
        rgba = getattr(spec_e, "rgba", (0.6, 0.6, 0.6, 1))
        _add_parts(body, spec_e.parts, rgba, e.name, density)
        if e.kind == "fixture":
            for region, (centre, half) in spec_e.regions.items():
                site = body.add_site(
                    name=f"{e.name}/{region}",
                    pos=list(centre),
                    size=list(half),
                    type=mujoco.mjtGeom.mjGEOM_BOX,
                    rgba=[0, 0, 0, 0],
                )
                site.group = 5
    hand.add_to(spec)
    return spec


@functools.lru_cache(maxsize=32)
def compile_layout(layout: Layout) -> mujoco.MjModel:
    """The compiled model of a layout (cached: layouts are immutable)."""
    return build_spec(layout).compile()
