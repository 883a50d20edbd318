"""Finds the law a scenario names: the book's (the paper's), a ``pkg.module:Class`` of the
user's own package, or an installed package's entry point (group ``forcerig.laws``).

Apart from the book (``controller.lawbook``), which defines what a law is, so that the
paper's laws (``controller.lawbook.paper``) register in it without a cycle.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any

import forcerig.controller.lawbook.paper  # noqa: F401  # registers the paper's laws
from forcerig.controller.lawbook import (
    BOOK,
    ENTRY_POINT_GROUP,
    SPEC,
    ControlLaw,
    LawContext,
    check_law_class,
    law_params,
)
from forcerig.errors import LawError


def _entry_points() -> dict[str, Any]:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def known_laws() -> list[str]:
    """The names a scenario may give ``controller.law``: the book's, then installed ones."""
    return [*BOOK, *(n for n in sorted(_entry_points()) if n not in BOOK)]


def law_class(spec: str) -> type[ControlLaw]:
    """The law ``controller.law`` names: a registered name, ``pkg.module:Class``, or the
    name of an entry point of the ``forcerig.laws`` group."""
    if spec in BOOK:
        return BOOK[spec]
    target = spec
    if not SPEC.fullmatch(spec):
        ep = _entry_points().get(spec)
        if ep is None:
            raise LawError("no such law; known: " + ", ".join(known_laws())
                           + ", or pkg.module:Class of your own package", law=spec)
        target = ep.value
    mod_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(mod_name)
    except Exception as exc:  # the user's module may raise anything while importing
        raise LawError(f"cannot import {mod_name}: {type(exc).__name__}: {exc}",
                       law=spec) from exc
    cls = getattr(module, attr, None)
    if cls is None:
        raise LawError(f"module {mod_name} ({getattr(module, '__file__', '?')}) has no "
                       f"{attr}", law=spec)
    check_law_class(cls, spec)
    return cls


def law_class_in(spec: str, file: str | None) -> type[ControlLaw]:
    """:func:`law_class`, its error naming the scenario file the law was named in."""
    try:
        return law_class(spec)
    except LawError as exc:
        if file is None or exc.file:
            raise
        raise LawError(exc.detail, law=spec, file=file, key=exc.key or "controller.law") \
            from exc.__cause__


def build(spec: str, table: dict[str, Any], ctx: LawContext) -> ControlLaw:
    """The named law, built with its parameters; whatever its constructor raises is a
    LawError naming it."""
    cls = law_class(spec)
    params = law_params(cls, table, spec)
    try:
        return cls(params, ctx)
    except LawError:
        raise
    except Exception as exc:
        raise LawError(f"could not be built: {type(exc).__name__}: {exc}", law=spec) from exc


