"""The registry of the paper's rows: what each row predicts, measures, judges and draws.

A row of the claims table is one scenario file, ``scenarios/ROW.toml``: its ``[run]``
says the claim, its sections the experiment, and its ``[row]`` table names, from the
catalogue below, how the rig judges it -- the prediction of one variant, the checks of
one run against it, the claim across variants and across bisections, the figure.
``forcerig paper`` runs every scenario whose ``[row]`` says ``paper = true``; adding a
row is adding that one file (and, only for a new kind of claim, its function here).

A scenario with no ``[row]`` kinds (the demo, a sweep's, one of your own) is judged by
its controller's law: the force loop for the Section V force laws, the steady state
of Section III otherwise; a law of the user's own by its own theory (when it gives
one) and by what the run measured (f -> f_des in contact, the arm settling in free
space). A log recorded before rows named their kinds is judged by
the row of the same ``run.id``.
"""

from __future__ import annotations

import functools
import re
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from forcerig.errors import ConfigError
from forcerig.rig.judging import claims, section3, series
from forcerig.rig.judging.results import Check
from forcerig.rig.judging.series import Series
from forcerig.rig.scenario import SCENARIO_DIR, Scenario

Predict = Callable[[Scenario], dict[str, Any]]
Measure = Callable[[Scenario, dict[str, Any], dict[str, Any], Any], list[Check]]
Across = Callable[[Scenario, dict[str, dict[str, Any]]], list[Check]]
Bisections = Callable[[Scenario, dict[str, Any]], list[Check]]
Draw = Callable[[Any, Scenario, dict[str, Any]], Series]

# -- the catalogue: every kind a row may name in its [row] table ----------------------
PREDICT: dict[str, Predict] = {
    "section_iii": section3.predict,  # steady state of the law: (3.5), (3.9b), (3.11)
    "spring": claims.p_spring,  # IV-1: x_des - x_ref = K_des^-1 F
    "damper": claims.p_damper,  # IV-2, IV-3: impulse / D_des
    "guarded": claims.p_guarded,  # IV-4: approach at f_des/D_des, then f_des
    "rcc": claims.p_rcc,  # IV-5: rotation about the centre of compliance
    "compensation": claims.p_compensation,  # IV-6 (4.2): K_p^-1 (F - F_appr)
    "contact_pd": claims.p_contact_pd,  # V-1: (5.4)-(5.5)
    "force_loop": claims.p_force,  # V-2 ... V-6: continuous and sampled-data stability
    "law_theory": claims.p_law_theory,  # a user's law: its own theory, if it gives one
}
MEASURE: dict[str, Measure] = {
    "section_iii": section3.measure,
    "tip_displacement": claims.m_tip_displacement,
    "no_drift": claims.m_no_drift,
    "guarded": claims.m_guarded,
    "rcc": claims.m_rcc,
    "compensation": claims.m_compensation,
    "contact_pd": claims.m_contact_pd,
    "force_loop": claims.m_force_loop,
    "law_measured": claims.m_law_measured,  # a user's law: f -> f_des, or the arm settles
}
ACROSS: dict[str, Across] = {
    "configuration": section3.configuration_across,  # III-2
    "kp_ratio": section3.kp_ratio_across,  # III-3
    "force_ratio": section3.force_ratio_across,  # III-4
    "shrinks": section3.shrinks_across,  # III-5
    "bouncing": claims.bouncing_across,  # V-4
    "force_laws": claims.force_laws_across,  # V-5, the demo
}
BISECTION: dict[str, Bisections] = {
    "order_of_magnitude": claims.order_of_magnitude_across,  # V-3
}
PLOT: dict[str, Draw] = {
    "section_iii": series.section_iii,
    "tip_displacement": series.tip_displacement,
    "contact_force": series.contact_force,
    "force": series.force,
    "tip_error": series.tip_error,
}


#: the kinds that judge a law of the user's own (no row of the paper uses them): its own
#: theory, what it measured, and its plot in contact / in free space
USER_LAW: dict[str, Any] = {"predict": "law_theory", "measure": ["law_measured"],
                            "plot": ["force", "tip_error"]}


@dataclass(frozen=True)
class Row:
    """How one scenario is judged: the kinds of its ``[row]`` table, resolved."""

    id: str
    predict: Predict
    measure: tuple[Measure, ...]
    across: tuple[Across, ...]
    bisection: tuple[Bisections, ...]
    plot: Draw


