"""The instruction parser's vocabulary, mined from the statistics (`perception.language.mined`):
the training instructions with the types and classes of their clauses, the names each object
type and fixture type had in the demonstrations, each fixture's regions and the region each
class was placed onto (a fixture no training clause placed onto that has one region: that
region, LIBERO's stove and its cook region); and a user's alias file on top (``--aliases FILE``:
``{"objects": {"cup": "mug"}, "destinations": {"bin": "basket"}}``)."""

from __future__ import annotations

from pathlib import Path

from perception.language import ParseError, Vocabulary, mined
from stats.schema import Stats

from ..errors import ConfigError
from .profile import read_json


def vocabulary(stats: Stats) -> Vocabulary:
    """The vocabulary of the demonstrations `stats` was mined from."""
    tasks = [t for s in stats.scenes.values() for t in s.tasks]
    instructions = [(t.instruction, [(c.object_type, c.cls) for c in t.clauses]) for t in tasks]
    default = {c.cls: c.region for t in tasks for c in t.clauses if c.region}
    for cls, f in stats.fixtures.items():   # a fixture no training clause placed onto, with one region: that one
        if cls not in default and len(f.regions) == 1:
            default[cls] = next(iter(f.regions))
    return mined(instructions, {k: t.names for k, t in stats.types.items()},
                 {k: f.names for k, f in stats.fixtures.items()},
                 {k: tuple(f.regions) for k, f in stats.fixtures.items()}, default)


def load_aliases(path: str | Path, base: Vocabulary) -> Vocabulary:
    """`base` with the alias file at `path`; `ConfigError` names what is wrong with it."""
    data = read_json(path, "--aliases")
    if not isinstance(data, dict) or not all(isinstance(v, dict) and all(isinstance(a, str) and isinstance(b, str)
                                                                           for a, b in v.items())
                                             for v in data.values()):
        raise ConfigError(f"--aliases {path}: expected {{\"objects\": {{PHRASE: TYPE}}, "
                          "\"destinations\": {PHRASE: CLASS}}")
    try:
        return base.extended(data)
    except ParseError as exc:
        raise ConfigError(f"--aliases {path}: {exc}") from None
