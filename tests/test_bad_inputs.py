"""Every bad input the command line can get, as a table: each one ends with exit 2 (1 for an I/O failure such as
a port in use), one line on stderr naming what is wrong, no traceback, within a second, and nothing written.

The cases run through `cli.main` in this process (stdout and stderr captured), after one warm-up call that loads
the package's modules and compiled kernels, so the time measured is the CLI's own.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from formation_mpc.cli import main
from formation_mpc.inputs import MAX_FILE_BYTES, MAX_YAML_ALIASES, MAX_YAML_DEPTH, MAX_YAML_NODES
from formation_mpc.scenario.schema import MAX_AGENTS

#: Each case: (id, argv with {D} for the case folder, expected exit code, text the one line must contain).
Case = tuple[str, list[str], int, str]

RUN = ["run", "paper-line", "--out", "{D}/out"]
PLOT = ["plot"]
ANIM = ["animate"]
NODE = ["node", "--scenario", "paper-line", "--id", "0", "--listen-port", "7400"]


def _set(*overrides: str) -> list[str]:
    out = list(RUN)
    for o in overrides:
        out += ["--set", o]
    return out


def _alias_tree(levels: int, width: int) -> str:
    """A 'billion laughs' YAML flow value: `levels` levels, each `width` aliases of the one below."""
    parts = ["&l0 [1, 1, 1, 1, 1, 1, 1, 1, 1]"]
    for k in range(1, levels + 1):
        parts.append(f"&l{k} [" + ", ".join([f"*l{k - 1}"] * width) + "]")
    return "[" + ", ".join(parts) + "]"


BOMB = _alias_tree(9, 9)  # 81 aliases, 9^10 values when expanded: loads at once, must render at once
BIG_BOMB = _alias_tree(12, 12)  # 144 aliases: beyond MAX_YAML_ALIASES

FLAGS: list[Case] = [
    ("no-command", [], 2, "required"),
    ("unknown-command", ["fly"], 2, "invalid choice"),
    ("heading-vfd-negative", ["analyze", "heading", "--v-fd", "-1", "--eps", "0.1", "--omega-fd", "5"], 2, "--v-fd"),
    ("heading-vfd-zero", ["analyze", "heading", "--v-fd", "0", "--eps", "0.1", "--omega-fd", "5"], 2, "--v-fd"),
    ("heading-vfd-nan", ["analyze", "heading", "--v-fd", "nan", "--eps", "0.1", "--omega-fd", "5"], 2, "finite"),
    ("heading-vfd-inf", ["analyze", "heading", "--v-fd", "inf", "--eps", "0.1", "--omega-fd", "5"], 2, "finite"),
    ("heading-vfd-word", ["analyze", "heading", "--v-fd", "fast", "--eps", "0.1", "--omega-fd", "5"], 2, "number"),
    ("heading-eps-zero", ["analyze", "heading", "--v-fd", "0.5", "--eps", "0", "--omega-fd", "5"], 2, "--eps"),
    ("heading-omega-word", ["analyze", "heading", "--v-fd", "0.5", "--eps", "0.1", "--omega-fd", "x"], 2, "--omega-fd"),
    ("heading-omega-missing", ["analyze", "heading", "--v-fd", "0.5", "--eps", "0.1"], 2, "--omega-fd"),
    (
        "heading-ne0-1",
        ["analyze", "heading", "--v-fd", "0.5", "--eps", "0.1", "--omega-fd", "5", "--n-e0", "1"],
        2,
        "--n-e0",
    ),
    (
        "heading-ne0-1e9",
        ["analyze", "heading", "--v-fd", "0.5", "--eps", "0.1", "--omega-fd", "5", "--n-e0", "1e9"],
        2,
        "--n-e0",
    ),
    (
        "heading-ne0-huge",
        ["analyze", "heading", "--v-fd", "0.5", "--eps", "0.1", "--omega-fd", "5", "--n-e0", "1000000000"],
        2,
        "at most 100000",
    ),
    (
        "heading-out-is-file",
        ["analyze", "heading", "--v-fd", "0.5", "--eps", "0.1", "--omega-fd", "5", "--out", "{D}/file"],
        2,
        "not a folder",
    ),
    (
        "heading-out-under-file",
        ["analyze", "heading", "--v-fd", "0.5", "--eps", "0.1", "--omega-fd", "5", "--out", "{D}/file/sub"],
        2,
        "cannot be created",
    ),
    ("run-missing-scenario", ["run"], 2, "SCENARIO_OR_FILE"),
    ("run-seed-word", [*RUN, "--seed", "x"], 2, "--seed"),
    ("run-seed-negative", [*RUN, "--seed", "-3"], 2, "seed = -3"),
    ("run-log-every-0", [*RUN, "--log-every", "0"], 2, "--log-every"),
    ("run-log-every-word", [*RUN, "--log-every", "often"], 2, "--log-every"),
    ("run-optimizer", [*RUN, "--optimizer", "adam"], 2, "--optimizer"),
    ("run-unknown-flag", [*RUN, "--fast"], 2, "unrecognized arguments"),
    ("run-set-no-equals", [*RUN, "--set", "mpc.horizon"], 2, "expected KEY=VALUE"),
    ("run-out-is-file", ["run", "paper-line", "--out", "{D}/file"], 2, "not a folder"),
    ("run-out-under-file", ["run", "paper-line", "--out", "{D}/file/sub"], 2, "cannot be created"),
    ("scenarios-show-unknown", ["scenarios", "--show", "paper-lin"], 2, "did you mean 'paper-line'"),
    ("reproduce-duration-0", ["reproduce", "--duration", "0", "--out", "{D}/r"], 2, "--duration"),
    ("reproduce-duration-nan", ["reproduce", "--duration", "nan", "--out", "{D}/r"], 2, "--duration"),
    ("animate-fps-0", [*ANIM, "{D}/run", "--fps", "0"], 2, "--fps"),
    ("animate-max-frames-0", [*ANIM, "{D}/run", "--max-frames", "0"], 2, "--max-frames"),
    ("animate-gif-and-mp4", [*ANIM, "{D}/run", "--gif", "--mp4"], 2, "not allowed with"),
    ("node-port-70000", ["node", "--scenario", "paper-line", "--id", "0", "--listen-port", "70000"], 2, "65535"),
    ("node-port-0", ["node", "--scenario", "paper-line", "--id", "0", "--listen-port", "0"], 2, "--listen-port"),
    ("node-port-negative", ["node", "--scenario", "paper-line", "--id", "0", "--listen-port", "-5"], 2, "listen-port"),
    ("node-port-word", ["node", "--scenario", "paper-line", "--id", "0", "--listen-port", "http"], 2, "port number"),
    ("node-port-missing", ["node", "--scenario", "paper-line", "--id", "0"], 2, "--listen-port"),
    ("node-connect-word", [*NODE, "--connect-ports", "7401,x"], 2, "--connect-ports"),
    ("node-connect-99999", [*NODE, "--connect-ports", "99999"], 2, "--connect-ports"),
    ("node-id-negative", ["node", "--scenario", "paper-line", "--id", "-1", "--listen-port", "7400"], 2, "--id"),
    ("node-id-word", ["node", "--scenario", "paper-line", "--id", "one", "--listen-port", "7400"], 2, "--id"),
    ("node-lease-5", [*NODE, "--lease-ms", "5"], 2, "--lease-ms"),
    ("node-lease-word", [*NODE, "--lease-ms", "long"], 2, "--lease-ms"),
    ("node-drop-1.5", [*NODE, "--drop", "1.5"], 2, "--drop"),
    ("node-drop-negative", [*NODE, "--drop", "-0.1"], 2, "--drop"),
    ("node-drop-1", [*NODE, "--drop", "1"], 2, "[0, 1)"),
    ("node-initial-pose-2", [*NODE, "--initial-pose", "1,2"], 2, "--initial-pose"),
    ("node-initial-pose-nan", [*NODE, "--initial-pose", "1,2,nan"], 2, "--initial-pose"),
    ("node-pose-every-0", [*NODE, "--pose-every", "0"], 2, "--pose-every"),
    ("node-rounds-per-step-0", [*NODE, "--rounds-per-step", "0"], 2, "--rounds-per-step"),
    ("node-wait-0", [*NODE, "--wait", "0"], 2, "--wait"),
    ("node-transport", [*NODE, "--transport", "tcp"], 2, "--transport"),
    ("node-start-at-word", [*NODE, "--start-at", "soon"], 2, "--start-at"),
    ("node-start-at-negative", [*NODE, "--start-at", "-5"], 2, "--start-at"),
    ("node-inproc", [*NODE, "--transport", "inproc"], 2, "threads of one process"),
    (
        "node-id-outside-team",
        ["node", "--scenario", "paper-line", "--id", "7", "--listen-port", "7400", "--key-file", "{D}/team.key"],
        2,
        "--id 7 is outside 0..6",
    ),
    ("node-key-missing", [*NODE, "--key-file", "{D}/none.key"], 2, "cannot read team key file"),
    ("node-key-short", [*NODE, "--key-file", "{D}/short.key"], 2, "need at least 16"),
    ("node-key-none", NODE, 2, "no team key"),
    ("node-scenario-unknown", ["node", "--scenario", "nope", "--id", "0", "--listen-port", "7400"], 2, "unknown"),
    (
        "node-port-busy",
        [
            "node",
            "--scenario",
            "paper-line",
            "--id",
            "0",
            "--listen-port",
            "{BUSY}",
            "--key-file",
            "{D}/team.key",
            "--wait",
            "1",
        ],
        1,
        "in use",
    ),
    (
        "record-meta-not-json",
        ["record", "--scenario", "paper-line", "--out", "{D}/rec", "--listen-port", "7400", "--meta", "{oops"],
        2,
        "--meta",
    ),
    (
        "record-meta-list",
        ["record", "--scenario", "paper-line", "--out", "{D}/rec", "--listen-port", "7400", "--meta", "[1]"],
        2,
        "--meta",
    ),
    ("record-out-missing", ["record", "--scenario", "paper-line", "--listen-port", "7400"], 2, "--out"),
    ("launch-drop-1", ["launch", "paper-line", "--drop", "1", "--out", "{D}/l"], 2, "--drop"),
    ("launch-rounds-per-step-x", ["launch", "paper-line", "--rounds-per-step", "x"], 2, "--rounds-per-step"),
    ("launch-transport", ["launch", "paper-line", "--transport", "mqtt", "--out", "{D}/l"], 2, "--transport"),
    ("launch-duration-negative", ["launch", "paper-line", "--duration", "-1", "--out", "{D}/l"], 2, "--duration"),
    ("launch-out-is-file", ["launch", "paper-line", "--transport", "inproc", "--out", "{D}/file"], 2, "not a folder"),
    ("launch-zenoh-out-is-file", ["launch", "paper-line", "--out", "{D}/file"], 2, "not a folder"),
    (
        "launch-one-robot",
        [
            "launch",
            "paper-line",
            "--transport",
            "inproc",
            "--set",
            "formation.count=1",
            "--set",
            "agents.count=1",
            "--out",
            "{D}/l",
        ],
        2,
        "at least 2 agents",
    ),
    ("launch-bad-set", ["launch", "paper-line", "--set", "mpc.horizon=-1", "--out", "{D}/l"], 2, "mpc.horizon"),
]

OVERRIDES: list[Case] = [
    (f"set-{i}", _set(*ov), 2, text)
    for i, (ov, text) in enumerate(
        [
            (["mpc.horizon=soon"], "mpc.horizon = 'soon': must be a number > 0"),
            (["mpc.horizon=-1"], "mpc.horizon = -1"),
            (["mpc.horizon=.nan"], "must be a finite number"),
            (["mpc.horizon=.inf"], "must be a finite number"),
            (["mpc.horizon=1" + "0" * 400], "must be a finite number"),
            (["mpc.dt=0.3"], "mpc.dt"),
            (["mpc.delta_execute=0.005"], "mpc.delta_execute"),
            (["mpc.weights=3"], "mpc.weights = 3: must be a mapping"),
            (["mpc.weights.goal=-1"], "mpc.weights.goal"),
            (["mpc.weights.speed=1"], "unknown key 'mpc.weights.speed'"),
            (["mpc.free=Psi"], "mpc.free"),
            (["mpc.free=[Psi, Psi]"], "twice"),
            (["mpc.free=[psi]"], "mpc.free[0]"),
            (["mpc.bounds.gamma=[0, 1]"], "mpc.bounds.gamma"),
            (["mpc.bounds.gamma=[2, 1]"], "lo must be <= hi"),
            (["mpc.gradient_clip=0"], "mpc.gradient_clip"),
            (["mpc.speed_feasible=maybe"], "true or false"),
            (["mpc.horizn=4"], "did you mean 'mpc.horizon'"),
            (["seed=yes"], "seed = true"),
            (["seed=1.5"], "seed = 1.5"),
            (["seed=" + "9" * 30], "below 2^63"),
            (["seed=" + "9" * 5000], "invalid YAML value"),
            (["schema_version=2"], "schema_version = 2"),
            (["name=''"], "name = '': must be a non-empty string"),
            (["description=[1, 2]"], "description"),
            (["optimizer.rounds=2.5"], "optimizer.rounds = 2.5"),
            (["optimizer.rounds=0"], "optimizer.rounds = 0"),
            (["optimizer.agreement_rounds=40"], "optimizer.agreement_rounds = 40"),
            (["optimizer.method=central"], "did you mean 'centralized'"),
            (["optimizer.agreement=flod"], "did you mean 'flood'"),
            (["optimizer.step=0"], "optimizer.step"),
            (["optimizer.k_P=-1"], "optimizer.k_P"),
            (["graph.kind=rang"], "did you mean 'range'"),
            (["graph.range=0"], "graph.range"),
            (["graph.k=0"], "graph.k"),
            (["graph.drop_probability=1"], "graph.drop_probability"),
            (["graph.kind=file"], "graph.file is required"),
            (["graph.file=nowhere.txt"], "graph.file"),
            (["formation.shape=lin"], "formation.shape = 'lin'"),
            (["formation.spacing=0"], "formation.spacing"),
            (["formation.count=0"], "formation.count"),
            (["formation.count=100000000000"], f"more than the {MAX_AGENTS} agents"),
            ([f"formation.count={MAX_AGENTS + 1}"], f"more than the {MAX_AGENTS} agents"),
            (["formation.count=1e11"], "must be an integer"),
            (["formation.offsets=[[0, 0]]"], "only used with formation.shape = offsets"),
            (["formation.shape=offsets"], "formation.offsets is required"),
            (["formation.shape=offsets", "formation.offsets=[[0, 0], [0, 0]]"], "share the point"),
            (["formation.shape=offsets", "formation.offsets=[]"], "non-empty list"),
            (["formation.shape=gt", "formation.count=3"], "shape gt has 16 agents"),
            (["agents.count=3"], "agents.count = 3"),
            (["agents.initial=grid"], "agents.initial = 'grid'"),
            (["agents.initial=[[0, 0, 0]]"], "got 1"),
            (["agents.initial=[[0,0,0],[0,0,0],[1,1,0],[2,2,0],[3,3,0],[4,4,0],[5,5,0]]"], "both start at [0.0, 0.0]"),
            (["agents.initial=[[0,0,0],[0,0.0001,0],[1,1,0],[2,2,0],[3,3,0],[4,4,0],[5,5,0]]"], "agents 0 and 1"),
            (["agents.initial_noise=[-1, 0]"], "standard deviations"),
            (["agents.limits.v_max=0"], "agents.limits.v_max"),
            (["agents.limits.eps=[0.1, 0.1]"], "one per agent"),
            (["agents.limits.speed=1"], "unknown key"),
            (["leader.initial=[0, 0]"], "leader.initial = [0, 0]"),
            (["leader.gamma=0"], "leader.gamma"),
            (["leader.v_l=fast"], "leader.v_l"),
            (["leader.initial=[4.3, -1.9, 0]"], "inside obstacles[1]"),
            (["waypoints.points=[]"], "non-empty list"),
            (["waypoints.points=[[1, a]]"], "waypoints.points[0] = [1, 'a']"),
            (["waypoints.points=[[4.0, 1.8]]"], "lies inside obstacles[0]"),
            (["waypoints.points[1]=[10.6, -0.3]"], "waypoints.points[1] = [10.6, -0.3]: lies inside obstacles[3]"),
            (["waypoints.radius=0"], "waypoints.radius"),
            (["obstacles[0].radius=-1"], "obstacles[0].radius"),
            (["obstacles[0]=3"], "obstacles[0] = 3: must be a mapping"),
            (["obstacles[0].center=[1]"], "obstacles[0].center"),
            (["obstacles[99].radius=1"], "has 10 entries"),
            (["obstacles=[{center: [4, 1.8], radius: 0.5}, {center: [4, 2.9], radius: 0.5}]"], "apart (surfaces)"),
            (["field.margin=-1"], "field.margin"),
            (["field.d_inf=0"], "field.d_inf"),
            (["world.duration=0"], "world.duration"),
            (["world.plant_dt=-0.01"], "world.plant_dt"),
            (["world.bounds=[1, 0, 0, 1]"], "world.bounds"),
            (["world.bounds=[100, 200, 100, 200]"], "outside world.bounds"),
            (["world.log_every=0"], "world.log_every"),
            (["world.start_time=-1"], "world.start_time"),
            (["world.durration=3"], "did you mean 'world.duration'"),
            (["formation.count=1", "agents.count=1"], "at least 2 agents"),
            (["formation.count=10000", "agents.count=10000", "obstacles=[]", "world.duration=600"], "GiB of logs"),
            (["mpc.horizon=" + "[" * 50_000 + "]" * 50_000], f"nested more than {MAX_YAML_DEPTH}"),
            (["mpc.horizon=" + "[" * 40 + "]" * 40], f"nested more than {MAX_YAML_DEPTH}"),
            (["mpc.horizon=" + "{a: " * 5_000 + "1" + "}" * 5_000], f"nested more than {MAX_YAML_DEPTH}"),
            (["mpc.horizon=" + "- " * 20_000 + "1"], f"nested more than {MAX_YAML_DEPTH}"),
            ([f"description={BOMB}"], "description"),
            ([f"waypoints.points={BOMB}"], "waypoints.points[0]"),
            ([f"mpc.weights={BOMB}"], "mpc.weights"),
            ([f"description={BIG_BOMB}"], f"more than {MAX_YAML_ALIASES} aliases"),
            (["description=[" + ", ".join(["1"] * (MAX_YAML_NODES + 10)) + "]"], f"more than {MAX_YAML_NODES} values"),
            (["description=*nothing"], "invalid YAML"),
            (["description=[1, 2"], "invalid YAML"),
            (["description='" + "x" * 100_000], "invalid YAML"),
            (["mpc..horizon=1"], "is not a field path"),
            (["mpc.horizon[0]=1"], "not a list"),
            (["=1"], "expected KEY=VALUE"),
            (["obstacles.center=1"], "a list; use an index like obstacles[0].center"),
        ]
    )
]

FILES: list[Case] = [
    ("file-fifo", ["run", "{D}/fifo.yaml", "--out", "{D}/out"], 2, "is a FIFO"),
    ("file-fifo-no-suffix", ["run", "{D}/fifo", "--out", "{D}/out"], 2, "is a FIFO"),
    ("file-dev-zero", ["run", "/dev/zero", "--out", "{D}/out"], 2, "is a device"),
    ("file-dev-null", ["run", "/dev/null", "--out", "{D}/out"], 2, "is a device"),
    ("file-link-to-device", ["run", "{D}/zero.yaml", "--out", "{D}/out"], 2, "is a device"),
    ("file-link-loop", ["run", "{D}/loop.yaml", "--out", "{D}/out"], 2, "cannot read"),
    ("file-8mb", ["run", "{D}/big.yaml", "--out", "{D}/out"], 2, f"more than the {MAX_FILE_BYTES} bytes"),
    ("file-2mb-list", ["run", "{D}/list2mb.yaml", "--out", "{D}/out"], 2, "bytes allowed"),
    ("file-many-values", ["run", "{D}/values.yaml", "--out", "{D}/out"], 2, f"more than {MAX_YAML_NODES} values"),
    ("file-deep-flow", ["run", "{D}/deep.yaml", "--out", "{D}/out"], 2, "nested more than"),
    ("file-deep-block", ["run", "{D}/deepblock.yaml", "--out", "{D}/out"], 2, "nested more than"),
    ("file-bomb-description", ["run", "{D}/bomb.yaml", "--out", "{D}/out"], 2, "description"),
    ("file-bomb-aliases", ["run", "{D}/bigbomb.yaml", "--out", "{D}/out"], 2, "aliases"),
    ("file-not-utf8", ["run", "{D}/latin1.yaml", "--out", "{D}/out"], 2, "not UTF-8"),
    ("file-binary", ["run", "{D}/binary.yaml", "--out", "{D}/out"], 2, "scenario file"),
    ("file-folder", ["run", "{D}/folder.yaml", "--out", "{D}/out"], 2, "is a folder"),
    ("file-missing", ["run", "{D}/none.yaml", "--out", "{D}/out"], 2, "not found"),
    ("file-empty", ["run", "{D}/empty.yaml", "--out", "{D}/out"], 2, "waypoints.points is required"),
    ("file-list-document", ["run", "{D}/list.yaml", "--out", "{D}/out"], 2, "must be a mapping of sections"),
    ("file-tab", ["run", "{D}/tab.yaml", "--out", "{D}/out"], 2, "found character '\\t'"),
    ("file-duplicate-key", ["run", "{D}/dup.yaml", "--out", "{D}/out"], 2, "duplicate key 'mpc'"),
    ("file-bad-indent", ["run", "{D}/indent.yaml", "--out", "{D}/out"], 2, ":4:6: invalid YAML"),
    ("file-python-tag", ["run", "{D}/tag.yaml", "--out", "{D}/out"], 2, "invalid YAML"),
    ("file-schema-version", ["run", "{D}/version.yaml", "--out", "{D}/out"], 2, "schema_version = 7"),
    ("file-huge-int", ["run", "{D}/intkey.yaml", "--out", "{D}/out"], 2, "invalid YAML value"),
    ("file-graph-edges-fifo", ["run", "{D}/edges-fifo.yaml", "--out", "{D}/out"], 2, "not a regular file"),
    ("file-graph-edges-bad", ["run", "{D}/edges-bad.yaml", "--out", "{D}/out"], 2, "line 1"),
    ("file-graph-edges-deep", ["run", "{D}/edges-deep.yaml", "--out", "{D}/out"], 2, "nested more than"),
    ("file-one-robot", ["run", "{D}/one.yaml", "--out", "{D}/out"], 2, "at least 2 agents"),
    (
        "file-node-scenario-fifo",
        ["node", "--scenario", "{D}/fifo.yaml", "--id", "0", "--listen-port", "7400"],
        2,
        "is a FIFO",
    ),
    (
        "file-node-scenario-8mb",
        ["node", "--scenario", "{D}/big.yaml", "--id", "0", "--listen-port", "7400"],
        2,
        "bytes allowed",
    ),
    ("file-launch-scenario-bomb", ["launch", "{D}/bomb.yaml", "--out", "{D}/l"], 2, "description"),
    ("file-key-fifo", [*NODE, "--key-file", "{D}/fifo"], 2, "team key"),
]

#: Run folders that `plot` and `animate` must refuse before they write anything: (folder name, text expected).
RUN_DIRS = [
    ("none", "does not exist"),
    ("empty", "no run.npz"),
    ("no-json", "no run.json"),
    ("npz-garbage", "cannot read the run"),
    ("npz-pickled", "cannot read the run"),
    ("json-garbage", "cannot read the run"),
    ("json-deep", "cannot read the run"),
    ("json-list", "no 'scenario' object"),
    ("json-no-scenario", "no 'scenario' object"),
    ("lacks-poses", "lacks the array 'poses'"),
    ("poses-2d", "'poses' has shape (5, 3)"),
    ("poses-wrong-n", "disagrees"),
    ("poses-wrong-last", "'poses' has shape (5, 3, 2)"),
    ("poses-strings", "has dtype"),
    ("poses-nan", "NaN or infinite"),
    ("time-empty", "no logged step"),
    ("time-inf", "'time' has NaN"),
    ("leader-wrong-c", "disagrees"),
    ("tau-wrong", "'tau' has shape"),
    ("obstacles-2col", "'obstacles' has shape"),
    ("waypoints-3col", "'waypoints' has shape"),
    ("radius-string", "scenario.waypoints.radius"),
    ("radius-negative", "scenario.waypoints.radius"),
    ("range-list", "scenario.graph.range"),
    ("graph-string", "scenario.graph is str"),
    ("one-agent", "at least 2 agents"),
]

RUNFILES: list[Case] = [
    (
        f"{cmd}-{name}",
        [cmd, f"{{D}}/runs/{name}", "--out", f"{{D}}/runs/{name}/{'figs' if cmd == 'plot' else 'a.gif'}"],
        2,
        text,
    )
    for cmd in ("plot", "animate")
    for name, text in RUN_DIRS
    if (cmd, name) != ("animate", "one-agent")  # an animation of one robot is fine
] + [
    ("animate-out-folder", ["animate", "{D}/runs/good", "--out", "{D}/runs"], 2, "is a folder"),
    ("animate-out-under-file", ["animate", "{D}/runs/good", "--out", "{D}/file/a.gif"], 2, "not a folder"),
    ("plot-out-file", ["plot", "{D}/runs/good", "--out", "{D}/file"], 2, "not a folder"),
]

CASES: list[Case] = FLAGS + OVERRIDES + FILES + RUNFILES


def _good_run() -> tuple[dict[str, np.ndarray], dict]:
    """A small valid run (T = 5 logged steps, N = 3 agents, C = 2 cycles), made without simulating."""
    t = np.arange(5) * 0.1
    poses = np.zeros((5, 3, 3))
    poses[:, :, 0] = t[:, None]
    poses[:, :, 1] = [0.0, 0.5, -0.5]
    arrays = {
        "time": t, "poses": poses, "inputs": np.zeros((5, 3, 2)), "desired": poses[:, :, :2].copy(),
        "cycle_time": np.array([0.2, 0.4]), "theta": np.zeros((2, 3, 4)), "leader": np.zeros((2, 3, 3)),
        "tau": np.array([[0.0, 0.0], [0.0, 0.5], [0.0, -0.5]]), "obstacles": np.array([[2.0, 0.0, 0.3]]),
        "waypoints": np.array([[3.0, 0.0], [4.0, 0.0]]), "reached": np.array(False),
    }  # fmt: skip
    return arrays, {"scenario": {"waypoints": {"radius": 0.5}, "graph": {"range": 2.0}}}


def _write_run(folder: Path, arrays: dict, meta: object) -> None:
    folder.mkdir(parents=True)
    np.savez(folder / "run.npz", **arrays)
    (folder / "run.json").write_text(json.dumps(meta))


def _run_dirs(root: Path) -> None:
    good, meta = _good_run()
    _write_run(root / "good", good, meta)
    (root / "empty").mkdir()
    (root / "no-json").mkdir()
    np.savez(root / "no-json" / "run.npz", **good)
    for name, change in {
        "lacks-poses": lambda a, m: a.pop("poses"),
        "poses-2d": lambda a, m: a.update(poses=np.zeros((5, 3))),
        "poses-wrong-n": lambda a, m: a.update(poses=np.zeros((5, 4, 3))),
        "poses-wrong-last": lambda a, m: a.update(poses=np.zeros((5, 3, 2))),
        "poses-strings": lambda a, m: a.update(poses=np.full((5, 3, 3), "x")),
        "poses-nan": lambda a, m: a["poses"].__setitem__((2, 1, 0), np.nan),
        "time-empty": lambda a, m: a.update(time=np.zeros(0), poses=np.zeros((0, 3, 3)), desired=np.zeros((0, 3, 2))),
        "time-inf": lambda a, m: a["time"].__setitem__(3, np.inf),
        "leader-wrong-c": lambda a, m: a.update(leader=np.zeros((3, 3, 3))),
        "tau-wrong": lambda a, m: a.update(tau=np.zeros((3, 3))),
        "obstacles-2col": lambda a, m: a.update(obstacles=np.zeros((1, 2))),
        "waypoints-3col": lambda a, m: a.update(waypoints=np.zeros((2, 3))),
        "radius-string": lambda a, m: m["scenario"]["waypoints"].update(radius="big"),
        "radius-negative": lambda a, m: m["scenario"]["waypoints"].update(radius=-1),
        "range-list": lambda a, m: m["scenario"]["graph"].update(range=[1, 2]),
        "graph-string": lambda a, m: m["scenario"].update(graph="range"),
        "one-agent": lambda a, m: a.update(
            poses=a["poses"][:, :1],
            desired=a["desired"][:, :1],
            inputs=a["inputs"][:, :1],
            leader=a["leader"][:, :1],
            theta=a["theta"][:, :1],
            tau=a["tau"][:1],
        ),
    }.items():
        arrays, meta = _good_run()
        change(arrays, meta)
        _write_run(root / name, arrays, meta)
    _write_run(root / "json-list", good, [1, 2])
    _write_run(root / "json-no-scenario", good, {"seed": 1})
    _write_run(root / "npz-garbage", good, meta)
    (root / "npz-garbage" / "run.npz").write_bytes(b"PK\x03\x04 not a zip")
    _write_run(root / "npz-pickled", {**good, "poses": np.array([{"a": 1}], dtype=object)}, meta)
    _write_run(root / "json-garbage", good, meta)
    (root / "json-garbage" / "run.json").write_text("{scenario: ")
    _write_run(root / "json-deep", good, meta)
    (root / "json-deep" / "run.json").write_text("[" * 100_000 + "]" * 100_000)


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("bad")
    (d / "file").write_text("not a folder\n")
    (d / "team.key").write_text("ab" * 32 + "\n")
    (d / "short.key").write_text("abcd\n")
    os.mkfifo(d / "fifo.yaml")
    os.mkfifo(d / "fifo")
    os.symlink("/dev/zero", d / "zero.yaml")
    os.symlink(d / "loop.yaml", d / "loop.yaml")
    with open(d / "big.yaml", "w") as f:
        f.write("# padding\n" * ((8 << 20) // 10 + 1))
    (d / "list2mb.yaml").write_text("description: [" + ", ".join(["1.5"] * 400_000) + "]\n")
    values = "waypoints: {points: [[5, 0]]}\ndescription: [" + ",".join(["1"] * (MAX_YAML_NODES + 1)) + "]\n"
    assert len(values) < MAX_FILE_BYTES
    (d / "values.yaml").write_text(values)
    (d / "deep.yaml").write_text("description: " + "[" * 50_000 + "]" * 50_000 + "\n")
    (d / "deepblock.yaml").write_text("".join(" " * k + "- a:\n" for k in range(0, 400, 2)) + " " * 400 + "- 1\n")
    (d / "bomb.yaml").write_text(f"waypoints: {{points: [[5, 0]]}}\ndescription: {BOMB}\n")
    (d / "bigbomb.yaml").write_text(f"waypoints: {{points: [[5, 0]]}}\ndescription: {BIG_BOMB}\n")
    (d / "latin1.yaml").write_bytes("description: caf\xe9\n".encode("latin-1"))
    (d / "binary.yaml").write_bytes(bytes(range(256)) * 4)
    (d / "folder.yaml").mkdir()
    (d / "empty.yaml").write_text("")
    (d / "list.yaml").write_text("- 1\n- 2\n")
    (d / "tab.yaml").write_text("waypoints:\n\tpoints: [[1, 2]]\n")
    (d / "dup.yaml").write_text("name: x\nmpc: {}\nmpc: {}\n")
    (d / "indent.yaml").write_text("name: x\nmpc:\n  horizon: 4\n   dt: 3\n")
    (d / "tag.yaml").write_text("waypoints: !!python/object/apply:os.system ['echo pwned']\n")
    (d / "version.yaml").write_text("schema_version: 7\n")
    (d / "intkey.yaml").write_text("waypoints: {points: [[5, 0]]}\nseed: " + "9" * 5000 + "\n")
    os.mkfifo(d / "edges.fifo")
    (d / "edges-fifo.yaml").write_text(
        f"waypoints: {{points: [[5, 0]]}}\ngraph: {{kind: file, file: {d}/edges.fifo}}\n"
    )
    (d / "edges.txt").write_text("0 x\n")
    (d / "edges-bad.yaml").write_text("waypoints: {points: [[5, 0]]}\ngraph: {kind: file, file: edges.txt}\n")
    (d / "edges.yaml").write_text("[" * 5_000 + "]" * 5_000 + "\n")
    (d / "edges-deep.yaml").write_text("waypoints: {points: [[5, 0]]}\ngraph: {kind: file, file: edges.yaml}\n")
    (d / "one.yaml").write_text("waypoints: {points: [[5, 0]]}\nformation: {count: 1}\n")
    _run_dirs(d / "runs")
    return d


@pytest.fixture(scope="module")
def busy_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    yield s.getsockname()[1]
    s.close()


@pytest.fixture(scope="module", autouse=True)
def _warm(folder: Path) -> None:
    """Load the modules and kernels the cases reach once, so each case's time is the CLI's own."""
    import formation_mpc.runtime.launch
    import formation_mpc.runtime.zenoh_transport
    import formation_mpc.sim
    import formation_mpc.viz.animate
    import formation_mpc.viz.paper  # noqa: F401

    main(["run", "paper-line", "--set", "mpc.horizon=-1"])


def test_the_table_is_large() -> None:
    assert len(CASES) >= 150
    assert len({c[0] for c in CASES}) == len(CASES)


@pytest.mark.parametrize(("argv", "code", "text"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_clean_line(folder: Path, busy_port: int, monkeypatch, capsys, argv, code, text) -> None:
    monkeypatch.delenv("FMPC_TEAM_KEY", raising=False)
    monkeypatch.chdir(folder)
    args = [a.replace("{D}", str(folder)).replace("{BUSY}", str(busy_port)) for a in argv]
    before = sorted(p.relative_to(folder) for p in folder.rglob("*"))
    t0 = time.perf_counter()
    got = main(args)
    elapsed = time.perf_counter() - t0
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert got == code, err
    assert "Traceback" not in captured.err
    assert len(err.splitlines()) == 1, err
    assert text in err, err
    assert len(err) < 600
    assert elapsed < 1.0, f"{elapsed:.2f} s"
    assert sorted(p.relative_to(folder) for p in folder.rglob("*")) == before  # nothing written


def test_the_good_run_folder_plots(folder: Path, tmp_path: Path, capsys) -> None:
    """The run folders above differ from one that works in the one defect each names."""
    assert main(["plot", str(folder / "runs" / "good"), "--out", str(tmp_path / "figs")]) == 0
    assert len(list((tmp_path / "figs").glob("*.png"))) == 4
