"""Where the test suite's time goes: a pytest ``--durations=0`` output grouped by file and kind.

    pytest -m "not vcan" --durations=0 -p no:cacheprovider > runs/durations.txt
    .venv/bin/python bench/suite_time.py runs/durations.txt [--top 20] [--markdown]

Each test's time is its setup, call and teardown added (a module fixture's set-up is
charged to the first test that asks for it, as pytest reports it). Its kind is read from
its markers, as ``pyproject.toml`` declares them, in this order:

- ``vcan``: the vcan tier (in the microVM here);
- ``quiet``: judges realtime timing or needs the whole machine (run alone, serially);
- ``inproc``: a lockstep run on the inproc transport;
- ``slow``: the rig's own processes (distributed lockstep, faults, the CLI end to end);
- anything else: a unit test.

The markers come from one ``pytest --collect-only`` of the files named, run here.
"""

from __future__ import annotations

import argparse
import collections
import re
import subprocess
import sys
from pathlib import Path

#: The kinds, in the order a test's markers are read (the first that matches).
KINDS = ("vcan", "quiet", "inproc", "processes")
UNIT = "unit"
LINE = re.compile(r"^\s*([0-9.]+)s\s+(setup|call|teardown)\s+(\S.*?)\s*$")


def parse(text: str) -> dict[str, float]:
    """Each test's seconds (its phases added), from pytest's durations section."""
    out: dict[str, float] = collections.defaultdict(float)
    for line in text.splitlines():
        m = LINE.match(line)
        if m:
            out[m.group(3)] += float(m.group(1))
    return dict(out)


_COLLECT = """
import sys, pytest
class Markers:
    def pytest_collection_finish(self, session):
        for item in session.items:
            print("MARKS", item.nodeid, *sorted({m.name for m in item.iter_markers()}))
sys.exit(pytest.main(["--collect-only", "-q", "-p", "no:cacheprovider", *sys.argv[1:]],
                     plugins=[Markers()]))
"""


#: The marker that makes each kind, in :data:`KINDS`' order.
MARKER = {"vcan": "vcan", "quiet": "quiet", "inproc": "inproc", "processes": "slow"}


def kind_of_marks(marks: set[str]) -> str:
    """A test's kind from its markers' names: the first of :data:`KINDS` whose marker it
    has, else a unit test."""
    return next((k for k in KINDS if MARKER[k] in marks), UNIT)


def kinds(root: Path, files: list[str]) -> dict[str, str]:
    """Each test's kind, by its markers: one collection of the files named."""
    r = subprocess.run([sys.executable, "-c", _COLLECT, *files], cwd=root,
                       capture_output=True, text=True, timeout=600)
    out: dict[str, str] = {}
    for line in r.stdout.splitlines():
        if line.startswith("MARKS "):
            node, *marks = line.split(" ")[1:]
            out[node] = kind_of_marks(set(marks))
    return out


def _mmss(s: float) -> str:
    return f"{int(s // 60)}:{s % 60:04.1f}"


def table(times: dict[str, float], kind_of: dict[str, str], top: int) -> str:
    """The markdown tables: by kind, by file, and the slowest tests."""
    total = sum(times.values())
    by_kind: dict[str, list[float]] = collections.defaultdict(list)
    by_file: dict[str, dict[str, float]] = collections.defaultdict(
        lambda: collections.defaultdict(float))
    for node, s in times.items():
        k = kind_of.get(node, UNIT)
        by_kind[k].append(s)
        by_file[node.split("::")[0]][k] += s
    order = [*KINDS, UNIT]
    lines = [f"Total {_mmss(total)} over {len(times)} tests (serial seconds).", "",
             "| kind | tests | time | share |", "|---|---:|---:|---:|"]
    for k in order:
        if by_kind.get(k):
            s = sum(by_kind[k])
            lines.append(f"| {k} | {len(by_kind[k])} | {_mmss(s)} | {s / total:.0%} |")
    lines += ["", "| file | time | " + " | ".join(order) + " |",
              "|---|---:|" + "---:|" * len(order)]
    for f, per in sorted(by_file.items(), key=lambda kv: -sum(kv[1].values())):
        s = sum(per.values())
        if s < 0.02 * total and len(lines) > 40:
            continue
        cells = " | ".join(f"{per[k]:.0f}" if per.get(k) else "" for k in order)
        lines.append(f"| {f} | {s:.0f} s | {cells} |")
    lines += ["", f"| the {top} slowest | kind | s |", "|---|---|---:|"]
    for node, s in sorted(times.items(), key=lambda kv: -kv[1])[:top]:
        lines.append(f"| `{node}` | {kind_of.get(node, UNIT)} | {s:.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", type=Path, help="a pytest output with --durations=0")
    ap.add_argument("--top", type=int, default=20, help="how many slowest tests to list")
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1],
                    help="the repository whose tests are collected for their markers")
    args = ap.parse_args(argv)
    try:
        times = parse(args.log.read_text())
    except OSError as exc:
        print(f"suite_time: {args.log}: {exc.strerror}", file=sys.stderr)
        return 2
    if not times:
        print(f"suite_time: {args.log}: no durations section (run pytest with "
              "--durations=0)", file=sys.stderr)
        return 2
    files = sorted({node.split("::")[0] for node in times})
    print(table(times, kinds(args.root, files), args.top))
    return 0


if __name__ == "__main__":
    sys.exit(main())
