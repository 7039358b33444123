"""Robot-to-robot safety: the filter keeps every pair at least the minimum distance apart from poses alone, changes
no command that needs no change, keeps the limits, equals its NumPy twin; the separation term's gradient is exact;
the scenario section; and teams that came close without it keep the distance with it."""

from __future__ import annotations

import numpy as np
import pytest

from formation_mpc import backend, simulate
from formation_mpc.follower import limits_array
from formation_mpc.obstacles import FieldParams
from formation_mpc.plant import Unicycle
from formation_mpc.safety import (
    NeighbourCache,
    SafetyParams,
    extrapolate,
    filter_commands,
    neighbour_lists,
    separation_cost,
    separation_pairs,
    team_filter,
)
from formation_mpc.scenario import ScenarioError, load_scenario
from formation_mpc.setup import TeamSetup

PARAMS = SafetyParams(0.1, 10.0)
DT = 0.01


def _crowd(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n robots on a jittered grid 0.3 m apart, headings random."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n] * 0.3
    xy = grid + rng.uniform(-0.08, 0.08, (n, 2))
    return np.c_[xy, rng.uniform(-np.pi, np.pi, n)], rng


def _drive(poses: np.ndarray, targets: np.ndarray, limits: np.ndarray, steps: int, safe: bool) -> float:
    """Robots driven straight at their targets (through each other) for `steps` plant steps; the closest pair."""
    plant, closest = Unicycle(), np.inf
    for _ in range(steps):
        to = targets - poses[:, :2]
        ang = np.arctan2(to[:, 1], to[:, 0]) - poses[:, 2]
        err = np.arctan2(np.sin(ang), np.cos(ang))
        u = np.c_[np.clip(np.linalg.norm(to, axis=1), 0, 1) * np.cos(err).clip(0), 4.0 * err]
        u = np.clip(u, -limits[:, 2:4], limits[:, 2:4])
        if safe:
            u = team_filter(poses, u, limits, PARAMS, DT)
        poses = plant.step(poses, u, DT)
        d = np.linalg.norm(poses[:, None, :2] - poses[None, :, :2], axis=-1) + np.eye(len(poses)) * 1e9
        closest = min(closest, float(d.min()))
    return closest


def test_robots_driven_through_each_other_never_come_closer_than_the_distance() -> None:
    poses, rng = _crowd(30, seed=0)
    limits = limits_array(0.1, 1.5, 1.0, 4.0, len(poses))
    targets = poses[rng.permutation(len(poses)), :2]  # everyone crosses the crowd
    assert _drive(poses, targets, limits, 400, safe=False) < PARAMS.distance  # they would collide
    assert _drive(poses, targets, limits, 400, safe=True) >= PARAMS.distance


def test_a_command_that_needs_no_change_is_kept_bitwise_and_the_limits_hold() -> None:
    poses, rng = _crowd(40, seed=1)
    u = np.c_[rng.uniform(-0.2, 0.2, 40), rng.uniform(-2.0, 2.0, 40)]
    limits = limits_array(0.1, 1.5, 0.3, 4.0, 40, 0.3, 0.05)
    _, count = neighbour_lists(poses[:, :2], 0.5)
    assert count.max() > 0
    for steer in (False, True):
        slow = SafetyParams(0.1, 1.0, steer)  # a slow barrier: some robots must slow down (or turn)
        out = team_filter(poses, u, limits, slow, DT)
        far = SafetyParams(0.01, 10.0, steer)  # a distance every pair is far beyond, and slow robots: nothing binds
        np.testing.assert_array_equal(team_filter(poses, u * 0.01, limits, far, DT), u * 0.01)
        changed = np.any(out != u, axis=1)
        assert 0 < changed.sum() < 40
        assert np.all(np.abs(out[:, 0]) + 0.05 * np.abs(out[:, 1]) <= 0.3 + 1e-12)  # the wheels
        assert np.all(np.abs(out) <= [0.3, 4.0])
        if not steer:
            np.testing.assert_array_equal(out[:, 1], u[:, 1])  # ω kept
            assert np.all(np.abs(out[changed, 0]) < np.abs(u[changed, 0]))  # v only reduced
        else:
            assert np.any(out[:, 1] != u[:, 1])  # some turn


def _drive_eps(poses: np.ndarray, targets: np.ndarray, params: SafetyParams | None, steps: int) -> tuple[float, float]:
    """Robots whose ε-points (0.1 m ahead) are driven straight at their targets, 1 m/s at most, like the formation
    controller's ε-point law; (the closest pair, the farthest ε-point from its target at the end)."""
    plant, closest, eps = Unicycle(), np.inf, 0.1
    limits = limits_array(eps, 1.5, 1.0, 4.0, len(poses))
    for _ in range(steps):
        h = np.c_[np.cos(poses[:, 2]), np.sin(poses[:, 2])]
        to = targets - (poses[:, :2] + eps * h)
        to *= np.minimum(1.5, 1.0 / np.maximum(np.linalg.norm(to, axis=1, keepdims=True), 1e-9))
        v, w = (h * to).sum(1), (h[:, 0] * to[:, 1] - h[:, 1] * to[:, 0]) / eps
        s = np.minimum(1.0, np.minimum(1.0 / np.maximum(abs(v), 1e-12), 4.0 / np.maximum(abs(w), 1e-12)))
        u = np.c_[v * s, w * s]
        if params is not None:
            u = team_filter(poses, u, limits, params, DT)
        poses = plant.step(poses, u, DT)
        d = np.linalg.norm(poses[:, None, :2] - poses[None, :, :2], axis=-1) + np.eye(len(poses)) * 1e9
        closest = min(closest, float(d.min()))
    h = np.c_[np.cos(poses[:, 2]), np.sin(poses[:, 2])]
    return closest, float(np.linalg.norm(targets - (poses[:, :2] + 0.1 * h), axis=1).max())


def test_steering_turns_two_robots_meeting_head_on_around_each_other() -> None:
    """Each drives at the other's start: held by the speed limit alone they stop nose to nose for good (measured
    0.55 m short of the targets after 6 s); steered, each turns to its right and both arrive (0.0003 m)."""
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, np.pi]])
    targets = poses[::-1, :2] + [[0.1, 0.0], [-0.1, 0.0]]
    closest, left = _drive_eps(poses.copy(), targets, SafetyParams(0.1, 10.0), 600)
    assert closest >= 0.1
    assert left > 0.5
    closest, left = _drive_eps(poses.copy(), targets, SafetyParams(0.1, 10.0, steer=True), 600)
    assert closest >= 0.1
    assert left < 0.01
    assert _drive_eps(poses.copy(), targets, None, 600)[0] < 0.1  # unfiltered they drive through each other


