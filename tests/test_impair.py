"""The link impairment model against its theory, its parsers against their examples.

Statistics run over 100k-200k messages with fixed seeds, so they are deterministic;
each tolerance is still set from the estimator's standard error (about 5 SE) so that a
change of seed would not break them. Where a delayed copy is released on the wall clock
is ``bus.links.linkrx.DueLine``'s (tests/test_linkrx.py).
"""

from __future__ import annotations

import math
import random
from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import norm

from forcerig.bus.links.impair import (
    JITTER_DISTS,
    LINKS,
    Impairer,
    LinkImpairment,
    _GilbertElliott,
    impairments_from_table,
    parse_link_arg,
)
from forcerig.errors import ConfigError

N = 100_000
MS = 1e-3


def delays(imp: LinkImpairment, n: int = N, seed: int = 7, link: str = "command") -> np.ndarray:
    """First-copy delays of n messages (the link must not lose any), s."""
    imp_ = Impairer(imp, seed, link)
    return np.array([imp_.fate(i)[0] for i in range(n)])


def run_lengths(lost: np.ndarray) -> np.ndarray:
    """Lengths of the runs of consecutive True in a boolean array."""
    padded = np.concatenate(([False], lost, [False])).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return edges[1::2] - edges[0::2]


# --------------------------------------------------------------------------- delay


def test_uniform_jitter_mean_std_and_bounds():
    d, j = 5 * MS, 1 * MS
    x = delays(LinkImpairment(delay=d, jitter=j, jitter_dist="uniform"))
    se = j / math.sqrt(3) / math.sqrt(N)
    assert abs(x.mean() - d) < 5 * se
    assert x.std() == pytest.approx(j / math.sqrt(3), rel=0.01)
    assert x.min() >= d - j and x.max() <= d + j


def test_normal_jitter_far_from_zero():
    d, j = 10 * MS, 0.5 * MS  # clipping at 0 is 20 sigma away
    x = delays(LinkImpairment(delay=d, jitter=j, jitter_dist="normal"))
    assert abs(x.mean() - d) < 5 * j / math.sqrt(N)
    assert x.std() == pytest.approx(j, rel=0.015)
    assert abs(np.mean(x > d) - 0.5) < 0.01


@pytest.mark.parametrize("ratio", [0.0, 0.5])
def test_normal_jitter_clipped_at_zero(ratio: float):
    """max(0, N(d, j**2)): the rectified normal's mean and std."""
    j = 1 * MS
    d = ratio * j
    x = delays(LinkImpairment(delay=d, jitter=j, jitter_dist="normal"))
    a = d / j
    mean = d * norm.cdf(a) + j * norm.pdf(a)
    second = (d * d + j * j) * norm.cdf(a) + d * j * norm.pdf(a)
    std = math.sqrt(second - mean * mean)
    assert x.min() == 0.0
    assert x.mean() == pytest.approx(mean, rel=0.01)
    assert x.std() == pytest.approx(std, rel=0.015)
    assert np.mean(x == 0.0) == pytest.approx(norm.cdf(-a), abs=0.006)


def test_pareto_jitter_mean_median_and_tail():
    """Lomax, shape 3, mean j: median 2j(2**(1/3) - 1), P(extra > 10j) = 6**-3."""
    d, j = 2 * MS, 1 * MS
    x = delays(LinkImpairment(delay=d, jitter=j, jitter_dist="pareto"))
    extra = x - d
    assert extra.min() >= 0.0
    assert extra.mean() == pytest.approx(j, abs=5 * math.sqrt(3) * j / math.sqrt(N))
    assert np.median(extra) == pytest.approx(2 * j * (2 ** (1 / 3) - 1), rel=0.02)
    assert np.mean(extra > 10 * j) == pytest.approx(6.0**-3, rel=0.1)
    assert extra.max() > 20 * j  # the heavy tail is there


def test_no_jitter_is_the_delay_exactly():
    assert set(delays(LinkImpairment(delay=3 * MS), n=1000)) == {3 * MS}


