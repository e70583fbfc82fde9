"""The instruction parser: a prompt to the clauses it asks for (``object``, ``destination``,
``region``, ``relation``), against a vocabulary of the phrases the training instructions use
for each object type and destination class (the paper parses the instruction, Sec. 3).

The grammar is the one of manipulation instructions of LIBERO and this repository: a verb
(``put``, ``place``, ``pick up``, ``push``, ``move``), an object phrase, a relation (``on``,
``on top of``, ``onto``, ``in``, ``into``, ``inside``; for a push ``into``, ``to``,
``toward(s)``, ``onto``) and a destination phrase; ``pick up A and place it in B`` is one
clause, ``put A on B and put C in D`` two. A phrase holds an optional colour word, size word and
spatial phrase (``from table center``, ``next to the stove``, ``on the left``; `phrases`
reads them), a head noun resolved to the longest vocabulary phrase with the same last word,
and, for a destination, an optional region of its fixture (``the top drawer of the wooden
cabinet``). A head noun the vocabulary lacks is an unseen object (`Phrase.target` None): the
grounding finds it as the segment no known type explains, by its colour and size words.

A prompt this cannot read raises `ParseError` (a `GroundingError`) naming why; the proxy then
passes the policy's chunks through with that reason.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from .errors import GroundingError

COLOURS = {
    "black": (0.1, 0.1, 0.1), "white": (0.92, 0.92, 0.92), "grey": (0.5, 0.5, 0.5), "gray": (0.5, 0.5, 0.5),
    "red": (0.8, 0.12, 0.12), "green": (0.15, 0.6, 0.2), "blue": (0.15, 0.3, 0.85), "yellow": (0.92, 0.82, 0.15),
    "orange": (0.95, 0.5, 0.1), "brown": (0.5, 0.3, 0.15), "pink": (0.95, 0.55, 0.7), "purple": (0.5, 0.2, 0.6),
}
"""Colour words and the sRGB colour [0, 1] each names: how an unseen object is matched."""
SIZES = ("small", "little", "big", "large", "tall", "short", "long", "wide")
ARTICLES = ("the", "a", "an", "this", "that")
VERBS = ("pick up", "pick", "put", "place", "push", "move", "set", "stack", "drop")
RELATIONS = (("on top of", "on"), ("onto", "on"), ("on", "on"), ("into", "in"), ("inside", "in"), ("in", "in"))
"""Relation words, longest first, and the relation each is."""
LOCATIVE = re.compile(r"\s+(?:on top of|on|in|inside|between|under|at)\s+(?:the\s+)?[a-z].*$")
"""Where an object stands, said after its noun: "the black bowl on the ramekin", "... between the
plate and the ramekin", "... in the top drawer of the wooden cabinet" (LIBERO-Spatial)."""
PUSH_RELATIONS = ("into", "onto", "towards", "toward", "to", "in", "on")
SPATIAL = re.compile(
    r"\s+(?:(?:from|at|in)\s+(?:the\s+)?(?:table\s+)?(?:center|centre|middle)"
    r"|next\s+to\s+(?:the\s+)?[a-z ]+?(?=$|\s+(?:and|on|in|into|onto)\s)"
    r"|(?:on|at|to)\s+(?:the\s+)?(?:left|right|front|back|far|near)(?:\s+side)?(?:\s+of\s+(?:the\s+)?[a-z ]+?)?"
    r"(?=$|\s+(?:and|on|in|into|onto)\s))")
"""Spatial phrases that follow a noun phrase and say which of identical instances is meant."""
PUSH = "push_toward"


class ParseError(GroundingError):
    """A prompt the parser cannot read into clauses; the message says where it stopped."""


@dataclass(frozen=True)
class Vocabulary:
    """What the parser knows: each object phrase's training type, each destination phrase's
    class, each region phrase's (class, region), and every class's default region (the area
    the demonstrations placed onto). Phrases are lower-case words separated by spaces."""

    objects: Mapping[str, str] = field(default_factory=dict)
    destinations: Mapping[str, str] = field(default_factory=dict)
    regions: Mapping[str, tuple[str, str]] = field(default_factory=dict)
    default_region: Mapping[str, str] = field(default_factory=dict)

    def extended(self, aliases: Mapping[str, Mapping[str, str]]) -> Vocabulary:
        """This vocabulary with a user's aliases (``{"objects": {phrase: type}, "destinations":
        {phrase: class}}``) added; an alias wins over a mined phrase."""
        unknown = set(aliases) - {"objects", "destinations"}
        if unknown:
            raise ParseError(f"alias file: unknown section {sorted(unknown)[0]!r} (objects, destinations)")
        return Vocabulary({**self.objects, **{normal(k): v for k, v in aliases.get("objects", {}).items()}},
                          {**self.destinations, **{normal(k): v for k, v in aliases.get("destinations", {}).items()}},
                          self.regions, self.default_region)


