"""The run's and the links' configuration, and how every section of a scenario is typed.

``RunCfg`` (the clock, the step, the seed) and ``LinkCfg`` (the lockstep structure, the
CAN bus, the impairments) are the bus's own sections. Every section, these and the
plant's, the sensor's and the controller's (``plant/config.py``, ``sensor/config.py``,
``controller/config.py``), is a :class:`Config`: a msgspec Struct whose fields carry
their constraints (``Annotated[float, POSITIVE]``, ``Vec6``, ``Literal[...]``).
:func:`from_table` builds one from its TOML table and refuses what does not fit, naming
the file, the key and what the field allows. The scenario (``rig/scenario.py``)
composes the sections and keeps the variants, overrides and cross-field checks.
"""

from __future__ import annotations

import functools
import math
import re
import typing
from collections.abc import Mapping
from types import MappingProxyType
from typing import Annotated, Any, Literal, Protocol, TypeVar

import msgspec

from forcerig.bus.links.impair import LINKS, LinkImpairment, impairments_from_table
from forcerig.errors import ConfigError

# -- every section of a scenario is a typed msgspec Struct with its constraints on its fields
# msgspec checks the types, the ranges (``msgspec.Meta``), the choices (``Literal``) and
# refuses unknown keys; :func:`from_table` turns what it refuses into a ConfigError that
# names the file, the key and what the field allows, and adds the one rule msgspec has
# not: every number is finite, but for a field marked ``MayBeInfinite``.


class Config(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A section of a scenario: typed fields, each with its default and constraints."""

    def check(self) -> None:
        """Rules of the section that its fields' types cannot say; raise a ConfigError
        whose ``key`` is the field's name."""


class MayBeInfinite:
    """A number that may be ``inf`` (every other number of a config must be finite)."""


POSITIVE = msgspec.Meta(gt=0)
NONNEGATIVE = msgspec.Meta(ge=0)
FRACTION = msgspec.Meta(gt=0, le=1)  # a fraction of the run in (0, 1]

Gain = Annotated[float, NONNEGATIVE]
Vec3 = Annotated[list[float], msgspec.Meta(min_length=3, max_length=3)]
Vec6 = Annotated[list[float], msgspec.Meta(min_length=6, max_length=6)]
Gains3 = Annotated[list[Gain], msgspec.Meta(min_length=3, max_length=3)]  # three gains >= 0
Gains6 = Annotated[list[Gain], msgspec.Meta(min_length=6, max_length=6)]  # six gains >= 0
# one value per joint of the arm: its length is checked against the arm's n when the
# scenario is composed (rig/scenario.py), which names the key, the arm and n
VecN = Annotated[list[float], msgspec.Meta(min_length=1)]
GainsN = Annotated[list[Gain], msgspec.Meta(min_length=1)]  # n gains >= 0

C = TypeVar("C", bound=Config)


def vec(*values: float) -> Any:
    """The default of a vector field: a fresh list of ``values`` for every section built."""
    return msgspec.field(default_factory=lambda: list(values))


def zeros(n: int) -> Any:
    """The default of a vector field of ``n`` zeros."""
    return msgspec.field(default_factory=lambda: [0.0] * n)


def _bounds(t: Any) -> str:
    """`` > 0``, `` in (0, 1]``, ... of a msgspec number type."""
    lo = ("(", t.gt) if t.gt is not None else ("[", t.ge) if t.ge is not None else None
    hi = (")", t.lt) if t.lt is not None else ("]", t.le) if t.le is not None else None
    if lo and hi:
        return f" in {lo[0]}{lo[1]:g}, {hi[1]:g}{hi[0]}"
    if lo:
        return f" {'>' if lo[0] == '(' else '>='} {lo[1]:g}"
    if hi:
        return f" {'<' if hi[0] == ')' else '<='} {hi[1]:g}"
    return ""


def describe(t: Any, infinite: bool = False) -> str:
    """What a field of this msgspec type (``msgspec.inspect``) allows, in words."""
    ins = msgspec.inspect
    if isinstance(t, ins.FloatType):
        return ("a number" if infinite else "a finite number") + _bounds(t) + (
            ", or inf" if infinite else "")
    if isinstance(t, ins.IntType):
        return "an integer" + _bounds(t)
    if isinstance(t, ins.BoolType):
        return "true or false"
    if isinstance(t, ins.StrType):
        return "a string"
    if isinstance(t, ins.LiteralType):
        return "one of " + ", ".join(map(str, t.values))
    if isinstance(t, ins.ListType):
        n = (f"{t.min_length}" if t.min_length == t.max_length and t.min_length is not None
             else "a list of")
        item = t.item_type
        if isinstance(item, ins.FloatType):
            return f"{n} finite numbers" + (f", each{_bounds(item)}" if _bounds(item) else "")
        if isinstance(item, ins.IntType):
            return f"{n} integers" + (f", each{_bounds(item)}" if _bounds(item) else "")
        return f"{n} strings" if isinstance(item, ins.StrType) else f"{n} values"
    if isinstance(t, ins.DictType):
        return "a table"
    return str(t)


def _plain(v: Any) -> Any:
    """``v`` with numbers of numpy's (or any float/int subclass) as Python's own, which is
    what msgspec's strict conversion takes (a value computed with numpy is a number)."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, float) and type(v) is not float:
        return float(v)
    if isinstance(v, int) and not isinstance(v, bool) and type(v) is not int:
        return int(v)
    if hasattr(v, "dtype") and getattr(v, "shape", None) == ():  # a numpy scalar
        return v.item()
    return v


@functools.cache
def _declared(section: type) -> tuple[dict[str, Any], dict[str, Any]]:
    """A section's fields (msgspec's view) and its type hints: read once a class, since
    reading them costs ~1 ms and a sweep's map validates thousands of scenarios."""
    info = {f.name: f for f in msgspec.inspect.type_info(section).fields}
    return info, typing.get_type_hints(section, include_extras=True)


