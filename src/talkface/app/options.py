"""Command-line options generated from a configuration class, so the two cannot drift apart.

A frozen dataclass such as :class:`talkface.dbn.DBNConfig` already holds every setting's name,
type, default and (in its numpydoc ``Parameters``) its meaning; :func:`add_config_options`
turns the chosen fields into argparse options with exactly those defaults and that help, and
:func:`config_from_options` builds the configuration back from the parsed arguments.

Public API
----------
add_config_options    one option per chosen field: type, nargs, default, choices and help
config_from_options   the parsed arguments -> an instance of the class
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["add_config_options", "config_from_options", "field_help"]


def field_help(cls: type) -> dict[str, str]:
    """Field name -> the first sentence of its description in the numpydoc ``Parameters`` (or
    ``Attributes``) section of ``cls``'s docstring; ``a, b : int`` documents both."""
    doc = inspect.getdoc(cls) or ""
    out: dict[str, str] = {}
    section = re.search(r"^(Parameters|Attributes)\n-+\n(.*?)(?:\n\n[A-Z][a-z]+\n-+\n|\Z)", doc,
                        re.S | re.M)
    if section is None:
        return out
    names: list[str] = []
    for line in section.group(2).splitlines():
        head = re.match(r"^(\w+(?:\s*,\s*\w+)*)\s*:", line)
        if head and not line.startswith(" "):
            names = [n.strip() for n in head.group(1).split(",")]
            for n in names:
                out[n] = ""
        elif line.strip() and names:
            for n in names:
                out[n] = (out[n] + " " + line.strip()).strip()
    return {n: re.split(r"(?<=[.;])\s", text, maxsplit=1)[0].rstrip(".;") for n, text in
            out.items()}


def _fields(cls: type) -> dict[str, dataclasses.Field[Any]]:
    return {f.name: f for f in dataclasses.fields(cls)}


def add_config_options(parser: argparse.ArgumentParser, cls: type,
                       flags: Mapping[str, str], *,
                       choices: Mapping[str, Sequence[Any]] | None = None,
                       metavars: Mapping[str, tuple[str, ...]] | None = None) -> None:
    """Add an option for each field in ``flags`` (field name -> option, e.g. ``"--states"``).

    Type and default come from the field's default value (a tuple default gives
    ``nargs=len(default)``), the help from :func:`field_help` with the default appended.
    """
    fields, helps = _fields(cls), field_help(cls)
    for name, flag in flags.items():
        f = fields[name]
        if f.default is dataclasses.MISSING:
            raise TypeError(f"{cls.__name__}.{name} has no default to offer as an option")
        default = f.default
        kw: dict[str, Any] = {"dest": name, "default": default}
        if isinstance(default, tuple):
            kw.update(nargs=len(default), type=type(default[0]), default=list(default))
            shown = " ".join(map(str, default))
        elif isinstance(default, bool):
            kw["action"] = "store_false" if default else "store_true"
            shown = str(default)
        else:
            kw["type"] = type(default)
            shown = str(default)
        if metavars and name in metavars:
            kw["metavar"] = metavars[name]
        if choices and name in choices:
            kw["choices"] = list(choices[name])
        # argparse %-formats help strings
        text = helps.get(name, "").replace("``", "").replace("%", "%%")
        kw["help"] = f"{text} (default: {shown})" if text else f"default: {shown}"
        parser.add_argument(flag, **kw)


def config_from_options(cls: type, args: argparse.Namespace, flags: Mapping[str, str],
                        **overrides: Any) -> Any:
    """``cls(**{field: args.<field>})`` for the fields of ``flags`` (lists back to tuples),
    plus ``overrides``; the class checks the values."""
    fields = _fields(cls)
    values: dict[str, Any] = {}
    for name in flags:
        v = getattr(args, name)
        default = fields[name].default
        values[name] = tuple(v) if isinstance(default, tuple) else v
    return cls(**values, **overrides)
