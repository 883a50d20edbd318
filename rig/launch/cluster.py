"""Run many rig commands as tasks on a Dask distributed cluster, and never leave one behind.

The second engine of ``forcerig sweep`` and ``forcerig paper`` (``--cluster dask``), with
:func:`rig.pool.run_many`'s contract: each job (key -> argv) is one task on one worker,
which runs the argv as a child process (:func:`rig.pool.run_json`: its own process group,
a JSON object on its stdout) and returns the result dict. Dask does the rest, better than
a pool of our own would: scheduling over any number of hosts, detecting a worker that
died, rescheduling its task, retrying a task that raised, futures for the progress bar.

The child is a whole lockstep rig; it writes its log itself, at the path in its argv. On
the embedded cluster (the default) that is this machine. With a real ``--scheduler``
the workers run the children on their own hosts, so the out folder must be a path every
worker can reach (a shared filesystem), and forcerig must be installed on them too.

Nothing is left behind, however the call ends (normally, Ctrl-C, an error):

- a child is started with a parent-death signal (``prctl(PR_SET_PDEATHSIG, SIGTERM)``),
  so a worker that dies, or is killed when the cluster closes, takes its rig with it (the
  rig's orchestrator then stops its nodes, which die with it in turn);
- a task cancelled while its child runs (Ctrl-C: the client cancels what is left)
  notices within :data:`POLL_S` and stops the child's process group (SIGINT, SIGKILL
  after :data:`rig.pool.GRACE_S`), also on a worker that stays up (a real cluster);
- the embedded cluster (scheduler, worker processes) is closed on the way out, and every
  process it started that is still alive then is waited for and, past the grace, killed.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from forcerig.errors import ConfigError, RigError
from forcerig.rig.launch.pool import GRACE_S, run_json, run_many, stop_all

ALLOWED_FAILURES = 1
"""Worker deaths a task may cause before it is reported failed: one retry, then failed
(``distributed.scheduler.allowed-failures`` of the embedded cluster)."""

POLL_S = 0.5
"""How often a running task checks whether it was cancelled."""

CONNECT_TIMEOUT_S = 30.0
"""How long to try to reach a ``--scheduler`` before giving up."""

DEFAULT_SCHEDULER_PORT = 8786

_ADDRESS = re.compile(r"tcp://(\[[0-9A-Fa-f:.]+\]|[^\s:/\[\]]+):(\d{1,5})")

# Run by the worker in place of the job's argv: arm the parent-death signal, then become
# the job (exec keeps the PID, the process group and the pipes run_json reads). argv[1]
# is the worker's PID: if the worker died before prctl, the parent is already someone
# else, and the job must not start at all.
_DIE_WITH_WORKER = (
    "import ctypes, os, signal, sys\n"
    "ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)\n"  # PR_SET_PDEATHSIG
    "if os.getppid() != int(sys.argv[1]):\n"
    "    sys.exit(128 + signal.SIGTERM)\n"
    "os.execvp(sys.argv[2], sys.argv[2:])\n"
)


def check_scheduler(address: str, *, allow_remote: bool = False, flag: str = "option.scheduler"
                    ) -> str:
    """Validate a Dask scheduler address ``tcp://HOST:PORT``; remote hosts need ``allow_remote``.

    As for the rig's Zenoh endpoints (:func:`bus.wire.session.check_endpoint`), the traffic
    stays on this machine unless someone asks otherwise on purpose: a scheduler on another
    host is refused without ``--allow-remote-scheduler``; the refusal names the option
    (``flag``), the value and the form allowed.
    """
    m = _ADDRESS.fullmatch(address.strip())
    if not m or not 0 < int(m[2]) <= 65535:
        raise ConfigError(f"{flag} {address!r}: not a Dask scheduler address; allowed: "
                          f"tcp://HOST:PORT, e.g. tcp://127.0.0.1:{DEFAULT_SCHEDULER_PORT}")
    from forcerig.bus.wire.session import is_loopback  # here: a worker needs no Zenoh

    host = m[1].strip("[]")
    if not allow_remote and not is_loopback(host):
        raise ConfigError(f"{flag} {address}: not on loopback (allowed: tcp://127.0.0.1:PORT "
                          "or tcp://localhost:PORT); pass option.allow_remote_scheduler to use a "
                          "scheduler on another host")
    return address.strip()


# -- on a worker ----------------------------------------------------------------------
def dask_setup(worker: Any) -> None:
    """The embedded cluster's worker preload: a process group of its own.

    So a Ctrl-C at the terminal reaches the command alone (as with pool.py's children),
    which then cancels the tasks and closes the cluster in order; otherwise every worker
    would die of it at once, each printing its traceback.
    """
    os.setpgid(0, 0)


def _cancelled(worker: Any, key: str) -> bool:
    """Whether the scheduler no longer wants ``key`` from this worker (Ctrl-C, close)."""
    ts = worker.state.tasks.get(key)
    return ts is None or ts.state == "cancelled"


def run_task(argv: Sequence[str], client_python: str) -> dict[str, Any]:
    """The task: run ``argv`` as a child on this worker (:func:`rig.pool.run_json`).

    The child dies with this worker process (parent-death signal). If the task is
    cancelled while the child runs, its process group is stopped, and the task raises
    ``CancelledError`` (nobody waits for its result). An argv that starts with the
    client's Python runs with this worker's (same forcerig, maybe another path).
    """
    from concurrent.futures import CancelledError

    from distributed import get_worker

    worker = get_worker()
    key = str(worker.get_current_task())
    job = list(argv)
    if job and job[0] == client_python:
        job[0] = sys.executable
    wrapped = [sys.executable, "-c", _DIE_WITH_WORKER, str(os.getpid()), *job]
    procs: dict[str, Any] = {}
    box: dict[str, Any] = {}

    def child() -> None:
        try:
            box["result"] = run_json(wrapped, procs, key)
        except BaseException as exc:  # re-raised in the task's thread: Dask retries it
            box["error"] = exc

    t = threading.Thread(target=child, name=f"forcerig-{key}", daemon=True)
    t.start()
    while t.is_alive():
        t.join(POLL_S)
        if t.is_alive() and _cancelled(worker, key):
            while t.is_alive():  # until the child is registered and stopped
                stop_all(procs)
                t.join(0.1)
            raise CancelledError(f"{key}: cancelled; its child was stopped")
    if "error" in box:
        raise box["error"]
    return box["result"]


# -- on the client --------------------------------------------------------------------
def _times(n: int) -> str:
    return {1: "once", 2: "twice"}.get(n, f"{n} times")


def _failed(error: str, t0: float) -> dict[str, Any]:
    """A job that returned no result, in the shape of :func:`rig.pool.run_json`'s errors."""
    return {"ok": False, "checks": [], "error": error, "wall_s": time.monotonic() - t0,
            "stderr": "", "returncode": None}


def _outcome(fut: Any, t0: float) -> dict[str, Any]:
    """A finished future's result dict; a worker death or an exception as a failed one."""
    from distributed import KilledWorker

    try:
        res = fut.result()
    except KilledWorker as exc:
        return _failed(f"worker died {_times(exc.allowed_failures + 1)} running it ({exc})",
                       t0)
    except Exception as exc:
        return _failed(f"{type(exc).__name__}: {exc}", t0)
    if not isinstance(res, dict):
        return _failed(f"the task returned {type(res).__name__}, not a result", t0)
    return res


def _trees(pids: Sequence[int | None]) -> dict[int, Any]:
    """These processes and their live descendants, PID -> psutil.Process (its create time
    kept: a PID reused later is not mistaken for one of them)."""
    import psutil

    out: dict[int, Any] = {}
    for pid in pids:
        if not pid:
            continue
        with contextlib.suppress(psutil.Error):
            root = psutil.Process(pid)
            for p in [root, *root.children(recursive=True)]:
                with contextlib.suppress(psutil.Error):
                    if p.status() != psutil.STATUS_ZOMBIE:
                        out[p.pid] = p
    return out


def _running(p: Any) -> bool:
    """Whether a process still runs (a zombie does not: it is only not yet reaped, maybe
    by nobody, e.g. an orphan of a subreaper that does not wait for it)."""
    import psutil

    try:
        return bool(p.is_running()) and p.status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        return False


def _reap(procs: dict[int, Any]) -> None:
    """Wait for these processes to end (up to the grace period), then SIGKILL the rest."""
    import psutil

    deadline = time.monotonic() + GRACE_S
    left = [p for p in procs.values() if _running(p)]
    while left and time.monotonic() < deadline:
        time.sleep(0.05)
        left = [p for p in left if _running(p)]
    for p in left:
        with contextlib.suppress(psutil.Error):
            p.kill()


@contextlib.contextmanager
def _embedded(workers: int) -> Iterator[Any]:
    """A ``LocalCluster`` on this machine (loopback only, no dashboard), closed on the way
    out with every worker process and every child of theirs.

    Its worker processes are spawned (multiprocessing): a script that calls this must
    guard its main code with ``if __name__ == "__main__":`` (the console script does).
    """
    import dask
    from distributed import LocalCluster

    cluster = None
    try:
        with dask.config.set({
                "distributed.scheduler.allowed-failures": ALLOWED_FAILURES,
                # one task at a time on a one-thread worker: a worker that dies takes
                # only the task it ran with it (the default, 1.1, queues a second)
                "distributed.scheduler.worker-saturation": 1.0}):
            cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1,
                                   processes=True, host="127.0.0.1", protocol="tcp://",
                                   dashboard_address=None, worker_dashboard_address=None,
                                   # no dashboard; its HTTP routes (health, metrics) on
                                   # loopback, any free port (8787 may be someone else's)
                                   scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                                   # the children hold the memory, not the worker
                                   memory_limit=0, silence_logs=logging.CRITICAL,
                                   preload=[__name__])  # dask_setup
        yield cluster
    finally:
        if cluster is not None:
            # taken before the close, while the workers' children are still theirs
            left = _trees([w.pid for w in cluster.workers.values()])
            try:
                cluster.close()
            finally:
                _reap(left)