@dataclass(frozen=True)
class Phrase:
    """A noun phrase of the instruction: as written, its head resolved to a vocabulary phrase
    (`noun`) and that phrase's type or class (`target`; None: not in the vocabulary, an unseen
    object), its colour and size words, its spatial phrase, and a region of a destination."""

    text: str
    noun: str
    target: str | None
    colours: tuple[str, ...] = ()
    sizes: tuple[str, ...] = ()
    spatial: str = ""
    region: str | None = None


@dataclass(frozen=True)
class ParsedClause:
    object: Phrase
    destination: Phrase
    relation: str   # on, in or push_toward


def normal(text: str) -> str:
    """Lower case, words of letters and digits separated by one space."""
    return " ".join(re.findall(r"[a-z0-9]+", text.lower().replace("_", " ")))


def words_of(name: str) -> list[str]:
    """The words of an entity name, digits dropped: ``akita_black_bowl_1`` -> akita black bowl."""
    return [w for w in normal(name).split() if not w.isdigit()]


def _resolve(text: str, table: Mapping[str, str]) -> tuple[str, str | None]:
    """The longest phrase of `table` inside `text` whose last word is the head (last) word of
    `text`, and its entry; else the head words themselves and None."""
    words = text.split()
    if not words:
        raise ParseError("an empty noun phrase")
    best = None
    for phrase in table:
        p = phrase.split()
        if p[-1] != words[-1] or len(p) > len(words):
            continue
        if words[len(words) - len(p):] == p and (best is None or len(p) > len(best.split())):
            best = phrase
    if best is None:
        return text, None
    return best, table[best]


def phrase(text: str, table: Mapping[str, str], regions: Mapping[str, tuple[str, str]] | None = None,
           locative: bool = False) -> Phrase:
    """A noun phrase read against `table` (object or destination phrases); `locative`: an
    object's phrase, which may say where it stands ("the black bowl on the ramekin")."""
    spatial = ""
    m = SPATIAL.search(" " + text) or (LOCATIVE.search(" " + text) if locative else None)
    if m:
        spatial = m.group(0).strip()
        text = (" " + text)[:m.start()].strip()
    region = None
    if regions is not None and " of " in text:   # the top drawer of the wooden cabinet
        part, _, whole = text.partition(" of ")
        part_words = [w for w in part.split() if w not in ARTICLES]
        hit = next((r for p, r in sorted(regions.items(), key=lambda kv: -len(kv[0])) if part_words[-len(p.split()):]
                    == p.split()), None)
        if hit is not None:
            region, text = hit[1], whole
    words = [w for w in text.split() if w not in ARTICLES]
    colours = tuple(w for w in words if w in COLOURS)
    sizes = tuple(w for w in words if w in SIZES)
    noun, target = _resolve(" ".join(words), table)
    if target is None:   # the colour and size words are not part of an unknown head
        noun = " ".join(w for w in words if w not in COLOURS and w not in SIZES) or noun
    return Phrase(text, noun, target, colours, sizes, spatial, region)


def _clauses(prompt: str) -> list[str]:
    """The prompt cut into one text per clause: at ``and`` before a verb whose object is not
    ``it`` (``pick up the soup and place it in the basket`` stays one)."""
    verbs = "|".join(v.replace(" ", r"\s+") for v in VERBS)
    parts = re.split(rf"\s+and\s+(?=(?:{verbs})\s)", prompt)
    out: list[str] = []
    for p in parts:
        if out and re.match(rf"(?:{verbs})\s+it\b", p):
            out[-1] = f"{out[-1]} and {p}"
        else:
            out.append(p)
    return out