def test_the_neighbour_cache_gives_the_k_d_trees_lists_at_every_step_and_builds_few_trees() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = int(rng.integers(2, 300))
        p = rng.uniform(0.0, rng.uniform(0.5, 8.0), (n, 2))
        cache = NeighbourCache(skin=float(rng.uniform(0.05, 0.4)))
        for _ in range(40):
            r = float(rng.uniform(0.05, 0.8))
            if rng.random() < 0.3:  # the radius exactly a pair's distance: the boundary test is the tree's
                i, j = rng.choice(n, 2, replace=False)
                r = float(np.sqrt(((p[i] - p[j]) ** 2).sum()))
            if rng.random() < 0.1:
                p = np.round(p, 1)  # lattice points: many pairs at the same distance
            ref, got = neighbour_lists(p, r), cache(p, r)
            np.testing.assert_array_equal(got[0], ref[0])
            np.testing.assert_array_equal(got[1], ref[1])
            p = p + rng.normal(0.0, 0.005, p.shape)
    # robots moving 1 cm per step at a fixed radius: a tree every skin / 2 cm of motion, not at every step
    cache = NeighbourCache(skin=0.2)
    p = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0)), -1).reshape(-1, 2) * 0.25
    for k in range(100):
        np.testing.assert_array_equal(cache(p + np.array([0.01 * k, 0.0]), 0.3)[1], neighbour_lists(p, 0.3)[1])
    assert cache.builds == 10


