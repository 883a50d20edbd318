"""One typed scenario: what an experiment of the rig is, validated on load.

A scenario is a TOML file under ``scenarios/`` with the sections below; every field
has a default and a comment. Any key can be overridden (``--set controller.kp=[...]``).
Unknown keys, wrong types and out-of-range values raise :class:`ConfigError` naming
the file, the key and what is allowed -- before any process starts.

A scenario may define ``[variants.NAME]`` tables of overrides; ``forcerig run`` then
runs each variant (III-3 runs Kp x1, x2, x4 this way).
"""

from __future__ import annotations

import copy
import functools
import json
import math
import tomllib
import typing
from pathlib import Path
from typing import Annotated, Any

import msgspec

from forcerig.arm import ArmSpec, arm_of, is_resource, resolve_urdf
from forcerig.bus.config import Config, LinkCfg, RunCfg, Vec3, Vec6, from_table
from forcerig.bus.links.impair import LINKS
from forcerig.controller import lawbook
from forcerig.controller.config import ControllerCfg
from forcerig.controller.lawbook import find as lawfind
from forcerig.errors import ArmError, ConfigError
from forcerig.plant.config import DisturbanceCfg, EnvironmentCfg, PlantCfg
from forcerig.sensor.config import SensorCfg

__all__ = ["ControllerCfg", "DisturbanceCfg", "EnvironmentCfg", "LinkCfg", "PlantCfg", "RunCfg",
           "Scenario", "SensorCfg", "Vec3", "Vec6"]

# scenarios/ beside rig/ in the repository; forcerig/scenarios beside forcerig/rig when
# installed from a wheel (package data, pyproject.toml): the same relative place
SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"



class BisectCfg(Config, frozen=True):
    """A stability threshold to measure by bisection over runs (V-2, V-3, V-6)."""

    key: str = ""  # the scalar to vary, e.g. controller.d_des_n; "" = none
    variant: str = ""  # run the bisection on this variant ("" = the scenario, or each variant)
    lo: float = 0.0  # the bracket: one end stable, the other unstable
    hi: float = 0.0
    # bisection runs (the bracket shrinks 2^runs times, geometrically)
    runs: Annotated[int, msgspec.Meta(ge=1)] = 7


class RowCfg(Config, frozen=True):
    """How the rig judges the scenario: its row of the paper's claims table.

    Each field names kinds from the catalogue in ``rig/judging/rows.py`` (``forcerig paper
    --list`` lists them). A table that names none leaves the judging to the controller's
    law (Section III laws: their steady state; the Section V force laws: the force loop
    and, across variants, the paper's claims of (5.20) and (5.22)); one that names some
    gets its law's predict, measure and plot where it leaves them out, and no claims
    across variants or bisections but those it names. A scenario with ``paper = true``
    is a row of the claims table, and ``forcerig paper`` runs it.
    """

    paper: bool = False  # a row of the paper's claims table: `forcerig paper` runs it
    predict: str = ""  # the theory's prediction of one variant
    measure: list[str] = msgspec.field(default_factory=list)  # checks of one run against it
    across: list[str] = msgspec.field(default_factory=list)  # the claim across the variants
    bisection: list[str] = msgspec.field(default_factory=list)  # across the bisections
    plot: str = ""  # the quantity the row's figure shows against time


