"""The registry of the paper's rows (rig/judging/rows.py): found from the scenario files, one
file per row, every kind resolved or refused by name."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from forcerig.errors import ConfigError
from forcerig.rig import scenario as sm
from forcerig.rig.judging import claims, rows, section3, series

PAPER = ["III-1", "III-2", "III-3", "III-4", "III-5", "IV-1", "IV-2", "IV-3", "IV-4", "IV-5",
         "IV-6", "V-1", "V-2", "V-3", "V-4", "V-5", "V-6"]


def test_the_paper_rows_are_the_scenarios_that_say_so_in_the_papers_order() -> None:
    found = rows.paper_rows()
    assert list(found) == PAPER  # the claims table, III-1 ... V-6; not the demo or sweeps
    for rid, r in found.items():
        assert r.path.stem == rid and r.claim
        scen = sm.load(str(r.path))
        row = rows.row_of(scen)  # every named kind exists
        assert row.predict is rows.PREDICT[r.kinds["predict"]]
        assert row.measure == tuple(rows.MEASURE[m] for m in r.kinds["measure"])


def test_every_kind_of_the_catalogue_judges_some_row_or_a_users_law() -> None:
    used: dict[str, set[str]] = {"predict": set(), "measure": set(), "across": set(),
                                 "bisection": set(), "plot": set()}
    for r in rows.paper_rows().values():
        for k, v in r.kinds.items():
            used[k] |= {v} if isinstance(v, str) else set(v)
    for k, v in rows.USER_LAW.items():  # or a law of the user's own
        used[k] |= {v} if isinstance(v, str) else set(v)
    assert used["predict"] == set(rows.PREDICT)
    assert used["measure"] == set(rows.MEASURE)
    assert used["across"] == set(rows.ACROSS)
    assert used["bisection"] == set(rows.BISECTION)
    assert used["plot"] == set(rows.PLOT)


NEW_ROW = """
[run]
id = "III-6"
title = "Joint PD, a softer push"
claim = "settles at theta_ss of (3.5), whatever the push"
duration = 1.0

[row]
paper = true
predict = "section_iii"
measure = ["section_iii"]
plot = "section_iii"

[controller]
law = "joint_pd"
q_d = [0.0, 0.6, 2.6, 0.0, 0.6, 0.0]

[disturbance]
kind = "step"
force = [5.0, 0.0, 0.0]
"""


def test_adding_a_row_is_adding_one_file(tmp_path: Path) -> None:
    folder = tmp_path / "scenarios"
    shutil.copytree(sm.SCENARIO_DIR, folder)
    (folder / "III-6.toml").write_text(NEW_ROW)
    found = rows.paper_rows(folder)
    assert list(found) == [*PAPER[:5], "III-6", *PAPER[5:]]  # in its place in the table
    scen = sm.load(str(folder / "III-6.toml"))
    row = rows.row_of(scen)
    assert (row.predict, row.measure, row.across, row.plot) == (
        section3.predict, (section3.measure,), (), series.section_iii)


def test_a_row_has_only_the_claims_across_variants_it_names() -> None:
    v6 = rows.row_of(sm.load("V-6"))  # integral feedback, three variants, no across claim
    assert v6.across == () and v6.measure == (claims.m_force_loop,)
    assert rows.row_of(sm.load("V-5")).across == (claims.force_laws_across,)


def test_an_unknown_kind_is_refused_naming_file_key_and_the_kinds(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text(NEW_ROW.replace('measure = ["section_iii"]', 'measure = ["theta_ss"]'))
    scen = sm.load(str(path))
    with pytest.raises(ConfigError) as e:
        rows.row_of(scen)
    msg = str(e.value)
    assert str(path) in msg and "row.measure" in msg and "'theta_ss'" in msg
    assert "tip_displacement" in msg and "force_loop" in msg  # the allowed kinds


def test_a_scenario_naming_no_kinds_is_judged_by_its_law() -> None:
    demo = rows.row_of(sm.load("demo"))  # direct and integral force feedback
    assert demo.predict is claims.p_force and demo.measure == (claims.m_force_loop,)
    assert demo.across == (claims.force_laws_across,) and demo.plot is series.force
    mine = sm.with_overrides(sm.load("III-1"), {"run.id": "mine"}, "test")
    mine = sm.from_dict({**{k: v for k, v in mine.to_dict().items()
                            if k not in ("row", "variants", "source", "overrides")}})
    r = rows.row_of(mine)
    assert r.predict is section3.predict and r.across == () and r.plot is series.section_iii


def test_a_log_from_before_rows_named_kinds_is_judged_by_its_row() -> None:
    data = sm.load("III-3").to_dict()
    old = {k: v for k, v in data.items() if k not in ("row", "variants", "source", "overrides")}
    r = rows.row_of(sm.from_dict(old))  # metadata of a log recorded before [row] existed
    assert r.across == (section3.kp_ratio_across,)


def test_forcerig_paper_lists_its_rows_and_kinds() -> None:
    out = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "paper", "--list"],
                         capture_output=True, text=True, timeout=120, check=True).stdout
    lines = out.splitlines()
    assert [ln.split()[0] for ln in lines[1:18]] == PAPER
    assert "order_of_magnitude" in next(ln for ln in lines if ln.startswith("V-3"))
    assert any(ln.strip().startswith("across") and "kp_ratio" in ln for ln in lines)