def _by_law(scen: Scenario) -> dict[str, Any]:
    """The kinds of a scenario that names none: those of its (paper's) law."""
    if scen.controller.law.startswith("force_"):
        return {"predict": "force_loop", "measure": ["force_loop"], "across": ["force_laws"],
                "bisection": [], "plot": "force"}
    return {"predict": "section_iii", "measure": ["section_iii"], "across": [],
            "bisection": [], "plot": "section_iii"}


def _pick(table: dict[str, Any], name: str, scen: Scenario, key: str) -> Any:
    if name not in table:
        raise ConfigError(f"unknown kind {name!r}; allowed: {', '.join(table)}",
                          file=scen.source or None, key=f"row.{key}")
    return table[name]


def kinds(scen: Scenario) -> dict[str, Any]:
    """The kind names that judge ``scen``: its ``[row]`` table, else the same row's, else
    its law's (and its law's predict, measure and plot where the table leaves them out).
    A law of the user's own is judged by its own kinds whatever the table says: the
    catalogue's are claims of the paper's laws."""
    from forcerig.controller.config import PAPER_LAWS
    from forcerig.controller.lawbook import find as lawfind

    if scen.controller.law not in PAPER_LAWS:  # the catalogue's are claims of the paper's
        contact = lawfind.law_class(scen.controller.law).contact
        return {"predict": USER_LAW["predict"], "measure": list(USER_LAW["measure"]),
                "across": [], "bisection": [], "plot": USER_LAW["plot"][0 if contact else 1]}
    r = scen.row
    named = {"predict": r.predict, "measure": list(r.measure), "across": list(r.across),
             "bisection": list(r.bisection), "plot": r.plot}
    if not any(named.values()) and scen.run.id in paper_rows():
        named = paper_rows()[scen.run.id].kinds  # a row's log from before [row] existed
    law = _by_law(scen)
    if not any(named.values()):
        return law
    # a row that names its kinds: what it leaves out of predict, measure and plot is its
    # law's, but an empty across or bisection means no such claim
    return {k: v or (law[k] if k in ("predict", "measure", "plot") else v)
            for k, v in named.items()}


def row_of(scen: Scenario) -> Row:
    """The resolved row of a scenario; an unknown kind is a :class:`ConfigError` naming
    the file, the ``row.`` key and the allowed kinds."""
    k = kinds(scen)
    return Row(
        id=scen.run.id,
        predict=_pick(PREDICT, k["predict"], scen, "predict"),
        measure=tuple(_pick(MEASURE, m, scen, "measure") for m in k["measure"]),
        across=tuple(_pick(ACROSS, a, scen, "across") for a in k["across"]),
        bisection=tuple(_pick(BISECTION, b, scen, "bisection") for b in k["bisection"]),
        plot=_pick(PLOT, k["plot"], scen, "plot"),
    )


def _row_order(row: str) -> tuple[int, int, str]:
    """III-1 < III-2 < ... < IV-1 < ... < V-6: by section, then by number."""
    m = re.fullmatch(r"(I{1,3}|IV|V|VI{0,3})-(\d+)", row)
    roman = {"I": 1, "II": 2, "III": 3, "IV": 4, "V": 5, "VI": 6, "VII": 7, "VIII": 8}
    return (roman[m.group(1)], int(m.group(2)), row) if m else (99, 0, row)


@dataclass(frozen=True)
class PaperRow:
    """A row of the claims table as its file says it."""

    id: str
    path: Path  # its scenario
    claim: str  # run.claim
    kinds: dict[str, Any]  # the [row] table's kinds (empty ones: by law)


@functools.cache
def _scan(folder: Path) -> dict[str, PaperRow]:
    out: dict[str, PaperRow] = {}
    for path in sorted(folder.glob("*.toml")):
        try:
            data = tomllib.loads(path.read_text())
        except (tomllib.TOMLDecodeError, OSError, UnicodeDecodeError):
            continue  # not a row; loading it by name reports what is wrong
        row, run = data.get("row"), data.get("run", {})
        if isinstance(row, dict) and row.get("paper") is True:
            rid = str(run.get("id", path.stem))
            out[rid] = PaperRow(rid, path, str(run.get("claim", "")), {
                k: row.get(k, [] if k in ("measure", "across", "bisection") else "")
                for k in ("predict", "measure", "across", "bisection", "plot")})
    return dict(sorted(out.items(), key=lambda kv: _row_order(kv[0])))


def paper_rows(folder: Path = SCENARIO_DIR) -> dict[str, PaperRow]:
    """The rows of the claims table found in ``folder`` (the scenarios whose ``[row]``
    says ``paper = true``), in the paper's order, by row id."""
    return _scan(folder.resolve())