class Scenario(msgspec.Struct, frozen=True):
    """A whole experiment: every section above plus its variants."""

    run: RunCfg = msgspec.field(default_factory=RunCfg)
    plant: PlantCfg = msgspec.field(default_factory=PlantCfg)
    environment: EnvironmentCfg = msgspec.field(default_factory=EnvironmentCfg)
    disturbance: DisturbanceCfg = msgspec.field(default_factory=DisturbanceCfg)
    controller: ControllerCfg = msgspec.field(default_factory=ControllerCfg)
    sensor: SensorCfg = msgspec.field(default_factory=SensorCfg)
    link: LinkCfg = msgspec.field(default_factory=LinkCfg)
    bisect: BisectCfg = msgspec.field(default_factory=BisectCfg)
    row: RowCfg = msgspec.field(default_factory=RowCfg)
    variants: dict[str, dict[str, Any]] = msgspec.field(default_factory=dict)
    source: str = ""  # file it came from
    overrides: dict[str, Any] = msgspec.field(default_factory=dict)  # --set: win over variants

    @property
    def n_steps(self) -> int:
        """Number of plant steps of the run."""
        return round(self.run.duration / self.run.dt)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-able; inf as a string) for nodes and MCAP metadata."""
        return json.loads(json.dumps(msgspec.to_builtins(self), default=str))

    def to_json(self) -> str:
        """JSON text of :meth:`to_dict`, the form handed to child processes."""
        return json.dumps(msgspec.to_builtins(self))


SECTIONS: dict[str, type[Config]] = {
    f.name: typing.get_type_hints(Scenario)[f.name]
    for f in msgspec.structs.fields(Scenario)
    if f.name not in ("variants", "source", "overrides")
}


def parse_value(text: str) -> Any:
    """A command-line value as TOML (``2.5``, ``[1, 2]``, ``true``), else a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(
    data: dict[str, Any], overrides: dict[str, Any], file: str | None, origin: str
) -> dict[str, Any]:
    """Set ``section.key`` values in a raw scenario table (validated later)."""
    out = copy.deepcopy(data)
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        if len(parts) == 3 and parts[0] == "link" and parts[1] in LINKS:
            # an impairment field: link.command.delay = "2ms"
            table = out.setdefault("link", {}).setdefault(parts[1], {})
            if not isinstance(table, dict):
                raise ConfigError("expected a table of impairment fields", file=file,
                                  key=f"link.{parts[1]}")
            table[parts[2]] = value
            continue
        if len(parts) == 3 and parts[:2] == ["controller", "params"]:
            # a parameter of the user's law: controller.params.gain = 2
            table = out.setdefault("controller", {}).setdefault("params", {})
            if not isinstance(table, dict):
                raise ConfigError("expected a table of the law's parameters", file=file,
                                  key="controller.params")
            table[parts[2]] = value
            continue
        if len(parts) != 2 or parts[0] not in SECTIONS:
            raise ConfigError(
                f"bad {origin} key; use SECTION.KEY with SECTION one of {', '.join(SECTIONS)}"
                f", link.LINK.FIELD with LINK one of {', '.join(LINKS)}, or "
                "controller.params.NAME (a parameter of the scenario's law)",
                file=file,
                key=dotted,
            )
        out.setdefault(parts[0], {})[parts[1]] = value
    return out


def from_dict(data: dict[str, Any], file: str | None = None) -> Scenario:
    """Build and validate a Scenario from a raw table (a parsed TOML file)."""
    known = [*SECTIONS, "variants"]
    for name, value in data.items():
        if name not in known:
            raise ConfigError(f"unknown section; allowed: {', '.join(known)}", file=file, key=name)
        if not isinstance(value, dict):
            raise ConfigError("expected a table", file=file, key=name)
    sections = {
        name: from_table(cls, data.get(name, {}), file, name) for name, cls in SECTIONS.items()
    }
    variants = data.get("variants", {})
    for vname, table in variants.items():
        if not isinstance(table, dict):
            raise ConfigError("a variant is a table of SECTION.KEY = value", file=file,
                              key=f"variants.{vname}")
        # validate each variant now, so a bad one fails before anything starts
        base = {k: v for k, v in data.items() if k != "variants"}
        from_dict(apply_overrides(base, table, file, f"variants.{vname}"), file)
    plant = sections["plant"]
    if plant.urdf:  # a path relative to the scenario's folder, absolute from here on
        where = Path(file).resolve().parent if file else Path.cwd()
        sections["plant"] = msgspec.structs.replace(
            plant, urdf=plant.urdf if is_resource(plant.urdf)
            else str(resolve_urdf(plant.urdf, where)))
    scen = Scenario(**sections, variants=variants, source=file or "")
    check_consistency(scen, file)
    return scen



