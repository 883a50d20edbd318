"""Stability of the force-controlled direction (Section V), continuous and sampled.

The rig's force laws act along the surface normal n; along n the arm is a mass
``m_eff = (n^T J M^-1 J^T n)^-1`` rigidly in contact with the environment (5.9)
(mass M_E, damping D_E, stiffness K_E). With x the displacement into the surface
(m), F the commanded force along n (N) and f the force the arm exerts (N)::

    (m_eff + M_E) x'' + D_E x' + K_E x = F,    f = M_E x'' + D_E x' + K_E x = F - m_eff x''

A rigid environment is ``K_E = math.inf``: x = 0 and f = F.

Two predictions are made for each law, so that a measured threshold can be held
against both:

- **continuous time, as the paper does**: the characteristic polynomial of the
  linearised closed loop and the Routh-Hurwitz test; closed-form thresholds
  (:func:`min_stable_d_des`, :func:`max_stable_kf_integral`);
- **sampled data, as the rig runs**: the controller runs every dt on the measurement
  of state k; its command is applied (zero-order hold) from plant step k + d to
  k + d + 1; the measurement f_k at state k is the force of step k-1 -> k; the plant
  is DART's semi-implicit Euler. The closed loop is a linear map z_{k+1} = A z_k
  (:func:`sampled_matrix`) whose spectral radius decides stability
  (:func:`sampled_radius`), and thresholds are found by scan and bisection
  (:func:`sampled_min_d_des`, :func:`sampled_max_kf_integral`).

API (all pure; every quantity in SI units)::

    ForceLoop(m_eff, M_E, D_E, K_E)                    # the 1-D plant; K_E may be inf
    ImpedanceGains(Kp, Kv, D_des)                      # (5.10)-(5.13), M_des = K_des = 0
    DirectGains(K_F)                                   # (5.20), unitless
    IntegralGains(K_F)                                 # (5.22), 1/s
    char_poly_impedance(loop, g) / char_poly_integral(loop, g) / char_poly_direct(loop, g)
    routh_hurwitz(coeffs) -> bool
    continuous_stable(loop, gains) -> bool
    min_stable_d_des(m_eff, M_E, D_E, K_E, Kp, Kv) -> float          # N s/m
    max_stable_kf_integral(m_eff, M_E, D_E, K_E) -> float             # 1/s, may be inf
    as_law(gains) -> (law name, laws5.ForceGains)                      # the paper's law of gains
    sampled_matrix(loop, gains, dt, delay=1) -> A
    sampled_poles(loop, gains, dt, delay=1) / sampled_radius(loop, gains, dt, delay=1)
    plant_step(loop, dt, x, v, u) -> (x, v, f)                        # one step along n
    growth_per_sample_direct(K_F, delay=1) -> float
    rigid_integral_max_kf(dt, delay=1) -> float                       # 1/s
    sampled_min_d_des(loop, Kp, Kv, dt, delay=1) -> float             # N s/m, may be inf
    sampled_max_kf_integral(loop, dt, delay=1) -> float               # 1/s, may be inf

The law is named by the type of its gains object. Polynomial coefficients are
highest power first (``numpy.roots`` order).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from forcerig.controller.section5 import laws as laws5
from forcerig.errors import ConfigError

Vec = NDArray[np.float64]
Mat = NDArray[np.float64]


def _check(key: str, v: float, *, lo: float = -math.inf, lo_open: bool = False,
           allow_inf: bool = False) -> None:
    v = float(v)
    if math.isnan(v) or (math.isinf(v) and not (allow_inf and v > 0)):
        raise ConfigError(f"must be a finite number{' or inf' if allow_inf else ''}, got {v}",
                          key=key)
    if v < lo or (lo_open and v == lo):
        raise ConfigError(f"must be {'>' if lo_open else '>='} {lo}, got {v}", key=key)


@dataclass(frozen=True)
class ForceLoop:
    """The force direction: arm effective mass and the environment of (5.9).

    m_eff: kg, (n^T J M^-1 J^T n)^-1 at the contact configuration (> 0).
    M_E: kg, D_E: N s/m (>= 0). K_E: N/m (> 0), ``math.inf`` for a rigid surface
    (then M_E and D_E do not enter: the surface does not move).
    """

    m_eff: float
    M_E: float = 0.0
    D_E: float = 0.0
    K_E: float = math.inf

    def __post_init__(self) -> None:
        _check("m_eff", self.m_eff, lo=0.0, lo_open=True)
        _check("M_E", self.M_E, lo=0.0)
        _check("D_E", self.D_E, lo=0.0)
        _check("K_E", self.K_E, lo=0.0, lo_open=True, allow_inf=True)

    @property
    def rigid(self) -> bool:
        return math.isinf(self.K_E)


@dataclass(frozen=True)
class ImpedanceGains:
    """(5.10)-(5.13) with M_des = K_des = 0: x_des' = -(f - f_des)/D_des, PD along n.

    Kp: N/m (> 0), Kv: N s/m (>= 0), D_des: N s/m (> 0).
    """

    Kp: float
    Kv: float
    D_des: float

    def __post_init__(self) -> None:
        _check("Kp", self.Kp, lo=0.0, lo_open=True)
        _check("Kv", self.Kv, lo=0.0)
        _check("D_des", self.D_des, lo=0.0, lo_open=True)


@dataclass(frozen=True)
class DirectGains:
    """(5.20) F = f_des + K_F (f - f_des); K_F unitless (any finite value)."""

    K_F: float

    def __post_init__(self) -> None:
        _check("K_F", self.K_F)


@dataclass(frozen=True)
class IntegralGains:
    """(5.22) F = f_des - K_F * integral(f - f_des) dt; K_F in 1/s (>= 0)."""

    K_F: float

    def __post_init__(self) -> None:
        _check("K_F", self.K_F, lo=0.0)


Gains = ImpedanceGains | DirectGains | IntegralGains


# ---- continuous time: the paper's analysis --------------------------------------------


def char_poly_impedance(loop: ForceLoop, g: ImpedanceGains) -> Vec:
    """Characteristic polynomial of impedance force control, (5.13) in (5.16).

    Differentiating (m_eff + M_E) x'' + D_E x' + K_E x = Kp (x_des - x) - Kv x' once and
    substituting x_des' = -f/D_des, f = M_E x'' + D_E x' + K_E x (f_des = 0):

        a3 = m_eff + M_E,  a2 = D_E + Kv + Kp M_E / D_des,
        a1 = K_E + Kp (1 + D_E / D_des),  a0 = Kp K_E / D_des,

    the coefficients of the equation after (5.16) (its "D" is a0). Rigid surface: f = F
    = Kp x_des, so f' = -(Kp/D_des) f: the polynomial is s + Kp/D_des (the integral law
    (5.14) with K_F = Kp/D_des), the limit of a(s)/K_E as K_E -> inf.
    """
    if loop.rigid:
        return np.array([1.0, g.Kp / g.D_des])
    m, ME, DE, KE = loop.m_eff, loop.M_E, loop.D_E, loop.K_E
    Kp, Kv, Dd = g.Kp, g.Kv, g.D_des
    return np.array([m + ME, DE + Kv + Kp * ME / Dd, KE + Kp * (1.0 + DE / Dd), Kp * KE / Dd])


def char_poly_integral(loop: ForceLoop, g: IntegralGains) -> Vec:
    """Characteristic polynomial of integral force feedback, (5.23) in one dimension.

    (m_eff + M_E) s^3 + (D_E + K_F M_E) s^2 + (K_E + K_F D_E) s + K_F K_E; on a rigid
    surface f = F and F' = -K_F f, i.e. s + K_F.
    """
    if loop.rigid:
        return np.array([1.0, g.K_F])
    m, ME, DE, KE, K = loop.m_eff, loop.M_E, loop.D_E, loop.K_E, g.K_F
    return np.array([m + ME, DE + K * ME, KE + K * DE, K * KE])


def char_poly_direct(loop: ForceLoop, g: DirectGains) -> Vec:
    """Characteristic polynomial of direct force feedback (5.20), finite K_E only.

    F = K_F f with f = M_E x'' + D_E x' + K_E x in the plant gives
    (m_eff + (1 - K_F) M_E) s^2 + (1 - K_F) D_E s + (1 - K_F) K_E. On a rigid surface
    the loop is algebraic (f = K_F f, no dynamics in continuous time) and the paper
    argues in discrete time instead: see :func:`growth_per_sample_direct`.
    """
    if loop.rigid:
        raise ConfigError("direct force feedback on a rigid surface is an algebraic loop; "
                          "use growth_per_sample_direct", key="K_E")
    c = 1.0 - g.K_F
    return np.array([loop.m_eff + c * loop.M_E, c * loop.D_E, c * loop.K_E])


def routh_hurwitz(coeffs: Vec | list[float], rtol: float = 1e-12) -> bool:
    """True iff every root of the polynomial (highest power first) has Re < 0.

    Strict: a zero leading coefficient, a coefficient of the wrong sign or zero, or a
    first-column entry of the Routh array that vanishes (|entry| <= rtol times the
    size of the rows it came from; the degenerate case, roots on or symmetric about the
    imaginary axis) all give False. A nonzero constant has no roots: True.
    """
    a = np.asarray(coeffs, dtype=float)
    if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)):
        raise ConfigError(f"need a 1-D array of finite coefficients, got {a!r}", key="coeffs")
    if a[0] == 0.0:
        return False
    a = a if a[0] > 0 else -a
    if a.size == 1:
        return True
    if np.any(a <= 0.0):  # necessary condition (all coefficients of one sign)
        return False
    n = a.size
    width = (n + 1) // 2
    prev = np.zeros(width)
    cur = np.zeros(width)
    prev[: len(a[0::2])] = a[0::2]
    cur[: len(a[1::2])] = a[1::2]
    for _ in range(n - 2):  # rows s^(n-2) .. s^0
        scale = max(np.max(np.abs(prev)), np.max(np.abs(cur)))
        if cur[0] <= rtol * scale:
            return False
        nxt = np.zeros(width)
        nxt[:-1] = (cur[0] * prev[1:] - prev[0] * cur[1:]) / cur[0]
        prev, cur = cur, nxt
    scale = max(np.max(np.abs(prev)), np.max(np.abs(cur)))
    return bool(cur[0] > rtol * scale)


def continuous_stable(loop: ForceLoop, gains: Gains) -> bool:
    """Routh-Hurwitz verdict of the paper's continuous-time loop for any law.

    Direct feedback on a rigid surface has no continuous dynamics; the verdict there is
    the paper's discrete-time one, |K_F| < 1 (5.20).
    """
    if isinstance(gains, ImpedanceGains):
        return routh_hurwitz(char_poly_impedance(loop, gains))
    if isinstance(gains, IntegralGains):
        return routh_hurwitz(char_poly_integral(loop, gains))
    if isinstance(gains, DirectGains):
        if loop.rigid:
            return abs(gains.K_F) < 1.0
        return routh_hurwitz(char_poly_direct(loop, gains))
    raise ConfigError(f"unknown law gains {type(gains).__name__}", key="gains")


def _first_sign_change(A: float, B: float, C: float) -> float:
    """Smallest u > 0 at which q(u) = A u^2 + B u + C (A, C >= 0) stops being > 0.

    0.0 if q is not positive just above 0, inf if q > 0 for every u > 0.
    """
    if C <= 0.0:
        return 0.0 if B < 0.0 or (B == 0.0 and A <= 0.0) else math.inf
    if B >= 0.0:
        return math.inf
    disc = B * B - 4.0 * A * C
    if disc <= 0.0:
        return math.inf
    return 2.0 * C / (-B + math.sqrt(disc))  # the smaller root, without cancellation


def min_stable_d_des(m_eff: float, M_E: float, D_E: float, K_E: float,
                     Kp: float, Kv: float) -> float:
    """Smallest D_des (N s/m) above which impedance force control (5.13) is stable.

    For the cubic of :func:`char_poly_impedance` (all coefficients > 0) Routh-Hurwitz
    reduces to a2 a1 > a3 a0. With u = 1/D_des this is q(u) = A u^2 + B u + C > 0,

        A = Kp^2 M_E D_E,
        B = Kp ((D_E + Kv) D_E + Kp M_E - m_eff K_E),
        C = (D_E + Kv)(K_E + Kp),

    (the M_E K_E terms cancel). q(0) = C > 0 (position control alone is stable); the
    loop first loses stability at the smaller positive root u1 of q, so
    D_des,min = 1/u1 = (-B + sqrt(B^2 - 4AC)) / (2C), and 0.0 when q has no positive
    root (every D_des > 0 stable; always so for K_E = inf). As K_E -> inf,
    D_des,min -> Kp m_eff / (D_E + Kv): stiffer surfaces need larger D_des but the
    bound saturates, and jumps to 0 at K_E = inf (the paper's discontinuity).

    When A > 0 the continuous loop is stable again below 1/u2 (a very small D_des:
    huge integral gain, the environment's own damping takes over). Sampling shrinks
    that window (with the V-3 numbers a sliver is left at dt = 10 us and none at 1 ms),
    so it is ignored here: the result is the boundary of the range containing large D_des.
    Returns inf when no D_des stabilises (only possible with D_E + Kv = 0).
    """
    loop = ForceLoop(m_eff, M_E, D_E, K_E)
    ImpedanceGains(Kp, Kv, 1.0)  # validates Kp, Kv
    if loop.rigid:
        return 0.0
    A = Kp * Kp * M_E * D_E
    B = Kp * ((D_E + Kv) * D_E + Kp * M_E - m_eff * K_E)
    C = (D_E + Kv) * (K_E + Kp)
    u1 = _first_sign_change(A, B, C)
    return 0.0 if math.isinf(u1) else (math.inf if u1 == 0.0 else 1.0 / u1)


def max_stable_kf_integral(m_eff: float, M_E: float, D_E: float, K_E: float) -> float:
    """Smallest K_F > 0 (1/s) at which the (5.23) cubic loses stability; inf if none.

    a2 a1 > a3 a0 for (5.23) is q(K_F) = M_E D_E K_F^2 + (D_E^2 - m_eff K_E) K_F
    + D_E K_E > 0, and the bound is the smaller positive root of q. It exists once
    m_eff K_E > D_E^2 + 2 D_E sqrt(M_E K_E) (i.e. for all but very soft surfaces), falls
    as K_E grows and tends to D_E / m_eff (0 when D_E = 0: then every K_F > 0 is
    unstable on a finite-stiffness surface). For K_E = inf the loop is s + K_F: any
    K_F > 0 is stable in continuous time, the discontinuity the paper points out.
    As for D_des, the continuous loop re-stabilises for very large K_F (above the
    larger root); that window is mostly lost to sampling (none left at 1 ms with the
    V-3 numbers) and is ignored.
    """
    loop = ForceLoop(m_eff, M_E, D_E, K_E)
    if loop.rigid:
        return math.inf
    return _first_sign_change(M_E * D_E, D_E * D_E - m_eff * K_E, D_E * K_E)


# ---- sampled data: the rig ---------------------------------------------------------


def _check_sampling(dt: float, delay: int) -> None:
    _check("dt", dt, lo=0.0, lo_open=True)
    if isinstance(delay, bool) or not isinstance(delay, int | np.integer) or delay < 0:
        raise ConfigError(f"must be an integer >= 0 (samples), got {delay!r}", key="delay")


def _has_memory(gains: Gains) -> bool:
    return not isinstance(gains, DirectGains)


def paper_force(law: str, memory: float, f_E: float, x_E: float, v_E: float,
                g: laws5.ForceGains, dt: float) -> tuple[float, float]:
    """The force commanded along n, as the paper writes each law, sampled every ``dt``:
    ``(memory after the sample, F_E)``; ``memory`` is x_E_des for (5.13), the integral
    for (5.22) and unused for (5.20).

    Written here from the paper, not taken from the controller's code: the predictions
    are then the paper's, and a wrong law in the controller shows as a measurement that
    disagrees instead of moving its own prediction along
    (``tests/test_theory_force.py`` holds the two against each other on random inputs).
    The sampling is the rig's: the desired position or the integral is advanced by one
    forward-Euler step on the sample's f_E, then used.

    - (5.8) with M_des = 0: D_des v_E_des = -(f_E - f_E_des); (5.13) first line:
      F_E = -K_p (x_E - x_E_des) - K_v v_E;
    - (5.20): F_E = K_F (f_E - f_E_des) + f_E_des;
    - (5.22): F_E = f_E_des - K_F int (f_E - f_E_des) dt.
    """
    if law == "force_impedance":
        if g.d_des <= 0:  # (5.8) divides by it
            raise ConfigError("impedance force control needs D_des > 0", key="controller.d_des")
        x_des = memory - dt * (f_E - g.f_des) / g.d_des  # x_des += dt v_E_des, by (5.8)
        return x_des, -g.kp * (x_E - x_des) - g.kv * v_E
    if law == "force_direct":
        return memory, g.k_f * (f_E - g.f_des) + g.f_des
    if law == "force_integral":
        integral = memory + dt * (f_E - g.f_des)
        return integral, g.f_des - g.k_f * integral
    raise ValueError(f"{law!r} is not one of the paper's force laws "
                     f"({', '.join(laws5.NORMAL_FORCE_LAWS)})")


def as_law(gains: Gains) -> tuple[str, laws5.ForceGains]:
    """The law's name and gains for a theory's gains object."""
    if isinstance(gains, ImpedanceGains):
        return ("force_impedance",
                laws5.ForceGains(0.0, d_des=gains.D_des, kp=gains.Kp, kv=gains.Kv))
    if isinstance(gains, IntegralGains):
        return "force_integral", laws5.ForceGains(0.0, k_f=gains.K_F)
    return "force_direct", laws5.ForceGains(0.0, k_f=gains.K_F)


def _step(loop: ForceLoop, gains: Gains, dt: float, delay: int, z: Vec) -> Vec:
    """One sample of the homogeneous loop (f_des = 0), state z at plant state k.

    z = [x, v (finite K_E only), f_k, controller state (x_des or I), queue], where
    the queue holds the commands computed at states k-d .. k-1 (oldest first).
    """
    i = 0
    x = v = 0.0
    if not loop.rigid:
        x, v = z[0], z[1]
        i = 2
    f = z[i]
    i += 1
    c = 0.0
    if _has_memory(gains):
        c = z[i]
        i += 1
    queue = list(z[i:i + delay])
    # the controller at state k, on f_k, x_k, v_k: the paper's law (deviations from the
    # equilibrium, so f_des = 0; every law is affine, so this is exact)
    law, g = as_law(gains)
    c, F = paper_force(law, c, f, x, v, g, dt)
    queue.append(F)
    u = queue.pop(0)  # applied over step k -> k+1 (zero-order hold)
    x, v, f_next = plant_step(loop, dt, x, v, u)
    out = ([] if loop.rigid else [x, v]) + [f_next] + ([c] if _has_memory(gains) else [])
    return np.array(out + queue, dtype=float)


def plant_step(loop: ForceLoop, dt: float, x: float, v: float, u: float
               ) -> tuple[float, float, float]:
    """One plant step along n under the commanded force ``u``: (x, v, f) after it.

    DART's semi-implicit Euler, spring and damper from the step's start; f is the force
    the arm exerts on the surface during the step (the F/T reading of the next state).
    A rigid surface does not move: f = u.
    """
    if loop.rigid:
        return x, v, u
    a = (u - loop.D_E * v - loop.K_E * x) / (loop.m_eff + loop.M_E)
    v = v + dt * a
    return x + dt * v, v, u - loop.m_eff * a


def sampled_matrix(loop: ForceLoop, gains: Gains, dt: float, delay: int = 1) -> Mat:
    """A of z_{k+1} = A z_k for deviations from equilibrium (see :func:`_step`).

    Size: 2 (x, v; finite K_E) + 1 (f) + 1 (x_des or I; not for (5.20)) + delay.
    """
    _check_sampling(dt, delay)
    n = (0 if loop.rigid else 2) + 1 + int(_has_memory(gains)) + delay
    return np.column_stack([_step(loop, gains, dt, delay, e) for e in np.eye(n)])


def sampled_poles(loop: ForceLoop, gains: Gains, dt: float, delay: int = 1) -> NDArray:
    """Eigenvalues of :func:`sampled_matrix`, largest magnitude first."""
    ev = np.linalg.eigvals(sampled_matrix(loop, gains, dt, delay))
    return ev[np.argsort(-np.abs(ev), kind="stable")]


def sampled_radius(loop: ForceLoop, gains: Gains, dt: float, delay: int = 1) -> float:
    """Spectral radius of the sampled loop: < 1 stable, > 1 unstable (per sample)."""
    return float(np.max(np.abs(np.linalg.eigvals(sampled_matrix(loop, gains, dt, delay)))))


def growth_per_sample_direct(K_F: float, delay: int = 1) -> float:
    """Growth factor per sample of (5.20) on a rigid surface: |K_F|^(1/(d+1)).

    The paper's Delta f((N+1)T) = K_F Delta f(NT) with the rig's timing: f_{k+1} is
    the force of step k, which is the command applied in that step, F_{k-d} =
    K_F f_{k-d}; hence z^(d+1) = K_F and all roots have modulus |K_F|^(1/(d+1)). The
    verdict, |K_F| < 1, is the same for every d >= 0: K_F > 1 diverges with any delay,
    and even d = 0 holds one sample of delay, since the force measured at state k+1 is
    the force of the step the command was applied in.
    """
    _check("K_F", K_F)
    _check_sampling(1.0, delay)
    return abs(float(K_F)) ** (1.0 / (delay + 1))


def rigid_integral_max_kf(dt: float, delay: int = 1) -> float:
    """Largest stable K_F (1/s) of (5.22) (or Kp/D_des of (5.14)) on a rigid surface.

    With g = K_F dt the sampled loop is z^d (z - 1) + g = 0 (I_{k+1} = I_k + dt f_k,
    f_{k+1} = -K_F I_{k+1-d}). On |z| = 1, z - 1 = 2i sin(w/2) e^(iw/2) gives
    |g| = 2 sin(w/2) and the phase condition (d + 1/2) w = pi/2, so the loop is stable
    for 0 < g < 2 sin(pi / (4d + 2)): g < 2 for d = 0, g < 1 for d = 1.
    """
    _check_sampling(dt, delay)
    return 2.0 * math.sin(math.pi / (4 * delay + 2)) / dt


def _boundary(unstable: Callable[[float], bool], grid: Vec, rtol: float) -> tuple[float, float]:
    """(last value before the first unstable one, first unstable value) along grid.

    The pair is then narrowed geometrically to ``rtol``; (nan, grid[0]) when grid[0] is
    already unstable and (grid[-1], nan) when no grid value is.
    """
    prev = math.nan
    for val in grid:
        if unstable(float(val)):
            if math.isnan(prev):
                return math.nan, float(val)
            a, b = prev, float(val)
            while abs(b / a - 1.0) > rtol:
                mid = math.sqrt(a * b)
                if unstable(mid):
                    b = mid
                else:
                    a = mid
            return a, b
        prev = float(val)
    return prev, math.nan


def sampled_min_d_des(loop: ForceLoop, Kp: float, Kv: float, dt: float, delay: int = 1,
                      lo: float = 1e-3, hi: float = 1e9, per_decade: int = 12,
                      rtol: float = 1e-4) -> float:
    """Smallest D_des (N s/m) above which the sampled impedance loop is stable.

    Scans a log grid from ``hi`` down for the first unstable D_des, then bisects the
    bracket to ``rtol``. Returns inf when D_des = hi is already unstable (the PD
    position loop itself is, e.g. too stiff a surface for dt) and 0.0 when nothing down
    to ``lo`` is unstable. Instability at D_des above a stable grid value is not looked
    for: the result is the boundary of the stable range that contains ``hi``.
    """
    _check_sampling(dt, delay)
    _check("lo", lo, lo=0.0, lo_open=True)
    _check("hi", hi, lo=lo, lo_open=True)

    def unstable(D: float) -> bool:
        return sampled_radius(loop, ImpedanceGains(Kp, Kv, D), dt, delay) >= 1.0

    n = max(2, round(per_decade * math.log10(hi / lo)) + 1)
    stable_side, unstable_side = _boundary(unstable, np.geomspace(hi, lo, n), rtol)
    if math.isnan(stable_side):
        return math.inf
    if math.isnan(unstable_side):
        return 0.0
    return math.sqrt(stable_side * unstable_side)


def sampled_max_kf_integral(loop: ForceLoop, dt: float, delay: int = 1,
                            lo: float = 1e-6, hi: float = 1e9, per_decade: int = 12,
                            rtol: float = 1e-4) -> float:
    """Smallest K_F (1/s) at which the sampled integral loop (5.22) loses stability.

    Scans a log grid from ``lo`` up for the first unstable K_F, then bisects to
    ``rtol``. Returns 0.0 when K_F = lo is already unstable and inf when nothing up
    to ``hi`` is.
    """
    _check_sampling(dt, delay)
    _check("lo", lo, lo=0.0, lo_open=True)
    _check("hi", hi, lo=lo, lo_open=True)

    def unstable(K: float) -> bool:
        return sampled_radius(loop, IntegralGains(K), dt, delay) >= 1.0

    n = max(2, round(per_decade * math.log10(hi / lo)) + 1)
    stable_side, unstable_side = _boundary(unstable, np.geomspace(lo, hi, n), rtol)
    if math.isnan(stable_side):
        return 0.0
    if math.isnan(unstable_side):
        return math.inf
    return math.sqrt(stable_side * unstable_side)