# --------------------------------------------------------------------------- loss


def test_independent_loss_rate():
    p = 0.05
    imp = Impairer(LinkImpairment(loss=p), 3, "state")
    lost = np.array([imp.fate(i) == () for i in range(N)])
    assert abs(lost.mean() - p) < 5 * math.sqrt(p * (1 - p) / N)
    assert imp.lost == lost.sum() and imp.messages == N
    assert run_lengths(lost).mean() == pytest.approx(1 / (1 - p), rel=0.05)


def test_gilbert_elliott_loss_rate_and_burst_length():
    """Bad fraction p/(p+r), bursts of mean length 1/r (ge_loss_bad 1, good 0)."""
    p, r, n = 0.05, 0.3, 200_000
    li = LinkImpairment(ge_p=p, ge_r=r)
    imp = Impairer(li, 11, "can")
    lost = np.array([imp.fate(i) == () for i in range(n)])
    bad = p / (p + r)
    # the chain's samples are correlated: variance factor (1 + lambda) / (1 - lambda)
    lam = 1 - p - r
    se = math.sqrt(bad * (1 - bad) * (1 + lam) / (1 - lam) / n)
    assert abs(lost.mean() - bad) < 5 * se
    assert li.expected_loss == pytest.approx(bad)
    bursts = run_lengths(lost)
    se_len = math.sqrt(1 - r) / r / math.sqrt(len(bursts))
    assert abs(bursts.mean() - 1 / r) < 5 * se_len


def test_gilbert_elliott_with_partial_loss_in_both_states_and_independent_loss():
    p, r, lb, lg, q, n = 0.02, 0.2, 0.5, 0.01, 0.02, 200_000
    li = LinkImpairment(ge_p=p, ge_r=r, ge_loss_bad=lb, ge_loss_good=lg, loss=q)
    imp = Impairer(li, 5, "truth")
    rate = np.mean([imp.fate(i) == () for i in range(n)])
    bad = p / (p + r)
    expected = 1 - (1 - q) * (1 - (bad * lb + (1 - bad) * lg))
    assert li.expected_loss == pytest.approx(expected)
    assert rate == pytest.approx(expected, rel=0.05)


# --------------------------------------------------------------------------- dup / reorder


def test_duplicate_and_reorder_fractions():
    dup, reo = 0.1, 0.2
    imp = Impairer(LinkImpairment(delay=2 * MS, duplicate=dup, reorder=reo), 2, "command")
    fates = [imp.fate(i) for i in range(N)]
    copies = sum(len(f) for f in fates)
    assert imp.duplicated == sum(len(f) == 2 for f in fates)
    assert imp.duplicated / N == pytest.approx(dup, abs=5 * math.sqrt(dup * (1 - dup) / N))
    assert imp.reordered / copies == pytest.approx(reo, abs=5 * math.sqrt(reo * (1 - reo) / N))
    # default gap = one delay: a held copy takes 4 ms, the others 2 ms
    assert {d for f in fates for d in f} == {2 * MS, 4 * MS}
    assert sum(d == 4 * MS for f in fates for d in f) == imp.reordered


def test_reordered_message_arrives_after_later_ones():
    """Sent every 1 ms with 2 ms delay, a copy held by 2 ms more lands behind the next."""
    period = 1 * MS
    imp = Impairer(LinkImpairment(delay=2 * MS, reorder=0.1), 4, "state")
    arrival = np.array([i * period + imp.fate(i)[0] for i in range(10_000)])
    held = np.flatnonzero(arrival - np.arange(10_000) * period > 3 * MS)
    assert len(held) > 500
    held_set = set(held.tolist())
    for i in held[held < 9_999]:
        if i + 1 not in held_set:  # two held in a row keep their order
            assert arrival[i] > arrival[i + 1]


