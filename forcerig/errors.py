"""The rig's one exception tree.

Every error the rig raises on purpose derives from :class:`RigError`, so a caller can
catch the rig's failures without swallowing programming errors. ``RigTimeoutError``
is also a ``TimeoutError`` (as python-can's ``CanTimeoutError`` is), so generic code
that waits on something can catch either.
"""

from __future__ import annotations


class RigError(Exception):
    """Base of every error the rig raises deliberately."""


class ConfigError(RigError, ValueError):
    """A scenario, override or parameter is invalid.

    The message names the file (when there is one), the key, the bad value and what
    is allowed, so the user can fix it without reading the code.
    """

    def __init__(self, message: str, *, file: str | None = None, key: str | None = None):
        self.file = file
        self.key = key
        self.message = message
        where = ""
        if file:
            where += f"{file}: "
        if key:
            where += f"{key}: "
        super().__init__(where + message)


class BusError(RigError):
    """A transport (Zenoh session or CAN bus) could not be opened or used."""


class ProtocolError(RigError):
    """A message or CAN frame does not follow the rig's wire protocol."""


class ModelError(RigError):
    """The robot model (URDF, parameter set) could not be loaded or is inconsistent."""


class ArmError(ConfigError):
    """The arm a scenario names cannot be run: its URDF is not a serial chain of revolute
    joints from a fixed base to the flange, lacks a link named, has a joint without
    limits or a link without inertia, or DART and Pinocchio read it differently. The
    message names the file and the reason; the CLI exits 2 as for any bad scenario."""


class RigTimeoutError(RigError, TimeoutError):
    """Something the rig waited for (readiness, a lockstep message) did not come."""


class ChildFailedError(RigError):
    """A process of the rig exited or reported a failure during a run."""


class LawError(ConfigError):
    """A control law (``controller.law``) cannot be found, imported, built or run.

    The message names the law as the scenario gave it; a law that failed during a run
    stops it (the controller exits with :data:`LAW_EXIT`), and the CLI exits 2 as for
    any bad scenario.
    """

    def __init__(self, message: str, *, law: str, file: str | None = None,
                 key: str = "controller.law"):
        self.law = law
        self.detail = message  # what is wrong, without the law's name
        super().__init__(f"law {law!r}: {message}", file=file, key=key)


#: the exit code of a controller whose law failed during the run (a LawError)
LAW_EXIT = 3
