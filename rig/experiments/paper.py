"""``forcerig paper``: every row of the claims table, run, judged, reported.

The rows are the scenarios whose ``[row]`` table says ``paper = true`` (``rig/judging/rows.py``
finds them), in the paper's order. Each row is a ``forcerig run ROW --json`` child
process (its own process group, so a Ctrl-C stops it and everything it spawned
cleanly), two at a time on the machine's two cores. The table ``row | claim |
predicted | measured | verdict`` goes to the terminal, the full checks and one plot
per row to a Markdown report.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from tqdm import tqdm

from forcerig.rig.judging.rows import paper_rows
from forcerig.rig.judging.timing import NOT_MET
from forcerig.rig.launch.cluster import check_engine, run_jobs
from forcerig.rig.scenario import SCENARIO_DIR


def simulated_s(path: Path) -> float:
    """How much a row simulates, s: its duration times its runs (each variant, and each
    bisection's probes): what its ``forcerig run`` costs, near enough to order rows by."""
    from forcerig.rig import scenario as scen_mod

    scen = scen_mod.load(str(path))
    variants = max(1, len(scen.variants))
    probes = 0 if not scen.bisect.key else scen.bisect.runs * (
        1 if scen.bisect.variant or not scen.variants else variants)
    return scen.run.duration * (variants + probes)


def _key_check(res: dict[str, Any]) -> dict[str, Any] | None:
    """The check that states the row's claim: its own, else the first run's first."""
    row = res.get("row_checks") or []
    checks = res.get("checks") or []
    return row[-1] if row else (checks[0] if checks else None)


def run_paper(rows: list[str], outdir: Path, workers: int = 2, progress: bool = True,
              cluster: str = "local", scheduler: str = "", allow_remote: bool = False,
              transport: str | None = None, folder: Path = SCENARIO_DIR
              ) -> list[dict[str, Any]]:
    """Run the rows (``workers`` at a time); always stops every child on the way out.

    ``transport``: what carries every run of a row, its bisections' probes included
    (``forcerig run --transport``); None: the rows on the rig, the probes inproc.

    ``cluster``, ``scheduler``: the engine (:func:`rig.cluster.run_jobs`), a child
    process per row on this machine or a task per row on a Dask cluster.
    """
    check_engine(cluster)
    if scheduler:
        outdir = outdir.absolute()  # a relative path means another folder on another host
    outdir.mkdir(parents=True, exist_ok=True)
    known = paper_rows(folder)  # an arm's rows: its folder of scenarios
    # the longest rows first (their bisections), so that no worker is left with one at the
    # end while the other idles: V-6 alone was a third of the command's time, last
    order = sorted(rows, key=lambda r: -simulated_s(known[r].path))
    jobs = {r: [sys.executable, "-m", "forcerig.rig.cli", "run", str(known[r].path), "--json",
                "--no-progress", "--out", str(outdir / f"{r}.mcap"),
                *(("--transport", transport) if transport else ())] for r in order}
    bar = tqdm(total=len(rows), unit="row", disable=not progress, desc="paper")

    def done(row: str, res: dict[str, Any]) -> None:
        res.setdefault("id", row)
        bar.set_postfix_str(f"{row}: {_verdict(res)}")
        bar.update(1)

    try:
        results = run_jobs(jobs, done, cluster=cluster, workers=workers,
                           scheduler=scheduler, allow_remote=allow_remote)
    finally:
        bar.close()
    return [results[r] for r in rows if r in results]


def _claim(row: str, folder: Path = SCENARIO_DIR) -> str:
    known = paper_rows(folder)
    return known[row].claim if row in known else ""


def listing(folder: Path = SCENARIO_DIR) -> str:
    """The rows and the kinds that judge each (``forcerig paper --list``), then the
    catalogue of kinds a ``[row]`` table may name."""
    from forcerig.rig.judging import rows as reg

    lines = [f"{'row':6s} {'scenario':18s} {'predict':13s} {'measure':28s} {'across':14s} "
             f"{'bisection':19s} plot"]
    for r in paper_rows(folder).values():
        k = r.kinds
        lines.append(f"{r.id:6s} {r.path.name:18s} {k['predict']:13s} "
                     f"{','.join(k['measure']):28s} {','.join(k['across']) or '-':14s} "
                     f"{','.join(k['bisection']) or '-':19s} {k['plot']}")
    lines.append("")
    lines.append("kinds a scenario's [row] table may name (rig/judging/rows.py):")
    for key, table_ in (("predict", reg.PREDICT), ("measure", reg.MEASURE),
                        ("across", reg.ACROSS), ("bisection", reg.BISECTION),
                        ("plot", reg.PLOT)):
        lines.append(f"  {key:10s} {', '.join(table_)}")
    return "\n".join(lines)


def table(results: list[dict[str, Any]], folder: Path = SCENARIO_DIR) -> str:
    """The terminal table."""
    lines = [f"{'row':6s} | {'claim':48s} | {'predicted':26s} | {'measured':26s} | verdict"]
    lines.append("-" * len(lines[0]))
    for r in results:
        c = _key_check(r)
        pred = "" if c is None else str(c["predicted"])
        meas = r.get("error", "") if c is None else str(c["measured"])
        verdict = _verdict(r)
        lines.append(f"{r['id']:6s} | {_claim(r['id'], folder)[:48]:48s} | {pred[:26]:26s} | "
                     f"{meas[:26]:26s} | {verdict}")
    return "\n".join(lines)


def _verdict(r: dict[str, Any]) -> str:
    """A row's word in the table: a row whose runs yielded no check is not judged, and
    fails (``judged`` is absent from the results of an older rig: then by its checks)."""
    if r.get("timing"):
        return NOT_MET
    if not r.get("judged", bool(r.get("checks"))) and not r.get("error"):
        return "NOT JUDGED"
    return "agrees" if r.get("ok") else "DISAGREES"


def _verdict_md(r: dict[str, Any]) -> str:
    if r.get("timing"):
        return f"**{NOT_MET}** (" + "; ".join(f"{k}: {v}" for k, v in r["timing"].items()) + ")"
    word = _verdict(r)
    return word if word == "agrees" else f"**{word}**"


def markdown(results: list[dict[str, Any]], outdir: Path, folder: Path = SCENARIO_DIR) -> str:
    """The report: a section per row with every check and the row's plot."""
    n_ok = sum(1 for r in results if r.get("ok"))
    md = ["# forcerig: Wen & Murphy (1991), row by row", "",
          f"{n_ok} of {len(results)} rows agree with the paper (lockstep runs of the rig).", "",
          "| row | claim | verdict |", "|---|---|---|"]
    md += [f"| {r['id']} | {_claim(r['id'], folder)} | {_verdict_md(r)} |" for r in results]
    for r in results:
        md += ["", f"## {r['id']}: {_claim(r['id'], folder)}", ""]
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