def test_reorder_gap_default_and_explicit():
    assert LinkImpairment().effective_reorder_gap == 1 * MS
    assert LinkImpairment(delay=5 * MS).effective_reorder_gap == 5 * MS
    li = LinkImpairment(delay=5 * MS, reorder=1.0, reorder_gap=0.5 * MS)
    assert Impairer(li, 0, "can").fate(0) == (5.5 * MS,)


def test_fate_steps_round_up():
    dt = 1 * MS
    assert Impairer(LinkImpairment(), 0, "state").fate_steps(0, dt) == (0,)
    assert Impairer(LinkImpairment(delay=2 * MS), 0, "state").fate_steps(0, dt) == (2,)
    assert Impairer(LinkImpairment(delay=2.2 * MS), 0, "state").fate_steps(0, dt) == (3,)
    assert Impairer(LinkImpairment(delay=0.003), 0, "state").fate_steps(0, 0.001) == (3,)
    assert Impairer(LinkImpairment(loss=1.0), 0, "state").fate_steps(0, dt) == ()
    imp = Impairer(LinkImpairment(delay=1 * MS, jitter=1 * MS), 9, "can")
    for i in range(1000):
        (s,) = imp.fate_steps(i, dt)
        assert 0 <= s <= 2
    with pytest.raises(ValueError):
        imp.fate_steps(0, 0.0)


# --------------------------------------------------------------------------- reproducible

RICH = LinkImpairment(
    delay=2 * MS, jitter=1 * MS, jitter_dist="normal", loss=0.05,
    ge_p=0.02, ge_r=0.25, reorder=0.1, duplicate=0.1,
)  # fmt: skip


def test_identical_seeds_give_identical_fates():
    a, b = Impairer(RICH, 42, "command"), Impairer(RICH, 42, "command")
    assert [a.fate(i) for i in range(20_000)] == [b.fate(i) for i in range(20_000)]
    assert (a.lost, a.duplicated, a.reordered) == (b.lost, b.duplicated, b.reordered)


def test_different_seeds_or_links_differ():
    def first(seed: int, link: str) -> list[tuple[float, ...]]:
        imp = Impairer(RICH, seed, link)
        return [imp.fate(i) for i in range(2000)]

    ref, other_seed, other_link = first(42, "command"), first(43, "command"), first(42, "state")
    assert sum(x != y for x, y in zip(ref, other_seed, strict=True)) > 1500
    assert sum(x != y for x, y in zip(ref, other_link, strict=True)) > 1500


def test_out_of_order_calls_give_the_in_order_fates_without_burst():
    """Without the chain every message is independent: any order, any repetition."""
    li = replace(RICH, ge_p=0.0)
    n = 20_000
    ref = Impairer(li, 8, "truth")
    in_order = [ref.fate(i) for i in range(n)]
    idx = list(range(n)) * 2
    random.Random(1).shuffle(idx)
    shuffled = Impairer(li, 8, "truth")
    assert all(shuffled.fate(i) == in_order[i] for i in idx)


def test_out_of_order_calls_give_the_in_order_fates_with_burst():
    """With the chain: locally shuffled, repeated, and a jump far ahead then back."""
    n = 20_000
    ref = Impairer(RICH, 8, "truth")
    in_order = [ref.fate(i) for i in range(n)]
    rng = random.Random(1)
    idx: list[int] = []
    for start in range(0, n, 500):  # a link's disorder is local
        chunk = list(range(start, min(start + 500, n))) * 2
        rng.shuffle(chunk)
        idx += chunk
    shuffled = Impairer(RICH, 8, "truth")
    assert all(shuffled.fate(i) == in_order[i] for i in idx)
    far = Impairer(RICH, 8, "truth")
    assert far.fate(n - 1) == in_order[-1]  # runs the chain up to n - 1
    assert [far.fate(i) for i in range(n)] == in_order  # evicted blocks recomputed


