"""Crash-safe recording: a run folder always loads, as a complete or a partial run, whatever stopped the run.

Subprocess tests kill `formation-mpc run` with SIGKILL or SIGINT at random times after its first chunk; every
wait is bounded. The full disk is simulated in-process: the chunk writer's file writes raise ENOSPC.
"""

from __future__ import annotations

import errno
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from _signals import sigint_default
from formation_mpc import cli, io, runlog
from formation_mpc.result import RunResult
from formation_mpc.scenario import load_scenario
from formation_mpc.sim import simulate

SHORT = ["--set", "agents.count=3", "--set", "formation.count=3"]


@pytest.fixture(autouse=True)
def _compiled() -> None:
    """The kernels compiled (cached) before a subprocess is timed: a cold cache takes minutes on 2 cores."""
    from formation_mpc.warmup import ensure_compiled

    ensure_compiled()


def _run_cmd(out: Path, duration: float, *extra: str) -> list[str]:
    return [sys.executable, "-m", "formation_mpc.cli", "run", "paper-line", *SHORT, "--set",
            f"world.duration={duration}", "--out", str(out), *extra]  # fmt: skip


def _env() -> dict[str, str]:
    src = str(Path(__file__).resolve().parents[1] / "src")
    return dict(os.environ, PYTHONPATH=src + os.pathsep + os.environ.get("PYTHONPATH", ""))


def _wait_for(path: Path, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while not path.exists():
        if time.monotonic() > end:
            return False
        time.sleep(0.02)
    return True


def _check_loads(out: Path) -> dict:
    """The folder loads as a run (arrays consistent, metrics computable); returns its summary."""
    result = RunResult.load(out)
    arrays, meta = io.load_run(out)
    io.check_run(arrays, meta, str(out), tuple(io.RUN_SHAPES))
    assert result.poses.shape[0] == result.time.shape[0] >= 1
    assert np.all(np.diff(result.time) > 0)
    summary = result.summary()
    assert summary["partial"] == bool(meta["partial"])
    return summary


def test_sigkill_of_run_at_random_times_leaves_a_partial_run(tmp_path: Path) -> None:
    """Three `run`s killed (SIGKILL) at random times after their first chunk: each folder loads as a partial
    run whose steps are a prefix of the uninterrupted simulation's."""
    rng = random.Random(1)
    # a waypoint the team cannot reach in 400 s, so a run lasts seconds of wall time however fast the machine
    far = "waypoints.points=[[400.0, 0.0]]"
    killed = []
    for k in range(3):
        out = tmp_path / f"run{k}"
        proc = subprocess.Popen(_run_cmd(out, 400.0, "--set", far), env=_env(), stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)  # fmt: skip
        try:
            assert _wait_for(out / "chunks" / "steps-000000.npz", 120.0), "the run wrote no chunk"
            time.sleep(rng.uniform(0.0, 2.5))
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
        summary = _check_loads(out)
        assert summary["partial"] is True
        killed.append(RunResult.load(out))
    # the uninterrupted simulation up to two cycles past the longest prefix: a run's steps do not depend on its
    # duration (measured: the 4.4 s and 40 s runs are bitwise prefixes of the 400 s one, whose 1000 cycles took
    # 65 CPU-s; the runs were killed 0-11 s into their simulated time at a load average of 4)
    until = 0.4 * (int(max(r.time[-1] for r in killed) / 0.4) + 2)
    ref = simulate(
        load_scenario("paper-line", ["agents.count=3", "formation.count=3", f"world.duration={until:g}", far])
    )
    for result in killed:
        t = result.time.shape[0]
        assert t < ref.time.shape[0]
        np.testing.assert_array_equal(result.poses, ref.poses[:t])
        np.testing.assert_array_equal(result.time, ref.time[:t])


def test_sigint_of_run_writes_a_partial_run_with_its_manifest(tmp_path: Path) -> None:
    out = tmp_path / "run"
    # a waypoint it cannot reach in the duration: the run is still going when the signal comes (a 60 s run of 3
    # robots to paper-line's last waypoint ended by itself within the second after its first chunk)
    cmd = _run_cmd(out, 600.0, "--set", "waypoints.points=[[400.0,0.0]]")
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=sigint_default)  # fmt: skip
    try:
        assert _wait_for(out / "chunks" / "steps-000000.npz", 120.0)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == 130
    assert "partial run written to" in err
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] is False
    assert set(manifest["files"]) == {"run.npz", "run.json", "summary.json"}
    assert runlog.verify_run(out)
    assert not (out / "chunks").exists()
    assert json.loads((out / "summary.json").read_text())["partial"] is True
    assert _check_loads(out)["partial"] is True


