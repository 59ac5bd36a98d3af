"""Settings dataclasses as the single source of defaults, bounds and help text.

A stage's settings are a frozen dataclass whose fields are made with :func:`option`: the
default, the help text, the bounds and the choices live in the field's metadata, nowhere
else. From them come the checks (:func:`check`, run by ``__post_init__``, errors name the
command-line flag), the command line (:func:`add_options` / :func:`from_args`), the manifest
of an artefact (:func:`to_dict` / :func:`from_dict`) and the report's settings table
(:func:`describe`). A field made with :func:`group` nests another settings dataclass, whose
options become an argument group of their own, so shared groups (the cage, say) are defined
once.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from dataclasses import MISSING, field, fields, is_dataclass
from functools import cache
from typing import Any

from .errors import InputError


def option(default: Any, help: str, *, minimum: float | None = None,
           maximum: float | None = None, above: float | None = None,
           below: float | None = None, choices: tuple | None = None,
           metavar: str | None = None, flag: str | None = None, unit: str | None = None):
    """A setting: ``minimum``/``maximum`` are inclusive bounds, ``above``/``below`` strict."""
    meta = {"help": help, "minimum": minimum, "maximum": maximum, "above": above,
            "below": below, "choices": choices, "metavar": metavar, "flag": flag, "unit": unit}
    return field(default=default, metadata=meta)


def group(cls: type, title: str):
    """A nested settings dataclass (default: its defaults), shown as one argument group."""
    return field(default_factory=cls, metadata={"group": title})


class Settings:
    """Base of the settings dataclasses: values are checked against their bounds on
    construction (:func:`check`), whoever constructs them (CLI, manifest, code)."""

    def __post_init__(self):
        check(self)


def flag_of(f: dataclasses.Field) -> str:
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


@cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def check(settings) -> None:
    """Raise :class:`InputError` naming the flag of the first value out of its bounds."""
    for f in fields(settings):
        meta, value = f.metadata, getattr(settings, f.name)
        if "help" not in meta or value is None:
            continue
        name = flag_of(f)
        if meta["choices"] is not None and value not in meta["choices"]:
            raise InputError(f"{name} must be one of {', '.join(map(str, meta['choices']))}, "
                             f"got {value!r}")
        for key, ok, words in (("minimum", lambda v, b: v >= b, ">="),
                               ("maximum", lambda v, b: v <= b, "<="),
                               ("above", lambda v, b: v > b, ">"),
                               ("below", lambda v, b: v < b, "<")):
            bound = meta[key]
            if bound is not None and not ok(value, bound):
                raise InputError(f"{name} must be {words} {bound:g}, got {value:g}")


# -- command line ---------------------------------------------------------------------------


def _split(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def _not_none(kind):
    """``int`` of ``int | None``: the type a command-line value converts to."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        return next(k for k in typing.get_args(kind) if k is not type(None))
    return kind


def add_options(parser, cls: type, prefix: str = "", root=None) -> None:
    """Add an option per field of ``cls`` (and an argument group per nested :func:`group`).

    argparse keeps no defaults (SUPPRESS): what the user did not give comes from the
    dataclass in :func:`from_args`, so the default lives in one place.
    """
    hints = _hints(cls)
    root = root or parser  # argparse shows groups of groups only when made on the parser
    for f in fields(cls):
        if "group" in f.metadata:
            sub = root.add_argument_group(f.metadata["group"])
            add_options(sub, hints[f.name], f"{prefix}{f.name}.", root)
            continue
        meta = f.metadata
        if "help" not in meta:
            continue
        default = f.default if f.default is not MISSING else None
        kind = hints[f.name]
        base = _not_none(kind)
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        if isinstance(default, bool):
            shown = "on" if default else "off"
        unit = f" {meta['unit']}" if meta["unit"] else ""
        text = meta["help"] + (f" (default {shown}{unit})" if default not in (None, "") else "")
        kwargs: dict[str, Any] = {"dest": prefix + f.name, "default": argparse.SUPPRESS,
                                  "help": text.replace("%", "%%")}
        if base is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        else:
            kwargs["type"] = _split if typing.get_origin(base) is tuple else base
            if meta["choices"] is not None:
                kwargs["choices"] = meta["choices"]
            kwargs["metavar"] = meta["metavar"] or (None if meta["choices"] else
                                                    f.name.upper())
        parser.add_argument(flag_of(f), **kwargs)


def from_args(cls: type, args: argparse.Namespace, prefix: str = ""):
    """The settings the user asked for: given options over the dataclass defaults."""
    values = vars(args)
    hints = _hints(cls)
    kwargs = {}
    for f in fields(cls):
        if "group" in f.metadata:
            kwargs[f.name] = from_args(hints[f.name], args, f"{prefix}{f.name}.")
        elif prefix + f.name in values:
            kwargs[f.name] = values[prefix + f.name]
    return cls(**kwargs)


# -- manifests and reports ------------------------------------------------------------------


def to_dict(settings) -> dict:
    """JSON-ready dict of a settings dataclass (nested groups as nested dicts)."""
    out = {}
    for f in fields(settings):
        value = getattr(settings, f.name)
        if is_dataclass(value):
            out[f.name] = to_dict(value)
        elif isinstance(value, tuple):
            out[f.name] = list(value)
        else:
            out[f.name] = value
    return out


def from_dict(cls: type, doc: dict):
    """Inverse of :func:`to_dict` (unknown keys are an error: a manifest of other code)."""
    hints = _hints(cls)
    names = {f.name for f in fields(cls)}
    unknown = set(doc) - names
    if unknown:
        raise InputError(f"unknown setting(s) {', '.join(sorted(unknown))} for {cls.__name__}")
    kwargs = {}
    for f in fields(cls):
        if f.name not in doc:
            continue
        value, kind = doc[f.name], hints[f.name]
        if is_dataclass(kind) and isinstance(value, dict):
            value = from_dict(kind, value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[f.name] = value
    return cls(**kwargs)


def describe(settings, prefix: str = "") -> list[tuple[str, str, str]]:
    """(name, value, meaning) rows of every setting, for the report's settings table."""
    rows = []
    for f in fields(settings):
        value = getattr(settings, f.name)
        meta = f.metadata
        if is_dataclass(value):
            rows += describe(value, f"{prefix}{f.name}.")
            continue
        shown = ",".join(map(str, value)) if isinstance(value, tuple) else str(value)
        if meta.get("unit"):
            shown += f" {meta['unit']}"
        rows.append((prefix + f.name, shown, meta.get("help", "")))
    return rows
