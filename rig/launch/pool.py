"""Run many rig commands as child processes, a few at a time, and never leave one behind.

``forcerig paper`` (a row per child) and ``forcerig sweep`` (a grid point per child)
both need this: each child is its own process group, so that a Ctrl-C reaches it and
everything it spawned; on the way out -- normally, on Ctrl-C, or on an error -- every
child still running is stopped (SIGINT, then SIGKILL after a grace period).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import Any

GRACE_S = 15.0
"""How long a child gets to stop after SIGINT before it is killed."""


def run_json(argv: Sequence[str], procs: dict[str, subprocess.Popen[str]], key: str
             ) -> dict[str, Any]:
    """Run one child that prints a JSON object; its result, or an ``error`` entry."""
    t0 = time.monotonic()
    p = subprocess.Popen(list(argv), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    procs[key] = p
    stdout, stderr = p.communicate()
    try:
        res = json.loads(stdout)
        if not isinstance(res, dict):
            raise ValueError("not an object")
    except ValueError:
        res = {"ok": False, "checks": [],
               "error": (stderr.strip().splitlines() or ["no output"])[-1]}
    res["wall_s"] = time.monotonic() - t0
    res["stderr"] = stderr
    res["returncode"] = p.returncode
    return res


def stop_all(procs: dict[str, subprocess.Popen[str]]) -> None:
    """SIGINT every child still running (its group), then SIGKILL what is left."""
    for p in procs.values():
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGINT)  # each child stops its own children
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + GRACE_S
    for p in procs.values():
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()


def run_many(jobs: dict[str, Sequence[str]], workers: int,
             on_done: Callable[[str, dict[str, Any]], None] | None = None
             ) -> dict[str, dict[str, Any]]:
    """Run every job (key -> argv) ``workers`` at a time; results by key.

    ``on_done(key, result)`` is called as each finishes (progress). Whatever happens,
    no child is left running when this returns or raises.
    """
    procs: dict[str, subprocess.Popen[str]] = {}
    results: dict[str, dict[str, Any]] = {}
    pool = ThreadPoolExecutor(max_workers=max(1, workers))
    try:
        futures = {pool.submit(run_json, argv, procs, key): key for key, argv in jobs.items()}
        for fut in as_completed(futures):
            key = futures[fut]
            results[key] = fut.result()
            if on_done is not None:
                on_done(key, results[key])
    except BaseException:
        for fut in futures:
            fut.cancel()
        stop_all(procs)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        stop_all(procs)
    return results