def test_full_disk_leaves_a_partial_run_and_one_line(tmp_path: Path, monkeypatch, capsys) -> None:
    """The chunk writer's third chunk fails with ENOSPC: exit 1, one line naming the folder, and the folder
    loads as a partial run of the chunks written before."""
    real = io.write_atomic

    def full(path: Path, write, binary: bool = False) -> None:
        if path.name.startswith("steps-") and path.name >= "steps-000002.npz":
            raise OSError(errno.ENOSPC, "No space left on device")
        real(path, write, binary)

    monkeypatch.setattr(io, "write_atomic", full)
    monkeypatch.setattr(runlog, "CHUNK_BYTES", 192 * 10)  # 10 logged steps of 3 robots (192 bytes each) per chunk
    out = tmp_path / "run"
    code = cli.main(["run", "paper-line", *SHORT, "--set", "world.duration=5", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "No space left on device" in lines[0]
    assert "partial run" in lines[0]
    monkeypatch.setattr(io, "write_atomic", real)
    summary = _check_loads(out)
    assert summary["partial"] is True
    assert RunResult.load(out).time.shape[0] == 11  # the chunks written: the first step, then 10


def test_finished_folder_is_never_overwritten_without_force(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    args = ["run", "paper-line", *SHORT, "--set", "world.duration=0.8", "--out", str(out)]
    assert cli.main(args) == 0
    before = (out / "run.npz").read_bytes()
    capsys.readouterr()
    assert cli.main([*args[:-2], "--set", "world.duration=1.2", "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "run.npz").read_bytes() == before
    assert cli.main([*args[:-2], "--set", "world.duration=1.2", "--out", str(out), "--force"]) == 0
    assert runlog.verify_run(out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["simulated_time_s"] == pytest.approx(1.2)
    assert summary["partial"] is False


def test_chunked_summary_equals_the_in_memory_one(tmp_path: Path, monkeypatch) -> None:
    """Streaming through many small chunks gives run.npz and summary numbers equal to `simulate`'s."""
    monkeypatch.setattr(runlog, "CHUNK_BYTES", 192 * 7)  # 7 logged steps per chunk
    out = tmp_path / "run"
    assert cli.main(["run", "paper-line", *SHORT, "--set", "world.duration=4", "--out", str(out)]) == 0
    ref = simulate(load_scenario("paper-line", ["agents.count=3", "formation.count=3", "world.duration=4"]))
    arrays, _ = io.load_run(out)
    for name, a in ref.arrays().items():
        np.testing.assert_array_equal(arrays[name], a, err_msg=name)
    got = json.loads((out / "summary.json").read_text())
    for key, value in io.summarize(ref).items():
        if key not in ("wall_time_s", "post_time_s", "real_time_factor"):
            assert got[key] == value, key


def test_summary_leaves_dead_robots_out_of_the_formation_measures() -> None:
    result = simulate(load_scenario("paper-line", ["world.duration=2"]))
    frozen = result.poses.copy()
    frozen[:, 3] = frozen[0, 3] + np.array([5.0, 5.0, 0.0])  # robot 3 dead far off its place
    dead = RunResult(**{**result.__dict__, "poses": frozen})
    with_dead = io.summarize(dead)
    without = io.summarize(dead, exclude=[3])
    assert with_dead["formation_max_distance_m"] > 1.0
    assert without["dead_robots"] == [3]
    assert with_dead["dead_robots"] == []
    keep = [0, 1, 2, 4, 5, 6]
    ref = io.summarize(RunResult(**{**result.__dict__, "poses": result.poses[:, keep], "desired":
                                    result.desired[:, keep], "tau": result.tau[keep]}))  # fmt: skip
    assert without["formation_max_distance_m"] == pytest.approx(ref["formation_max_distance_m"], rel=1e-12)
    assert without["naive_max_distance_m"] == pytest.approx(ref["naive_max_distance_m"], rel=1e-12)


def _stream_peak(out: Path, n: int, steps: int) -> tuple[int, dict]:
    """Peak Python heap [bytes] while `steps` logged steps of n robots, and a cycle at each, go through ChunkLog
    and `finalize`."""
    import tracemalloc

    rng = np.random.default_rng(0)
    tau = np.stack([0.5 * (np.arange(n) % 10), 0.5 * (np.arange(n) // 10)], axis=1)
    tracemalloc.start()
    try:
        log = runlog.ChunkLog(out, n, tau=tau, obstacles=np.zeros((0, 3)), waypoints=np.array([[50.0, 0.0]]),
                              meta={"scenario": {}, "seed": 0}, chunk_bytes=256 << 10)  # fmt: skip
        for k in range(steps):
            p = np.concatenate([tau + 0.01 * k + rng.normal(0.0, 0.01, (n, 2)), np.zeros((n, 1))], axis=1)
            log.add_step(time=0.1 * k, poses=p, inputs=np.zeros((n, 2)), desired=p[:, :2] + 0.01)
            # a cycle at every logged step: per-agent cycle records as big as the steps'
            log.add_cycle(cycle_time=0.1 * k, theta=np.full((n, 4), k), leader=np.full((n, 3), -k),
                          theta_spread=np.zeros(4), leader_spread=np.zeros(2), team_cost=0.0,
                          goal=np.zeros(2), waypoint_index=0, optimality_gap=None)  # fmt: skip
        log.close(complete=True)
        summary = runlog.finalize(out, loop_time=1.0)
        return tracemalloc.get_traced_memory()[1], summary
    finally:
        tracemalloc.stop()


def test_streamed_log_and_its_metrics_do_not_grow_with_the_duration(tmp_path: Path) -> None:
    """100 robots, 500 and then 2,000 logged steps with a cycle at each (5.6 and 22 MB of records, half of them
    θ and leader poses per cycle) through the chunk writer and `finalize` (run.npz streamed, the per-agent cycle
    records too, metrics chunk by chunk): 4x the duration, about the same peak heap (the chunks and the
    metrics' fixed-size blocks); run.npz holds every step and every cycle in order."""
    short, _ = _stream_peak(tmp_path / "short", 100, 500)
    long, summary = _stream_peak(tmp_path / "long", 100, 2000)
    assert long < 1.25 * short + (1 << 20), f"peak {short / 2**20:.1f} MB, then {long / 2**20:.1f} MB"
    with np.load(tmp_path / "long" / "run.npz") as z:
        assert z["poses"].shape == (2000, 100, 3)
        assert z["theta"].shape == (2000, 100, 4)
        assert z["leader"].shape == (2000, 100, 3)
        np.testing.assert_array_equal(z["theta"][:, 0, 0], np.arange(2000.0))
        np.testing.assert_array_equal(z["leader"][:, -1, 2], -np.arange(2000.0))
    assert summary["cycles"] == 2000
    assert summary["partial"] is False
    assert summary["naive_mean_distance_m"] == pytest.approx(0.01 * np.sqrt(2), rel=1e-9)
