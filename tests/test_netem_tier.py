"""The netem tier's harness (bench/netem_tier.py): its figures from known round trips, and
its ping-pong across two network namespaces with the rig's model on the link (the netem
half needs a kernel with netem: ``./dev netem-tier`` runs it in the microVM)."""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from forcerig.rig.launch.hosts import check_possible

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("netem_tier", ROOT / "bench" / "netem_tier.py")
assert _spec is not None and _spec.loader is not None
nt = importlib.util.module_from_spec(_spec)
sys.modules["netem_tier"] = nt
_spec.loader.exec_module(nt)


def _possible() -> str:
    try:
        check_possible()
    except Exception as e:  # what is missing: the skip's reason
        return str(e)
    return ""


def test_the_figures_take_out_the_baseline_and_compare_the_two_links() -> None:
    rng = np.random.default_rng(7)
    base = list(0.7 + rng.exponential(0.1, 400))
    same = list(0.7 + 40 + rng.normal(0, 0.5, 400))
    lost = [None if i % 10 == 0 else v for i, v in enumerate(same)]
    late = [v + 210.0 if i % 10 == 0 else v for i, v in enumerate(same)]  # sent again
    fields = nt.settings(0.02, 0.005, 0.05)
    names = ["delay", "delay + loss"]
    fields = {n: fields[n] for n in names}
    runs = {"baseline": {"rtt_ms": base},
            "delay / netem": {"rtt_ms": same}, "delay / model": {"rtt_ms": list(same)},
            "delay + loss / netem": {"rtt_ms": late}, "delay + loss / model": {"rtt_ms": lost}}
    fig = nt.figures(runs, fields)
    b50 = float(np.median(base))
    assert fig["baseline"]["median_ms"] == pytest.approx(b50)
    d = fig["delay"]
    assert d["netem"]["p50"] == pytest.approx(float(np.median(same)) - b50)
    assert d["ks"]["distance"] == 0.0 and d["netem"]["delivered"] == 400
    # a loss: netem's comes late (TCP sends it again), the model's never comes
    lo = fig["delay + loss"]
    assert lo["netem"]["delivered"] == 400 and lo["netem"]["late_150ms"] == 40
    assert lo["netem"]["held"] == 40 and lo["held_over_ms"] == pytest.approx(60.0)
    assert lo["model"]["delivered"] == 360 and lo["model"]["late_150ms"] == 0
    assert lo["ks"]["distance"] == pytest.approx(0.1, abs=1e-9)  # the late tenth
    text = nt.table(fig, fields)
    assert "delay 20 ms, loss 5%" in text and "360/400" in text and "0.100" in text
    every = nt.settings(0.02, 0.005, 0.05)
    assert set(every) == {"delay", "delay + jitter", "delay + loss"}
    assert nt.spec(every["delay + jitter"]) == "delay 20 ms, jitter 5 ms (normal)"


def test_the_tier_names_what_it_lacks_and_refuses_bad_options(
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(nt, "check_possible", lambda: "this kernel has no netem (sch_netem)")
    assert nt.main(["--count", "40", "--out", "/nonexistent/x"]) == 3
    assert "cannot run here: this kernel has no netem" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        nt.main(["--count", "3"])
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        nt.main(["--delay", "soon"])
    assert "delay" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.skipif(bool(_possible()), reason=_possible() or "possible")
def test_a_ping_pong_across_two_hosts_with_the_model_on_the_link(
        tmp_path: Path, no_leftovers: None) -> None:
    args = argparse.Namespace(count=40, rate=20.0)
    base = nt.run_condition("baseline", {}, args, tmp_path / "b.json", 1)
    assert all(r is not None and r > 0 for r in base["rtt_ms"])
    model = nt.run_condition("model", {"delay": 0.02, "loss": 0.05}, args,
                             tmp_path / "m.json", 1)
    back = [r for r in model["rtt_ms"] if r is not None]
    # each way 20 ms (a DueLine never releases early); the losses are the model's own
    assert min(back) >= 40.0 and len(back) == 40 - model["model_lost"] - _echo_lost(1, 40)
    assert math.isfinite(max(back))


def _echo_lost(seed: int, count: int) -> int:
    """The pings the model drops on the way out (the echo's link), by its fate."""
    from forcerig.bus.links.impair import Impairer, LinkImpairment

    imp = Impairer(LinkImpairment(delay=0.02, loss=0.05), seed, "command")
    return sum(1 for i in range(count) if not imp.fate(i))
