"""Scenario files: validation messages, resolution into the arrays the code uses, round trips, overrides,
and the geometry of the built-in scenarios (clear starts, connected graphs, passable obstacle field)."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math

import numpy as np
import pytest
import yaml

from formation_mpc import formation
from formation_mpc.obstacles import FieldParams
from formation_mpc.scenario import (
    THETA_NAMES,
    Scenario,
    ScenarioError,
    apply_overrides,
    builtin_names,
    builtin_text,
    load_scenario,
    parse_scenario,
    parse_yaml,
    with_overrides,
)

MINIMAL = {"waypoints": {"points": [[5.0, 0.0]]}}


def _error(fn, *args) -> str:
    with pytest.raises(ScenarioError) as info:
        fn(*args)
    message = str(info.value)
    assert "\n" not in message
    assert isinstance(info.value, ValueError)
    return message


# ------------------------------------------------------------------------------------------- bad inputs

BAD_OVERRIDES = [
    # wrong types
    (["mpc.horizon=soon"], "mpc.horizon = 'soon': must be a number > 0"),
    (["seed=yes"], "seed = true: must be an integer >= 0"),
    (["optimizer.rounds=2.5"], "optimizer.rounds = 2.5: must be an integer >= 1"),
    (
        ["optimizer.agreement_rounds=40"],
        "optimizer.agreement_rounds = 40: must be an integer >= 0 and < optimizer.rounds",
    ),
    (["mpc.weights=3"], "mpc.weights = 3: must be a mapping"),
    (["mpc.free=Psi"], "mpc.free = 'Psi': must be a list of parameter names"),
    (["waypoints.points=[[1, a]]"], "waypoints.points[0] = [1, 'a']: must be a list [x, y] of finite numbers"),
    (["leader.initial=[0, 0]"], "leader.initial = [0, 0]: must be a list [x, y, psi]"),
    (["agents.initial=grid"], "agents.initial = 'grid': must be 'formation' or a list of 7 poses"),
    (["graph.kind=rang"], "graph.kind = 'rang': must be one of range, knn, complete, file; did you mean 'range'?"),
    (["optimizer.method=central"], "must be one of pi, centralized; did you mean 'centralized'?"),
    (["formation.shape=lin"], "formation.shape = 'lin': must be one of line, gt, wedge, grid, circle, offsets"),
    # negative or zero where positive is required
    (["obstacles[2].radius=-0.5"], "obstacles[2].radius = -0.5: must be a number > 0"),
    (["waypoints.radius=0"], "waypoints.radius = 0: must be a number > 0"),
    (["agents.limits.eps=[0.1, 0.1, 0.1, 0.1, 0.1, 0.1, -1]"], "agents.limits.eps[6] = -1: must be a number > 0"),
    (["mpc.weights.goal=-1"], "mpc.weights.goal = -1: must be a number >= 0"),
    (["agents.initial_noise=[-0.1, 0]"], "agents.initial_noise = [-0.1, 0.0]: standard deviations must be >= 0"),
    (["graph.drop_probability=1"], "graph.drop_probability = 1: must be a number >= 0 and < 1"),
    # NaN and inf
    (["mpc.dt=.nan"], "mpc.dt = nan: must be a finite number > 0"),
    (["world.duration=.inf"], "world.duration = inf: must be a finite number > 0"),
    (["world.start_time=-5"], "world.start_time = -5: must be a number > 0"),
    (["world.start_time=soon"], "world.start_time = 'soon': must be a number > 0"),
    (["obstacles[0].center=[.nan, 0]"], "obstacles[0].center = [nan, 0]: must be a list [x, y] of finite numbers"),
    # unknown keys, with the nearest known key
    (["mpc.horizn=3"], "unknown key 'mpc.horizn'; did you mean 'mpc.horizon'?"),
    (["obstacles[0].radus=1"], "unknown key 'obstacles[0].radus'; did you mean 'obstacles[0].radius'?"),
    (["horizon=3"], "unknown key 'horizon'; did you mean 'mpc.horizon'?"),
    (["optimizer.kG=1"], "unknown key 'optimizer.kG'; did you mean 'optimizer.k_G'?"),
    (["world.zzz=1"], "unknown key 'world.zzz'; known keys: duration, plant_dt, bounds"),
    # empty formation
    (["formation.shape=offsets", "formation.offsets=[]"], "formation.offsets = []: must be a non-empty list"),
    (["formation.count=0"], "formation.count = 0: must be an integer >= 1"),
    (["formation.shape=offsets"], "formation.offsets is required when formation.shape = offsets"),
    (["formation.shape=offsets", "formation.offsets=[[0, 0], [0, 0]]"], "agents 0 and 1 share the point"),
    # mismatched counts
    (["agents.count=5"], "agents.count = 5: must equal the number of formation offsets (7)"),
    (["agents.limits.v_max=[1, 1]"], "agents.limits.v_max = [1, 1]: must be a number or a list of 7 numbers"),
    (["agents.initial=[[0, 0, 0]]"], "agents.initial = [[0, 0, 0]]: must be 'formation' or a list of 7 poses"),
    (["formation.shape=gt", "formation.count=7"], "formation.count = 7: shape gt has 16 agents"),
    (["formation.shape=offsets", "formation.offsets=[[0, 0], [1, 0]]", "formation.count=3"], "must equal the number"),
    # free parameters, bounds, schema version
    (["mpc.free=[Psi, gama]"], "mpc.free[1] = 'gama': must be one of Psi, gamma, v_l, omega_l; did you mean 'gamma'?"),
    (["mpc.free=[Psi, Psi]"], "mpc.free = ['Psi', 'Psi']: lists 'Psi' twice"),
    (["mpc.bounds.gamma=[2, 1]"], "mpc.bounds.gamma = [2, 1]: lo must be <= hi"),
    (["mpc.bounds.gamma=[0, 1]"], "mpc.bounds.gamma = [0.0, 1.0]: lo must be > 0"),
    (["leader.gamma=3"], "leader.gamma = 3.0: must lie within mpc.bounds.gamma = [0.3, 2] (gamma is free)"),
    (["schema_version=2"], "schema_version = 2: must be 1"),
    # timing that does not fit the steps
    (["mpc.dt=0.03"], "mpc.dt = 0.03: must divide mpc.horizon = 4 into a whole number of steps"),
    (["mpc.delta_execute=0.405"], "mpc.delta_execute = 0.405: must be a whole number of world.plant_dt = 0.01 steps"),
    (["mpc.delta_execute=5"], "mpc.delta_execute = 5: must be a number > 0 and <= 4"),
    # cross-section checks
    (["graph.kind=file"], "graph.file is required when graph.kind = file"),
    (["graph.file=no-such-links.txt"], "graph.file = 'no-such-links.txt': file not found"),
    (
        ["obstacles[0]={center: [0, 0], radius: 0.2}"],
        "agents.initial: agent 3 starts at [0.0, 0.0], inside obstacles[0]",
    ),
    (["world.bounds=[0, 1, 0, 1]"], "agent 0 starts at [0.0, -1.5], outside world.bounds"),
    (["world.bounds=[1, 0, 0, 1]"], "world.bounds = [1, 0, 0, 1]: must be [xmin, xmax, ymin, ymax] with xmin < xmax"),
    (["waypoints.points=[]"], "waypoints.points = []: must be a non-empty list of points [x, y]"),
    (["obstacles[0]={radius: 1}"], "obstacles[0].center is required"),
]


@pytest.mark.parametrize(("overrides", "expected"), BAD_OVERRIDES, ids=[" ".join(o) for o, _ in BAD_OVERRIDES])
def test_bad_value_names_field_value_and_fix(overrides, expected):
    message = _error(load_scenario, "paper-line", overrides)
    assert expected in message
    # the message names its source: the --set that wrote the bad field, else the file
    assert "(from --set " in message or message.startswith("paper-line.yaml: ")


BAD_OVERRIDE_SYNTAX = [
    ("mpc", "bad override 'mpc': expected KEY=VALUE"),
    ("a..b=1", "bad override 'a..b=1': 'a..b' is not a field path"),
    ("=1", "bad override '=1': expected KEY=VALUE"),
    ("mpc.horizon=[1", "bad override 'mpc.horizon=[1': the value is not a YAML value"),
    ("obstacles[12].radius=1", "cannot set 'obstacles[12].radius': obstacles has 10 entries (indices 0..9, or 10"),
    ("seed.x=1", "cannot set 'seed.x': seed is 0, not a mapping"),
    ("obstacles.radius=1", "a list; use an index like obstacles[0].radius"),
    ("mpc[0]=1", "cannot set 'mpc[0]': mpc is {"),
]


@pytest.mark.parametrize(("override", "expected"), BAD_OVERRIDE_SYNTAX)
def test_bad_override_path_or_value(override, expected):
    assert expected in _error(load_scenario, "paper-line", [override])


BAD_MAPPINGS = [
    ({}, "waypoints.points is required"),
    ({"waypoints": {"pints": [[1, 0]]}}, "unknown key 'waypoints.pints'; did you mean 'waypoints.points'?"),
    ({**MINIMAL, "obstacles": {"center": [1, 1], "radius": 1}}, "obstacles = {center: [1, 1], radius: 1}: must be a"),
    ({**MINIMAL, "obstacles": [[1, 1, 0.5]]}, "obstacles[0] = [1, 1, 0.5]: must be a mapping"),
    ({**MINIMAL, "world": [1, 2]}, "world = [1, 2]: must be a mapping"),
    ({**MINIMAL, "name": 3}, "name = 3: must be a string"),
    ({**MINIMAL, "schema_version": "1"}, "schema_version = '1': must be 1"),
    ({**MINIMAL, "schema_version": True}, "schema_version = true: must be 1"),
    ({**MINIMAL, "field": {"d_inf": 0}}, "field.d_inf = 0: must be a number > 0"),
    ({**MINIMAL, "agents": {"limits": {"omega_max": [1.0] * 8}}}, "list of 7 numbers (one per agent), got 8"),
]


@pytest.mark.parametrize(("raw", "expected"), BAD_MAPPINGS)
def test_bad_mapping(raw, expected):
    assert expected in _error(parse_scenario, raw)


BAD_FILES = [
    ("name: x\nmpc:\n  horizon: 4\n   dt: 3\n", ":4:6: invalid YAML: mapping values are not allowed here"),
    ("name: x\nmpc: {}\nmpc: {}\n", ":3:1: invalid YAML: duplicate key 'mpc'"),
    ("waypoints:\n\tpoints: [[1, 2]]\n", ":2:1: invalid YAML: found character '\\t'"),
    ("- 1\n- 2\n", ": the document must be a mapping of sections"),
    ("waypoints: {points: [[3, 0]]}\nmpc: {horizon: -1}\n", ".yaml: mpc.horizon = -1: must be a number > 0"),
    ("schema_version: 7\n", ".yaml: schema_version = 7: must be 1"),
]


@pytest.mark.parametrize(("text", "expected"), BAD_FILES)
def test_bad_file_names_file_and_line(tmp_path, text, expected):
    path = tmp_path / "s.yaml"
    path.write_text(text)
    message = _error(load_scenario, str(path))
    assert message.startswith(str(path))
    assert expected in message


def test_unreadable_file_and_unknown_builtin(tmp_path):
    assert "scenario file" in _error(load_scenario, str(tmp_path / "none.yaml"))
    assert "not found" in _error(load_scenario, str(tmp_path / "none.yaml"))
    assert "is a folder" in _error(load_scenario, str(tmp_path))
    message = _error(load_scenario, "paper-lin")
    assert "unknown scenario 'paper-lin'; did you mean 'paper-line'?" in message
    assert all(name in message for name in builtin_names())
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00bad")
    assert "cannot read scenario file" in _error(load_scenario, str(tmp_path / "bin.yaml"))


# ------------------------------------------------------------------------------------------- resolution


def test_defaults_map_onto_the_code_defaults():
    sc = parse_scenario(MINIMAL)
    assert sc.n_agents == 7
    np.testing.assert_array_equal(sc.offsets(), formation.line(7, 0.5))
    assert sc.field_params() == FieldParams()
    np.testing.assert_array_equal(sc.rho(), [1, 1, 1, 1, 0])
    np.testing.assert_array_equal(sc.free_mask(), [True, True, False, True])
    np.testing.assert_array_equal(sc.bounds_array(), [[-math.pi, math.pi], [0.3, 2.0], [0.0, 1.0], [-1.0, 1.0]])
    np.testing.assert_array_equal(sc.limits(), np.tile([0.1, 1.5, 1.0, 4.0, np.inf, 0.0], (7, 1)))
    np.testing.assert_array_equal(sc.theta0(), [0.0, 1.0, 0.5, 0.0])
    assert sc.obstacles_array().shape == (0, 3)
    assert (sc.mpc.horizon, sc.mpc.dt, sc.mpc.delta_execute, sc.world.plant_dt) == (4.0, 0.05, 0.4, 0.01)
    assert (sc.optimizer.k_G, sc.optimizer.k_P, sc.optimizer.k_I, sc.optimizer.rounds) == (1.0, 2.5, 1.5, 40)
    assert sc.graph == type(sc.graph)(kind="range", range=2.0, k=6, file=None, drop_probability=0.0)
    assert sc.name == "scenario"


def test_per_agent_limits_and_explicit_offsets():
    offsets = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]
    raw = {
        **MINIMAL,
        "formation": {"shape": "offsets", "offsets": offsets},
        "agents": {"limits": {"v_max": [0.5, 0.6, 0.7], "eps": 0.2}},
    }
    sc = parse_scenario(raw)
    np.testing.assert_array_equal(sc.offsets(), offsets)
    assert sc.n_agents == sc.formation.count == 3
    np.testing.assert_array_equal(sc.limits()[:, 2], [0.5, 0.6, 0.7])
    np.testing.assert_array_equal(sc.limits()[:, 0], [0.2, 0.2, 0.2])
    assert sc.limits().shape == (3, 6)


def test_gt_resolves_to_16_agents_and_listed_initial_poses():
    poses = [[float(i), 0.0, 0.1 * i] for i in range(16)]
    sc = parse_scenario({**MINIMAL, "formation": {"shape": "gt"}, "agents": {"initial": poses}})
    assert sc.n_agents == sc.formation.count == 16
    np.testing.assert_array_equal(sc.offsets(), formation.gt())
    np.testing.assert_array_equal(sc.initial_poses(), poses)


def test_start_poses_are_desired_points_of_the_leader_pose_plus_seeded_noise():
    raw = {**MINIMAL, "leader": {"initial": [1.0, 2.0, 0.7], "Psi": 0.3, "gamma": 0.8}}
    sc = parse_scenario(raw)
    tau = sc.offsets()
    a = 0.7 + 0.3
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    expected = 0.8 * tau @ R.T + [1.0, 2.0]
    np.testing.assert_allclose(sc.initial_poses()[:, :2], expected, atol=1e-12)
    np.testing.assert_array_equal(sc.initial_poses()[:, 2], 0.7)

    noisy = sc.replace(agents=dataclasses.replace(sc.agents, initial_noise=(0.1, 0.2)))
    first, again = noisy.initial_poses(), noisy.initial_poses()
    np.testing.assert_array_equal(first, again)
    other = noisy.replace(seed=1).initial_poses()
    assert not np.array_equal(first, other)
    spread = first - sc.nominal_poses()
    assert 0.0 < np.abs(spread[:, :2]).max() < 0.1 * 6
    assert 0.0 < np.abs(spread[:, 2]).max() < 0.2 * 6


def test_yaml_numbers_with_exponents_are_floats():
    assert parse_yaml("a: 1e-3\nb: 2E5\nc: -1.5e+2\nd: 3\n") == {"a": 1e-3, "b": 2e5, "c": -150.0, "d": 3}


def test_graph_file_resolves_relative_to_the_scenario_file(tmp_path):
    (tmp_path / "links.txt").write_text("0 1\n")
    (tmp_path / "s.yaml").write_text("waypoints: {points: [[3, 0]]}\ngraph: {kind: file, file: links.txt}\n")
    sc = load_scenario(str(tmp_path / "s.yaml"))
    assert sc.graph.file == str((tmp_path / "links.txt").resolve())
    assert sc.name == "s"


# ------------------------------------------------------------------------------------------- built-ins


@pytest.fixture(params=["paper-line", "paper-gt", "open-field"])
def builtin(request) -> Scenario:
    return load_scenario(request.param)


def test_builtin_list():
    assert builtin_names() == ["open-field", "paper-gt", "paper-line", "robotarium-line", "scale-demo"]


def test_builtin_resolves(builtin):
    sc = builtin
    n = sc.n_agents
    assert sc.offsets().shape == (n, 2)
    assert np.all(np.isfinite(sc.offsets()))
    np.testing.assert_array_equal(sc.offsets(), formation.shape(sc.formation.shape, n, sc.formation.spacing))
    limits = sc.limits()
    assert limits.shape == (n, 6)
    assert np.all(limits[:, :5] > 0)
    assert np.all(limits[:, 5] >= 0)
    assert isinstance(sc.field_params(), FieldParams)
    assert sc.rho().shape == (5,)
    assert np.all(sc.rho() >= 0)
    assert sc.free_mask().shape == (4,)
    assert sc.free_mask().dtype == bool
    b = sc.bounds_array()
    assert b.shape == (4, 2)
    assert np.all(b[:, 0] <= b[:, 1])
    theta = sc.theta0()
    free = sc.free_mask()
    assert np.all((theta[free] >= b[free, 0]) & (theta[free] <= b[free, 1]))
    assert sc.initial_poses().shape == (n, 3)
    assert sc.name in builtin_text(sc.name)


def test_builtin_round_trips(builtin):
    data = builtin.to_dict()
    assert parse_scenario(data) == builtin
    assert parse_scenario(json.loads(json.dumps(data))) == builtin  # the run's JSON sidecar
    assert parse_scenario(yaml.safe_load(yaml.safe_dump(data))) == builtin
    assert data["schema_version"] == 1
    assert data["agents"]["count"] == builtin.n_agents


def test_paper_builtins_match_the_paper_setup():
    line, gt = load_scenario("paper-line"), load_scenario("paper-gt")
    assert (line.n_agents, gt.n_agents) == (7, 16)
    assert line.obstacles == gt.obstacles
    assert line.waypoints == gt.waypoints
    for sc in (line, gt):
        np.testing.assert_array_equal(sc.free_mask(), [True, True, False, True])  # v_l held (footnote 2)
        np.testing.assert_array_equal(sc.rho(), [1, 1, 1, 1, 0])
        assert sc.leader.v_l == 0.5
        assert 10 <= len(sc.obstacles) <= 12
        assert all(0.3 <= o.radius <= 0.8 for o in sc.obstacles)
    open_field = load_scenario("open-field")
    assert open_field.obstacles == ()
    assert open_field.free_mask().all()
    np.testing.assert_array_equal(open_field.rho(), [0, 1, 1, 1, 1])
    assert open_field.formation.shape == "wedge"
    assert open_field.n_agents == 5


def _clearance(points: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """Distance of each point (..., 2) to the nearest obstacle surface; inf without obstacles."""
    if obstacles.shape[0] == 0:
        return np.full(points.shape[:-1], np.inf)
    return (np.linalg.norm(points[..., None, :] - obstacles[:, :2], axis=-1) - obstacles[:, 2]).min(axis=-1)


def _desired(tau, q_l, psi_l, Psi, gamma):
    """q_fd = R(ψ_l + Ψ) γ τ + q_l for arrays of Psi and gamma (broadcast), written out with NumPy."""
    a = np.asarray(psi_l + Psi)[..., None]
    g = np.asarray(gamma)[..., None]
    x = g * (np.cos(a) * tau[:, 0] - np.sin(a) * tau[:, 1]) + q_l[0]
    y = g * (np.sin(a) * tau[:, 0] + np.cos(a) * tau[:, 1]) + q_l[1]
    return np.stack([x, y], axis=-1)


def test_builtin_starts_are_clear_of_obstacles(builtin):
    sc = builtin
    x, y, psi = sc.leader.initial
    starts = _desired(sc.offsets(), np.array([x, y]), psi, sc.leader.Psi, sc.leader.gamma)
    fp = sc.field_params()
    # clear by more than the field's and the cost's bands: nothing acts on the team at t = 0
    assert _clearance(starts, sc.obstacles_array()).min() > fp.margin + max(fp.d_inf, fp.d_cost)
    assert _clearance(sc.waypoints_array(), sc.obstacles_array()).min() > sc.waypoints.radius


def test_builtin_range_graph_of_nominal_offsets_is_connected(builtin):
    sc = builtin
    assert sc.graph.kind == "range"
    tau = sc.offsets()
    adjacency = np.linalg.norm(tau[:, None] - tau[None], axis=-1) <= sc.graph.range
    reached = np.zeros(sc.n_agents, dtype=bool)
    reached[0] = True
    for _ in range(sc.n_agents):
        reached = reached | adjacency[reached].any(axis=0)
    assert reached.all()


def _path_samples(sc: Scenario, step: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Leader positions (S, 2) along the polyline start -> waypoints, and the heading of each segment (S,)."""
    corners = np.vstack([sc.leader_pose0()[:2], sc.waypoints_array()])
    points, headings = [], []
    for a, b in itertools.pairwise(corners):
        n = int(np.ceil(np.linalg.norm(b - a) / step))
        s = np.linspace(0.0, 1.0, n + 1)[:, None]
        points.append(a + s * (b - a))
        headings.append(np.full(n + 1, math.atan2(*(b - a)[::-1])))
    return np.concatenate(points), np.concatenate(headings)


