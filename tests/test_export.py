"""`formation-mpc export`: MCAP read back with the `mcap` reader and decoded as ROS 2 messages (by mcap-ros2-support
and, independently, by rosbags' CDR), CSV and Parquet reloaded equal to run.npz."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from formation_mpc.cli import main
from formation_mpc.export import CYCLE_COLUMNS, STEP_COLUMNS, TEAM_COLUMNS, msgdef
from formation_mpc.runner import run_scenario


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    _, out = run_scenario("paper-line", ["world.duration=1.2", "world.log_every=4"], tmp_path_factory.mktemp("x") / "r")
    return out


@pytest.fixture(scope="module")
def arrays(run_dir: Path) -> dict:
    with np.load(run_dir / "run.npz") as z:
        return {k: z[k] for k in z.files}


def _mcap(run_dir: Path, out: Path) -> list:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    assert main(["export", str(run_dir), "--format", "mcap", "--out", str(out)]) == 0
    with out.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        return list(reader.iter_decoded_messages())


def test_mcap_holds_ros2_messages_equal_to_the_run(run_dir: Path, arrays: dict, tmp_path: Path) -> None:
    msgs = _mcap(run_dir, tmp_path / "run.mcap")
    t, poses, n = arrays["time"], arrays["poses"], arrays["poses"].shape[1]
    by_topic: dict[str, list] = {}
    for schema, channel, message, decoded in msgs:
        assert (channel.message_encoding, schema.encoding) == ("cdr", "ros2msg")
        assert schema.data.decode() == msgdef(schema.name)  # ROS 2 Jazzy's definitions, as ros2 bag writes them
        by_topic.setdefault(channel.topic, []).append((schema.name, message, decoded))
    n_t, n_c = t.shape[0], arrays["cycle_time"].shape[0]
    assert n_c == 3
    for i in range(n):
        pose = by_topic[f"/robot_{i}/pose"]
        assert len(pose) == n_t
        assert {name for name, _, _ in pose} == {"geometry_msgs/msg/PoseStamped"}
        got = np.array([[d.pose.position.x, d.pose.position.y, 2 * math.atan2(d.pose.orientation.z,
                        d.pose.orientation.w)] for _, _, d in pose])  # fmt: skip
        np.testing.assert_array_equal(got[:, :2], poses[:, i, :2])
        np.testing.assert_allclose(np.angle(np.exp(1j * (got[:, 2] - poses[:, i, 2]))), 0.0, atol=1e-12)
        stamps = [d.header.stamp.sec + d.header.stamp.nanosec * 1e-9 for _, _, d in pose]
        np.testing.assert_allclose(stamps, t, atol=1e-9)
        assert [m.log_time for _, m, _ in pose] == [round(x * 1e9) for x in t]
        assert {d.header.frame_id for _, _, d in pose} == {"world"}
        cmd = by_topic[f"/robot_{i}/cmd_vel"]
        assert len(cmd) == n_t - 1  # the last logged step has no input
        np.testing.assert_array_equal([[d.linear.x, d.angular.z] for _, _, d in cmd], arrays["inputs"][:-1, i])
        want = by_topic[f"/robot_{i}/desired"]
        np.testing.assert_array_equal([[d.point.x, d.point.y] for _, _, d in want], arrays["desired"][:, i])
        lead = by_topic[f"/robot_{i}/leader_estimate"]
        np.testing.assert_array_equal([[d.pose.position.x, d.pose.position.y] for _, _, d in lead],
                                      arrays["leader"][:, i, :2])  # fmt: skip
        theta = by_topic[f"/robot_{i}/theta"]
        np.testing.assert_array_equal([list(d.data) for _, _, d in theta], arrays["theta"][:, i])
    goal = by_topic["/goal"]
    np.testing.assert_array_equal([[d.point.x, d.point.y] for _, _, d in goal], arrays["goal"])
    ((_, _, obstacles),) = by_topic["/obstacles"]
    got = np.array([[m.pose.position.x, m.pose.position.y, m.scale.x / 2] for m in obstacles.markers])
    np.testing.assert_array_equal(got, arrays["obstacles"])
    assert {m.type for m in obstacles.markers} == {3}  # CYLINDER
    ((_, _, waypoints),) = by_topic["/waypoints"]
    assert len(waypoints.markers) == arrays["waypoints"].shape[0]
    log_times = [m.log_time for _, _, m, _ in msgs]
    assert log_times == sorted(log_times)  # written in time order


def test_mcap_payloads_decode_with_rosbags_cdr(run_dir: Path, arrays: dict, tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    out = tmp_path / "run.mcap"
    assert main(["export", str(run_dir), "--format", "mcap", "--out", str(out)]) == 0
    seen = set()
    with out.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=["/robot_3/pose", "/obstacles"]):
            msg = store.deserialize_cdr(message.data, schema.name)
            seen.add(channel.topic)
            if channel.topic == "/robot_3/pose":
                k = round(message.log_time * 1e-9 / (arrays["time"][1] - arrays["time"][0]))
                assert (msg.pose.position.x, msg.pose.position.y) == tuple(arrays["poses"][k, 3, :2])
            else:
                assert len(msg.markers) == arrays["obstacles"].shape[0]
    assert seen == {"/robot_3/pose", "/obstacles"}


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    with path.open() as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    return {h: np.array([float(r[j]) if r[j] else math.nan for r in body]) for j, h in enumerate(header)}


def _check_tables(tabs: dict[str, dict[str, np.ndarray]], arrays: dict) -> None:
    n_t, n = arrays["poses"].shape[:2]
    steps = tabs["steps"]
    assert list(steps) == list(STEP_COLUMNS)
    np.testing.assert_array_equal(steps["time_s"].reshape(n_t, n), np.repeat(arrays["time"][:, None], n, 1))
    np.testing.assert_array_equal(steps["robot"].reshape(n_t, n), np.tile(np.arange(n), (n_t, 1)))
    got = np.stack([steps[c].reshape(n_t, n) for c in ("x_m", "y_m", "psi_rad")], axis=-1)
    np.testing.assert_array_equal(got, arrays["poses"])
    got = np.stack([steps[c].reshape(n_t, n) for c in ("v_mps", "omega_radps")], axis=-1)
    np.testing.assert_array_equal(got, arrays["inputs"])  # NaN in the last row too
    got = np.stack([steps[c].reshape(n_t, n) for c in ("desired_x_m", "desired_y_m")], axis=-1)
    np.testing.assert_array_equal(got, arrays["desired"])
    cycles = tabs["cycles"]
    assert list(cycles) == list(CYCLE_COLUMNS)
    n_c = arrays["cycle_time"].shape[0]
    got = np.stack([cycles[c].reshape(n_c, n) for c in ("Psi_rad", "gamma", "v_l_mps", "omega_l_radps")], axis=-1)
    np.testing.assert_array_equal(got, arrays["theta"])
    got = np.stack([cycles[c].reshape(n_c, n) for c in ("leader_x_m", "leader_y_m", "leader_psi_rad")], axis=-1)
    np.testing.assert_array_equal(got, arrays["leader"])
    team = tabs["team"]
    assert list(team) == list(TEAM_COLUMNS)
    np.testing.assert_array_equal(team["time_s"], arrays["cycle_time"])
    np.testing.assert_array_equal(np.stack([team["goal_x_m"], team["goal_y_m"]], axis=-1), arrays["goal"])
    np.testing.assert_array_equal(team["team_cost"], arrays["team_cost"])
    np.testing.assert_array_equal(team["waypoint_index"], arrays["waypoint_index"])


def test_csv_reloads_equal_to_the_run(run_dir: Path, arrays: dict, tmp_path: Path) -> None:
    assert main(["export", str(run_dir), "--format", "csv", "--out", str(tmp_path / "csv")]) == 0
    _check_tables({n: _read_csv(tmp_path / "csv" / f"{n}.csv") for n in ("steps", "cycles", "team")}, arrays)


def test_parquet_reloads_equal_to_the_run(run_dir: Path, arrays: dict, tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    assert main(["export", str(run_dir), "--format", "parquet", "--out", str(tmp_path / "pq")]) == 0
    tabs = {}
    for name in ("steps", "cycles", "team"):
        table = pq.read_table(tmp_path / "pq" / f"{name}.parquet")
        tabs[name] = {c: table.column(c).to_numpy() for c in table.column_names}
        meta = json.loads(table.schema.metadata[b"formation_mpc.run_json"])
        assert meta["scenario"]["name"] == "paper-line"
    assert tabs["steps"]["robot"].dtype.kind == "i"
    _check_tables(tabs, arrays)


def test_export_refuses_to_overwrite_and_names_the_missing_extra(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "a.mcap"
    out.write_text("mine")
    assert main(["export", str(run_dir), "--format", "mcap", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "--force" in err
    assert out.read_text() == "mine"
    assert main(["export", str(run_dir), "--format", "mcap", "--out", str(out), "--force"]) == 0
    assert out.read_bytes().startswith(b"\x89MCAP")
    capsys.readouterr()
    import sys

    for name in ("pyarrow", "pyarrow.parquet"):
        monkeypatch.setitem(sys.modules, name, None)  # as if not installed: importing it raises ImportError
    assert main(["export", str(run_dir), "--format", "parquet", "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "pip install 'formation-mpc[export]'" in err
    assert not (tmp_path / "p").exists()


def test_a_partial_run_exports_too(run_dir: Path, arrays: dict, tmp_path: Path) -> None:
    """A run cut before its first switch (as a recorder stopped early leaves it): no cycles, a few steps."""
    import shutil

    part = tmp_path / "partial"
    part.mkdir()
    shutil.copy(run_dir / "run.json", part / "run.json")
    cut = dict(arrays)
    for k in ("time", "poses", "inputs", "desired", "min_clearance", "min_separation"):
        cut[k] = arrays[k][:3]
    for k in ("cycle_time", "theta", "leader", "theta_spread", "leader_spread", "team_cost", "goal", "waypoint_index"):
        cut[k] = arrays[k][:0]
    np.savez(part / "run.npz", **cut)
    msgs = _mcap(part, tmp_path / "p.mcap")
    topics = {c.topic for _, c, _, _ in msgs}
    assert "/robot_0/pose" in topics
    assert "/robot_0/theta" not in topics  # no cycle switched
    assert main(["export", str(part), "--format", "csv", "--out", str(tmp_path / "csv")]) == 0
    assert len((tmp_path / "csv" / "steps.csv").read_text().splitlines()) == 1 + 3 * arrays["poses"].shape[1]
    assert len((tmp_path / "csv" / "cycles.csv").read_text().splitlines()) == 1  # the header only


def test_a_killed_run_exports_from_its_chunks(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """A run stopped mid-way without closing its log (as SIGKILL leaves it: chunks only, no run.npz): every
    format exports the steps and cycles written, equal to the first part of the uninterrupted run, and the
    command says the run is partial."""
    from formation_mpc import runlog
    from formation_mpc.scenario import load_scenario
    from formation_mpc.sim import TeamSetup, simulate, simulate_to_log

    class KilledError(Exception):
        pass

    overrides = ["agents.count=3", "formation.count=3", "world.duration=4"]
    setup = TeamSetup.from_scenario(load_scenario("paper-line", overrides))
    ref = simulate(setup)
    out = tmp_path / "killed"
    log = runlog.ChunkLog(out, setup.n_agents, tau=setup.tau, obstacles=setup.obstacles, waypoints=setup.waypoints,
                          meta={"scenario": load_scenario("paper-line", overrides).to_dict()}, flush_s=0.0)  # fmt: skip

    def stop_after_three(t: float, _duration: float) -> None:
        if t > 1.1:  # the switches at 0.4, 0.8 and 1.2 s: killed right after the third
            raise KilledError

    with pytest.raises(KilledError):
        simulate_to_log(setup, log, progress=stop_after_three)
    assert not (out / "run.npz").exists()
    assert runlog.is_partial(out)
    assert main(["export", str(out), "--format", "csv"]) == 0
    assert "partial run" in capsys.readouterr().out
    tabs = {n: _read_csv(out / "csv" / f"{n}.csv") for n in ("steps", "cycles", "team")}
    n_t = tabs["steps"]["time_s"].shape[0] // 3
    n_c = tabs["team"]["time_s"].shape[0]
    assert 0 < n_t < ref.time.shape[0]
    assert n_c == 3
    np.testing.assert_array_equal(tabs["steps"]["time_s"].reshape(n_t, 3)[:, 0], ref.time[:n_t])
    np.testing.assert_array_equal(tabs["steps"]["x_m"].reshape(n_t, 3), ref.poses[:n_t, :, 0])
    np.testing.assert_array_equal(tabs["cycles"]["Psi_rad"].reshape(n_c, 3), ref.theta[:n_c, :, 0])
    msgs = _mcap(out, out / "run.mcap")
    poses = [d for _, c, _, d in msgs if c.topic == "/robot_1/pose"]
    assert len(poses) == n_t
    np.testing.assert_array_equal([d.pose.position.y for d in poses], ref.poses[:n_t, 1, 1])
    assert len([c for _, c, _, _ in msgs if c.topic == "/robot_1/theta"]) == n_c
    assert main(["export", str(out), "--format", "parquet"]) == 0
    assert "partial run" in capsys.readouterr().out
