"""The Dask engine of sweep and paper (rig/launch/cluster.py): the same results as the local
pool, a worker's death retried once then reported, a cancelled task's rig stopped, a
Ctrl-C leaving nothing behind, remote schedulers refused unless asked for."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from forcerig.errors import ConfigError
from forcerig.rig.launch import cluster

pytestmark = pytest.mark.slow  # a Dask scheduler and its workers: processes of their own

# the tiny grid: 3 lockstep points, short runs, one axis (a map of two draws the theories'
# boundaries from ~3400 predictions, which takes longer than the runs here)
GRID = ["sweep", "sweep-direct", "--vary", "controller.k_f=0.5,0.9,1.5", "--link",
        "command.delay=2ms", "--set", "run.duration=1.0", "--no-progress"]

# A job that kills the worker running it (its parent) on its first attempt: the marker
# file (argv[1]) tells the second attempt, which prints its result. "always" kills every
# attempt.
KILL_WORKER = (
    "import json, os, signal, sys, time\n"
    "marker = sys.argv[1]\n"
    "if marker == 'always' or not os.path.exists(marker):\n"
    "    if marker != 'always':\n"
    "        open(marker, 'w').write(str(os.getppid()))\n"
    "    os.kill(os.getppid(), signal.SIGKILL)\n"
    "    time.sleep(60)\n"
    "print(json.dumps({'ok': True, 'worker': os.getppid()}))\n"
)

# A job that writes its PID and sleeps (a long rig), to be cancelled while it runs.
SLEEPER = ("import os, sys, time\n"
           "open(sys.argv[1], 'w').write(str(os.getpid()))\n"
           "time.sleep(120)\n")


@pytest.fixture(scope="module", autouse=True)
def _resource_tracker() -> None:
    """Start multiprocessing's resource tracker before any test's ``no_leftovers``
    snapshot: the embedded cluster's spawned workers start it once, and by design it
    lives as long as this process; it is no test's leftover."""
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()