@pytest.mark.parametrize("name", ["paper-line", "paper-gt"])
def test_paper_obstacle_field_is_passable_but_not_as_is(name):
    """Along the waypoint path some (Ψ, γ) within bounds keeps every desired point clear by the field's margin
    plus 0.2 m, while the nominal formation (Ψ = 0, γ = 1) would enter an obstacle's margin: the team must adapt."""
    sc = load_scenario(name)
    tau, obstacles, b = sc.offsets(), sc.obstacles_array(), sc.bounds_array()
    Psi, gamma = np.meshgrid(np.linspace(-math.pi / 2, math.pi / 2, 13), np.linspace(b[1, 0], 1.0, 15))
    points, headings = _path_samples(sc)
    lengths = np.linalg.norm(np.diff(np.vstack([sc.leader_pose0()[:2], sc.waypoints_array()]), axis=0), axis=1)
    assert 20.0 <= lengths.sum() <= 30.0
    assert sc.world.duration >= 1.3 * lengths.sum() / sc.leader.v_l
    best, nominal = [], []
    for q, psi in zip(points, headings, strict=True):
        clear = _clearance(_desired(tau, q, psi, Psi, gamma), obstacles).min(axis=-1)  # (grid)
        best.append(clear.max())
        nominal.append(_clearance(_desired(tau, q, psi, 0.0, 1.0), obstacles).min())
    assert min(best) > sc.field.margin + 0.2
    assert min(nominal) < sc.field.margin