@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    """A config class's field types, read once a class (a map's fine grid asks thousands
    of times)."""
    return typing.get_type_hints(cls)


def key_type(s: Scenario, key: str) -> Any:
    """The type of the field ``key`` names: a section's (``controller.k_f``) or its law's
    parameters' (``controller.params.k_p``); None for any other key."""
    parts = key.split(".")
    if len(parts) == 3 and parts[:2] == ["controller", "params"]:
        return _hints(lawfind.law_class(s.controller.law).Config).get(parts[2])
    sec, _, name = key.partition(".")
    cls = SECTIONS.get(sec)
    return _hints(cls).get(name) if cls else None


def is_number_key(s: Scenario, key: str) -> bool:
    """Whether ``key`` names a number of the scenario (``controller.k_f``) or of its law's
    parameters (``controller.params.k_p``): what a sweep or a bisection may vary."""
    return key_type(s, key) in (float, int)


#: the keys with one value per joint of the arm
PER_JOINT = ("plant.q0", "plant.dq0", "plant.hold_damping", "controller.q_d", "controller.kp",
             "controller.kv")


def arm(s: Scenario) -> ArmSpec:
    """The arm the scenario runs, read and checked from its URDF (ArmError if it cannot)."""
    return arm_of(s.plant)


def check_arm(s: Scenario, file: str | None) -> ArmSpec:
    """The arm, and the keys that depend on it: one value per joint, points it has."""
    try:
        spec = arm(s)
    except ArmError as exc:  # the scenario's file and key, then the URDF's and the reason
        raise ArmError(f"{exc.file}: {exc.message}" if exc.file else exc.message, file=file,
                       key=exc.key or ("plant.urdf" if s.plant.urdf else "plant.arm")) from None
    for key in PER_JOINT:
        sec, _, name = key.partition(".")
        got = len(getattr(getattr(s, sec), name))
        if got != spec.n:
            raise ConfigError(f"got {got} values, but the arm {spec.name} has n = {spec.n} joints "
                              f"({', '.join(spec.joints)}): give {spec.n}", file=file, key=key)
    points = [("disturbance.point", s.disturbance.point)]
    if s.controller.law == "hybrid":  # the only law that holds a point of its own
        points.append(("controller.point", s.controller.point))
    for key, point in points:
        if point not in spec.points:
            raise ConfigError(f"{point!r} is not a point of the arm {spec.name}; allowed: "
                              f"{', '.join(spec.points)}", file=file, key=key)
    return spec


def check_consistency(s: Scenario, file: str | None) -> None:
    """Cross-field rules that single fields cannot express."""
    check_arm(s, file)
    b = s.bisect
    if b.key and not is_number_key(s, b.key):
        raise ConfigError("must name a number of the scenario, e.g. controller.d_des_n, or "
                          "of its law's parameters, e.g. controller.params.k_p", file=file,
                          key="bisect.key")
    if b.key:
        if not 0 < b.lo < b.hi:
            raise ConfigError(f"need 0 < lo < hi, got lo={b.lo:g}, hi={b.hi:g}", file=file,
                              key="bisect.lo")
    ratio = 1.0 / (s.sensor.rate_hz * s.run.dt)
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ConfigError(
            f"sensor rate must divide the plant rate {1 / s.run.dt:g} Hz, got {s.sensor.rate_hz:g}",
            file=file,
            key="sensor.rate_hz",
        )
    law = lawfind.law_class_in(s.controller.law, file)
    lawbook.law_params(law, s.controller.params, s.controller.law, file)
    if law.contact and s.environment.kind == "free":
        raise ConfigError(f"{s.controller.law} controls a contact force: it needs a surface "
                          "(environment.kind = wall or msd)", file=file, key="environment.kind")
    n = math.fsum(x * x for x in s.environment.normal)
    if s.environment.kind != "free" and n < 1e-12:
        raise ConfigError("normal must be a non-zero vector", file=file, key="environment.normal")


