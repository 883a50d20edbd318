"""``forcerig replay``: run again exactly what a log recorded, and say whether it matched.

A log's metadata holds the resolved scenario (every value, the variant applied, the
seed) and the links' impairments; under the lockstep clock that is everything a run
depends on, so running it again must give the same recorded values, bit for bit. Under
the realtime clock it runs the same experiment, but the transport's timing is new, so
only the lockstep comparison is a check.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from forcerig.bus.wire import schema
from forcerig.errors import RigError
from forcerig.rig.metrics.analysis import Log, read_log

COMPARED = ((schema.STATE, "q"), (schema.STATE, "cmd_step"), (schema.COMMAND, "tau"),
            (schema.SAMPLE, "counts"))
"""The recorded values compared: joint positions, the command each step used, the
torques, the sensor's counts."""


@dataclass
class Replay:
    """The original log, the replayed one, and where (if anywhere) they first differ."""

    original: Path
    replayed: Path
    ok: bool  # the run itself finished
    failure: str
    identical: bool | None  # None: not comparable (realtime)
    first_difference: str

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {k: str(v) if isinstance(v, Path) else v for k, v in self.__dict__.items()}


def first_difference(a: Log, b: Log) -> str:
    """'' if the compared values are equal, else where they first differ."""
    for topic, name in COMPARED:
        xs, ys = [m[name] for m in a.get(topic)], [m[name] for m in b.get(topic)]
        if len(xs) != len(ys):
            return f"{topic}: {len(xs)} messages recorded, {len(ys)} replayed"
        for i, (x, y) in enumerate(zip(xs, ys, strict=True)):
            if x != y:
                return f"{topic}[{i}].{name}: {x} recorded, {y} replayed"
    return ""


def replay(original: Path, out: Path, *, progress: bool = True) -> Replay:
    """Run the scenario recorded in ``original`` again into ``out`` and compare."""
    from forcerig.rig.launch.orchestrator import Orchestrator

    if out.resolve() == original.resolve():
        raise RigError(f"option.out {out}: would overwrite the log being replayed")
    log = read_log(original)
    scen = log.scenario
    res = Orchestrator(scen, out, progress=progress).run()
    if not res.ok:
        return Replay(original, out, False, res.failure, None, "")
    if scen.run.clock != "lockstep":
        return Replay(original, out, True, "", None,
                      "realtime: the transport's timing differs from run to run")
    diff = first_difference(log, read_log(out))
    return Replay(original, out, True, "", not diff, diff)
