"""`formation-mpc sweep`: combinations × seeds as run folders, the table, up-front validation, resume after a
kill, the Dask scheduler path on a loopback cluster, and `reproduce --sensitivity` on a small neighbourhood."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import pytest
from PIL import Image

from formation_mpc import cli
from formation_mpc.sensitivity import claim_holds, fractions, table_lines, variations
from formation_mpc.sweep import (
    MANIFEST,
    SweepError,
    grid_points,
    parse_grid,
    read_table,
    run_sweep,
    split_values,
)

#: a tiny scenario: 3 agents of paper-line for 1 s (5 cycles take well under a second)
TINY = ["--set", "world.duration=1", "--set", "agents.count=3", "--set", "formation.count=3"]
TINY_SET = [TINY[i + 1] for i in range(0, len(TINY), 2)]


def _run_dirs(out: Path) -> list[str]:
    return sorted(p.name for p in (out / "runs").iterdir() if p.is_dir() and not p.name.startswith("."))


def _cast(text: str, value: object) -> object:
    """A sweep.csv cell read back as the JSON value it was written from."""
    if value is None:
        return None if text == "" else text
    if isinstance(value, bool):
        return {"True": True, "False": False}[text]
    return type(value)(text)


def test_split_values_keeps_brackets_and_quotes() -> None:
    assert split_values("1,2.5, 3") == ["1", "2.5", "3"]
    assert split_values("[0, 0.1],[0.1, 0],{a: 1, b: 2}") == ["[0, 0.1]", "[0.1, 0]", "{a: 1, b: 2}"]
    assert split_values("'a,b',c") == ["'a,b'", "c"]


def test_grid_points_product_and_seeds() -> None:
    pts = grid_points({"a.b": [1, 2, 3], "c": ["x", "y"]}, seeds=2)
    assert len(pts) == 12
    assert pts[0].values == (("a.b", "1"), ("c", "x"), ("seed", "0"))
    assert pts[-1].values == (("a.b", "3"), ("c", "y"), ("seed", "1"))
    assert len({p.name(i) for i, p in enumerate(pts)}) == 12
    assert [p.values for p in grid_points({"k": [0.5]}, seeds=[4, 7])] == [
        (("k", "0.5"), ("seed", "4")),
        (("k", "0.5"), ("seed", "7")),
    ]
    with pytest.raises(SweepError, match="seed"):
        grid_points({"seed": [1, 2]}, seeds=2)
    with pytest.raises(SweepError, match="given twice"):
        grid_points({"k": [1, 1]})
    with pytest.raises(SweepError, match="already varied"):
        parse_grid(["k=1,2", "k=3"])


def test_run_folder_names_are_safe_and_bounded() -> None:
    from formation_mpc.sweep import MAX_NAME, SweepPoint

    p = SweepPoint((("graph.file", "/tmp/a b/graph.csv"), ("agents.initial_noise", "[0.05, 0.1]")))
    assert p.name(3) == "0003-file=_tmp_a_b_graph.csv-initial_noise=_0.05_0.1"
    long = SweepPoint((("mpc.horizon", "4" * 200),))
    assert len(long.name(12)) == MAX_NAME
    assert long.name(12).startswith("0012-horizon=444")
    assert SweepPoint((), label="baseline-all-ones").name(0) == "0000-baseline-all-ones"


def test_sweep_runs_every_combination_and_tables_the_summaries(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sw"
    argv = ["sweep", "paper-line", "--grid", "agents.limits.k_track=1,2", "--grid", "mpc.horizon=3.2,4",
            "--seeds", "2", *TINY, "--jobs", "2", "--out", str(out)]  # fmt: skip
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out.splitlines()
    assert sum(line.startswith("[") for line in printed) == 8  # one line per finished run
    names = _run_dirs(out)
    assert names == [
        f"{i:04d}-k_track={k}-horizon={h}-seed={s}"
        for i, (k, h, s) in enumerate((k, h, s) for k in (1, 2) for h in ("3.2", "4") for s in (0, 1))
    ]
    rows = read_table(out / "sweep.csv")
    assert len(rows) == 8
    assert list(rows[0])[:5] == ["index", "run", "agents.limits.k_track", "mpc.horizon", "seed"]
    for row, name in zip(rows, names, strict=True):
        folder = out / "runs" / name
        assert {p.name for p in folder.iterdir()} >= {"run.npz", "run.json", "summary.json"}
        meta = json.loads((folder / "run.json").read_text())
        scn = meta["scenario"]
        assert row["run"] == name
        assert float(row["agents.limits.k_track"]) == scn["agents"]["limits"]["k_track"]
        assert float(row["mpc.horizon"]) == scn["mpc"]["horizon"]
        assert int(row["seed"]) == meta["seed"] == scn["seed"]
        assert scn["world"]["duration"] == 1.0
        assert scn["agents"]["count"] == 3
        assert meta["command"] == (
            f"formation-mpc run paper-line --set world.duration=1 --set agents.count=3 --set formation.count=3 "
            f"--set agents.limits.k_track={row['agents.limits.k_track']} --set mpc.horizon={row['mpc.horizon']} "
            f"--set seed={row['seed']} --out {folder}"
        )
        summary = json.loads((folder / "summary.json").read_text())
        for key, value in summary.items():
            if isinstance(value, dict):  # details ("violations") stay in summary.json
                assert key not in row
            elif isinstance(value, list):
                assert [_cast(row[f"{key}[{i}]"], v) for i, v in enumerate(value)] == value
            else:
                assert _cast(row[key], value) == value, key
    with Image.open(out / "sweep.png") as im:
        assert im.format == "PNG"
        assert im.size[0] > 400
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["grid"] == {"agents.limits.k_track": ["1", "2"], "mpc.horizon": ["3.2", "4"]}
    assert manifest["seeds"] == 2
    assert manifest["set"] == ["world.duration=1", "agents.count=3", "formation.count=3"]
    assert [r["name"] for r in manifest["runs"]] == names


@pytest.mark.parametrize(
    ("grid", "message"),
    [
        (["agents.limits.k_trak=1,2"], "unknown key 'agents.limits.k_trak'; did you mean 'agents.limits.k_track'?"),
        (["agents.limits.k_track=1,-2"], "run 1 (agents.limits.k_track=-2): agents.limits.k_track = -2: must be"),
        (["mpc.horizon=4", "graph.kind=knn,bogus"], "run 1 (mpc.horizon=4, graph.kind=bogus): graph.kind"),
        (["agents.limits.k_track=1,,2"], "empty value"),
        (["agents.limits.k_track"], "expected KEY=V1,V2"),
        (["mpc.horizon=[1,2"], "not a YAML value"),
    ],
)
def test_bad_grid_is_one_line_before_anything_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], grid: list[str], message: str
) -> None:
    out = tmp_path / "bad"
    argv = ["sweep", "paper-line", *(x for g in grid for x in ("--grid", g)), "--out", str(out)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith("formation-mpc sweep: error: ")
    assert message in err
    assert not out.exists()


def test_a_different_sweep_into_the_same_folder_is_refused_unless_forced(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sw"
    base = ["sweep", "paper-line", *TINY, "--out", str(out)]
    assert cli.main([*base, "--grid", "mpc.horizon=4"]) == 0
    first = _run_dirs(out)
    assert cli.main([*base, "--grid", "mpc.horizon=3.2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "holds a different sweep" in err
    assert "--force" in err
    assert _run_dirs(out) == first  # nothing touched
    assert cli.main([*base, "--grid", "mpc.horizon=3.2", "--force"]) == 0
    assert _run_dirs(out) == ["0000-horizon=3.2"]
    assert [r["mpc.horizon"] for r in read_table(out / "sweep.csv")] == ["3.2"]


def _wait_for_runs(out: Path, proc: subprocess.Popen[str], at_least: int, timeout: float) -> list[str]:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if (out / "runs").is_dir() and len(names := _run_dirs(out)) >= at_least:
            return names
        assert proc.poll() is None, "the sweep ended before it was interrupted"
        time.sleep(0.02)
    raise AssertionError(f"fewer than {at_least} runs finished within {timeout} s")


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def test_interrupted_sweep_resumes_where_it_stopped(tmp_path: Path) -> None:
    """SIGINT to the process group (as Ctrl-C: exit 130, one line), then SIGKILL of the sweep process alone (its
    pool workers end by themselves); each rerun runs only the runs without a finished folder and leaves the
    finished ones untouched."""
    out = tmp_path / "sw"
    argv = [sys.executable, "-m", "formation_mpc.cli", "sweep", "paper-line", "--grid",
            "mpc.horizon=2.4,2.8,3.2,3.6,4,4.4,4.8,5.2", "--set", "world.duration=3", *TINY[2:],
            "--out", str(out)]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(Path(cli.__file__).parents[1]))
    total = 8
    stamps: dict[str, int] = {}

    def stamp(names: list[str]) -> None:
        for n in names:
            mtime = (out / "runs" / n / "summary.json").stat().st_mtime_ns
            assert stamps.setdefault(n, mtime) == mtime, f"{n} was run again"

    for sig, after in ((signal.SIGINT, 1), (signal.SIGKILL, len(stamps) + 3)):
        proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)  # fmt: skip
        try:
            _wait_for_runs(out, proc, max(after, len(stamps) + 1), timeout=60)
            if sig == signal.SIGINT:
                os.killpg(proc.pid, sig)
            else:
                os.kill(proc.pid, sig)
            stdout, _ = proc.communicate(timeout=30)
            end = time.monotonic() + 20
            while _group_alive(proc.pid) and time.monotonic() < end:  # the workers it started end too
                time.sleep(0.05)
            assert not _group_alive(proc.pid), "a pool worker outlived the killed sweep"
        finally:
            if _group_alive(proc.pid):
                os.killpg(proc.pid, signal.SIGKILL)
            if proc.poll() is None:
                proc.wait(timeout=10)
        done_before = len(stamps)
        assert f"{done_before} already done, {total - done_before} to run" in stdout
        if sig == signal.SIGINT:
            assert proc.returncode == 130
            assert "rerun the same command to resume" in stdout
        else:
            assert proc.returncode == -signal.SIGKILL
        stamp(_run_dirs(out))
        assert done_before < len(stamps) < total
    done_before = len(stamps)
    rerun = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=120, check=True)
    assert f"{done_before} already done, {total - done_before} to run" in rerun.stdout
    assert sum(line.startswith("[") for line in rerun.stdout.splitlines()) == total - done_before
    stamp(_run_dirs(out))
    assert len(stamps) == total
    assert not [p for p in (out / "runs").iterdir() if p.name.startswith(".")]  # no half-written run left
    assert len(read_table(out / "sweep.csv")) == total


def test_dask_scheduler_runs_on_the_cluster_workers(tmp_path: Path) -> None:
    import distributed  # the 'cluster' extra, part of the 'test' extra

    out = tmp_path / "sw"
    with distributed.LocalCluster(host="127.0.0.1", n_workers=2, processes=True, threads_per_worker=1,
                                  dashboard_address=None, silence_logs=40) as cluster:  # fmt: skip
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        result = run_sweep("paper-line", {"mpc.horizon": [3.2, 4.0]}, seeds=2, out=out,
                           scheduler=cluster.scheduler_address, overrides=TINY_SET, report=None)  # fmt: skip
        assert result.complete
        assert len(result.ran) == 4
        assert cluster.scheduler.task_prefixes["run_point"].state_counts["memory"] == 4  # ran on the workers
        again = run_sweep("paper-line", {"mpc.horizon": [3.2, 4.0]}, seeds=2, out=out,
                          scheduler=cluster.scheduler_address, overrides=TINY_SET, report=None)  # fmt: skip
        assert again.ran == []
        assert len(again.skipped) == 4
        assert cluster.scheduler.task_prefixes["run_point"].state_counts["memory"] == 4
    assert _run_dirs(out) == [
        "0000-horizon=3.2-seed=0", "0001-horizon=3.2-seed=1", "0002-horizon=4.0-seed=0", "0003-horizon=4.0-seed=1"
    ]  # fmt: skip
    assert [r["mpc.horizon"] for r in read_table(out / "sweep.csv")] == ["3.2", "3.2", "4.0", "4.0"]


def test_malformed_scheduler_address_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["sweep", "paper-line", "--grid", "mpc.horizon=4", "--scheduler", "127.0.0.1:8786", "--out", str(tmp_path)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "expected tcp://HOST:PORT" in err


# --- reproduce --sensitivity --------------------------------------------------------------------------------


def _summary(mx: float, mean: float, reached: bool = True) -> dict[str, object]:
    return {"formation_max_distance_m": mx, "formation_mean_distance_m": mean, "final_waypoint_reached": reached}


def test_claim_needs_both_errors_smaller_and_both_runs_to_arrive() -> None:
    lo = _summary(1.4, 0.2)
    assert claim_holds(lo, _summary(0.06, 0.01))
    assert not claim_holds(lo, _summary(1.5, 0.01))  # max worse
    assert not claim_holds(lo, _summary(0.06, 0.2))  # mean equal
    assert not claim_holds(lo, _summary(0.06, 0.01, reached=False))
    assert not claim_holds(_summary(1.4, 0.2, reached=False), _summary(0.06, 0.01))
    assert not claim_holds(lo, None)  # the run did not finish
    rows = [{"formation": "a", "holds": True}, {"formation": "a", "holds": False}, {"formation": "b", "holds": True}]
    assert fractions(rows) == {"a": 0.5, "b": 1.0}


def test_variations_are_one_at_a_time_around_the_builtin() -> None:
    v = variations({"mpc.horizon": (3.2, 4.8), "seed": (1,)}, {"seed": ("agents.initial_noise=[0.0, 0.1]",)})
    assert v == {
        "baseline": (),
        "mpc.horizon=3.2": (("mpc.horizon", "3.2"),),
        "mpc.horizon=4.8": (("mpc.horizon", "4.8"),),
        "seed=1": (("seed", "1"), ("agents.initial_noise", "[0.0, 0.1]")),
    }


def test_reproduce_sensitivity_on_a_small_neighbourhood(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sens"
    argv = ["reproduce", "--sensitivity", "--vary", "mpc.horizon=3.2", "--vary", "seed=1", "--duration", "1.2",
            "--jobs", "2", "--out", str(out)]  # fmt: skip
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    rows = read_table(out / "sensitivity.csv")
    assert [(r["formation"], r["variation"]) for r in rows] == [
        (f, v) for f in ("paper-line", "paper-gt") for v in ("baseline", "mpc.horizon=3.2", "seed=1")
    ]
    for r in rows:
        runs = out / r["formation"] / "runs"
        (lo,) = runs.glob(f"*-{r['variation']}-leader-only")
        (ao,) = runs.glob(f"*-{r['variation']}-all-ones")
        s_lo, s_ao = (json.loads((d / "summary.json").read_text()) for d in (lo, ao))
        assert float(r["lo_max_m"]) == s_lo["formation_max_distance_m"]
        assert float(r["ao_mean_m"]) == s_ao["formation_mean_distance_m"]
        assert r["holds"] == str(claim_holds(s_lo, s_ao))
        assert r["holds"] == "False"  # 1.2 s is far too short to reach the last waypoint
        meta = json.loads((ao / "run.json").read_text())["scenario"]
        assert [meta["mpc"]["weights"][k] for k in ("obstacle", "scale", "formation", "heading")] == [1.0] * 4
        assert meta["mpc"]["horizon"] == (3.2 if r["variation"] == "mpc.horizon=3.2" else 4.0)
        assert meta["seed"] == (1 if r["variation"] == "seed=1" else 0)
        assert meta["agents"]["initial_noise"] == ([0.0, 0.1] if r["variation"] == "seed=1" else [0.0, 0.0])
    data = json.loads((out / "sensitivity.json").read_text())
    assert data["fraction_holds"] == {"paper-line": 0.0, "paper-gt": 0.0}
    lines = table_lines(data["rows"])
    assert all(len(line) <= 100 for line in lines)
    assert "\n".join(lines) in printed
    assert "paper-gt: the claim holds in 0 of 3 variations (0 %)" in printed
    assert (out / "paper-gt" / "sweep.csv").is_file()
    for formation in ("paper-line", "paper-gt"):
        with Image.open(out / f"sensitivity-{formation}.png") as im:
            assert im.format == "PNG"


def test_reproduce_sensitivity_bad_key_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["reproduce", "--sensitivity", "--vary", "optimizer.stepp=0.1", "--out", str(tmp_path / "s")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "did you mean 'optimizer.step'?" in err
    assert not (tmp_path / "s").exists()


def test_the_builtin_neighbourhood_validates_for_both_formations() -> None:
    """Every run of the built-in study is a valid scenario (a renamed key fails here, not after an hour)."""
    from formation_mpc.reproduce import FORMATIONS
    from formation_mpc.sensitivity import NEIGHBOURHOOD, VARIATION_EXTRAS, study_points
    from formation_mpc.sweep import validate_points

    names = variations(NEIGHBOURHOOD, VARIATION_EXTRAS)
    assert len(names) == 1 + sum(len(v) for v in NEIGHBOURHOOD.values())
    points, _ = study_points(names)
    for formation in FORMATIONS:
        assert len(validate_points(formation, points)) == 2 * len(names)


def test_unreachable_scheduler_is_a_run_error() -> None:
    import socket

    from formation_mpc.errors import RunError
    from formation_mpc.sweep import connect

    with socket.socket() as s:  # a loopback port that nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    with pytest.raises(RunError, match=f"cannot reach the Dask scheduler at tcp://127.0.0.1:{port}"):
        connect(f"tcp://127.0.0.1:{port}", timeout=1.0)
    assert time.monotonic() - t0 < 15