def link_steps(s: Scenario) -> dict[str, int]:
    """The mean network delay of each link in whole plant steps (rounded up; jitter ignored)."""
    return {name: max(0, math.ceil(imp.delay / s.run.dt - 1e-9))
            for name, imp in s.link.impairments.items()}


def loop_delay_steps(s: Scenario) -> int:
    """The loop's delay in samples as the theory models it: one delay for the whole loop.

    The structural delays (``command_delay``, ``ft_delay``) plus the network's mean
    delays: the command link, and the longer of the two feedback paths (joint state;
    true wrench -> sensor -> CAN). Jitter, loss and reordering are not in the model.
    """
    st = link_steps(s)
    return (s.link.command_delay + s.link.ft_delay + st["command"]
            + max(st["state"], st["truth"] + st["can"]))


def tracker_delay_steps(s: Scenario) -> int:
    """The position loop's delay in samples: command delay plus the state and command links."""
    st = link_steps(s)
    return s.link.command_delay + st["command"] + st["state"]


def arm_scenarios(arm: str) -> Path:
    """The folder of an arm's scenarios: the PUMA's (the paper's) are ``scenarios/``,
    another built-in arm's ``scenarios/ARM/`` (``panda/demo``, ``panda/III-1``)."""
    return SCENARIO_DIR if arm == "puma560" else SCENARIO_DIR / arm


def resolve_path(name: str) -> Path:
    """A scenario file: a path, or a name (``III-1``) in the scenarios folder."""
    p = Path(name)
    if p.suffix == ".toml" and p.exists():
        if p.is_dir():
            raise ConfigError("is a directory, not a scenario file (a .toml)", file=str(p))
        return p
    for cand in (SCENARIO_DIR / f"{name}.toml", SCENARIO_DIR / name):
        if cand.is_file():
            return cand
    names = sorted(q.stem for q in SCENARIO_DIR.glob("*.toml"))
    raise ConfigError(f"no scenario {name!r}; known: {', '.join(names)} (or a path to a .toml)")


def load(name: str, overrides: dict[str, Any] | None = None) -> Scenario:
    """Load, override and validate a scenario by name or path."""
    path = resolve_path(name)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", file=str(path)) from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not UTF-8 text (TOML is UTF-8): {exc}", file=str(path)) from None
    except OSError as exc:
        raise ConfigError(f"cannot read it: {exc.strerror}", file=str(path)) from None
    if not data:
        raise ConfigError(f"the file is empty: a scenario has at least one of the sections "
                          f"{', '.join(SECTIONS)}", file=str(path))
    data = apply_overrides(data, overrides or {}, str(path), "--set")
    return msgspec.structs.replace(from_dict(data, str(path)),
                                   overrides=dict(overrides or {}))


def variant(s: Scenario, name: str) -> Scenario:
    """The scenario with one of its variants applied (and no variants of its own)."""
    if name not in s.variants:
        raise ConfigError(f"no variant {name!r}; known: {', '.join(s.variants) or 'none'}",
                          file=s.source)
    data = apply_overrides(_sections(s), s.variants[name], s.source, f"variants.{name}")
    data = apply_overrides(data, s.overrides, s.source, "--set")  # the command line wins
    return from_dict(data, s.source)


def _sections(s: Scenario) -> dict[str, Any]:
    return {k: msgspec.to_builtins(getattr(s, k)) for k in SECTIONS}


def with_overrides(s: Scenario, overrides: dict[str, Any], origin: str) -> Scenario:
    """The scenario with some ``section.key`` values changed (validated again)."""
    return from_dict(apply_overrides(_sections(s), overrides, s.source, origin), s.source)


def from_json(text: str) -> Scenario:
    """Rebuild a Scenario handed to a child process as JSON."""
    data = json.loads(text)
    source = data.pop("source", "")
    variants = data.pop("variants", {})
    overrides = data.pop("overrides", {})
    scen = from_dict(data, source or None)
    return msgspec.structs.replace(scen, variants=variants, source=source,
                                   overrides=overrides)