def _forcerig(args: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "forcerig.rig.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def _alive(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie is not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _csv_rows(path: Path, outdir: Path) -> list[list[str]]:
    """The CSV's rows, the log column's folder (the one thing that differs) replaced."""
    rows = list(csv.reader(path.open()))
    head = rows[0]
    assert "log" in head and not any("wall" in h for h in head)  # nothing timed in it
    i = head.index("log")
    for row in rows[1:]:
        assert row[i].startswith(str(outdir) + "/"), row[i]
        row[i] = row[i][len(str(outdir)):]
    return rows


def test_a_dask_sweep_gives_the_local_pools_results_and_writes_its_map(
        tmp_path: Path, no_leftovers: None) -> None:
    local, dask = tmp_path / "local", tmp_path / "dask"
    r1 = _forcerig([*GRID, "--out", str(local)], tmp_path)
    assert r1.returncode == 0, r1.stdout + r1.stderr
    r2 = _forcerig([*GRID, "--out", str(dask), "--cluster", "dask", "--workers", "2"], tmp_path)
    assert r2.returncode == 0, r2.stdout + r2.stderr
    # the same table and scores (the first line has the wall time, the last two the paths)
    assert r2.stdout.splitlines()[1:-2] == r1.stdout.splitlines()[1:-2]
    assert "3 runs in" in r2.stdout.splitlines()[0]
    # the same deterministic lockstep points, run by the other engine: the same CSV
    assert _csv_rows(dask / "sweep.csv", dask) == _csv_rows(local / "sweep.csv", local)
    assert len(_csv_rows(dask / "sweep.csv", dask)) == 1 + 3
    pts = {e: json.loads((d / "sweep.json").read_text())["points"] for e, d in
           (("local", local), ("dask", dask))}

    def measured(p: dict) -> dict:
        return {k: v for k, v in p["measured"].items() if k not in ("wall_s", "log")}

    assert [measured(p) for p in pts["dask"]] == [measured(p) for p in pts["local"]]
    assert all(p["measured"]["ok"] for p in pts["dask"])
    assert (dask / "map.png").stat().st_size > 10_000
    for p in pts["dask"]:
        assert Path(p["measured"]["log"]).stat().st_size > 0  # each log written by its worker
    # the points' configurations went under the out folder (for real workers), then away
    assert not [f for f in dask.iterdir() if f.name.startswith(".forcerig-sweep-")]


# a cube of 2 x 2 x 2 short points: integral force feedback (5.22) on a soft and on a stiff
# surface, where the sampled-data boundary moves with the stiffness and the delay
CUBE = ["sweep", "sweep-integral", "--vary", "controller.k_f=4,12", "--vary",
        "link.command.delay=0,4ms", "--vary", "environment.k_e=1e4,3e5", "--set",
        "run.duration=0.8", "--cluster", "dask", "--no-progress"]


def test_a_cube_on_dask_is_drawn_in_slices_and_started_again_runs_only_what_it_lacks(
        tmp_path: Path, no_leftovers: None) -> None:
    import pyarrow.parquet as pq

    out = tmp_path / "cube"
    r1 = _forcerig([*CUBE, "--out", str(out)], tmp_path)
    assert r1.returncode == 0, r1.stdout + r1.stderr
    assert "8 runs in" in r1.stdout.splitlines()[0] and "kept" not in r1.stdout
    for k_e in ("10000", "300000"):  # a score per slice, and the map's slices
        assert f"at environment.k_e = {k_e}: right at" in r1.stdout
    assert "next to it" in r1.stdout
    rows = list(csv.DictReader((out / "sweep.csv").open()))
    assert len(rows) == 8 and {r["environment.k_e"] for r in rows} == {"10000.0", "300000.0"}
    table = pq.read_table(out / "sweep.parquet").to_pylist()  # the CSV's rows, typed
    assert [str(t["environment.k_e"]) for t in table] == [r["environment.k_e"] for r in rows]
    assert [t["stable"] for t in table] == [r["stable"] == "True" for r in rows]
    assert [t["log"] for t in table] == [r["log"] for r in rows]
    assert all(Path(t["log"]).is_file() for t in table)
    assert (out / "map.png").stat().st_size > 10_000
    kept = sorted(f.name for f in (out / "points").iterdir())
    assert kept == [f"{i}_{j}_{k}.json" for i in "01" for j in "01" for k in "01"]

    # as if the first start had been killed before two points were measured: one lost
    # its result, the other's log is gone too; a third was kept for another scenario
    (out / "points" / "1_1_1.json").unlink()
    (out / "points" / "0_1_0.json").unlink()
    (out / "sweep-integral.0_1_0.mcap").unlink()
    other = json.loads((out / "points" / "0_0_1.json").read_text())
    (out / "points" / "0_0_1.json").write_text(json.dumps({**other, "config": "another"}))
    stamps = {f.name: f.stat().st_mtime_ns for f in out.glob("*.mcap")}
    r2 = _forcerig([*CUBE, "--out", str(out)], tmp_path)
    assert r2.returncode == 0, r2.stdout + r2.stderr
    assert "(5 of them kept from an earlier start)" in r2.stdout.splitlines()[0]
    assert "5 of 8 points kept from an earlier start" in r2.stdout
    again = {f.name: f.stat().st_mtime_ns for f in out.glob("*.mcap")}
    rerun = sorted(n for n in again if again[n] != stamps.get(n))
    assert rerun == [f"sweep-integral.{n}.mcap" for n in ("0_0_1", "0_1_0", "1_1_1")]
    # the same lockstep points: the same table, the same scores
    assert list(csv.DictReader((out / "sweep.csv").open())) == rows
    assert r2.stdout.splitlines()[1:-3] == r1.stdout.splitlines()[1:-2]


def test_a_dask_paper_row_gives_the_local_pools_verdict(
        tmp_path: Path, no_leftovers: None) -> None:
    runs = {}
    for engine in ("local", "dask"):
        out = tmp_path / engine
        runs[engine] = _forcerig(["paper", "--only", "III-1", "--out", str(out), "--no-progress",
                                  "--cluster", engine], tmp_path)
        assert runs[engine].returncode in (0, 1), runs[engine].stdout + runs[engine].stderr
        assert (out / "III-1.mcap").stat().st_size > 0 and "## III-1" in (
            out / "report.md").read_text()
    # the table (predicted, measured, verdict) is the same; the last line has the time
    assert runs["dask"].stdout.splitlines()[:-1] == runs["local"].stdout.splitlines()[:-1]


def test_a_job_whose_worker_dies_is_retried_once_then_reported_failed(
        tmp_path: Path, no_leftovers: None) -> None:
    marker = tmp_path / "first-attempt"
    jobs = {"fine": [sys.executable, "-c", "import json; print(json.dumps({'ok': True}))"],
            "dies-once": [sys.executable, "-c", KILL_WORKER, str(marker)],
            "dies-always": [sys.executable, "-c", KILL_WORKER, "always"]}
    seen: list[str] = []
    res = cluster.run_many_dask(jobs, lambda k, r: seen.append(k), workers=2)
    assert sorted(seen) == sorted(jobs) == sorted(res)  # each reported once, none missing
    assert res["fine"]["ok"] and res["fine"]["returncode"] == 0
    # the first attempt killed its worker (its PID in the marker); the retry, on a live
    # worker, succeeded
    assert res["dies-once"]["ok"], res["dies-once"]
    assert res["dies-once"]["worker"] != int(marker.read_text())
    assert not _alive(int(marker.read_text()))
    bad = res["dies-always"]
    assert bad["ok"] is False and bad["checks"] == [] and bad["returncode"] is None
    assert bad["error"].startswith("worker died twice running it (")
    assert {"wall_s", "stderr"} <= set(bad)  # the shape of run_json's failed results


def test_a_cancelled_task_stops_its_child_and_its_worker_lives_on(
        tmp_path: Path, no_leftovers: None) -> None:
    from distributed import Client

    pidfile = tmp_path / "child.pid"
    with cluster._embedded(1) as lc, Client(lc) as client:
        worker_pid = next(iter(lc.workers.values())).pid
        fut = client.submit(cluster.run_task, [sys.executable, "-c", SLEEPER, str(pidfile)],
                            sys.executable, key="forcerig-test-cancel", pure=False)
        deadline = time.monotonic() + 60
        while not pidfile.exists() or not pidfile.read_text():
            assert time.monotonic() < deadline, "the task's child never started"
            time.sleep(0.1)
        child = int(pidfile.read_text())
        assert _alive(child)
        fut.cancel()
        deadline = time.monotonic() + cluster.POLL_S + 30
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(child), "the cancelled task's child still runs"
        assert _alive(worker_pid)  # stopped by the task itself, not by a dying worker
        # and the worker takes the next task
        again = client.submit(cluster.run_task, [sys.executable, "-c", "print('{}')"],
                              sys.executable, key="forcerig-test-after", pure=False)
        assert again.result(timeout=60)["returncode"] == 0


@pytest.fixture
def external_cluster(tmp_path: Path) -> Iterator[str]:
    """A ``dask scheduler`` and one ``dask worker`` on loopback, started as a user would
    start a real cluster; its address; both stopped by PID afterwards."""
    bindir = Path(sys.executable).parent
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([str(bindir / "dask"), "scheduler", "--host", "127.0.0.1",
                               "--port", "0", "--no-dashboard", "--scheduler-file",
                               str(sched_file)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, cwd=tmp_path)]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists() or not sched_file.read_text():
            assert time.monotonic() < deadline, "the scheduler did not start"
            time.sleep(0.2)
        time.sleep(0.2)  # the file is written whole, but not necessarily at once
        address = json.loads(sched_file.read_text())["address"]
        procs.append(subprocess.Popen([str(bindir / "dask"), "worker", address, "--host",
                                       "127.0.0.1", "--nthreads", "1", "--nworkers", "1",
                                       "--no-dashboard"], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, cwd=tmp_path))
        yield address
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


def test_jobs_run_on_a_running_cluster_named_by_its_scheduler(
        tmp_path: Path, no_leftovers: None, external_cluster: str) -> None:
    jobs = {f"j{i}": [sys.executable, "-c",
                      f"import json, os; print(json.dumps({{'ok': True, 'n': {i}, "
                      "'worker': os.getppid()}))"] for i in range(3)}
    res = cluster.run_many_dask(jobs, scheduler=external_cluster, workers=99)
    assert sorted(res) == sorted(jobs)
    assert [res[k]["n"] for k in sorted(res)] == [0, 1, 2]
    assert all(r["ok"] and r["worker"] != os.getpid() for r in res.values())
    # and a sweep, from the command line, on that cluster
    r = _forcerig(["sweep", "sweep-direct", "--vary", "controller.k_f=0.5,1.5", "--set",
                   "run.duration=1.0", "--no-progress", "--out", "rel", "--cluster", "dask",
                   "--scheduler", external_cluster], tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    rows = list(csv.DictReader((tmp_path / "rel" / "sweep.csv").open()))
    assert [row["measured"] for row in rows] == ["converged", "diverging"]
    for row in rows:  # the workers were given the out folder as an absolute path
        assert row["log"].startswith(str(tmp_path / "rel") + "/") and Path(row["log"]).exists()


def test_ctrl_c_of_a_dask_sweep_leaves_nothing_running(
        tmp_path: Path, no_leftovers: None, family: Callable[[int | None], dict[int, str]]
        ) -> None:
    # started in a session of its own: the Ctrl-C goes to its whole group, as a terminal's
    # on the rig (--transport zenoh): a worker's child with a rig of its own below it
    p = subprocess.Popen([sys.executable, "-m", "forcerig.rig.cli", *GRID[:-3], "--set",
                          "run.duration=30", "--out", str(tmp_path / "sw"), "--cluster", "dask",
                          "--no-progress", "--transport", "zenoh"], cwd=tmp_path,
                         stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not any("forcerig.bus.busproc" in c for c in family(p.pid).values()):
            assert p.poll() is None and time.monotonic() < deadline, "no rig started"
            time.sleep(0.2)
        running = family(p.pid)
        assert sum("forcerig.rig.experiments.sweep point" in c for c in running.values()) >= 1
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=120)
        assert p.returncode == 130, err
        assert "forcerig: interrupted" in err
        assert "Traceback" not in err  # the workers did not die of it: they were closed
        deadline = time.monotonic() + 10  # the last may still be on its way out
        while (left := {pid: c for pid, c in running.items() if _alive(pid)}) and \
                time.monotonic() < deadline:
            time.sleep(0.1)
        assert not left, left
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_a_remote_scheduler_is_refused_unless_asked_for(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as e:
        cluster.check_scheduler("tcp://192.0.2.7:8786")
    assert "option.scheduler tcp://192.0.2.7:8786" in str(e.value)  # the CLI: --scheduler
    assert "option.allow_remote_scheduler" in str(e.value)
    assert "tcp://127.0.0.1:PORT" in str(e.value)
    assert cluster.check_scheduler("tcp://192.0.2.7:8786", allow_remote=True)
    assert cluster.check_scheduler("tcp://127.0.0.1:8786")
    assert cluster.check_scheduler("tcp://localhost:8786")
    for bad in ("192.0.2.7:8786", "tcp://192.0.2.7", "tls://127.0.0.1:8786",
                "tcp://127.0.0.1:99999"):
        with pytest.raises(ConfigError, match="allowed: tcp://HOST:PORT"):
            cluster.check_scheduler(bad)
    # refused before anything is connected to or started
    with pytest.raises(ConfigError, match=r"option\.scheduler"):
        cluster.run_many_dask({"x": ["true"]}, scheduler="tcp://192.0.2.7:8786")
    # on the command line, before any run
    for extra, words in (
            (["--cluster", "dask", "--scheduler", "tcp://192.0.2.7:8786"],
             ["--scheduler tcp://192.0.2.7:8786", "--allow-remote-scheduler"]),
            (["--scheduler", "tcp://127.0.0.1:8786"], ["--scheduler", "--cluster dask"]),
            (["--cluster", "dask", "--scheduler", "127.0.0.1:8786"],
             ["--scheduler", "tcp://HOST:PORT"])):
        for cmd in ([*GRID, "--out", str(tmp_path / "sw")],
                    ["paper", "--only", "III-1", "--out", str(tmp_path / "paper")]):
            r = _forcerig([*cmd, *extra], tmp_path, timeout=120)
            assert r.returncode == 2, r.stdout + r.stderr
            for w in words:
                assert w in r.stderr, (cmd, r.stderr)
    assert not (tmp_path / "sw").exists() and not (tmp_path / "paper").exists()
