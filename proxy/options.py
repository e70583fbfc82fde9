"""Options declared once (principle 10).

A configuration dataclass declares each of its command-line options in its field, with
`option`: the flag, the help, the unit, the metavar and how the text becomes a value. The
argparse flags (`add_arguments`), the dataclass built from the parsed flags (`from_args`) and
the documentation's table (`markdown`) are all generated from those fields, so an option is
written in one place and its page cannot drift from the parser (``tests/test_options.py``).
A field declared without `option` is not a command-line option.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from typing import Any

_KEY = "reguide.option"


@dataclasses.dataclass(frozen=True, kw_only=True)
class Option:
    """What the command line and the docs need to know of one field.

    help: one sentence or two, for ``--help`` and the docs table.
    flag: the flag (default: ``--`` and the field's name with dashes).
    metavar: the placeholder of its value in ``--help`` and the docs.
    unit: the unit of its value, e.g. ``s`` or ``m``: shown in brackets after the help.
    parse: text to value (default: the type of the field's default; ``str`` for None).
    choices: the values allowed, checked by argparse and listed in the docs.
    repeat: the flag may be given several times; the field gets a tuple of every value.
    switch: a flag without a value that sets the field to True.
    shown_default: how the docs show the default, where its value alone says little.
    """

    help: str
    flag: str | None = None
    metavar: str | None = None
    unit: str | None = None
    parse: Callable[[str], Any] | None = None
    choices: tuple[str, ...] | None = None
    repeat: bool = False
    switch: bool = False
    shown_default: str | None = None


def option(default: Any = dataclasses.MISSING, **declared: Any) -> Any:
    """A dataclass field that is also a command-line option (the keywords of `Option`)."""
    meta = {_KEY: Option(**declared)}
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def declared(cls: type) -> list[tuple[dataclasses.Field, Option]]:
    """The fields of `cls` that are command-line options, in declaration order."""
    return [(f, f.metadata[_KEY]) for f in dataclasses.fields(cls) if _KEY in f.metadata]


def flag_of(f: dataclasses.Field, opt: Option) -> str:
    return opt.flag or "--" + f.name.replace("_", "-")


def _help(opt: Option) -> str:
    return f"{opt.help} [{opt.unit}]" if opt.unit else opt.help


def _parse_like(default: Any) -> Callable[[str], Any]:
    """A flag's text becomes the type of its field's default (text when there is none)."""
    return str if default is None or default is dataclasses.MISSING else type(default)


def _explained(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """`parse`, whose ValueError argparse shows with its own message (a usage error, exit 2)."""
    def checked(text: str) -> Any:
        try:
            return parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    checked.__name__ = getattr(parse, "__name__", "value")
    return checked


def add_arguments(parser: argparse.ArgumentParser, cls: type) -> None:
    """Add a flag to `parser` for each option of `cls`; its value lands under the field's name."""
    for f, opt in declared(cls):
        kwargs: dict[str, Any] = {"dest": f.name, "help": _help(opt)}
        if opt.switch:
            kwargs["action"] = "store_true"
        else:
            required = f.default is dataclasses.MISSING and not opt.repeat
            kwargs.update(metavar=opt.metavar, choices=opt.choices, required=required,
                          type=_explained(opt.parse) if opt.parse else _parse_like(f.default))
            if opt.repeat:
                kwargs.update(action="append", default=[])
            elif not required:
                kwargs["default"] = f.default
        parser.add_argument(flag_of(f, opt), **kwargs)


def from_args(cls: type, args: argparse.Namespace, **others: Any) -> Any:
    """`cls` built by keyword from the parsed flags of its options, plus `others`."""
    values = {f.name: tuple(getattr(args, f.name)) if opt.repeat else getattr(args, f.name)
              for f, opt in declared(cls)}
    return cls(**values, **others)


def _shown(f: dataclasses.Field, opt: Option) -> str:
    if opt.shown_default is not None:
        return opt.shown_default
    if opt.switch:
        return "off"
    if f.default is dataclasses.MISSING:
        return "(required)"
    if f.default is None:
        return "none"
    return f"`{f.default}`"


def markdown(cls: type) -> str:
    """The options of `cls` as a Markdown table: option, default, meaning."""
    rows = ["| option | default | meaning |", "|---|---|---|"]
    for f, opt in declared(cls):
        name = flag_of(f, opt) + (f" {opt.metavar}" if opt.metavar and not opt.switch else "")
        text = _help(opt)
        if opt.choices:
            text += "; one of " + ", ".join(f"`{c}`" for c in opt.choices)
        if opt.repeat:
            text += " (repeatable)"
        rows.append(f"| `{name}` | {_shown(f, opt)} | {text.replace('|', chr(92) + '|')} |")
    return "\n".join(rows) + "\n"
