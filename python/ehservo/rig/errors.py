"""What goes wrong building or running the simulated rig."""

from __future__ import annotations

from typing import Sequence


class RigError(Exception):
    """A rig that cannot be built or run as asked: bad EDS, fault spec, log path or interface."""


class RigConfigError(RigError):
    """The EDS files and rig.toml disagree; ``problems`` lists every disagreement."""

    def __init__(self, problems: Sequence[str]):
        self.problems = list(problems)
        n = len(self.problems)
        super().__init__(f"the EDS files and rig.toml disagree ({n} problem{'s' if n != 1 else ''}):\n  "
                         + "\n  ".join(self.problems))


class FaultSpecError(RigError, ValueError):
    """A fault spec string that does not parse (see ``ehservo.rig.parse_fault``)."""
