"""The team simulator, Algorithm 1 end to end, `formation-mpc run` and its files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from formation_mpc.cli import main
from formation_mpc.io import SUMMARY_KEYS, load_run, summarize
from formation_mpc.obstacles import clearance
from formation_mpc.scenario import builtin_names, load_scenario
from formation_mpc.setup import TeamSetup
from formation_mpc.sim import simulate


def _setup(name: str, *overrides: str) -> TeamSetup:
    return TeamSetup.from_scenario(load_scenario(name, list(overrides)))


def test_same_seed_gives_bit_identical_runs() -> None:
    """Message drops draw from the seeded generator: two runs with one seed are identical, another seed is not."""
    setup = _setup("paper-line", "world.duration=2.0", "graph.drop_probability=0.3")
    a = simulate(setup).arrays()
    b = simulate(setup).arrays()
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    c = simulate(_setup("paper-line", "world.duration=2.0", "graph.drop_probability=0.3", "seed=1")).arrays()
    assert not np.array_equal(a["theta"], c["theta"])


@pytest.mark.parametrize("name", builtin_names())
def test_every_builtin_runs_a_few_cycles_with_finite_values(name: str) -> None:
    delta = load_scenario(name).mpc.delta_execute  # 0.4 s; robotarium-line's 0.33 s is 10 Robotarium steps
    setup = _setup(name, f"world.duration={3 * delta}")
    r = simulate(setup)
    assert r.cycle_time.shape == (3,)
    assert r.poses.shape == (-(-3 * setup.steps_per_cycle // setup.log_every) + 1, setup.n_agents, 3)
    for k, v in r.arrays().items():
        if v.dtype.kind == "f" and k not in ("inputs", "min_clearance"):
            assert np.all(np.isfinite(v)), k
    assert r.min_clearance.shape == r.time.shape
    assert r.min_separation.shape == r.time.shape
    if setup.obstacles.shape[0]:
        assert np.all(np.isfinite(r.min_clearance))
    else:
        assert np.all(r.min_clearance == np.inf), "no obstacles: clearance is inf by definition"
    assert np.all(np.isfinite(r.inputs[:-1]))


@pytest.mark.slow
def test_paper_line_holds_agreement_avoids_obstacles_and_reaches_last_waypoint(builtin_run) -> None:
    setup = _setup("paper-line")
    r = builtin_run("paper-line")
    assert r.reached, "the last waypoint is reached"
    assert r.time[-1] < setup.duration
    assert np.all(r.theta_spread < 1e-3), f"max θ disagreement at a switch {r.theta_spread.max(axis=0)}"
    assert np.all(r.leader_spread[:, 0] < 1e-3), "leader position estimates agree to 1 mm"
    assert np.all(r.leader_spread[:, 1] < 1e-3), "leader heading estimates agree to 1 mrad"
    assert clearance(r.poses[:, :, :2], setup.obstacles).min() > 0.0, "no agent enters an obstacle"
    s = summarize(r)
    assert s["formation_mean_distance_m"] < 0.1, "mean formation error below ε"


def test_run_cli_writes_files_with_documented_summary(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    code = main(["run", "paper-line", "--set", "world.duration=0.8", "--out", str(out), "--seed", "3"])
    assert code == 0
    arrays, meta = load_run(out)
    assert meta["seed"] == 3
    assert meta["scenario"]["seed"] == 3
    assert meta["scenario"]["world"]["duration"] == 0.8
    assert arrays["poses"].shape[1:] == (7, 3)
    assert arrays["theta"].shape == (2, 7, 4)
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == set(SUMMARY_KEYS)
    text = capsys.readouterr().out
    assert "final waypoint reached" in text
    assert "max disagreement at switch" in text


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["run", "no-such-scenario"], "no-such-scenario"),
        (["run", "paper-line", "--set", "mpc.horizn=3"], "did you mean 'mpc.horizon'"),
        (["run", "paper-line", "--set", "obstacles[0].radius=-1"], "obstacles[0].radius"),
        (["run", "paper-line", "--set", "world.duration=nan"], "world.duration"),
        (["run", "paper-line", "--optimizer", "magic"], "invalid choice"),
    ],
)
def test_run_cli_bad_input_is_one_line_exit_2(args, needle, capsys) -> None:
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert needle in err
    assert "Traceback" not in err


def test_centralized_optimizer_runs_and_agrees_by_construction(tmp_path) -> None:
    setup = TeamSetup.from_scenario(load_scenario("paper-line", ["world.duration=1.2"]), optimizer="centralized")
    r = simulate(setup)
    np.testing.assert_array_equal(r.theta_spread, 0.0)
    assert np.all(np.isfinite(r.theta))