def test_burst_chain_is_exact_under_random_access_and_eviction():
    """The chain alone, with tiny blocks and cache, read in a random order."""
    key = 12345
    ref = _GilbertElliott(0.1, 0.3, key, block=64, keep=2)
    expected = [ref.bad(i) for i in range(5000)]
    chain = _GilbertElliott(0.1, 0.3, key, block=64, keep=2)
    idx = list(range(5000))
    random.Random(3).shuffle(idx)
    assert all(chain.bad(i) == expected[i] for i in idx)
    assert len(chain._cache) == 2 and len(chain._entry) == 5000 // 64 + 2


def test_enabling_one_effect_does_not_reshuffle_the_others():
    """Each decision has its own draw: adding duplication keeps every original's delay."""
    base = LinkImpairment(delay=2 * MS, jitter=1 * MS, jitter_dist="pareto")
    a = Impairer(base, 1, "can")
    b = Impairer(replace(base, duplicate=0.5), 1, "can")
    assert all(a.fate(i)[0] == b.fate(i)[0] for i in range(5000))


# --------------------------------------------------------------------------- validation

BAD_FIELDS = [
    ("delay", -1e-3, ">= 0"),
    ("delay", math.inf, ">= 0"),
    ("delay", "2ms", ">= 0"),
    ("jitter", -0.1, ">= 0"),
    ("reorder_gap", -1.0, ">= 0"),
    ("jitter_dist", "cauchy", "uniform, normal, pareto"),
    ("loss", 1.5, "[0, 1]"),
    ("loss", -0.1, "[0, 1]"),
    ("loss", True, "[0, 1]"),
    ("ge_p", 2.0, "[0, 1]"),
    ("ge_r", math.nan, "[0, 1]"),
    ("ge_loss_bad", 1.01, "[0, 1]"),
    ("ge_loss_good", -1.0, "[0, 1]"),
    ("reorder", 1.1, "[0, 1]"),
    ("duplicate", -0.5, "[0, 1]"),
]


@pytest.mark.parametrize(("name", "value", "allowed"), BAD_FIELDS)
def test_bad_fields_raise_config_error_naming_field_and_range(name, value, allowed):
    with pytest.raises(ConfigError) as e:
        LinkImpairment(**{name: value})
    assert e.value.key == name
    assert allowed in str(e.value) and name in str(e.value)


def test_valid_fields_are_stored_as_float():
    li = LinkImpairment(delay=1, loss=0, ge_p=1)
    assert isinstance(li.delay, float) and isinstance(li.loss, float)
    assert LinkImpairment().is_identity and not li.is_identity
    assert LinkImpairment(reorder_gap=1.0, ge_loss_bad=0.5).is_identity
    assert not LinkImpairment(ge_p=0.1).is_identity
    assert set(JITTER_DISTS) == {"uniform", "normal", "pareto"}


BAD_ARGS = [
    ("comand.delay=2ms", "state, truth, can, command"),
    ("delay=2ms", "state, truth, can, command"),
    ("command.dely=2ms", "delay, jitter, jitter_dist, loss"),
    ("command.delay=-2ms", ">= 0"),
    ("command.delay=2 parsecs", "s, ms, us"),
    ("command.delay=2%", "s, ms, us"),
    ("state.loss=1.5", "[0, 1]"),
    ("state.loss=150%", "[0, 1]"),
    ("state.loss=1ms", "0.01 or 1%"),
    ("command.jitter=1ms:cauchy", "uniform, normal, pareto"),
    ("command.jitter_dist=cauchy", "uniform, normal, pareto"),
    ("can.burst=0.1", "ge_p:ge_r"),
    ("can.burst=0.1:1.3", "[0, 1]"),
    ("command.delay", "LINK.FIELD=VALUE"),
]


@pytest.mark.parametrize(("arg", "allowed"), BAD_ARGS)
def test_bad_link_args_raise_config_error_listing_allowed(arg, allowed):
    with pytest.raises(ConfigError) as e:
        parse_link_arg(arg)
    assert allowed in str(e.value)


