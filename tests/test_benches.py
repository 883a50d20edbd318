"""Every benchmark of bench/ runs to its end at its smallest size and prints its figures.

The benches are no tests of this machine: nothing here asserts a timing, a ratio or a
share (they are the machine's). What is asserted is that each one runs as its docstring
says, on the packages as they are now, exits as it should and prints the lines its
figures are read from (the numbers themselves, by pattern). Each runs as a user runs it:
``python bench/NAME.py ...`` from the repository, a process of its own, at its smallest
size (a second's window, one run, a few hundred steps); a bench that needs what this
machine lacks runs the part that can run here and is skipped, naming what is missing.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "bench"
TIMEOUT = 150.0  # s: a guard against a hang; each bench here takes well under 60 s
NUM = r"-?\d+(?:\.\d+)?"  # a figure as the benches print it


def bench(name: str, *args: str, ok: tuple[int, ...] = (0,), env: dict[str, str] | None = None,
          timeout: float = TIMEOUT) -> str:
    """Run ``bench/NAME ARGS`` from the repository; its stdout and stderr, once it exited
    with a code in ``ok``."""
    cmd = (["bash", str(BENCH / name)] if name.endswith(".sh")
           else [sys.executable, str(BENCH / name)])
    p = subprocess.run([*cmd, *args], cwd=ROOT, capture_output=True, text=True,
                       timeout=timeout, env=None if env is None else {**os.environ, **env})
    said = p.stdout + p.stderr
    assert p.returncode in ok, f"bench/{name} {' '.join(args)} exited {p.returncode}:\n" \
                               f"{said[-4000:]}"
    return said


def figures(said: str, *patterns: str) -> list[re.Match[str]]:
    """The first match of each pattern (a line's figures; ``re.M``), each one required."""
    got = []
    for pat in patterns:
        m = re.search(pat, said, re.M)
        assert m is not None, f"no line like {pat!r} in:\n{said[-4000:]}"
        got.append(m)
    return got


def _short_log(tmp: Path) -> Path:
    """A small lockstep log of III-1 (half a second)."""
    log = tmp / "iii1.mcap"
    p = subprocess.run([sys.executable, "-m", "forcerig.rig.cli", "run", "III-1", "--set",
                        "run.duration=0.5", "--out", str(log), "--no-progress"], cwd=ROOT,
                       capture_output=True, text=True, timeout=TIMEOUT)
    assert log.is_file(), f"no log (exit {p.returncode}):\n{(p.stdout + p.stderr)[-3000:]}"
    return log


def _package_links(pp: Path) -> Path:
    """A PYTHONPATH folder whose ``forcerig`` is made of links into this checkout, as
    bench/analyse.py's docstring makes one of another commit."""
    pkg = pp / "forcerig"
    pkg.mkdir(parents=True)
    for f in (ROOT / "forcerig").glob("*.py"):
        (pkg / f.name).symlink_to(f)
    for d in ("plant", "controller", "sensor", "bus", "rig", "scenarios"):
        (pkg / d).symlink_to(ROOT / d)
    return pp


def test_analyse_times_a_log_against_a_baseline(tmp_path: Path, no_leftovers: None) -> None:
    log = _short_log(tmp_path)
    base = _package_links(tmp_path / "pp")
    said = bench("analyse.py", str(log), "--repeat", "1", "--base", str(base))
    figures(said, rf"^iii1\.mcap\s+{NUM}\s+{NUM}\s+{NUM}\s+{NUM}\s+{NUM}\s+{NUM}\s+yes$",
            r"^every output identical to the baseline's$")


def test_cluster_prices_the_dask_engine(no_leftovers: None) -> None:
    said = bench("cluster.py", "--repeat", "1", "--jobs", "2", "--grid", "2x1",
                 "--duration", "0.2")
    figures(said, rf"sweep-direct 2x1 \(lockstep, 0\.2 s runs\): local pool {NUM} s, "
                  rf"embedded dask {NUM} s",
            rf"2 no-op jobs: local pool {NUM} s, embedded dask {NUM} s")


@pytest.mark.quiet
def test_demo_repeat_tallies_one_short_demo(tmp_path: Path, no_leftovers: None) -> None:
    # exit 1 when the demo did not give the three verdicts with its timing met: that is
    # this machine's figure, not the bench's failure; its tally is what is held here
    said = bench("demo_repeat.py", "1", "--out", str(tmp_path), "--set", "run.duration=1",
                 ok=(0, 1))
    figures(said, r"^\[1/1 loopback\] (reproduced|timing \(\w\)+|disagrees)\s",
            r"^loopback: [01] of 1 demos gave the three verdicts \(idle machine; \d+ s in "
            r"all\); timing not met [01] \(by reason: [^)]+\), disagreed [01], failed 0$",
            rf"^late steps a run: median \d+, max \d+ \(the old envelope allowed 3 in 3001\); "
            rf"host steal {NUM}% of CPU time over the demos$")


def test_encoding_prices_each_way_to_say_the_encoding(no_leftovers: None) -> None:
    said = bench("encoding.py", "--puts", "1000", "--rounds", "1")
    cols = rf"(\s+{NUM} \(\s*[+-]{NUM}\)){{3}}"
    figures(said, rf"^none{cols}\s+zenoh/bytes$",
            rf"^publisher: application/json{cols}\s+application/json$",
            rf"^publisher: application/json;forcerig\.JointState{cols}\s+"
            r"application/json;forcerig\.JointState$",
            rf"^each put: application/json{cols}\s+application/json$")


def _paced(said: str, name: str) -> None:
    roles = {"realtime": ("router", "recorder", "sensor", "controller", "plant"),
             "loop": ("router", "controller", "plant")}[name]
    figures(said, *(rf"^{name}\s+{role}\s+{NUM} cores\s+{NUM} us/step$" for role in roles),
            rf"^{name}\s+total\s+{NUM} cores\s+{NUM} us/step\s+steps \d+\s+overruns \d+$",
            rf"^{name}\s+loop delay \{{.*\}}.*at one {NUM} %\s+p99 \d+\s+max \d+")


@pytest.mark.quiet
def test_floor_measures_the_transport_alone(no_leftovers: None) -> None:
    said = bench("floor.py", "--seconds", "1", "--warmup", "0.3", "--lockstep-steps", "200",
                 "--pings", "100")
    _paced(said, "realtime")
    _paced(said, "loop")
    figures(said, r"^realtime recorded \d+ messages$",
            rf"^lockstep \d+ steps/s\s+{NUM} cores \(router {NUM}\s+recorder {NUM}\s+sensor "
            rf"{NUM}\s+controller {NUM}\s+plant {NUM}\)$",
            rf"^pingpong p50 {NUM} us\s+p99 {NUM} us\s+max {NUM} us")
    out = json.loads(said.strip().splitlines()[-1])
    assert {"realtime", "loop", "lockstep", "pingpong"} <= set(out) and "work" not in out


@pytest.mark.quiet
def test_floor_with_the_rigs_work(no_leftovers: None) -> None:
    said = bench("floor.py", "--only", "realtime", "--seconds", "1", "--warmup", "0.3",
                 "--work")
    _paced(said, "realtime")
    (rec,) = figures(said, r"^realtime recorded (\d+) messages, (\d+) B \(log batches and CAN\)$")
    out = json.loads(said.strip().splitlines()[-1])
    assert out["work"] is True and out["realtime"]["work"] is True and set(out) == {
        "mode", "dt", "rt_priority", "work", "realtime"}
    assert int(rec[1]) > 0 and int(rec[2]) > 0


def test_foxglove_prices_the_view(no_leftovers: None) -> None:
    said = bench("foxglove.py", "--runs", "1", "--seconds", "1", "--warmup", "0.5")
    figures(said, *(rf"^round 0 {case}\s*: {NUM} cores \(plant {NUM}, sensor {NUM}, "
                    rf"controller {NUM}, bus {NUM}, recorder {NUM}\); at 1 sample {NUM}%"
                    for case in ("off", "log", "live")),
            r"client got \d+ messages, [\d.]+ MB on \d+ channels",
            *(rf"^\s+{case}\s+{NUM}\s+{NUM}\s+{NUM}\s+{NUM}%$" for case in ("off", "log", "live")))


def test_lockstep_hash_finds_a_lockstep_run_the_same(tmp_path: Path,
                                                     no_leftovers: None) -> None:
    prints = []
    for name in ("a", "b"):
        out = tmp_path / f"{name}.json"
        said = bench("lockstep_hash.py", "--out", str(out), "--set", "run.duration=0.3",
                     "III-1")
        figures(said, r"^III-1: 1 run\(s\), verdict: ", rf"^fingerprints: {re.escape(str(out))}$")
        prints.append(out)
    said = bench("lockstep_hash.py", "--compare", *map(str, prints))
    figures(said, r"^III-1\.mcap: every topic the same \(\d+ topics\)$",
            r"^1 run\(s\) the same bit for bit, 0 not$")


def _load_netem_tier() -> object:
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_netem_tier", BENCH / "netem_tier.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_netem_tier_runs_or_names_what_it_lacks(tmp_path: Path, no_leftovers: None) -> None:
    why = _load_netem_tier().check_possible()  # type: ignore[attr-defined]
    if why:  # what runs here: the bench's own check of the machine, and its refusal
        said = bench("netem_tier.py", "--count", "20", "--out", str(tmp_path), ok=(3,))
        figures(said, rf"^netem tier: cannot run here: {re.escape(why)}$")
        pytest.skip(f"bench/netem_tier.py needs root, network namespaces and netem: {why}")
    said = bench("netem_tier.py", "--count", "20", "--rate", "50", "--out", str(tmp_path))
    figures(said, rf"^baseline \(nothing on the link\): median round trip {NUM} ms",
            *(rf"^\s+{kind}\s+\d+/20\s" for kind in ("netem", "model")),
            r"^\[netem tier\] 7 conditions in \d+ s")


def _py_spy_missing() -> str:
    """'' where bench/profile.sh can sample a process with py-spy here, else what is missing."""
    if not (ROOT / ".venv" / "bin" / "py-spy").is_file():
        return "no .venv/bin/py-spy (the test extra)"
    try:
        scope = Path("/proc/sys/kernel/yama/ptrace_scope").read_text().strip()
    except OSError:
        scope = "0"
    if os.geteuid() != 0 and scope != "0":
        return f"py-spy needs ptrace: root, or kernel.yama.ptrace_scope = 0 (it is {scope})"
    return ""


@pytest.mark.parametrize("node", ["plant", "bus"])
def test_profile_sh_profiles_a_node(node: str, tmp_path: Path, no_leftovers: None) -> None:
    if shutil.which("bash") is None:
        pytest.skip("bench/profile.sh needs bash")
    if node == "bus" and (why := _py_spy_missing()):
        pytest.skip(f"bench/profile.sh bus samples with py-spy: {why}")
    # py-spy samples SECONDS - 4 s from 2 s after the start: 8 leaves the run 2 s more
    # than the sample (CI once sampled after a 5 s run had ended)
    seconds = "2" if node == "plant" else "8"
    # the bus is sampled mid-run: a run that cannot stop early (the demo's tracker, in free
    # space; CI once starved the demo's force loop into its limits at 2.2 s of 8)
    steady = [] if node == "plant" else ["scenarios/demo.toml", "--set",
                                         "controller.law=task_pd", "--set",
                                         "environment.kind=free"]
    said = bench("profile.sh", node, seconds, *steady, env={"PROFILE_OUT": str(tmp_path)})
    if node == "plant":
        figures(said, rf"profile-plant\.prof: {NUM} s of the loop thread's CPU",
                r"\d+ function calls .*in [\d.]+ seconds", r"plant/node\.py:\d+\(step\)")
    else:
        figures(said, r"^py-spy raw folded stacks of bus \(pid \d+\): ")
        assert "busproc" in (tmp_path / "profile-bus.txt").read_text()


@pytest.mark.quiet
def test_realtime_holds_the_rig_against_its_floor(tmp_path: Path, no_leftovers: None) -> None:
    js = tmp_path / "rt.json"
    said = bench("realtime.py", "--runs", "1", "--seconds", "1", "--warmup", "0.5", "--json",
                 str(js))
    figures(said, rf"^run 0: rig {NUM} cores \(plant {NUM}, sensor {NUM}, controller {NUM}, "
                  rf"bus {NUM}, recorder {NUM}\) = \d+ us CPU per step; floor {NUM} -> {NUM}x; "
                  rf"at 1 sample {NUM}% \(bare loop {NUM}%\)",
            *(rf"^\s+{k}\s+{NUM}\s+\d+\s+\d+\s+\d+\s+{NUM}$"
              for k in ("plant", "sensor", "controller", "bus", "recorder")),
            rf"^\s+all\s+{NUM}\s+\d+\s+{NUM}\s+-> rig / floor {NUM}x",
            r"^\s+loop round trip p50 (\d+|nan) us = ")
    (row,) = json.loads(js.read_text())
    assert set(row) == {"floor", "loop_floor", "ping_pong", "rig"} and row["rig"]["steps"] > 0


def test_realtime_lockstep_steps_per_second(no_leftovers: None) -> None:
    said = bench("realtime.py", "--lockstep", "--runs", "1", "--steps", "300")
    figures(said, rf"^run 0: rig \d+ steps/s, floor \d+ steps/s -> {NUM}x",
            rf"^median of 1: rig / floor {NUM}x$")


def test_inproc_against_the_nodes_own_work(no_leftovers: None) -> None:
    said = bench("inproc.py", "--rounds", "1", "--steps", "300")
    figures(said, rf"^round 1: inproc +\d+ steps/s \( *\d+ us a step\); the nodes' own work "
            rf"+\d+ us a step \(\d+ steps/s\): {NUM}x$",
            rf"^median of 1: inproc \d+ steps/s, the nodes' own work \d+ steps/s, ratio "
            rf"{NUM}x")


def test_run_memory_of_a_short_run(tmp_path: Path, no_leftovers: None) -> None:
    log = tmp_path / "rm.mcap"
    said = bench("run_memory.py", "III-1", "--minutes", "0.01", "--clock", "lockstep",
                 "--out", str(log))
    figures(said, r"^exit \d+; wall \d+ s: recorded by \d+ s", rf"^log .*rm\.mcap: {NUM} MB$",
            r"^RSS peaks \(sampled each second\): recording (\d+ MB|-)",
            r"^peak RSS of the command: \d+ MB$")
    assert log.is_file() and (tmp_path / "rm.out").is_file()


def test_soak_of_a_few_seconds_and_its_log_again(tmp_path: Path, no_leftovers: None) -> None:
    log = tmp_path / "soak.mcap"
    said = bench("soak.py", "--minutes", "0.05", "--every", "1", "--warmup", "1", "--out",
                 str(log), "--json", str(tmp_path / "soak.json"))
    figures(said, r"^soak: 0\.05 min realtime, exit \d+",
            *(rf"^\s+RSS {k}\s+{NUM} ->\s+{NUM} MB \(\+?{NUM}%\) over \d+ s$"
              for k in ("bus", "controller", "plant", "recorder", "sensor")),
            r"^\s+lost per channel \(against the senders' counts\): .*CAN frames missing from "
            r"the log: \d+ of \d+",
            rf"^\s+recorder lag on CAN: p50 {NUM} ms, p99 {NUM} ms, max {NUM} ms$")
    assert "rss_growth" in json.loads((tmp_path / "soak.json").read_text())
    again = bench("soak.py", "--log", str(log))
    figures(again, r"^\s+lost per channel \(against the senders' counts\): ",
            rf"^\s+recorder lag on CAN: p50 {NUM} ms")


def test_steps_times_each_node_alone(no_leftovers: None) -> None:
    said = bench("steps.py", "--steps", "50")
    figures(said, r"^hot: \d+ steps$", r"^after a 1 ms sleep: \d+ steps$",
            *(rf"^{node}\s+{NUM}\s+{NUM}\s+{NUM}\s+{NUM}$"
              for node in ("plant", "sensor", "controller")),
            rf"^all\s+{NUM}\s+{NUM}$")


@pytest.mark.quiet
def test_schedtrace_says_who_had_the_cpus_while_the_plant_waited(
        tmp_path: Path, no_leftovers: None) -> None:
    """As root it traces a short realtime run and reports the plant's waits; tracefs is
    left as it was (tracing off). Elsewhere it names what it lacks and exits 2."""
    if os.geteuid() != 0:
        said = bench("schedtrace.py", "--", "run", "III-1", ok=(2,))
        figures(said, r"^bench/schedtrace.py: cannot trace here: needs root")
        pytest.skip("bench/schedtrace.py needs root")
    said = bench("schedtrace.py", "--json", "--min-wait-us", "0", "--top", "2", "--out",
                 str(tmp_path / "run.mcap"), "--", "run", "III-1", "--clock", "realtime",
                 "--set", "run.duration=1", "--no-progress", ok=(0, 2))
    if "cannot trace here" in said:
        pytest.skip(said.strip().splitlines()[-1])
    rep = json.loads([ln for ln in said.splitlines() if ln.startswith('{"')][-1])
    assert rep["exit_code"] in (0, 1), said[-3000:]  # the traced run's verdict: 1 s of III-1
    (run,) = rep["runs"]
    assert run["waits"] > 500 and run["p50_us"] <= run["p99_us"] <= run["max_us"]
    assert len(run["longest"]) == 2 and all(w["ran"] for w in run["longest"])
    for d in (Path("/sys/kernel/tracing"), Path("/sys/kernel/debug/tracing")):
        if (d / "tracing_on").exists():
            assert (d / "tracing_on").read_text().strip() == "0"
            assert (d / "events/sched/sched_switch/enable").read_text().strip() == "0"


def test_replay_prices_each_model(no_leftovers: None) -> None:
    said = bench("replay.py", "--steps", "300", "--repeat", "1")
    for name in ("1-D force loop", "whole arm in contact", "position tracker"):
        figures(said, rf"^{name} .*replay median {NUM} ms, max {NUM} ms over 300 steps "
                      rf"\(1 replays; model built in \d+ ms\); \|z\| {NUM} (converged|unstable)$")


@pytest.mark.quiet
def test_egress_prices_a_held_state_link(no_leftovers: None) -> None:
    said = bench("egress.py", "--pairs", "1", "--seconds", "0.6")
    figures(said, rf"^pair 1: loop delay without \{{.*\}}, with 2ms \{{.*\}}; {NUM}% of "
                  rf"commands 2 samples later; held states sent late by p50 {NUM} / p99 "
                  rf"{NUM} / max {NUM} us",
            rf"^median over 1 pairs: {NUM}% of commands 2ms = 2 samples later \(target "
            rf">= 99%\); held states sent late by p99 {NUM} us \(target <= 50\); rig "
            rf"{NUM} -> {NUM} cores$")


def test_suite_time_groups_a_durations_section_by_file_and_kind(tmp_path: Path) -> None:
    # a made-up durations section: two tests of a unit file, a quiet one (its phases added)
    log = tmp_path / "durations.txt"
    log.write_text("============ slowest durations ============\n"
                   "3.00s call     tests/test_run_timing.py::test_a_busy_core_never_gives_a_"
                   "wrong_verdict\n"
                   "1.00s setup    tests/test_run_timing.py::test_a_busy_core_never_gives_a_"
                   "wrong_verdict\n"
                   "0.50s call     tests/test_clock.py::test_x\n"
                   "0.50s call     tests/test_clock.py::test_y\n")
    said = bench("suite_time.py", str(log), "--top", "2")
    figures(said, r"^Total 0:05\.0 over 3 tests \(serial seconds\)\.$",
            r"^\| quiet \| 1 \| 0:04\.0 \| 80% \|$", r"^\| unit \| 2 \| 0:01\.0 \| 20% \|$",
            r"^\| tests/test_run_timing\.py \| 4 s \|", r"^\| `tests/test_run_timing\.py::"
            r"test_a_busy_core_never_gives_a_wrong_verdict` \| quiet \| 4\.0 \|$")
    empty = tmp_path / "none.txt"
    empty.write_text("no durations here\n")
    said = bench("suite_time.py", str(empty), ok=(2,))
    assert "none.txt: no durations section (run pytest with --durations=0)" in said


def test_node_start_prices_the_fork_server(no_leftovers: None) -> None:
    said = bench("node_start.py", "--repeat", "1", "--", "run", "III-1", "--set",
                 "run.duration=0.1", "--no-progress")
    figures(said, rf"^fork server: wall {NUM} s, CPU {NUM} s, first nodes ready {NUM} s$",
            rf"^fresh interpreters: wall {NUM} s, CPU {NUM} s, first nodes ready {NUM} s$",
            rf"^fork server / fresh: wall {NUM}, CPU {NUM}, first ready {NUM}; saved {NUM} s "
            rf"wall and {NUM} s CPU a command$")