def run_many_dask(jobs: dict[str, Sequence[str]],
                  on_done: Callable[[str, dict[str, Any]], None] | None = None, *,
                  scheduler: str = "", workers: int = 2, retries: int = 1,
                  allow_remote: bool = False) -> dict[str, dict[str, Any]]:
    """Run every job (key -> argv) as a task on a Dask cluster; results by key.

    ``scheduler == ""``: an embedded ``distributed.LocalCluster`` on this machine,
    ``workers`` worker processes of one thread each, on 127.0.0.1 only, no dashboard.
    ``scheduler = "tcp://HOST:PORT"``: that cluster's scheduler (loopback unless
    ``allow_remote``); the out folder in the argvs must then be one its workers reach
    (a shared filesystem), and forcerig be installed on them.

    A job whose worker dies is run again once (the embedded cluster's
    ``allowed-failures``; a real scheduler applies its own, default 3), then reported as
    ``{"ok": False, "error": "worker died twice running it (...)", ...}``; a task that
    raises is retried ``retries`` times, then reported likewise. Every job has a result:
    none goes missing. ``on_done(key, result)`` is called as each finishes (progress).
    Whatever happens, no child, task or embedded worker is left running when this
    returns or raises.
    """
    from distributed import Client, as_completed

    if scheduler:
        check_scheduler(scheduler, allow_remote=allow_remote)
    if not jobs:
        return {}
    results: dict[str, dict[str, Any]] = {}
    with contextlib.ExitStack() as stack:
        if scheduler:
            try:
                client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
            except (OSError, TimeoutError) as exc:
                raise RigError(f"option.scheduler {scheduler}: no Dask scheduler answered "
                               f"({type(exc).__name__}: {exc})") from None
        else:
            client = Client(stack.enter_context(_embedded(workers)))
        stack.callback(client.close)
        token = uuid.uuid4().hex[:8]  # keys unique on a scheduler shared with others
        t0 = time.monotonic()
        futures = {client.submit(run_task, list(argv), sys.executable,
                                 key=f"forcerig-{token}-{name}", retries=max(0, retries),
                                 pure=False): name
                   for name, argv in jobs.items()}
        try:
            for fut in as_completed(futures):
                name = futures[fut]
                results[name] = _outcome(fut, t0)
                if on_done is not None:
                    on_done(name, results[name])
        except BaseException:
            # the tasks still running stop their children (run_task); on the embedded
            # cluster the close that follows ends the workers, too
            with contextlib.suppress(Exception):
                client.cancel([f for f in futures if not f.done()], force=True)
            raise
    return results