def test_impairer_refuses_unknown_link_and_bad_seed():
    with pytest.raises(ConfigError, match="state, truth, can, command"):
        Impairer(LinkImpairment(), 0, "sensor")
    with pytest.raises(ConfigError, match="seed"):
        Impairer(LinkImpairment(), 1.5, "can")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        Impairer(LinkImpairment(), 0, "can").fate(-1)


# --------------------------------------------------------------------------- parsing


@pytest.mark.parametrize(
    ("arg", "expected"),
    [
        ("command.delay=2ms", ("command", {"delay": 2e-3})),
        ("command.delay=0.002", ("command", {"delay": 0.002})),
        ("command.delay=0.002s", ("command", {"delay": 0.002})),
        ("truth.delay=250us", ("truth", {"delay": 250e-6})),
        ("command.jitter=0.5ms:normal", ("command", {"jitter": 0.5e-3, "jitter_dist": "normal"})),
        ("command.jitter=1e-4", ("command", {"jitter": 1e-4})),
        ("state.loss=0.01", ("state", {"loss": 0.01})),
        ("state.loss=1%", ("state", {"loss": 0.01})),
        ("can.burst=0.01:0.3", ("can", {"ge_p": 0.01, "ge_r": 0.3})),
        (
            "can.burst=0.01:0.3:0.8:0.001",
            ("can", {"ge_p": 0.01, "ge_r": 0.3, "ge_loss_bad": 0.8, "ge_loss_good": 0.001}),
        ),
        ("state.reorder_gap=3ms", ("state", {"reorder_gap": 3e-3})),
        ("state.duplicate=0.2", ("state", {"duplicate": 0.2})),
        ("truth.jitter_dist=pareto", ("truth", {"jitter_dist": "pareto"})),
    ],
)
def test_parse_link_arg_examples(arg, expected):
    link, values = parse_link_arg(arg)
    assert link == expected[0]
    assert set(values) == set(expected[1])
    for k, v in expected[1].items():
        assert values[k] == (pytest.approx(v) if isinstance(v, float) else v)


def test_impairments_from_table_and_link_args():
    table = {
        "command": {"delay": 0.002, "jitter": 0.0005, "jitter_dist": "normal"},
        "can": {"burst": [0.01, 0.3], "delay": "1ms"},
    }
    imps = impairments_from_table(table)
    assert set(imps) == set(LINKS)
    assert imps["command"] == LinkImpairment(delay=0.002, jitter=0.0005, jitter_dist="normal")
    assert imps["can"] == LinkImpairment(ge_p=0.01, ge_r=0.3, delay=1e-3)
    assert imps["state"].is_identity and imps["truth"].is_identity
    assert parse_link_arg("command.delay=5ms") == ("command", {"delay": 5e-3})
    link, values = parse_link_arg("state.loss=2%")
    assert link == "state" and values["loss"] == pytest.approx(0.02)


@pytest.mark.parametrize(
    ("table", "allowed"),
    [
        ({"sensor": {"delay": 0.1}}, "state, truth, can, command"),
        ({"command": {"lag": 0.1}}, "delay, jitter"),
        ({"command": {"delay": -0.1}}, ">= 0"),
        ({"command": {"loss": 2}}, "[0, 1]"),
        ({"command": {"jitter_dist": "cauchy"}}, "uniform, normal, pareto"),
        ({"command": {"delay": "2 days"}}, "s, ms, us"),
        ({"command": 0.1}, "table of fields"),
    ],
)
def test_bad_tables_raise_config_error(table, allowed):
    with pytest.raises(ConfigError) as e:
        impairments_from_table(table, file="scenarios/x.toml")
    assert allowed in str(e.value)
    assert str(e.value).startswith("scenarios/x.toml: ")
    link = next(iter(table))
    assert e.value.key is not None and e.value.key.startswith(link)


def test_table_error_names_link_and_field():
    with pytest.raises(ConfigError) as e:
        impairments_from_table({"can": {"loss": 2}})
    assert e.value.key == "can.loss" and str(e.value).startswith("can.loss: ")
