"""DART and Pinocchio must read an arm's URDF the same way, or its run is refused.

The plant simulates the arm with DART and the controller models it with Pinocchio, both
from the rig's URDF of the arm (:class:`forcerig.arm.ArmSpec`). A file the two read
differently (a joint axis or an inertia one of them takes otherwise, say) would make
every run a test of that difference, not of the laws: before a run of a user's arm
starts, M(q) and g(q) are compared at a few configurations drawn within the joints'
limits, and a difference is an :class:`~forcerig.errors.ArmError` naming the file, the
quantity, the configuration and how far apart they are. The built-in arms are held to
the same comparison by the tests (``tests/test_arm.py``), to 1e-9.
"""

from __future__ import annotations

import numpy as np

from forcerig.arm import ArmSpec
from forcerig.errors import ArmError

#: configurations compared, and the tolerance (relative to the largest entry, >= 1)
SAMPLES = 6
TOLERANCE = 1e-8


def disagreement(spec: ArmSpec, samples: int = SAMPLES, seed: int = 0
                 ) -> tuple[str, np.ndarray, float]:
    """The largest difference between DART's and Pinocchio's M(q), g(q) and the flange's
    Jacobian: (what, at which q, how much, relative to max(1, the largest entry))."""
    import dartpy as dart  # the plant's simulator, loaded only for this check

    from forcerig.controller.arm_model import ArmModel
    from forcerig.plant.model import load_arm

    arm = load_arm(dart.simulation.World(), spec=spec)
    model = ArmModel(spec=spec)
    rng = np.random.default_rng(seed)
    lo, hi = np.array(spec.lower), np.array(spec.upper)
    flange = arm.skeleton.getBodyNode(spec.flange)
    worst: tuple[str, np.ndarray, float] = ("", np.zeros(spec.n), 0.0)
    for _ in range(samples):
        q = lo + rng.random(spec.n) * (hi - lo)
        arm.skeleton.setPositions(q)
        arm.skeleton.setVelocities(np.zeros(spec.n))
        pairs = (("M(q)", arm.skeleton.getMassMatrix(), model.mass_matrix(q)),
                 ("g(q)", arm.skeleton.getGravityForces(), model.gravity(q)),
                 ("the flange's Jacobian", flange.getWorldJacobian(np.zeros(3)),
                  model.point_jacobian(q, "flange")))
        for what, a, b in pairs:
            a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
            d = float(np.max(np.abs(a - b))) / max(1.0, float(np.max(np.abs(a))))
            if d > worst[2]:
                worst = (what, q, d)
    return worst


_AGREED: set[str] = set()  # the rig URDFs (their digests) found read alike here


def check_arm_models(spec: ArmSpec) -> None:
    """Refuse a user's arm that DART and Pinocchio read differently (once a process for
    each arm); the built-in arms are held to it by the tests."""
    if spec.builtin or spec.digest in _AGREED:
        return
    what, q, d = disagreement(spec)
    if d > TOLERANCE:
        raise ArmError(f"DART and Pinocchio read the arm differently: {what} at q = "
                       f"{np.round(q, 4).tolist()} differs by {d:.2e} (relative; allowed "
                       f"{TOLERANCE:g})", file=str(spec.file), key="plant.urdf")
    _AGREED.add(spec.digest)