def from_table(section: type[C], table: dict[str, Any], file: str | None, prefix: str) -> C:
    """Build and validate one section from its table (a parsed TOML table).

    Refuses, as a :class:`ConfigError` naming ``file``, the key (``prefix.field``) and
    what the field allows: an unknown key, a wrong type, a value outside the field's
    constraints, a number that is not finite, and what the section's ``check`` refuses.
    """
    info, hints = _declared(section)

    def infinite_ok(name: str) -> bool:
        return any(isinstance(m, MayBeInfinite) for m in getattr(hints[name], "__metadata__", ()))

    def refuse(name: str, value: Any, index: int | None = None) -> ConfigError:
        t, inf, key = info[name].type, infinite_ok(name), f"{prefix}.{name}"
        if index is not None:  # one element of a vector: what an element allows
            t, key = t.item_type, f"{key}[{index}]"
        got = f"{len(value)} values {value!r}" if isinstance(value, list) else repr(value)
        choices = typing.get_args(hints[name]) if typing.get_origin(hints[name]) is Literal else ()
        allowed = ("one of " + ", ".join(choices)) if choices else describe(t, inf)
        return ConfigError(f"got {got}; allowed: {allowed}", file=file, key=key)

    table = _plain(table)
    try:
        cfg = msgspec.convert(table, section)
    except msgspec.ValidationError as exc:
        text = str(exc)
        unknown = re.match(r"Object contains unknown field `(.+?)`", text)
        if unknown:
            raise ConfigError(f"unknown key; allowed in [{prefix}]: {', '.join(info)}",
                              file=file, key=f"{prefix}.{unknown.group(1)}") from None
        at = re.search(r" - at `\$\.(\w+)(?:\[(\d+)\])?", text)
        if at is None or at.group(1) not in info:
            raise ConfigError(text, file=file, key=prefix) from None
        name, index = at.group(1), at.group(2)
        value = table.get(name)
        if index is not None and isinstance(value, list):
            raise refuse(name, value[int(index)], int(index)) from None
        raise refuse(name, value) from None
    for name in info:
        v = getattr(cfg, name)
        nums = v if isinstance(v, list) else [v]
        for x in nums:
            if isinstance(x, float) and not math.isfinite(x) and not (
                    infinite_ok(name) and x > 0):
                raise refuse(name, v)
    try:
        cfg.check()
    except ConfigError as exc:
        raise ConfigError(exc.message, file=file,
                          key=f"{prefix}.{exc.key}" if exc.key else prefix) from None
    return cfg


