"""The statistics file: its JSON schema, the loader the proxy calls, and typed access.

`load(path)` validates the file against `SCHEMA_JSON` (with `jsonschema`) and returns a
`Stats`; a malformed file raises `StatsInputError` naming the file and the field. `Stats`
resolves a grasp slice in the fall-back order of App. A.5 (object type x task, then the same
destination, then the same destination class, then the class with the closest release tilt).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jsonschema

from .embedding import DEFAULT, encoder
from .errors import StatsInputError

VERSION = 1
POOLED_CLASS = "*"
"""The destination class pooled over every class approached from above: the reference for a
destination class no demonstration placed onto."""

_num = {"type": ["number", "null"]}
_vec3 = {"type": ["array", "null"], "items": {"type": "number"}, "minItems": 3, "maxItems": 3}

SCHEMA_JSON: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "ReGuide demonstration statistics",
    "type": "object",
    "required": ["schema", "version", "config", "global", "types", "slices", "classes", "scenes"],
    "properties": {
        "schema": {"const": "reguide-stats"},
        "version": {"const": VERSION},
        "demos": {"type": "integer", "minimum": 0},
        "config": {
            "type": "object",
            "required": [
                "target",
                "upper",
                "lower",
                "trigger",
                "n_consecutive",
                "epsilon",
                "bin_width",
                "min_bin_samples",
                "min_class_demos",
                "engagement_window",
                "onset_height",
                "transports_per_stage",
                "pos_scale",
                "rot_scale",
            ],
        },
        "global": {
            "type": "object",
            "required": [
                "kappa_p",
                "kappa_R",
                "step_approach",
                "step_carry",
                "step_rot",
                "envelope_approach",
                "envelope_carry",
                "envelope_rot",
                "N",
                "N_after_clause",
            ],
            "properties": {
                "kappa_p": {"type": "number", "exclusiveMinimum": 0, "maximum": 1.5},
                "kappa_R": {"type": "number", "exclusiveMinimum": 0, "maximum": 1.5},
                "step_approach": {"type": "number", "exclusiveMinimum": 0},
                "step_carry": {"type": "number", "exclusiveMinimum": 0},
                "step_rot": {"type": "number", "exclusiveMinimum": 0},
                **{f"envelope_{k}": {"type": "number", "minimum": 0} for k in ("approach", "carry", "rot")},
                "N": {"type": "integer", "minimum": 1},
                "N_after_clause": {"type": "integer", "minimum": 1},
            },
        },
        "types": {
            "type": "object",
            "additionalProperties": {
                "type": "object",
                "required": ["demos", "half_extents_local", "symmetric", "commitment_radius", "entry_altitude"],
                "properties": {"commitment_radius": _num, "entry_altitude": _num, "half_extents_local": _vec3},
            },
        },
        "slices": {
            "type": "array",
            "items": {
                "type": "object",
                "required": [
                    "level",
                    "type",
                    "demos",
                    "grasp_offset",
                    "grasp_rotation",
                    "posture_tolerance",
                    "yaw_free",
                    "lateral_tolerance",
                ],
                "properties": {
                    "level": {"enum": ["task", "destination", "class", "type"]},
                    "grasp_offset": _vec3,
                    "grasp_rotation": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4},
                },
            },
        },
        "classes": {
            "type": "object",
            "additionalProperties": {
                "type": "object",
                "required": ["demos", "carry_radius", "release_offset", "release_tolerance", "masked", "profile"],
                "properties": {
                    "release_offset": _vec3,
                    "masked": {"type": "boolean"},
                    "profile": {
                        "type": ["object", "null"],
                        "required": ["bin_width", "distance", "median", "lower", "samples"],
                    },
                },
            },
        },
        "scenes": {
            "type": "object",
            "additionalProperties": {
                "type": "object",
                "required": ["embedding", "tasks"],
                "properties": {"embedding": {"type": ["array", "null"], "items": {"type": "number"}}},
            },
        },
    },
}


@dataclass(frozen=True)
class Stats:
    """A validated statistics file. `raw` is the JSON content."""

    raw: dict
    path: str = ""

    @property
    def config(self) -> dict:
        return self.raw["config"]

    @property
    def globals(self) -> dict:
        return self.raw["global"]

    def type(self, name: str) -> dict | None:
        return self.raw["types"].get(name)

    def cls(self, name: str) -> dict | None:
        """A destination class's statistics, or the pooled top-approached class where no
        demonstration placed onto this one (a drawer when only plates and baskets were used)."""
        classes = self.raw["classes"]
        return classes.get(name) or classes.get(POOLED_CLASS)

    def slice(
        self, type_: str, task: str | None = None, destination: str | None = None, cls: str | None = None
    ) -> dict | None:
        """The grasp reference for an object type, in the fall-back order of App. A.5."""
        rows = [s for s in self.raw["slices"] if s["type"] == type_]
        for level, key, value in (
            ("task", "task", task),
            ("destination", "destination", destination),
            ("class", "class", cls),
        ):
            for s in rows:
                if s["level"] == level and value is not None and s.get(key) == value:
                    return s
        if cls is not None:
            target_tilt = (self.raw["classes"].get(cls) or {}).get("release_tilt")
            by_class = [s for s in rows if s["level"] == "class"]
            if by_class and target_tilt is not None:
                return min(by_class, key=lambda s: abs((s.get("release_tilt") or 0.0) - target_tilt))
        for s in rows:
            if s["level"] == "type":
                return s
        return None


def validate(data: dict, path: str = "<memory>") -> None:
    """Raise `StatsInputError` naming the first field that breaks the schema."""
    try:
        jsonschema.validate(data, SCHEMA_JSON)
    except jsonschema.ValidationError as exc:
        where = "/".join(str(p) for p in exc.absolute_path) or "(top level)"
        raise StatsInputError(path, exc.message, field=where) from None


def load(path: str | Path) -> Stats:
    """Load and validate a statistics file written by ``reguide-stats mine``."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise StatsInputError(path, "no such file") from None
    except json.JSONDecodeError as exc:
        raise StatsInputError(path, f"not JSON: {exc}") from None
    validate(data, str(path))
    spec = data["config"].get("scene_encoder", DEFAULT)
    try:
        encoder(spec)  # the scene encoder mining used must load here too (S1)
    except ValueError as exc:
        raise StatsInputError(path, f"config.scene_encoder: {exc}") from None
    return Stats(data, str(path))