def test_numpy_filter_equals_the_kernel() -> None:
    poses, rng = _crowd(50, seed=2)
    u = np.c_[rng.uniform(-1.0, 1.0, 50), rng.uniform(-4.0, 4.0, 50)]
    limits = limits_array(0.1, 1.5, 1.0, 4.0, 50)
    nbr, count = neighbour_lists(poses[:, :2], 0.4)
    args = (poses, u, limits, SafetyParams(0.1, 10.0, steer=True), DT, poses[:, :2], nbr, count)
    with backend.use("numba"):
        ref = filter_commands(*args)
    with backend.use("numpy"):
        got = filter_commands(*args)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    assert np.sum(ref[:, 0] != u[:, 0]) > 5
    assert np.sum(ref[:, 1] != u[:, 1]) > 5  # steered
    # with obstacles and walls in the steering: robots near both (the crowd spans 0..2.2 m)
    field = FieldParams(xmin=-0.1, xmax=2.0, ymin=0.0, ymax=np.inf)
    fenced = (*args, np.array([[0.75, 0.75, 0.1], [1.5, 1.2, 0.2]]), field)
    with backend.use("numba"):
        ref_f = filter_commands(*fenced)
    with backend.use("numpy"):
        got_f = filter_commands(*fenced)
    np.testing.assert_allclose(got_f, ref_f, rtol=0, atol=1e-12)
    assert np.sum(np.any(ref_f != ref, axis=1)) >= 2  # measured 3 robots held off an obstacle or wall


def test_one_robot_with_the_poses_it_heard_is_its_row_of_the_team() -> None:
    poses, rng = _crowd(12, seed=3)
    u = np.c_[rng.uniform(0.5, 1.0, 12), rng.uniform(-1.0, 1.0, 12)]
    limits = limits_array(0.1, 1.5, 1.0, 4.0, 12)
    steered = SafetyParams(0.1, 10.0, steer=True)
    team = team_filter(poses, u, limits, steered, DT)
    assert np.any(team[:, 1] != u[:, 1])
    for i in range(12):
        others = np.delete(poses, i, axis=0)  # everyone it heard, near or not
        k = len(others)
        one = filter_commands(poses[i : i + 1], u[i : i + 1], limits[i : i + 1], steered, DT, others,
                              np.arange(k)[None], np.array([k]))  # fmt: skip
        np.testing.assert_array_equal(one[0], team[i])


def test_extrapolated_poses_are_the_arcs_of_the_last_commands() -> None:
    p = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, np.pi / 2]])
    got = extrapolate(p, [[1.0, 0.0], [0.5, 0.0]], [0.2, 0.4])
    np.testing.assert_allclose(got, [[0.2, 0.0, 0.0], [1.0, 1.2, np.pi / 2]], atol=1e-12)


def test_separation_cost_gradient_is_exact() -> None:
    tau = np.array([[0.0, 0.0], [0.0, 0.19], [0.0, 0.6], [0.25, 0.1]])
    pairs = separation_pairs(tau, 0.1, 0.3)
    assert np.isfinite(pairs).sum() >= 4
    gamma = np.array([0.35, 0.6, 0.5, 0.45])
    j, g = separation_cost(gamma, pairs, 0.1, 2.0)
    h = 1e-6
    fd = (separation_cost(gamma + h, pairs, 0.1, 2.0)[0] - separation_cost(gamma - h, pairs, 0.1, 2.0)[0]) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-9)
    assert j.max() > 0
    assert separation_cost(np.full(4, 2.0), pairs, 0.1, 2.0)[0].max() == 0.0  # γ d ≥ 1.5 D: no term