ENGINES = ("local", "dask")
"""Where ``forcerig sweep`` and ``forcerig paper`` run their jobs (``--cluster``)."""


def check_engine(cluster: str) -> None:
    """Refuse a ``--cluster`` that is not one of :data:`ENGINES`, before anything starts."""
    if cluster not in ENGINES:
        raise ConfigError(f"{cluster!r}: allowed: {', '.join(ENGINES)}", key="option.cluster")


def run_jobs(jobs: dict[str, Sequence[str]],
             on_done: Callable[[str, dict[str, Any]], None] | None = None, *,
             cluster: str = "local", workers: int = 2, scheduler: str = "",
             allow_remote: bool = False) -> dict[str, dict[str, Any]]:
    """Every job (key -> argv) on the engine ``cluster`` names; results by key.

    ``"local"``: a child process per job on this machine, ``workers`` at a time
    (:func:`rig.pool.run_many`); ``"dask"``: a task per job on a Dask cluster
    (:func:`run_many_dask`), embedded here with ``workers`` workers unless ``scheduler``
    names one.
    """
    check_engine(cluster)
    if cluster == "dask":
        return run_many_dask(jobs, on_done, scheduler=scheduler, workers=workers,
                             allow_remote=allow_remote)
    return run_many(jobs, workers, on_done)