# ------------------------------------------------------------------------------------------- overrides


def test_apply_overrides_sets_nested_values_and_leaves_input_alone():
    raw = {"mpc": {"horizon": 4.0}, "obstacles": [{"center": [1, 1], "radius": 0.5}]}
    out = apply_overrides(
        raw,
        [
            "mpc.weights.goal=1",
            "obstacles[0].radius=0.25",
            "obstacles[1]={center: [2, 2], radius: 0.3}",
            "waypoints.points=[[1, 2]]",
            "optimizer.step=1e-3",
            "world.bounds=null",
        ],
    )
    assert raw == {"mpc": {"horizon": 4.0}, "obstacles": [{"center": [1, 1], "radius": 0.5}]}
    assert out["mpc"] == {"horizon": 4.0, "weights": {"goal": 1}}
    assert out["obstacles"] == [{"center": [1, 1], "radius": 0.25}, {"center": [2, 2], "radius": 0.3}]
    assert out["waypoints"] == {"points": [[1, 2]]}
    assert out["optimizer"]["step"] == 1e-3
    assert out["world"]["bounds"] is None


def test_overrides_change_the_loaded_scenario():
    sc = load_scenario("paper-line", ["mpc.weights.goal=1", "obstacles=[]", "waypoints.points=[[1,2]]", "seed=5"])
    assert sc.rho()[4] == 1.0
    assert sc.obstacles == ()
    assert sc.obstacles_array().shape == (0, 3)
    np.testing.assert_array_equal(sc.waypoints_array(), [[1.0, 2.0]])
    assert sc.seed == 5
    later = load_scenario("paper-line", ["mpc.horizon=2", "mpc.horizon=3"])
    assert later.mpc.horizon == 3.0
    assert with_overrides(load_scenario("paper-line"), ["optimizer.rounds=80"]).optimizer.rounds == 80


def test_scenario_is_frozen_and_replace_validates_again():
    sc = load_scenario("paper-line")
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.seed = 3  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.mpc.horizon = 1.0  # type: ignore[misc]
    assert sc.replace(seed=3).seed == 3
    assert sc.seed == 0
    assert sc.replace(seed=3).replace(seed=0) == sc
    smaller = dataclasses.replace(sc.formation, count=5)
    message = _error(lambda: sc.replace(formation=smaller))
    assert "agents.count = 7: must equal the number of formation offsets (5)" in message


def test_theta_names_order_matches_arrays():
    sc = parse_scenario({**MINIMAL, "leader": {"Psi": 0.1, "gamma": 0.9, "v_l": 0.4, "omega_l": 0.2}})
    np.testing.assert_array_equal(sc.theta0(), [getattr(sc.leader, n) for n in THETA_NAMES])
    np.testing.assert_array_equal(sc.theta0(), [0.1, 0.9, 0.4, 0.2])
