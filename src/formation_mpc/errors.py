"""The errors formation-mpc raises on purpose, in one hierarchy.

    FormationMPCError                  every error below; its message is one line that says what to do
    ├── UsageError (ValueError)        bad input the user can fix: a flag, a scenario, a file, a size
    │   ├── ScenarioError              a scenario file or --set value (`path` names the field)
    │   ├── RunFileError               a run directory that `plot`, `animate` or a reader cannot use
    │   └── LimitError                 input or work beyond a documented limit (size, depth, team, log budget)
    └── RunError (RuntimeError)        the environment stopped a run: a port in use, a peer that failed, a timeout

The command line prints a `UsageError` as one line and exits 2, a `RunError` (and an `OSError` such as a full
disk) as one line and exits 1. Anything else is a bug: it prints its traceback and asks for a report.

`UsageError` derives from `ValueError` so that code written against the earlier `ValueError` contract keeps
working; catch `UsageError` to tell a user's mistake from a failure inside the package.
"""

from __future__ import annotations


class FormationMPCError(Exception):
    """Base of every error formation-mpc raises on purpose; the message is one line (newlines are folded)."""

    def __init__(self, message: str = "", *args: object) -> None:
        super().__init__(" ".join(str(message).split()), *args)


class UsageError(FormationMPCError, ValueError):
    """Bad input the user can fix (a flag, a scenario, a file); the message names the input, the value and the fix."""


class ScenarioError(UsageError):
    """A scenario that cannot be used; the message is one line naming the field, the value and the fix.

    `path` is the dotted field path (e.g. "obstacles[2].radius") when the error concerns one field.
    """

    def __init__(self, message: str, path: str | None = None) -> None:
        super().__init__(message)
        self.path = path


class RunFileError(UsageError):
    """A run directory (run.npz, run.json) that is missing, unreadable or malformed."""


class LimitError(UsageError):
    """Input or planned work beyond a documented limit (file size, nesting depth, team size, log budget)."""


class RunError(FormationMPCError, RuntimeError):
    """The environment stopped a run (a port in use, a peer process that failed, a bounded wait ran out)."""


#: What the command line prints after the traceback of an error that is not one of the above.
REPORT_REQUEST = (
    "this is a bug in formation-mpc, not a problem with your input: please report it with the command line "
    "and the traceback above"
)

__all__ = [
    "REPORT_REQUEST",
    "FormationMPCError",
    "LimitError",
    "RunError",
    "RunFileError",
    "ScenarioError",
    "UsageError",
]
