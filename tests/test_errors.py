"""The error hierarchy and how the command line reports each kind: usage errors one line and exit 2, run and
I/O failures one line and exit 1, anything else (a bug) its traceback and a request for a report."""

from __future__ import annotations

import numpy as np
import pytest

from formation_mpc import cli
from formation_mpc.errors import (
    REPORT_REQUEST,
    FormationMPCError,
    LimitError,
    RunError,
    RunFileError,
    ScenarioError,
    UsageError,
)
from formation_mpc.runtime.keys import TeamKeyError
from formation_mpc.runtime.node import NodeError
from formation_mpc.runtime.transport import TransportError
from formation_mpc.scenario import ScenarioError as ReExported


def test_hierarchy() -> None:
    for cls in (ScenarioError, RunFileError, LimitError, TeamKeyError):
        assert issubclass(cls, UsageError)
        assert issubclass(cls, ValueError)  # the earlier contract of the loaders
    for cls in (TransportError, NodeError):
        assert issubclass(cls, RunError)
        assert not issubclass(cls, UsageError)
    assert issubclass(UsageError, FormationMPCError)
    assert issubclass(RunError, FormationMPCError)
    assert ReExported is ScenarioError
    assert str(UsageError("two\nlines")) == "two lines"
    assert ScenarioError("x", "a.b").path == "a.b"


def _raise(exc: BaseException):
    def handler(args: object) -> int:
        raise exc

    return handler


@pytest.mark.parametrize(
    ("exc", "code"),
    [
        (UsageError("--thing 3 is bad: use 1..2"), 2),
        (ScenarioError("mpc.horizon = -1: must be > 0", "mpc.horizon"), 2),
        (RunError("node 3 failed"), 1),
        (PermissionError(13, "Permission denied", "/root/x"), 1),
    ],
)
def test_known_errors_are_one_line(monkeypatch, capsys, exc: BaseException, code: int) -> None:
    monkeypatch.setattr(cli, "_cmd_scenarios", _raise(exc))
    assert cli.main(["scenarios"]) == code
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith("formation-mpc scenarios: error: ")
    assert "Traceback" not in err


def test_a_bug_shows_its_traceback_and_asks_for_a_report(monkeypatch, capsys) -> None:
    def broadcast(args: object) -> int:
        np.zeros(3) + np.zeros(4)  # a ValueError that is no user's mistake
        return 0

    monkeypatch.setattr(cli, "_cmd_scenarios", broadcast)
    assert cli.main(["scenarios"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err
    assert "operands could not be broadcast" in err
    assert REPORT_REQUEST in err
