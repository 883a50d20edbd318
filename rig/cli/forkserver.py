"""The fork server: one warmed process that forks the rig's nodes, so that each run does not
pay the imports of numpy, DART, Pinocchio and Zenoh again for each of its three nodes.

``python -m forcerig.rig.cli.forkserver`` is started by the orchestrator's process
(``rig.launch.forks``, which speaks to it), once for as long as that process lives. It
imports what a node imports, then, before any thread of its own or any Zenoh session
exists, waits for requests, one JSON line each on its stdin::

    {"argv": ["node", "plant", ...], "env": {...}, "cwd": "/where", "log": "/x/plant.log",
     "title": "python -m forcerig.rig.cli node plant ..."}

For each it forks twice: the first child forks the node and exits at once, so that the
node is handed to the nearest subreaper up the tree -- the orchestrator's process,
which ``rig.launch.forks`` made one. The node is then the orchestrator's child, as a
``subprocess.Popen`` node is: the orchestrator waits for it, signals it and reads its exit
code as before, and its parent-death signal (``bus.runtime.node.die_with_parent``) is set once the
orchestrator is its parent. Before it answers ``{"pid": N}`` on stdout the node has
its own process group, as ``Popen(process_group=0)`` gives, and its command line reads as the
spawned command's would (setproctitle), so that ps, top and the benches see ``node
plant``.

The node then runs ``forcerig node ...`` (``rig.cli.main``) as the spawned process would:
stdin /dev/null, stdout and stderr into its log, the environment it was given, its exit
code, or the signal that ended it, as the interpreter's own exit would give them.

The server ends at EOF on its stdin: when the process that started it closes it, or ends,
however it ends (the kernel closes its end of the pipe). No parent-death signal: that
follows the thread that started the server, and an orchestrator may run in a thread that
ends before the process does (the vcan tier's runs do).
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import sys
import threading
import traceback
from typing import Any

PR_SET_NAME = 15
#: How long a node waits to be handed to the orchestrator after the middle child exits, s.
REPARENT_WAIT = 5.0


def warm() -> None:
    """Import what the nodes import (their processes, the command line that starts them)."""
    import forcerig.controller.node
    import forcerig.plant.node
    import forcerig.rig.cli
    import forcerig.sensor.node  # noqa: F401


def _exit_as_interpreter(code: int | None, interrupted: bool) -> None:
    """End the node as the interpreter ends: non-daemon threads joined, atexit run, stdio
    flushed; an uncaught KeyboardInterrupt ends it by SIGINT."""
    try:
        threading._shutdown()  # type: ignore[attr-defined]  # what finalisation does first
    except Exception:
        pass
    import atexit

    atexit._run_exitfuncs()
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except (OSError, ValueError):
            pass
    if interrupted:
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGINT)
    os._exit(code or 0)


def _node(req: dict[str, Any], told: int, middle: int) -> None:
    """In the node (the grandchild of the server, the child of ``middle``): become what
    ``Popen`` would have started, then run."""
    code: int | None = 1
    interrupted = False
    try:
        os.setpgid(0, 0)
        import time

        deadline = time.monotonic() + REPARENT_WAIT
        while os.getppid() == middle and time.monotonic() < deadline:
            time.sleep(0.0002)  # the middle child exits at once
        import setproctitle

        with open("/proc/self/comm", "rb") as f:
            comm = f.read().strip()  # the interpreter's, as a node exec'd fresh has it
        setproctitle.setproctitle(req["title"])
        # setproctitle renames the thread too; the benches find a node's threads by the
        # interpreter's name (``python``), which each thread it starts inherits
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_NAME, ctypes.c_char_p(comm), 0, 0, 0)
        os.write(told, f"{os.getpid()}\n".encode())
        os.close(told)
        devnull = os.open(os.devnull, os.O_RDONLY)
        log = os.open(req["log"], os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        os.dup2(devnull, 0)
        os.dup2(log, 1)
        os.dup2(log, 2)
        os.close(devnull)
        os.close(log)
        os.environ.clear()
        os.environ.update(req["env"])
        os.chdir(req["cwd"])
        import forcerig.rig.cli
        from forcerig.rig.cli import main

        # what sys.argv[0] is under ``python -m forcerig.rig.cli``
        sys.argv = [os.path.join(os.path.dirname(forcerig.rig.cli.__file__), "__main__.py"),
                    *req["argv"]]
        code = main(req["argv"])
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if not isinstance(exc.code, int | None):
            print(exc.code, file=sys.stderr)
    except KeyboardInterrupt:
        interrupted = True
        traceback.print_exc()
    except BaseException:
        traceback.print_exc()
        code = 1
    _exit_as_interpreter(code, interrupted)


def _fork_node(req: dict[str, Any]) -> dict[str, Any]:
    """Fork the node of one request; what to answer."""
    r, w = os.pipe()
    middle = os.fork()
    if middle == 0:  # the middle child: fork the node, then go
        try:
            os.close(r)
            me = os.getpid()
            if os.fork() == 0:
                _node(req, w, me)
        finally:
            os._exit(0)
    os.close(w)
    os.waitpid(middle, 0)
    with os.fdopen(r) as f:
        said = f.readline().strip()
    return {"pid": int(said)} if said.isdigit() else {"error": "the node did not start"}


def main() -> int:
    """Serve requests until EOF on stdin."""
    warm()
    out = sys.stdout
    print("READY", file=out, flush=True)
    for line in sys.stdin:
        try:
            req = json.loads(line)
            reply = _fork_node(req)
        except (ValueError, KeyError, OSError) as exc:
            reply = {"error": f"{type(exc).__name__}: {exc}"}
        print(json.dumps(reply), file=out, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