def test_the_rollout_problem_adds_the_separation_term() -> None:
    scn = load_scenario("paper-gt", ["mpc.bounds.gamma=[0.3, 1.5]"])
    setup = TeamSetup.from_scenario(scn)
    sep = setup.mpc.separation
    assert sep is not None
    assert sep.distance == scn.safety.distance
    off = TeamSetup.from_scenario(load_scenario("paper-gt", ["safety.enabled=false"]))
    assert off.mpc.separation is None
    assert off.safety is None
    theta = np.tile([0.0, 0.5, 0.5, 0.0], (16, 1))  # a GT shrunk to half: its closest points 0.095 m apart
    args = (setup.poses0, np.tile(setup.leader0, (16, 1)), setup.tau, setup.limits, setup.waypoints[0],
            setup.obstacles, np.tile(setup.theta0, (16, 1)))  # fmt: skip
    j_on, g_on = setup.mpc.problem(*args).evaluate(theta)
    j_off, g_off = off.mpc.problem(*args).evaluate(theta)
    extra, slope = separation_cost(theta[:, 1], sep.pairs, sep.distance, sep.weight)
    np.testing.assert_allclose(j_on - j_off, extra, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(g_on[:, 1] - g_off[:, 1], slope, rtol=1e-9, atol=1e-12)
    assert slope.min() < 0  # pushes γ up


def test_safety_section_defaults_and_errors() -> None:
    scn = load_scenario("paper-line")
    assert scn.safety.enabled
    assert scn.safety.distance == 2 * scn.safety.radius
    assert TeamSetup.from_scenario(scn).safety == SafetyParams(scn.safety.distance, scn.safety.gain)
    with pytest.raises(ScenarioError, match=r"safety\.min_distance = 0\.05: must be >= 2 × safety\.radius = 0\.1"):
        load_scenario("paper-line", ["safety.min_distance=0.05"])
    with pytest.raises(ScenarioError, match=r"safety\.gain = 200: must be <= 1 / world\.plant_dt = 100"):
        load_scenario("paper-line", ["safety.gain=200"])
    with pytest.raises(ScenarioError, match=r"unknown key 'safety\.radious'; did you mean 'safety\.radius'"):
        load_scenario("paper-line", ["safety.radious=0.1"])


# ------------------------------------------------------------------------------------- teams, safety on and off

#: a wedge of 10 through paper-line's gates A and B, then a turn of 116° back (robots of radius 0.08: D = 0.16)
WEDGE = ["formation.shape=wedge", "formation.count=10", "agents.count=10", "world.duration=70",
         "waypoints.points=[[7.0, 0.0], [13.0, 2.5], [8.0, 7.0]]", "safety.radius=0.08"]  # fmt: skip
#: two robots through a gate 0.6 m wide (robots of radius 0.15: D = 0.3)
PAIR = [
    "formation.count=2",
    "agents.count=2",
    "world.duration=30",
    "waypoints.points=[[7.0, 0.0]]",
    "obstacles=[{center: [4.0, 0.9], radius: 0.6}, {center: [4.0, -0.9], radius: 0.6}]",
    "safety.radius=0.15",
]
CASES = {"paper-line": ("paper-line", []), "paper-gt": ("paper-gt", []), "wedge": ("paper-line", WEDGE),
         "pair": ("paper-line", PAIR)}  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_safety_keeps_the_distance_at_little_cost_in_formation_error(case: str, builtin_run) -> None:
    """Closest pair off → on [m] (D), formation error mean off → on [m], measured: paper-line 0.356 → 0.356 (0.1),
    0.0013 → 0.0013; paper-gt 0.090 → 0.102 (0.1), 0.0057 → 0.0057; wedge 0.154 → 0.218 (0.16), 0.0061 → 0.0056;
    pair 0.231 → 0.340 (0.3); the pair's fitted formation error is 0 by construction, so its distance to the
    commanded points is compared: 0.141 → 0.150 m. With safety.steer: paper-gt 0.118, 0.0067; wedge 0.218,
    0.0058; pair 0.346, 0.143 m."""
    name, overrides = CASES[case]
    scn = load_scenario(name, overrides)
    on = builtin_run(name) if not overrides else simulate(scn)  # a built-in as shipped: its run of the session
    off = simulate(load_scenario(name, [*overrides, "safety.enabled=false"]))
    d = scn.safety.distance
    assert on.reached
    assert off.reached
    assert on.min_separation.min() >= d
    if case in ("paper-gt", "wedge", "pair"):  # paper-line's robots stay 0.36 m apart: nothing to keep
        assert off.min_separation.min() < d
    key = "naive_mean_distance_m" if case == "pair" else "formation_mean_distance_m"
    e_on, e_off = on.summary()[key], off.summary()[key]
    assert e_on <= 1.5 * e_off, (e_on, e_off)


@pytest.mark.slow
def test_steering_keeps_the_distance_and_the_formation_in_the_wedge() -> None:
    """With safety.steer the wedge keeps 0.218 m (D 0.16) at a mean formation error of 0.0058 m (0.0061 off)."""
    name, overrides = CASES["wedge"]
    scn = load_scenario(name, [*overrides, "safety.steer=true"])
    assert TeamSetup.from_scenario(scn).safety == SafetyParams(scn.safety.distance, scn.safety.gain, True)
    on = simulate(scn)
    assert on.reached
    assert on.min_separation.min() >= scn.safety.distance
    assert on.summary()["formation_mean_distance_m"] <= 1.5 * 0.0061


@pytest.mark.slow
def test_the_thousand_robots_of_the_scale_demo_keep_the_distance_past_the_first_obstacles() -> None:
    """The scale-demo's first 20 s (without safety a pair first comes under D = 0.1 m at 13.4 s, as the grid meets
    the first obstacles): the closest pair 0.005 m without safety, 0.101 m with it, at a mean / max formation error
    of 0.0058 / 1.45 m against 0.0053 / 1.40 m (measured; the whole 100 s run is in the README)."""
    overrides = ["world.duration=20"]
    scn = load_scenario("scale-demo", overrides)
    on = simulate(scn)
    off = simulate(load_scenario("scale-demo", [*overrides, "safety.enabled=false"]))
    assert on.min_separation.min() >= scn.safety.distance
    assert off.min_separation.min() < scn.safety.distance
    for key in ("formation_mean_distance_m", "formation_max_distance_m"):
        assert on.summary()[key] <= 1.5 * off.summary()[key], key


def test_nodes_keep_the_distance_with_the_poses_they_hear(tmp_path) -> None:
    """Two robots whose desired points are each other's start (they must cross): lock-step nodes, POSE every step.
    Before its filter of step k a node waits for the others' POSE of step k − 1 and moves it on by the input it
    carries with the robot's plant: the others' poses at k, what the simulator's filter takes. So the nodes' run is
    `simulate`'s, bitwise, and keeps the distance (measured closest pair 0.100001 m, D = 0.1 m; without the filter
    they touch: 0.0002 m)."""
    from formation_mpc.runtime.launch import run_inproc

    swap = ["formation.shape=offsets", "formation.count=2", "formation.offsets=[[0.0, 0.3], [0.0, -0.3]]",
            "agents.count=2", "agents.initial=[[0.0, -0.3, 0.0], [0.0, 0.3, 0.0]]", "world.duration=4",
            "waypoints.points=[[7.0, 0.0]]", "obstacles=[]"]  # fmt: skip
    d = load_scenario("paper-line", swap).safety.distance
    got = run_inproc("paper-line", swap, tmp_path / "nodes", lockstep=True, pose_every=1, timeout_s=120).result
    ref = simulate(load_scenario("paper-line", swap))
    np.testing.assert_array_equal(got.poses, ref.poses)
    np.testing.assert_array_equal(got.inputs[:-1], ref.inputs[:-1])
    assert got.min_separation.min() >= d
    assert simulate(load_scenario("paper-line", [*swap, "safety.enabled=false"])).min_separation.min() < 0.01
