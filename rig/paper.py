"""``forcerig paper``: every row of the claims table, run, judged, reported.

Each row is a ``forcerig run ROW --json`` child process (its own process group, so a
Ctrl-C stops it and everything it spawned cleanly), two at a time on the machine's
two cores. The table ``row | claim | predicted | measured | verdict`` goes to the
terminal, the full checks and one plot per row to a Markdown report.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from tqdm import tqdm

from forcerig.rig.pool import run_many
from forcerig.rig.scenario import SCENARIO_DIR

ROWS = ["III-1", "III-2", "III-3", "III-4", "III-5", "IV-1", "IV-2", "IV-3", "IV-4", "IV-5",
        "IV-6", "V-1", "V-2", "V-3", "V-4", "V-5", "V-6"]


def _key_check(res: dict[str, Any]) -> dict[str, Any] | None:
    """The check that states the row's claim: its own, else the first run's first."""
    row = res.get("row_checks") or []
    checks = res.get("checks") or []
    return row[-1] if row else (checks[0] if checks else None)


def run_paper(rows: list[str], outdir: Path, workers: int = 2, progress: bool = True
              ) -> list[dict[str, Any]]:
    """Run the rows (``workers`` at a time); always stops every child on the way out."""
    outdir.mkdir(parents=True, exist_ok=True)
    jobs = {r: [sys.executable, "-m", "forcerig.rig.cli", "run", r, "--json", "--no-progress",
                "--out", str(outdir / f"{r}.mcap")] for r in rows}
    bar = tqdm(total=len(rows), unit="row", disable=not progress, desc="paper")

    def done(row: str, res: dict[str, Any]) -> None:
        res.setdefault("id", row)
        bar.set_postfix_str(f"{row}: {'agrees' if res.get('ok') else 'DISAGREES'}")
        bar.update(1)

    try:
        results = run_many(jobs, workers, done)
    finally:
        bar.close()
    return [results[r] for r in rows if r in results]


def _claim(row: str) -> str:
    import tomllib

    with (SCENARIO_DIR / f"{row}.toml").open("rb") as f:
        return str(tomllib.load(f).get("run", {}).get("claim", ""))


def table(results: list[dict[str, Any]]) -> str:
    """The terminal table."""
    lines = [f"{'row':6s} | {'claim':48s} | {'predicted':26s} | {'measured':26s} | verdict"]
    lines.append("-" * len(lines[0]))
    for r in results:
        c = _key_check(r)
        pred = "" if c is None else str(c["predicted"])
        meas = r.get("error", "") if c is None else str(c["measured"])
        verdict = "agrees" if r.get("ok") else "DISAGREES"
        lines.append(f"{r['id']:6s} | {_claim(r['id'])[:48]:48s} | {pred[:26]:26s} | "
                     f"{meas[:26]:26s} | {verdict}")
    return "\n".join(lines)


def markdown(results: list[dict[str, Any]], outdir: Path) -> str:
    """The report: a section per row with every check and the row's plot."""
    n_ok = sum(1 for r in results if r.get("ok"))
    md = ["# forcerig: Wen & Murphy (1991), row by row", "",
          f"{n_ok} of {len(results)} rows agree with the paper (lockstep runs of the rig).", "",
          "| row | claim | verdict |", "|---|---|---|"]
    md += [f"| {r['id']} | {_claim(r['id'])} | {'agrees' if r.get('ok') else '**DISAGREES**'} |"
           for r in results]
    for r in results:
        md += ["", f"## {r['id']}: {_claim(r['id'])}", ""]
        if r.get("error"):
            md.append(f"Run failed: `{r['error']}`")
        md += ["| check | predicted | measured | error | tol | verdict |",
               "|---|---|---|---|---|---|"]
        for c in r.get("checks", []):
            md.append(f"| {c['quantity']} | {c['predicted']} | {c['measured']} | "
                      f"{c['error']:.3g} | {c['tol']:g} {c['unit']} | {c['verdict']} |")
        plot = outdir / f"{r['id']}.png"
        if plot.exists():
            md += ["", f"![{r['id']}]({plot.name})"]
        for name, b in (r.get("bisections") or {}).items():
            probes = ", ".join(f"{v:.4g}: {cls}" for v, cls in b["probes"])
            md += ["", f"Bisection ({name}, {b['key']}): {probes}"]
    return "\n".join(md) + "\n"
