"""The F/T sensor model: bias, noise, low-pass, tare, saturation, faults (pure function)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from forcerig.errors import ConfigError
from forcerig.sensor import protocol as proto
from forcerig.sensor.model import SensorParams, SensorState, clear_tare, measure, tare

W0 = np.array([0.5, -0.25, 0.125, 10.0, -20.0, 30.0])  # [Tx, Ty, Tz, Fx, Fy, Fz]


def run(params: SensorParams, wrenches, noises=None, state: SensorState | None = None):
    """Measure a sequence; returns (final state, counts (n, 6), statuses, measured (n, 6))."""
    state = state or SensorState()
    counts, statuses, measured = [], [], []
    for i, w in enumerate(wrenches):
        z = None if noises is None else noises[i]
        state, c, s, m = measure(state, w, z, params, None)
        counts.append(c)
        statuses.append(s)
        measured.append(m)
    return state, np.array(counts), statuses, np.array(measured)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"rate_hz": 0}, "rate_hz"),
        ({"rate_hz": math.inf}, "rate_hz"),
        ({"rate_hz": 1000, "noise_std_force": -1}, "noise_std_force"),
        ({"rate_hz": 1000, "noise_std_torque": "x"}, "noise_std_torque"),
        ({"rate_hz": 1000, "bias": (0, 0, 0)}, "bias"),
        ({"rate_hz": 1000, "bias": (0, 0, 0, 0, 0, math.nan)}, "bias"),
        ({"rate_hz": 1000, "cutoff_hz": -5}, "cutoff_hz"),
        ({"rate_hz": 1000, "counts_per_force": 0}, "counts_per_force"),
    ],
)
def test_params_validation_names_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        SensorParams(**kwargs)


def test_params_defaults_come_from_the_dbc():
    p = SensorParams(rate_hz=1000, cutoff_hz=0)
    assert p.counts_per_force == proto.COUNTS_PER_FORCE == 64
    assert p.counts_per_torque == proto.COUNTS_PER_TORQUE == 1000
    assert p.cutoff_hz is None and p.filter_gain(1e-3) == 1.0
    assert p == SensorParams(rate_hz=1000.0) and hash(p) == hash(SensorParams(rate_hz=1000))


def test_bias_offsets_the_reading():
    bias = (0.01, 0.02, -0.03, 1.0, -2.0, 3.0)
    p = SensorParams(rate_hz=1000, bias=bias)
    _, counts, statuses, measured = run(p, [np.zeros(6), W0])
    np.testing.assert_allclose(measured[0], bias, atol=1 / 128)
    np.testing.assert_allclose(measured[1], W0 + bias, atol=1 / 128)
    np.testing.assert_array_equal(counts[1], np.rint((W0 + bias) * p.counts_per_unit))
    assert statuses == [0, 0]


def test_noise_statistics_with_a_seeded_generator():
    p = SensorParams(rate_hz=1000, noise_std_force=0.5, noise_std_torque=0.02)
    rng = np.random.default_rng(42)
    n = 8_000
    _, _, _, measured = run(p, np.tile(W0, (n, 1)), rng.standard_normal((n, 6)))
    err = measured - W0
    np.testing.assert_allclose(err.std(axis=0), [0.02] * 3 + [0.5] * 3, rtol=0.03)
    assert np.all(np.abs(err.mean(axis=0)) < 4 * p.noise_std / math.sqrt(n) + proto.COUNTS_SCALE)
    # the same draws give the same readings: no hidden random state
    _, _, _, again = run(p, np.tile(W0, (n, 1)), np.random.default_rng(42).standard_normal((n, 6)))
    np.testing.assert_array_equal(measured, again)


def test_low_pass_step_response_time_constant():
    tau_samples = 20
    fc = 1000 / (2 * math.pi * tau_samples)  # tau = 1 / (2 pi fc) = 20 ms = 20 samples
    p = SensorParams(rate_hz=1000, cutoff_hz=fc)
    step = np.array([0, 0, 0, 0, 0, 100.0])
    _, _, _, m = run(p, [np.zeros(6)] + [step] * 200)
    fz = m[:, 5]
    assert fz[0] == 0.0
    assert abs(fz[tau_samples] - 100 * (1 - math.exp(-1))) <= 1 / 64
    assert abs(fz[3 * tau_samples] - 100 * (1 - math.exp(-3))) <= 1 / 64
    assert np.all(np.diff(fz) >= 0) and abs(fz[-1] - 100) <= 1 / 64
    # dt is what the filter integrates over: two steps of dt equal one of 2 dt
    s1, *_ = measure(SensorState(), np.zeros(6), None, p, 1e-3)
    a, *_ = measure(measure(s1, step, None, p, 1e-3)[0], step, None, p, 1e-3)
    b, *_ = measure(s1, step, None, p, 2e-3)
    np.testing.assert_allclose(a.filtered, b.filtered, rtol=1e-12)


def test_tare_zeroes_the_reading_and_clear_restores_it():
    p = SensorParams(rate_hz=1000, bias=(0.1, 0, 0, 5, 0, 0), cutoff_hz=50)
    state, _, _, m = run(p, [W0] * 50)
    state = tare(state)
    assert state.tared
    state, counts, statuses, _ = run(p, [W0] * 3, state=state)
    assert counts.tolist() == [[0] * 6] * 3 and statuses == [proto.STATUS_TARED] * 3
    state, _, _, m2 = run(p, [W0 + np.array([0, 0, 0, 0, 0, 8.0])] * 200, state=state)
    np.testing.assert_allclose(m2[-1], [0, 0, 0, 0, 0, 8.0], atol=1 / 64)  # reads the change
    state, _, statuses, m3 = run(p, [W0] * 200, state=clear_tare(state))  # filter settles
    np.testing.assert_allclose(m3[-1], m[-1], atol=1 / 64)
    assert set(statuses) == {0} and not state.tared


def test_tare_before_any_sample_applies_at_the_first():
    p = SensorParams(rate_hz=1000, bias=(0, 0, 0, 1, 2, 3))
    state = tare(SensorState())
    assert state.tare_pending and not state.tared
    state, counts, statuses, _ = run(p, [W0, W0], state=state)
    assert counts.tolist() == [[0] * 6] * 2 and statuses == [proto.STATUS_TARED] * 2
    assert state.tared and not state.tare_pending


def test_saturation():
    p = SensorParams(rate_hz=1000)
    _, counts, statuses, m = run(p, [[0, 0, 40.0, 600.0, -600.0, 0], W0])
    assert counts[0].tolist() == [0, 0, 32767, 32767, -32768, 0]
    assert statuses == [proto.STATUS_SATURATED, 0]
    assert m[0][3] == 32767 / 64
    # taring shifts the reading, not the transducer range: 400 N tared, 900 N applied
    state, *_ = run(p, [[0, 0, 0, 0, 0, 400.0]])
    _, counts, statuses, _ = run(p, [[0, 0, 0, 0, 0, 900.0]], state=tare(state))
    assert statuses == [proto.STATUS_SATURATED | proto.STATUS_TARED]
    assert counts[0][5] == round((32767 / 64 - 400) * 64)
    # a tared reading can leave the int16 range even with the raw value in range
    state, *_ = run(p, [[0, 0, 0, 0, 0, -300.0]])
    _, counts, statuses, _ = run(p, [[0, 0, 0, 0, 0, 300.0]], state=tare(state))
    assert counts[0][5] == 32767 and statuses == [proto.STATUS_SATURATED | proto.STATUS_TARED]


def test_non_finite_input_is_a_fault_not_an_exception():
    p = SensorParams(rate_hz=1000, cutoff_hz=10)
    state, *_ = run(p, [W0])
    new, counts, status, m = measure(state, [np.nan, 0, 0, 0, 0, 0], None, p, None)
    assert new is state and status == proto.STATUS_FAULT
    assert counts.tolist() == [0] * 6 and m.tolist() == [0.0] * 6
    with pytest.raises(ConfigError, match="dt"):
        measure(state, W0, None, p, 0.0)
    with pytest.raises(ConfigError, match="wrench_true_S"):
        measure(state, W0[:3], None, p, None)


def test_model_counts_survive_the_wire():
    """What the model says it sent is what the host decodes."""
    p = SensorParams(rate_hz=1000, noise_std_force=0.3, noise_std_torque=0.01, cutoff_hz=100)
    rng = np.random.default_rng(7)
    state = SensorState()
    asm = proto.FrameAssembler()
    for k in range(300):
        w = W0 * math.sin(k / 30)
        state, counts, status, measured = measure(state, w, rng.standard_normal(6), p, None)
        a, b = proto.encode_sample(counts, status, k)
        asm.feed(a, 0)
        r = asm.feed(b, 0)
        np.testing.assert_array_equal(r.wrench_S, measured)
        assert r.status == status and r.sample == k


def test_inputs_are_not_mutated_and_state_is_read_only():
    p = SensorParams(rate_hz=1000, cutoff_hz=10)
    w = W0.copy()
    z = np.ones(6)
    state, *_ = measure(SensorState(), w, z, p, None)
    np.testing.assert_array_equal(w, W0)
    assert not state.filtered.flags.writeable and not state.tare_offset.flags.writeable


def _vectorised(state: SensorState, true: np.ndarray, z: np.ndarray, p: SensorParams):
    """measure()'s arithmetic on whole 6-vectors, numpy call by call (the formula it
    computes per component in plain floats)."""
    bias, std, cpu, scale, lo, hi = p._vectors
    raw = true + bias
    raw += std * z
    sensed = np.minimum(np.maximum(raw, lo), hi)
    saturated = bool((sensed != raw).any())
    filtered = sensed if state.filtered is None else \
        state.filtered + p.filter_gain(p.period_s) * (sensed - state.filtered)
    offset = filtered if state.tare_pending else state.tare_offset
    q = np.rint((filtered - offset) * cpu)
    counts = np.minimum(np.maximum(q, proto.INT16_MIN), proto.INT16_MAX)
    saturated = saturated or bool((counts != q).any())
    return filtered, counts.astype(np.int64), saturated, counts.astype(np.int64) * scale


def test_measure_is_the_vectorised_formula_to_the_bit():
    rng = np.random.default_rng(11)
    for trial in range(200):
        p = SensorParams(rate_hz=1000.0, noise_std_force=rng.uniform(0, 1),
                         noise_std_torque=rng.uniform(0, 0.05), bias=tuple(rng.normal(0, 2, 6)),
                         cutoff_hz=(None, 50.0, 300.0)[trial % 3])
        st = tare(SensorState()) if trial % 4 == 0 else SensorState()
        for k in range(15):
            true = rng.normal(0, [1, 1, 1, 50, 50, 50]) * (300 if trial % 7 == 0 else 1)
            z = rng.standard_normal(6)
            filtered, counts, saturated, wrench = _vectorised(st, true, z, p)
            st, got, status, w = measure(st, true, z, p)
            assert st.filtered.tobytes() == filtered.tobytes()
            assert got.dtype == np.int64 and got.tobytes() == counts.tobytes()
            assert w.tobytes() == wrench.tobytes()
            assert bool(status & proto.STATUS_SATURATED) == saturated
            if k == 7 and trial % 5 == 0:
                st = tare(st)
