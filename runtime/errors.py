"""One exception tree for the rig (STYLE 8).

Bad arguments raise ``ValueError`` (or :class:`ScenarioError`, which is one); everything that
goes wrong while the rig runs is a :class:`RigError`.
"""
from __future__ import annotations


class RigError(Exception):
    """Base of every error the rig raises on purpose."""


class RigInitializationError(RigError):
    """A process, link or tool could not be set up (port in use, FMU build failed, ...)."""


class RigOperationError(RigError):
    """Something failed while the rig was running (a process died, a link broke)."""


class RigTimeoutError(RigError):
    """A process or message did not arrive in time (health, lockstep acknowledgement, inputs)."""


class VveError(RigError):
    """A GNSS trace or a VVE option that cannot be used, with what was wrong."""


class ScenarioError(ValueError):
    """A scenario file is malformed; the message names the file, the key and what was expected."""

    def __init__(self, path: str, key: str, problem: str) -> None:
        self.path, self.key, self.problem = path, key, problem
        super().__init__(f"{path}: {key}: {problem}")
