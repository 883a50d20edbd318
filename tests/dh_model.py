"""The oracle of the controller's model: the PUMA 560 evaluated from its DH table.

Kinematics and rigid-body dynamics (gravity load, mass matrix, Jacobians) evaluated
directly from the DH table of the robot description (``forcerig/robot.py``) with link
Jacobians, in plain numpy. The controller ran it until it moved to Pinocchio
(``controller/arm_model.py``, built from the URDF); it stays here as an independent
evaluation that ``tests/test_model.py`` holds Pinocchio's model against, to 1e-9. It
does not read the URDF, so a wrong frame or unit in the file shows there.

Sign convention of the dynamics:  M(q) q'' + C(q, q') q' + k(q) = tau, so tau = k(q)
(:meth:`DHModel.gravity`) holds the arm still.  Spatial vectors and Jacobian rows are
ordered [angular; linear] like DART's.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np
import numpy.typing as npt

from forcerig.robot import DEFAULT_TOOL, GRAVITY, NAMED_POINTS, PUMA560, DHLink, Tool, frozen_array

__all__ = ["DHModel"]


# --------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------


class _Kin:
    """Kinematic quantities for one q, shared by the public methods (cached)."""

    __slots__ = ("K", "KO", "T", "Z", "jv", "org", "pc")

    def __init__(self, T, org, Z, K, KO, pc):
        self.T = T  # (7, 4, 4) T_0_j, j = 0..6
        self.org = org  # (7, 3) origins of frames {0}..{6}
        self.Z = Z  # (7, 3) z axes of frames {0}..{6}
        self.K = K  # (18, 3) stacked skew(z_i), i = 0..5: K[3i:3i+3] @ v = z_i x v
        self.KO = KO  # (6, 3) z_i x o_i
        self.pc = pc  # (6, 3) the links' centres of mass, world
        # (6, 3, 6) jv[i, :, j] = z_i x (p_c_j - o_i) if i < j+1 else 0; computed on first
        # use (the mass matrix): the control loop needs only gravity, which does without
        self.jv = None


# Levi-Civita symbol arranged so that (Z @ _EPS).reshape(n, 3, 3)[i] = skew(Z[i]).
_EPS = np.zeros((3, 3, 3))
for _a, _b, _c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _EPS[_a, _b, _c], _EPS[_a, _c, _b] = 1.0, -1.0
_EPS = _EPS.transpose(1, 0, 2).reshape(3, 9).copy()  # [b, (a, c)] = eps_abc
del _a, _b, _c


class DHModel:
    """Kinematics and rigid-body dynamics of a 6R arm given by standard DH links.

    The tool (if any) is rigidly attached to frame {6}; it is lumped into link 6 for the
    dynamics.  All methods take ``q`` as a (6,) array [rad] and return new numpy arrays.

    The last configuration's kinematics are cached, so calling :meth:`gravity`,
    :meth:`mass_matrix` and :meth:`point_jacobian` with the same ``q`` in one control
    step computes forward kinematics once.
    """

    def __init__(
        self,
        links: Sequence[DHLink] = PUMA560,
        tool: Tool | None = DEFAULT_TOOL,
        gravity: Iterable[float] = (0.0, 0.0, -GRAVITY),
    ) -> None:
        links = tuple(links)
        if len(links) != 6 or not all(isinstance(lk, DHLink) for lk in links):
            raise ValueError("links must be 6 DHLink objects")
        self.links: tuple[DHLink, ...] = links
        self.tool: Tool | None = tool
        self.gravity_vector = frozen_array("gravity", list(gravity), (3,))

        self._a = np.array([lk.a for lk in links])
        self._d = np.array([lk.d for lk in links])
        self._offset = np.array([lk.offset for lk in links])
        alpha = np.array([lk.alpha for lk in links])
        self._ca = np.cos(alpha)
        self._sa = np.sin(alpha)
        # Template of the six DH matrices: rows 2 and 3 do not depend on q.
        tpl = np.zeros((6, 4, 4))
        tpl[:, 2, 1] = self._sa
        tpl[:, 2, 2] = self._ca
        tpl[:, 2, 3] = self._d
        tpl[:, 3, 3] = 1.0
        self._tpl = tpl
        self._eye4 = np.eye(4)
        self._phase = np.array([0.0, math.pi / 2])  # cos(x - pi/2) = sin(x)
        self._a_col = self._a[:, None]
        self._flip = np.array([-1.0, 1.0])
        self._casa = np.stack((self._ca, -self._sa), axis=1)[:, None, :]  # (6, 1, 2)

        # Rigid-body parameters per link, with the tool lumped into link 6.
        mass = np.array([lk.mass for lk in links])
        com = np.array([lk.com for lk in links])
        inertia = np.array([lk.inertia for lk in links])
        if tool is not None:
            m6, c6, i6 = mass[5], com[5], inertia[5]
            mt, ct, it = tool.mass, tool.com, tool.inertia
            m = m6 + mt
            c = (m6 * c6 + mt * ct) / m if m > 0.0 else c6
            inertia[5] = i6 + it + _shift(m6, c6 - c) + _shift(mt, ct - c)
            mass[5], com[5] = m, c
        self._mass = mass
        self._com = com
        self._inertia = inertia
        self._mass_sqrt = np.sqrt(mass)  # broadcasts over the link axis of jv
        self._mass_suffix = np.cumsum(mass[::-1])[::-1]  # sum_{j>=i} m_j

        # Named points: link index and homogeneous offset in {j}.
        self._points: dict[str, tuple[int, np.ndarray]] = {}
        for name, (j, off) in NAMED_POINTS.items():
            if name == "tip":
                off = tool.tip if tool is not None else (0.0, 0.0, 0.0)
            self._points[name] = (j, np.array([*off, 1.0]))

        # Index helpers: joint i (0-based, axis z_i through o_i) moves link j iff i <= j.
        self._upper = np.triu(np.ones((6, 6)))[:, None, :]  # [i, 1, j]
        ii, kk = np.meshgrid(np.arange(6), np.arange(6), indexing="ij")
        self._ii, self._kk, self._mx = ii, kk, np.maximum(ii, kk)
        self._cache_key: bytes | None = None
        self._cache: _Kin | None = None

    # ---- kinematics ------------------------------------------------------------------

    @property
    def point_names(self) -> tuple[str, ...]:
        """Names accepted by :meth:`point_position` and :meth:`point_jacobian`."""
        return tuple(self._points)

    def _kin(self, q: npt.ArrayLike) -> _Kin:
        q = np.asarray(q, dtype=float)
        if q.shape != (6,):
            raise ValueError(f"q must have shape (6,), got {q.shape}")
        key = q.tobytes()
        if key == self._cache_key:
            return self._cache  # type: ignore[return-value]
        cs = np.cos((q + self._offset)[:, None] - self._phase)  # (6, 2): cos, sin
        A = self._tpl.copy()
        A[:, 0:2, 0] = cs
        A[:, 0:2, 3] = self._a_col * cs
        A[:, 0:2, 1:3] = (cs[:, ::-1] * self._flip)[:, :, None] * self._casa
        T = np.empty((7, 4, 4))
        T[0] = self._eye4
        t = T[0]
        for j in range(6):
            t = T[j + 1] = t @ A[j]
        org = T[:, :3, 3]
        Z = T[:, :3, 2]
        R = T[1:, :3, :3]
        pc = org[1:] + (R @ self._com[:, :, None])[:, :, 0]  # (6, 3) COM positions in world
        K = (Z[:6] @ _EPS).reshape(18, 3)
        KO = (K.reshape(6, 3, 3) @ org[:6, :, None])[:, :, 0]  # z_i x o_i
        kin = _Kin(T, org, Z, K, KO, pc)
        self._cache_key, self._cache = key, kin
        return kin

    def link_transforms(self, q: npt.ArrayLike) -> list[np.ndarray]:
        """Homogeneous transforms T_0_j (4x4) of the DH frames {0}..{6} in the world."""
        return [t.copy() for t in self._kin(q).T]

    def link_rotation(self, q: npt.ArrayLike, j: int) -> np.ndarray:
        """R_0_j (3x3) of DH frame {j} in the world (one, not all seven transforms)."""
        return self._kin(q).T[j][:3, :3].copy()

    def _point(self, name: str) -> tuple[int, np.ndarray]:
        try:
            return self._points[name]
        except KeyError:
            raise KeyError(f"unknown point {name!r}; known: {sorted(self._points)}") from None

    def point_position(self, q: npt.ArrayLike, name: str) -> np.ndarray:
        """World position (3,) of a named point (see :data:`NAMED_POINTS`)."""
        j, off = self._point(name)
        return self._kin(q).T[j][:3] @ off

    def point_jacobian(self, q: npt.ArrayLike, name: str) -> np.ndarray:
        """Geometric Jacobian (6, 6) of a named point, world coordinates.

        Rows are [angular; linear]: ``[w; v] = J q'`` with ``w`` the angular velocity of
        the point's link and ``v`` the linear velocity of the point.  Same layout as
        DART's ``BodyNode.getWorldJacobian(offset)``.
        """
        j, off = self._point(name)
        kin = self._kin(q)
        p = kin.T[j][:3] @ off
        J = np.zeros((6, 6))
        J[:3, :j] = kin.Z[:j].T
        J[3:, :j] = ((kin.K @ p).reshape(6, 3) - kin.KO)[:j].T  # z_i x (p - o_i)
        return J

    def tip_pose(self, q: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Tool frame pose: (R_0_6 (3, 3), tool tip position (3,)) in the world."""
        j, off = self._point("tip")
        T = self._kin(q).T
        return T[6][:3, :3].copy(), T[j][:3] @ off

    # ---- dynamics --------------------------------------------------------------------

    def mass_matrix(self, q: npt.ArrayLike) -> np.ndarray:
        """Joint-space mass matrix M(q) (6, 6), tool included, no rotor inertia.

        M = sum_j m_j Jv_j^T Jv_j + Jw_j^T R_j I_j R_j^T Jw_j over the links' COM
        Jacobians; the angular columns of link j are the joint axes z_0..z_{j-1}.
        """
        kin = self._kin(q)
        if kin.jv is None:
            jv = (kin.K @ kin.pc.T).reshape(6, 3, 6)
            jv -= kin.KO[:, :, None]
            jv *= self._upper
            kin.jv = jv
        # Linear part: stack sqrt(m_j) Jv_j^T over j into a 6 x 18 matrix X, M = X X^T.
        X = (kin.jv * self._mass_sqrt).reshape(6, 18)
        M = X @ X.T
        # Angular part: Z_i^T S_max(i,k) Z_k with S_m the world inertia of links m..6.
        R = kin.T[1:, :3, :3]
        Iw = R @ self._inertia @ R.transpose(0, 2, 1)
        S = np.cumsum(Iw[::-1], axis=0)[::-1]
        Z = kin.Z[:6]
        Q = Z @ S @ Z.T  # (6, 6, 6): Q[m] = Z S_m Z^T
        M += Q[self._mx, self._ii, self._kk]
        return M

    def gravity(self, q: npt.ArrayLike) -> np.ndarray:
        """Gravity load k(q) (6,) [N m]: the joint torques that hold the arm still.

        k = dV/dq = -sum_j m_j Jv_j^T g, with g the gravity vector (0, 0, -9.81). Column i
        of Jv_j is z_i x (p_c_j - o_i) for the links j >= i, so the sum over j is
        z_i x r_i with r_i = sum_{j>=i} m_j p_c_j - (sum_{j>=i} m_j) o_i: suffix sums, O(n),
        no Jacobians (they were most of the controller's kinematics per step).
        """
        kin = self._kin(q)
        mp = np.cumsum((self._mass[:, None] * kin.pc)[::-1], axis=0)[::-1]  # sum_{j>=i} m_j p_j
        r = mp - self._mass_suffix[:, None] * kin.org[:6]
        f = (kin.K @ r.T).reshape(6, 3, 6)[np.arange(6), :, np.arange(6)]  # z_i x r_i
        return -(f @ self.gravity_vector)


def _shift(m: float, r: np.ndarray) -> np.ndarray:
    """Parallel-axis term: inertia of point mass m at offset r about the origin."""
    return m * (float(r @ r) * np.eye(3) - np.outer(r, r))