class RunCfg(Config, frozen=True):
    """What the experiment is and how long it runs."""

    id: str = "custom"  # row of the claims table, e.g. "III-1"
    title: str = ""  # one line for humans
    claim: str = ""  # the paper's claim this scenario tests
    # simulated seconds (at most a day)
    duration: Annotated[float, msgspec.Meta(gt=0, le=86400)] = 3.0
    # seeds every random source of the run (sensor noise, impairments, ...)
    seed: Annotated[int, NONNEGATIVE] = 1
    # lockstep (deterministic) | realtime (plant paced on the wall clock)
    clock: Literal["lockstep", "realtime"] = "lockstep"
    dt: Annotated[float, POSITIVE] = 0.001  # plant step, s (1 kHz)
    # fraction of the run at its end used for steady-state values
    settle: Annotated[float, FRACTION] = 0.25
    # realtime clock: SCHED_FIFO priority asked for the nodes (0 = none)
    rt_priority: Annotated[int, NONNEGATIVE] = 50
    # realtime clock, where SCHED_FIFO is refused: the custom time slice (EEVDF, Linux >=
    # 6.12) the loop nodes ask for instead, us (0 = the kernel's default)
    rt_slice_us: Annotated[int, msgspec.Meta(ge=0, le=100_000)] = 100
    # Hz of Foxglove's view in the log (the arm's transforms, the force arrow and plot);
    # 0: none (the rig's own channels only)
    viz_rate: Annotated[float, msgspec.Meta(ge=0, le=1000)] = 100.0


class LinkCfg(Config, frozen=True, dict=True):
    """The links between processes: the lockstep structure, the CAN bus, the impairments.

    ``state``, ``truth``, ``can`` and ``command`` are the network impairments of the four
    links (:mod:`bus.links.impair`): tables such as ``[link.command] delay = "2ms"``, validated
    by :func:`bus.links.impair.impairments_from_table`; empty = a perfect link.
    """

    # The tables stay in the scenario's words (a scenario is written, overridden and logged
    # as the user wrote it); the nodes read ``impairments``, the same tables parsed once
    # into typed LinkImpairments (``dict=True`` gives the frozen struct the slot that keeps
    # them, outside its fields).

    # lockstep: the command of state k is applied at step k + delay
    command_delay: Annotated[int, NONNEGATIVE] = 1
    # lockstep: the controller at state k uses the F/T sample of k - ft_delay
    ft_delay: Annotated[int, NONNEGATIVE] = 0
    can_bus: str = "auto"  # auto | socketcan:IFACE | loopback:HOST:PORT | virtual:NAME
    # bit/s of the CAN bus, for the bus load analyse reports
    can_bitrate: Annotated[float, POSITIVE] = 1e6
    state: dict[str, Any] = msgspec.field(default_factory=dict)  # plant -> controller state
    truth: dict[str, Any] = msgspec.field(default_factory=dict)  # plant -> sensor wrench
    can: dict[str, Any] = msgspec.field(default_factory=dict)  # sensor -> controller CAN
    command: dict[str, Any] = msgspec.field(default_factory=dict)  # controller -> plant torque

    def check(self) -> None:
        """Each link's impairment, field by field, with its units (:mod:`bus.links.impair`)."""
        self.impairments  # noqa: B018 -- parsed (once) here, so a bad table is refused here

    @functools.cached_property
    def impairments(self) -> Mapping[str, LinkImpairment]:
        """The typed impairment of every link, by name (:data:`bus.links.impair.LINKS`), parsed
        from the tables on first use and kept (the struct is frozen: they cannot change)."""
        return MappingProxyType(
            impairments_from_table({n: getattr(self, n) for n in LINKS}))


class NodeSetup(Protocol):
    """What every node reads of a scenario: the run, the links, the number of steps.

    The scenario (``rig/scenario.py``) satisfies it; a node types its argument with its
    own extension of it, so that no node imports the rig above it.
    """

    @property
    def run(self) -> RunCfg: ...
    @property
    def link(self) -> LinkCfg: ...
    @property
    def n_steps(self) -> int: ...
