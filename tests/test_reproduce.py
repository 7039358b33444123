"""`reproduce`: the paper's trials end to end (shortened), their overrides, and the files written."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import pytest
from PIL import Image

from formation_mpc.reproduce import COLUMNS, TRIALS, reproduce, table_lines, trial_overrides
from formation_mpc.scenario import load_scenario


def test_trial_overrides_set_the_papers_weights() -> None:
    lo = load_scenario("paper-line", trial_overrides("leader-only", 3.0))
    w = lo.mpc.weights
    assert (w.obstacle, w.scale, w.formation, w.heading) == (0.0, 0.0, 0.0, 1.0)
    assert lo.world.duration == 3.0
    ones = load_scenario("paper-gt", trial_overrides("all-ones"))
    w = ones.mpc.weights
    assert (w.obstacle, w.scale, w.formation, w.heading) == (1.0, 1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="trial must be one of leader-only, all-ones"):
        trial_overrides("none")


def test_reproduce_short_run_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rows = reproduce(tmp_path, duration=2.0, formations=("paper-line",))
    assert [(r["formation"], r["trial"]) for r in rows] == [("paper-line", t) for t in TRIALS]
    with (tmp_path / "results.csv").open() as f:
        csv_rows = list(csv.DictReader(f))
    assert len(csv_rows) == 2
    assert list(csv_rows[0]) == list(COLUMNS)
    assert [r["weights"] for r in csv_rows] == ["(0,0,0,1)", "(1,1,1,1)"]
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["rows"] == json.loads(json.dumps(rows))
    for r, trial in zip(rows, TRIALS, strict=True):
        summary = json.loads((tmp_path / "paper-line" / trial / "summary.json").read_text())
        assert r["mean_distance_m"] == summary["formation_mean_distance_m"]
        assert r["max_disagreement"] == max(summary["max_disagreement_theta"])
        assert r["final_waypoint_reached"] is False  # 2 s is far too short to reach the last waypoint
    readme = (tmp_path / "README.md").read_text()
    assert "| paper-line | leader-only | (0,0,0,1) |" in readme
    figs = tmp_path / "paper-line" / "figures"
    for name in ("fig4_row", "fig3_fit", "environment", "snapshot_1", "snapshot_2", "bars"):
        assert f"(paper-line/figures/{name}.png)" in readme
        with Image.open(figs / f"{name}.png") as im:
            assert im.format == "PNG"
    printed = capsys.readouterr().out
    assert table_lines(rows)[0] in printed
    assert max(len(line) for line in table_lines(rows)) <= 100  # fits a terminal
    assert "1.23" in table_lines(rows)[1]  # the paper's stated max distance of the line's "leader only"


def test_reproduce_rejects_bad_duration(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="duration must be"):
        reproduce(tmp_path, duration=-1.0)
