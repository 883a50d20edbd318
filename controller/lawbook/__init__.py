"""The book of control laws: what a law is (this module), the paper's laws entered in it
(``paper``), and how the rig finds the one a scenario names (``find``).

A law is one class (:class:`ControlLaw`): its ``name``, its ``Config`` (a msgspec Struct of
its parameters, given in the scenario's ``[controller.params]`` table; unknown keys are
refused), its :meth:`~ControlLaw.step` (the torque for one state) and, optionally, its
:meth:`~ControlLaw.theory` (what a sampled-data model of the loop predicts, so the rig
can hold the run against it). The paper's laws are registered here the same way
(``controller.lawbook.paper``); a user's law comes from their own package, named in a
scenario either as ``controller.law = "pkg.module:Class"`` or by the name an installed
package gives it in the ``forcerig.laws`` entry-point group::

    [project.entry-points."forcerig.laws"]
    my_force = "mypkg.laws:MyForceLaw"

``controller.lawbook.find`` finds a law by the name a scenario gives it.

A law is pure in the sense of the paper's: it gets the state, the measured force and the
controller's model of the arm, and returns a torque. It does no I/O and reads no clock
(``LawInput.t`` is the state's simulation time), so a run replays by feeding the same
inputs. A law that cannot be found, imported or built, or that returns a non-finite
torque, is a :class:`~forcerig.errors.LawError` naming it.
"""

from __future__ import annotations

import inspect
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple, TypeVar

import msgspec
import numpy as np
from numpy.typing import NDArray

from forcerig.errors import LawError

if TYPE_CHECKING:
    from forcerig.controller.arm_model import ArmModel
    from forcerig.controller.config import ControllerSetup

Vec = NDArray[np.float64]

ENTRY_POINT_GROUP = "forcerig.laws"
SPEC = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_]\w*")  # pkg.module:Class


class NoParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The parameters of a law that takes none from ``[controller.params]``."""


@dataclass(frozen=True)
class LawContext:
    """What a law is built with, once, before the run."""

    scen: ControllerSetup  # the controller's view of the scenario (its section, the rates)
    model: ArmModel  # the controller's model of the arm (Pinocchio, with the tool it carries)
    dt: float  # s between states (the plant's step)
    normal: Vec  # unit vector along which the arm pushes on the surface (-environment.normal)


class LawInput(NamedTuple):
    """One state, as a law sees it (a tuple: made once per step, in the 1 kHz loop)."""

    step: int  # the state's plant step
    t: float  # its simulation time, s
    q: Vec  # joint positions, rad (read-only)
    dq: Vec  # joint velocities, rad/s
    f_tip: Vec  # the arm's wrench at the tool tip, world, [N m; N] (zero until tared)
    tared: bool  # the F/T offset is known (a force law should act only from then on)


@dataclass
class LawOutput:
    """One step's result: the torque, the law's error terms (logged), and its status."""

    tau: Vec
    err: Vec = field(default_factory=lambda: np.zeros(0))
    status: str = "ok"


class ControlLaw:
    """A control law of the rig. Subclass it, set ``name`` (and ``Config``), write step.

    ``contact`` says the law controls a contact force: the rig then needs a surface in
    the scenario, and judges the run by its force loop (f -> f_des); otherwise by the
    arm settling. ``theory`` is optional: when it returns a dict with ``"stable"``
    (bool), the rig holds the measured behaviour against it too.
    """

    name: ClassVar[str] = ""
    Config: ClassVar[type[msgspec.Struct]] = NoParams
    contact: ClassVar[bool] = False
    #: the equation this law is, in the paper's numbering, for the docs and the logs
    equation: ClassVar[str] = ""

    def __init__(self, params: Any, ctx: LawContext) -> None:
        self.params = params
        self.ctx = ctx

    def step(self, x: LawInput) -> LawOutput:
        """The torque for state ``x``."""
        raise NotImplementedError

    @classmethod
    def theory(cls, params: Any, scen: Any) -> dict[str, Any] | None:
        """What a model of the loop predicts for ``scen`` (with ``"stable": bool``), or
        None: the rig then judges the run by its measured behaviour alone."""
        return None


BOOK: dict[str, type[ControlLaw]] = {}
L = TypeVar("L", bound=type[ControlLaw])


def register(cls: L) -> L:
    """Class decorator: put a law in the book under its ``name``."""
    check_law_class(cls, cls.name or cls.__name__)
    if not cls.name or SPEC.fullmatch(cls.name) or "." in cls.name:
        raise LawError(f"a registered law needs a plain name, got {cls.name!r}", law=cls.__name__)
    if BOOK.get(cls.name, cls) is not cls:
        raise LawError(f"registered twice ({BOOK[cls.name].__qualname__} and "
                       f"{cls.__qualname__})", law=cls.name)
    BOOK[cls.name] = cls
    return cls


def check_law_class(cls: object, spec: str) -> None:
    """Refuse what cannot be a law: not a ControlLaw class, no step(self, x), a Config that
    is not a msgspec Struct, or a theory that is not a classmethod of (params, scen)."""
    if not (inspect.isclass(cls) and issubclass(cls, ControlLaw)):
        raise LawError(f"{cls!r} is not a subclass of forcerig.controller.lawbook.ControlLaw",
                       law=spec)
    if cls.step is ControlLaw.step:
        raise LawError(f"{cls.__qualname__} does not define step(self, x)", law=spec)
    _arity(cls.step, 2, f"{cls.__qualname__}.step(self, x)", spec)
    _arity(cls.__init__, 3, f"{cls.__qualname__}.__init__(self, params, ctx)", spec)
    if not (inspect.isclass(cls.Config) and issubclass(cls.Config, msgspec.Struct)):
        raise LawError(f"{cls.__qualname__}.Config must be a msgspec.Struct class, got "
                       f"{cls.Config!r}", law=spec)
    theory = inspect.getattr_static(cls, "theory")
    if theory is not inspect.getattr_static(ControlLaw, "theory"):
        if not isinstance(theory, classmethod | staticmethod):
            raise LawError(f"{cls.__qualname__}.theory must be a classmethod "
                           "theory(cls, params, scen)", law=spec)
        _arity(cls.theory, 2, f"{cls.__qualname__}.theory(cls, params, scen)", spec)


def _arity(fn: Callable[..., Any], n: int, want: str, spec: str) -> None:
    try:
        inspect.signature(fn).bind(*range(n))
    except TypeError:
        raise LawError(f"wrong signature {fn.__qualname__}{inspect.signature(fn)}: the rig "
                       f"calls {want}", law=spec) from None


def law_params(cls: type[ControlLaw], table: dict[str, Any], spec: str,
               file: str | None = None) -> Any:
    """``[controller.params]`` as the law's Config: an unknown key or a bad value is a
    LawError naming the key and what is allowed."""
    fields = [f.name for f in msgspec.structs.fields(cls.Config)]
    for key in table:
        if key not in fields:
            raise LawError("unknown parameter; " + (f"{spec} takes: {', '.join(fields)}"
                           if fields else f"{spec} takes none"), law=spec, file=file,
                           key=f"controller.params.{key}")
    try:
        return msgspec.convert(table, cls.Config, strict=False)
    except msgspec.ValidationError as exc:
        where = re.search(r"at `\$\.([\w.]+)", str(exc))
        key = "controller.params" + (f".{where.group(1)}" if where else "")
        raise LawError(str(exc).split(" - at ")[0], law=spec, file=file, key=key) from None


def checked(law: ControlLaw, spec: str, x: LawInput) -> LawOutput:
    """``law.step(x)``, held to its contract: a LawOutput whose tau is n finite numbers,
    one per joint of the arm (as many as q has)."""
    try:
        out = law.step(x)
    except Exception as exc:
        raise LawError(f"step raised {type(exc).__name__}: {exc} (state {x.step})",
                       law=spec) from exc
    if not isinstance(out, LawOutput):
        raise LawError(f"step returned {type(out).__name__}, not a LawOutput", law=spec)
    tau = out.tau
    n = len(x.q)
    if not isinstance(tau, np.ndarray) or tau.shape != (n,):
        raise LawError(f"step's tau must be {n} joint torques, got {np.shape(tau)}", law=spec)
    if not math.isfinite(float(tau.sum())):  # NaN and inf propagate into the sum
        raise LawError(f"step gave a non-finite torque {tau.tolist()} at state {x.step} "
                       f"(t = {x.t:g} s)", law=spec)
    return out
