"""A new user's install: `pip install .` (no extras) into a fresh virtual environment of its own (no system or
developer packages visible) simulates, reproduces and plots; the first run says it compiles; `launch` names the
extra it needs. Slow: it installs the dependencies (from the package index or pip's cache) and compiles."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from _pty import run_on_pty

ROOT = Path(__file__).resolve().parent.parent
FILES = ("pyproject.toml", "README.md", "LICENSE", "MANIFEST.in", "CITATION.cff")

pytestmark = pytest.mark.slow


def _copy_sources(dest: Path) -> Path:
    """A copy of what a clone holds for packaging (pip and build write into the tree they build from)."""
    dest.mkdir()
    for name in FILES:
        shutil.copy2(ROOT / name, dest / name)
    shutil.copytree(ROOT / "src", dest / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info", "*.nb?"))
    return dest


@pytest.fixture(scope="module")
def venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with `pip install .` of a copy of the sources (the checkout itself stays untouched)."""
    base = tmp_path_factory.mktemp("install")
    src = _copy_sources(base / "src-copy")
    env_dir = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(env_dir)], check=True, timeout=120)
    py = env_dir / "bin" / "python"
    cfg = (env_dir / "pyvenv.cfg").read_text()
    assert "include-system-site-packages = false" in cfg
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check", "."], cwd=src, check=True,
                   timeout=900)  # fmt: skip
    return env_dir


def _env(venv: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "NUMBA_CACHE_DIR")}
    return {**env, "PATH": f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}", "MPLBACKEND": "Agg"}


def test_base_install_has_no_extras(venv: Path) -> None:
    py = str(venv / "bin" / "python")
    listed = subprocess.run([py, "-m", "pip", "list", "--format=json"], capture_output=True, text=True, check=True)
    names = {p["name"].lower() for p in json.loads(listed.stdout)}
    assert {"formation-mpc", "numpy", "numba", "scipy", "matplotlib", "tqdm"} <= names
    assert not names & {"eclipse-zenoh", "casadi", "pytest", "mcap", "pyarrow", "rosbags"}
    # the installed package, not the checkout's sources
    where = subprocess.run([py, "-c", "import formation_mpc; print(formation_mpc.__file__)"], capture_output=True,
                           text=True, check=True, env=_env(venv), cwd=venv)  # fmt: skip
    assert str(venv) in where.stdout


def test_run_reproduce_and_launch_from_a_base_install(venv: Path, tmp_path: Path) -> None:
    exe = str(venv / "bin" / "formation-mpc")
    env = _env(venv)
    code, text = run_on_pty([exe, "run", "paper-line", "--set", "world.duration=0.8", "--out", str(tmp_path / "r")],
                            2400, env, cwd=str(tmp_path))  # fmt: skip
    assert code == 0, text
    assert "compiling the numerical kernels" in text  # a fresh install compiles once, and says so
    assert "compiled the kernels in" in text
    assert "100%|" in text
    meta = json.loads((tmp_path / "r" / "run.json").read_text())
    assert "eclipse-zenoh" not in meta["versions"]
    assert meta["git"] is None  # an installed package is not a checkout
    proc = subprocess.run([exe, "reproduce", "--duration", "0.8", "--out", str(tmp_path / "paper")], env=env,
                          capture_output=True, text=True, timeout=900, cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "compiling" not in proc.stderr  # the cache of the first run is used
    assert (tmp_path / "paper" / "results.csv").is_file()
    assert (tmp_path / "paper" / "paper-gt" / "figures" / "fig4_row.png").is_file()
    proc = subprocess.run([exe, "export", str(tmp_path / "r"), "--format", "csv"], env=env, capture_output=True,
                          text=True, timeout=300, cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr  # CSV needs no extra
    assert (tmp_path / "r" / "csv" / "steps.csv").is_file()
    proc = subprocess.run([exe, "export", str(tmp_path / "r"), "--format", "mcap"], env=env, capture_output=True,
                          text=True, timeout=300, cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 2
    assert "pip install 'formation-mpc[export]'" in proc.stderr
    proc = subprocess.run([exe, "launch", "paper-line", "--duration", "0.8", "--out", str(tmp_path / "l")], env=env,
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1
    assert "pip install 'formation-mpc[runtime]'" in proc.stderr
    assert not (tmp_path / "l").exists()


def test_wheel_and_sdist_build_with_the_license_and_the_scenarios(tmp_path: Path) -> None:
    import tarfile
    import zipfile

    src = _copy_sources(tmp_path / "src")
    subprocess.run([sys.executable, "-m", "build", "--outdir", str(tmp_path / "dist"), str(src)], check=True,
                   capture_output=True, timeout=900)  # fmt: skip
    (wheel,) = (tmp_path / "dist").glob("formation_mpc-*.whl")
    (sdist,) = (tmp_path / "dist").glob("formation_mpc-*.tar.gz")
    with zipfile.ZipFile(wheel) as whl:
        names = whl.namelist()
        meta = whl.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert {f"formation_mpc/scenario/builtin/{b}.yaml" for b in ("paper-line", "paper-gt", "scale-demo")} <= set(names)
    assert "formation_mpc/py.typed" in names
    assert not [n for n in names if n.endswith((".nbi", ".nbc", ".pyc"))]
    assert "License-Expression: MIT" in meta
    for extra in ("runtime", "export", "bench", "docs", "test"):
        assert f"Provides-Extra: {extra}" in meta
    runtime = [line for line in meta.splitlines() if line.startswith("Requires-Dist: eclipse-zenoh")]
    assert len(runtime) == 1
    assert 'extra == "runtime"' in runtime[0]  # Zenoh only with the runtime extra
    with tarfile.open(sdist) as tar:
        members = {m.split("/", 1)[1] for m in tar.getnames() if "/" in m}
    assert {"LICENSE", "CITATION.cff", "pyproject.toml", "README.md"} <= members
