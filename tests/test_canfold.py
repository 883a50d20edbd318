"""The CAN check folded as a log is read (rig.metrics.canfold) against the check of the
whole log (analysis.can_check_whole): the same figures in any interleaving of the
batches, and ``exact`` false wherever the joins would be ambiguous."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from forcerig.bus.wire import schema
from forcerig.rig import scenario as scen_mod
from forcerig.rig.metrics import canfold
from forcerig.rig.metrics.analysis import Log, can_check_whole
from forcerig.sensor import protocol

SCEN = scen_mod.load("V-1")


def _topics(n: int, seed: int = 0) -> dict[str, list[dict[str, Any]]]:
    """A sensor's n samples as CAN frames, sample messages and the plant's truths, with
    what a real log has: a sample whose B frame is lost, a step without its truth, a
    reading's error (decoded minus true) that is not zero."""
    rng = np.random.default_rng(seed)
    frames, samples, truths = [], [], []
    for i in range(n):
        counts = rng.integers(-3000, 3000, 6)
        sent = protocol.counts_to_wrench(counts)
        true = sent + rng.normal(0.0, 1e-3, 6)
        if i != 7:  # step 7's truth is not in the log
            truths.append({"step": i, "wrench_S": true.tolist()})
        samples.append({"sample": i, "step": i, "wrench_S": sent.tolist()})
        for j, m in enumerate(protocol.encode_sample(counts, 0, i)):
            if i == 11 and j == 1:  # sample 11's B frame is lost: no reading of it
                continue
            frames.append({"arbitration_id": m.arbitration_id, "is_extended_id": False,
                           "dlc": m.dlc, "data": list(m.data), "send_ns": 10**9 + 10**6 * i,
                           "recv_ns": 2 * 10**9 + 10**6 * i})
    return {"can/loopback": frames, f"forcerig/{schema.SAMPLE}": samples,
            f"forcerig/{schema.TRUTH}": truths}


def _whole(topics: dict[str, list[dict[str, Any]]]) -> Any:
    log = Log(path=Path("x.mcap"), metadata={"forcerig": {"scenario": SCEN.to_json()}},
              topics=topics)
    return can_check_whole(log)


def _fold(topics: dict[str, list[dict[str, Any]]], batch: dict[str, int],
          order: list[str]) -> canfold.CanFold:
    """The topics through a fold, ``batch[name]`` messages a batch, the topics taking
    turns in ``order`` (a topic whose messages are all in goes out of the turns)."""
    fold = canfold.CanFold()
    fold.topic = "can/loopback"
    names = {"frames": "can/loopback", "samples": f"forcerig/{schema.SAMPLE}",
             "truths": f"forcerig/{schema.TRUTH}"}
    at = dict.fromkeys(names, 0)
    while any(at[k] < len(topics[names[k]]) for k in names):
        for k in order:
            msgs = topics[names[k]][at[k]:at[k] + batch[k]]
            at[k] += len(msgs)
            if msgs:
                cols = {f: [m[f] for m in msgs] for f in msgs[0]}
                getattr(fold, k)(cols, len(msgs))
    return fold


def _result(fold: canfold.CanFold) -> Any:
    return fold.result({}, SCEN.link.can_bitrate, SCEN.sensor.rate_hz,
                       lockstep=SCEN.run.clock == "lockstep")


@pytest.mark.parametrize(("batch", "order"), [
    ({"frames": 64, "samples": 32, "truths": 32}, ["truths", "samples", "frames"]),
    ({"frames": 10, "samples": 40, "truths": 7}, ["frames", "samples", "truths"]),
    ({"frames": 1000, "samples": 3, "truths": 1000}, ["samples", "frames", "truths"]),
    ({"frames": 5, "samples": 5, "truths": 1}, ["frames", "truths", "samples"]),
])
@pytest.mark.parametrize("truths_reversed", [False, True])
def test_the_fold_says_what_the_whole_check_says_in_any_interleaving(
        batch: dict[str, int], order: list[str], truths_reversed: bool) -> None:
    topics = _topics(300)
    tr = f"forcerig/{schema.TRUTH}"
    if truths_reversed:  # the errors then come out of the readings' order, and are sorted
        topics[tr] = topics[tr][::-1]
    whole = _whole(topics)
    fold = _fold(topics, batch, order)
    assert fold.exact
    assert _result(fold) == whole
    assert whole.samples_decoded == 299 and whole.decoded_differs_from_sent == 0
    assert whole.measured_minus_true_mean is not None and whole.bus_load is not None


def test_a_key_twice_or_a_partner_out_of_the_window_is_not_exact(
        monkeypatch: pytest.MonkeyPatch) -> None:
    topics = _topics(100)
    every = {"frames": 1000, "samples": 1000, "truths": 1000}
    assert _fold(topics, every, ["truths", "samples", "frames"]).exact
    twice = dict(topics)
    sm = f"forcerig/{schema.SAMPLE}"
    twice[sm] = topics[sm] + [dict(topics[sm][5], wrench_S=[0.0] * 6)]  # the last would win
    assert not _fold(twice, every, ["truths", "samples", "frames"]).exact
    tr = f"forcerig/{schema.TRUTH}"
    twice = dict(topics, **{tr: topics[tr] + [topics[tr][3]]})
    assert not _fold(twice, every, ["truths", "samples", "frames"]).exact
    # every reading first, then the samples: with a window of 16, the readings left it
    monkeypatch.setattr(canfold, "WINDOW", 16)
    assert not _fold(topics, every, ["frames", "samples", "truths"]).exact
    # turn by turn, a few at a time, the partners stay within it
    assert _fold(topics, {"frames": 4, "samples": 2, "truths": 2},
                 ["truths", "samples", "frames"]).exact
    # a key no window holds
    neg = dict(topics, **{sm: [dict(m, sample=-1 - m["sample"]) for m in topics[sm]]})
    assert not _fold(neg, every, ["truths", "samples", "frames"]).exact


def test_frame_counts_are_those_of_the_frames_in_any_batches() -> None:
    frames = _topics(50)["can/loopback"]
    whole = canfold.FrameCounts()
    whole.add(canfold.frame_columns(frames), len(frames))
    parts = canfold.FrameCounts()
    for lo in range(0, len(frames), 9):
        part = frames[lo:lo + 9]
        parts.add(canfold.frame_columns(part), len(part))
    assert vars(parts).keys() == vars(whole).keys()
    for k, v in vars(whole).items():
        assert np.array_equal(getattr(parts, k), v), k
    assert whole.n == 99 and whole.data_ab == 99 and whole.data_b == 49