def _split(clause: str, push: bool) -> tuple[str, str, str]:
    """(object text, relation, destination text) of one clause."""
    verbs = "|".join(v.replace(" ", r"\s+") for v in sorted(VERBS, key=len, reverse=True))
    m = re.match(rf"(?:{verbs})\s+(.*)$", clause)
    if not m:
        raise ParseError(f"{clause!r} does not start with a verb ({', '.join(VERBS)})")
    rest = m.group(1)
    then = re.search(rf"\s+and\s+(?:{verbs})\s+it\s+", rest)   # pick up X and place it in Y
    if then:
        rest = f"{rest[:then.start()]} {rest[then.end():]}"
    masked = SPATIAL.sub(lambda s: " " + "_" * (len(s.group(0)) - 1), " " + rest)[1:]   # no relation inside them
    options = [(w, PUSH) for w in PUSH_RELATIONS] if push else list(RELATIONS)
    best = None
    for word, relation in options:
        for hit in re.finditer(rf"\s{word}\s", masked):
            if best is None or hit.start() > best[0] or (hit.start() == best[0] and len(word) > len(best[2])):
                best = (hit.start(), relation, word)
    if best is None:
        raise ParseError(f"{clause!r}: no relation word ({', '.join(w for w, _ in options)})")
    start, relation, word = best
    return rest[:start].strip(), relation, rest[start + len(word) + 2:].strip()


def parse(prompt: str, vocabulary: Vocabulary) -> tuple[ParsedClause, ...]:
    """The clauses of `prompt`; `ParseError` names what could not be read."""
    if not isinstance(prompt, str) or not normal(prompt):
        raise ParseError("the prompt is empty")
    text = " ".join(re.findall(r"[a-z0-9]+", prompt.lower()))
    out = []
    for clause in _clauses(text):
        push = clause.startswith("push ")
        obj_text, relation, dest_text = _split(clause, push)
        if not obj_text or not dest_text:
            raise ParseError(f"{clause!r}: an object and a destination are needed")
        obj = phrase(obj_text, vocabulary.objects, locative=True)
        dest = phrase(dest_text, vocabulary.destinations, vocabulary.regions)
        if dest.target is None:
            raise ParseError(f"{clause!r}: the destination {dest.noun!r} is none the demonstrations know")
        if dest.region is None and dest.target in vocabulary.default_region:
            dest = Phrase(dest.text, dest.noun, dest.target, dest.colours, dest.sizes, dest.spatial,
                          vocabulary.default_region[dest.target])
        out.append(ParsedClause(obj, dest, relation))
    return tuple(out)


def mined(instructions: Iterable[tuple[str, list[tuple[str, str]]]], objects: Mapping[str, Iterable[str]],
          fixtures: Mapping[str, Iterable[str]], regions: Mapping[str, Iterable[str]],
          default_region: Mapping[str, str]) -> Vocabulary:
    """A vocabulary from the demonstrations: every run of the words of a name the
    demonstrations gave an object type (`objects`: type -> names) or a fixture class
    (`fixtures`) is a phrase of it, as is a class's own name; the object and destination
    phrases of each training instruction (`instructions`: the instruction and the (object
    type, destination class) of each of its clauses) are phrases of its type and class; every
    region's words (``top drawer``) name it, and a ``..._region``'s with ``drawer`` for
    ``region`` (LIBERO's cabinet: ``top_region`` is its top drawer)."""
    objs: dict[str, str] = {}
    dests: dict[str, str] = {cls.replace("_", " "): cls for cls in fixtures}

    def runs(kinds: Mapping[str, Iterable[str]], out: dict[str, str]) -> None:
        for kind, names in sorted(kinds.items()):
            for name in names:
                w = words_of(name)
                for i in range(len(w)):
                    for j in range(i + 1, len(w) + 1):
                        out.setdefault(" ".join(w[i:j]), kind)

    for text, kinds in instructions:   # the phrases as the instructions say them win
        texts = _clauses(normal(text))
        if len(texts) != len(kinds):
            continue
        for clause, (type_, cls) in zip(texts, kinds):
            try:
                obj_text, _, dest_text = _split(clause, clause.startswith("push "))
            except ParseError:
                continue
            for t, table, kind in ((obj_text, objs, type_), (dest_text, dests, cls)):
                words = [w for w in SPATIAL.sub("", " " + t).split() if w not in ARTICLES and " of " not in t]
                if words and kind:
                    table[" ".join(words)] = kind
    runs(objects, objs)
    runs(fixtures, dests)
    region_table = {" ".join(words_of(r)): (cls, r) for cls, rs in sorted(regions.items()) for r in rs}
    for cls, rs in sorted(regions.items()):   # LIBERO names a cabinet's drawers top_region, middle_region, ...
        for r in rs:
            w = words_of(r)
            if len(w) > 1 and w[-1] == "region":
                region_table.setdefault(" ".join(w[:-1] + ["drawer"]), (cls, r))
    return Vocabulary(objs, dests, region_table, dict(default_region))
