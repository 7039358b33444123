"""The same scenario gives the same bits in every process: whether it compiled its kernels itself or loaded them
from numba's cache, and whatever ran before it in the process."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from formation_mpc import load_scenario, simulate

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = (("paper-line", ["world.duration=2"]), ("paper-gt", ["world.duration=2"]))
_CHILD = """
import sys
import numpy as np
from formation_mpc import load_scenario, simulate
out = {}
for k, (name, ov) in enumerate(%r):
    out[f"poses{k}"] = simulate(load_scenario(name, ov)).poses
np.savez(sys.argv[1], **out)
"""


def _child(out: Path, cache: Path) -> dict[str, np.ndarray]:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), PYTHONPATH=str(ROOT / "src"))
    code = _CHILD % (SCENARIOS,)
    subprocess.run([sys.executable, "-c", code, str(out)], env=env, check=True, timeout=600)
    with np.load(out) as f:
        return {k: f[k] for k in f.files}


@pytest.mark.slow
def test_first_run_on_a_machine_equals_every_later_run_and_this_process(tmp_path: Path) -> None:
    """A process with an empty kernel cache compiles everything itself (and fills the cache); a second one loads
    the cache; this test process has whatever it had. paper-line and paper-gt, 2 s (5 cycles) each: bitwise equal
    poses (every kernel runs in the first cycle; a longer run only repeats them)."""
    cache = tmp_path / "numba-cache"
    cold = _child(tmp_path / "cold.npz", cache)
    assert any(cache.rglob("*.nbc")), "the first process wrote no kernel cache"
    warm = _child(tmp_path / "warm.npz", cache)
    for k, (name, ov) in enumerate(SCENARIOS):
        here = simulate(load_scenario(name, ov)).poses
        np.testing.assert_array_equal(cold[f"poses{k}"], warm[f"poses{k}"], err_msg=f"{name}: cold vs cached")
        np.testing.assert_array_equal(cold[f"poses{k}"], here, err_msg=f"{name}: subprocess vs this process")
