"""Command-line options declared once, on the dataclass that holds them.

A field made with :func:`arg` is a command-line flag: ``--field-name`` (or ``flag``), its type from
the annotation (bool: a switch; ``X | None``: X or absent), its default the field's (or an
environment variable's, ``env``), its help the ``help`` text. A field whose type is itself a
dataclass (not ``X | None``) is a section: its flags join the same parser, and :func:`build` makes the nested object.
Fields without ``arg`` are not flags; :func:`build` still takes them from the parsed namespace when a
flag of the same name was declared elsewhere (the shared Zenoh flags of ``add_transport_args``).
``parse`` turns the flag's text into the field's value when the config is built, so a bad value is a
ValueError with the command's own message. The base install can import this (argparse only).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import types
import typing
from typing import Any, Callable

_MISSING = dataclasses.MISSING


def arg(default: Any = _MISSING, *, help: str, flag: str | None = None, metavar: str | None = None,
        choices: tuple | list | None = None, parse: Callable[[str], Any] | None = None, env: str | None = None,
        default_factory: Callable[[], Any] | Any = _MISSING, repeat: bool = False) -> Any:
    """A dataclass field that is also a command-line flag (see the module docstring). ``repeat``: a
    ``list[str]`` flag given once per value (``--set A --set B``) instead of several values after one."""
    meta = {"cli": {"help": help, "flag": flag, "metavar": metavar, "choices": choices, "parse": parse, "env": env,
                    "repeat": repeat}}
    if default_factory is not _MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _unwrap(tp) -> tuple[Any, bool]:
    """(the type, whether None is allowed) of an annotation such as ``int | None``."""
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return (args[0] if len(args) == 1 else str), True
    return tp, False


def add_arguments(ap: argparse.ArgumentParser, cls) -> None:
    """Declare ``cls``'s ``arg`` fields (and its sections') on ``ap``."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp, optional = _unwrap(hints[f.name])
        if dataclasses.is_dataclass(tp) and not optional:  # a section (an optional dataclass is a plain value)
            add_arguments(ap, tp)
            continue
        cli = f.metadata.get("cli")
        if not cli:
            continue
        flag = cli["flag"] or "--" + f.name.replace("_", "-")
        kw: dict[str, Any] = {"dest": f.name, "help": cli["help"]}
        default = f.default if f.default is not _MISSING else (
            f.default_factory() if f.default_factory is not _MISSING else None)
        if cli["env"]:
            default = os.environ.get(cli["env"], default)
        if tp is bool:
            kw["action"] = "store_true"
        else:
            origin = typing.get_origin(tp)
            if cli["parse"]:  # the text as given; build() parses it
                kw["type"] = str
            elif origin in (list, tuple):
                (item,) = typing.get_args(tp)[:1] or (str,)
                if cli.get("repeat"):
                    kw.update(action="append", type=item)
                    default = None  # argparse appends to its default: start from none, build() gives the field's
                else:
                    kw.update(nargs="+", type=item)
            else:
                kw["type"] = tp
            kw["default"] = default
            if cli["metavar"]:
                kw["metavar"] = cli["metavar"]
            if cli["choices"]:
                kw["choices"] = list(cli["choices"])
        if f.default is _MISSING and f.default_factory is _MISSING:
            kw["required"] = True
        ap.add_argument(flag, **kw)


def build(cls, ns: argparse.Namespace):
    """``cls`` from parsed flags: sections built recursively, ``parse`` applied, other fields taken from
    ``ns`` by name when present (else their defaults)."""
    hints = typing.get_type_hints(cls)
    kw = {}
    for f in dataclasses.fields(cls):
        tp, optional = _unwrap(hints[f.name])
        if dataclasses.is_dataclass(tp) and not optional:
            kw[f.name] = build(tp, ns)
            continue
        if not hasattr(ns, f.name):
            continue
        v = getattr(ns, f.name)
        cli = f.metadata.get("cli") or {}
        if cli.get("parse") and isinstance(v, str):
            v = cli["parse"](v)
        if v is None and f.default_factory is not _MISSING:
            v = f.default_factory()
        kw[f.name] = v
    return cls(**kw)


__all__ = ["arg", "add_arguments", "build"]
