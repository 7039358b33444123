"""Zenoh endpoints beyond 127.0.0.1: nodes listening on different addresses form a team, as on several hosts.

Loopback only (127.0.0.2-4 are loopback addresses too), multicast scouting off, explicit endpoints; every wait
is bounded and every process started is stopped in a `finally`.
"""

from __future__ import annotations

import json
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from formation_mpc.cli import main
from formation_mpc.runtime.keys import generate_key
from formation_mpc.runtime.launch import _stop, free_ports, peer_endpoints, read_events, read_launch, warm_up
from formation_mpc.runtime.zenoh_transport import zenoh_config
from formation_mpc.scenario import load_scenario
from formation_mpc.setup import TeamSetup
from formation_mpc.sim import simulate

OV = ["agents.count=2", "formation.count=2", "world.duration=2.0"]


def _refused(host: str, port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(1.0)
        return s.connect_ex((host, port)) != 0


@pytest.mark.network
def test_two_nodes_on_different_addresses_with_explicit_endpoints_form_a_team(tmp_path: Path) -> None:
    """Node 0 on 127.0.0.2, node 1 on 127.0.0.3, the recorder on 127.0.0.4, each dialling the others' endpoints
    (`--listen tcp/ADDR:PORT --connect ...`): both see each other (READY), bind only their own address, and the
    lock-step run they record together equals `simulate` of the same 2-robot team to 1e-9."""
    setup = TeamSetup.from_scenario(load_scenario("paper-line", OV))
    warm_up(setup)  # compile once here (and cache), not in the three processes side by side
    key = tmp_path / "team.key"
    generate_key(key)
    (p0,), (p1,), (pr,) = free_ports(1, "127.0.0.2"), free_ports(1, "127.0.0.3"), free_ports(1, "127.0.0.4")
    ep0, ep1, epr = f"tcp/127.0.0.2:{p0}", f"tcp/127.0.0.3:{p1}", f"tcp/127.0.0.4:{pr}"
    sets = [a for o in OV for a in ("--set", o)]
    base = [sys.executable, "-m", "formation_mpc.cli"]
    cmds = {
        0: [*base, "node", "--scenario", "paper-line", "--id", "0", "--key-file", str(key), "--listen", ep0,
            "--connect", ep1, "--lockstep", "--pose-every", "1", "--log", str(tmp_path / "node-0.jsonl"), *sets],
        1: [*base, "node", "--scenario", "paper-line", "--id", "1", "--key-file", str(key), "--listen", ep1,
            "--connect", f"{ep0},{epr}", "--lockstep", "--pose-every", "1", "--log", str(tmp_path / "node-1.jsonl"),
            *sets],
        2: [*base, "record", "--scenario", "paper-line", "--out", str(tmp_path), "--key-file", str(key),
            "--listen", epr, "--connect", ep0, "--connect", ep1, "--lockstep", *sets],
    }  # fmt: skip
    procs: dict[int, subprocess.Popen] = {}
    try:
        for i, cmd in cmds.items():
            with open(tmp_path / f"proc-{i}.err", "w") as err:
                procs[i] = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err,
                                            text=True, start_new_session=True)  # fmt: skip
        pending = {procs[i].stdout: i for i in procs}
        end = time.monotonic() + 180.0
        while pending and time.monotonic() < end:  # READY: a node's only peer is alive (liveliness across hosts)
            ready, _, _ = select.select(list(pending), [], [], 0.5)
            for f in ready:
                if f.readline().strip() == "READY":
                    del pending[f]
            assert all(p.poll() is None for p in procs.values()), [(tmp_path / f"proc-{i}.err").read_text()
                                                                   for i in procs]  # fmt: skip
        assert not pending, f"not READY within 180 s: {sorted(pending.values())}"
        # each listens on its own address only
        assert _refused("127.0.0.1", p0)
        assert _refused("127.0.0.1", p1)
        assert not _refused("127.0.0.2", p0)
        time.sleep(0.3)
        start = time.time() + 0.5
        for p in procs.values():
            assert p.stdin is not None
            p.stdin.write(f"START {start!r}\n")
            p.stdin.flush()
        for i in (0, 1):
            assert procs[i].wait(timeout=120) == 0, (tmp_path / f"proc-{i}.err").read_text()
        rec = procs[2]
        assert rec.stdin is not None
        rec.stdin.write("STOP\n")
        rec.stdin.flush()
        assert rec.wait(timeout=60) == 0, (tmp_path / "proc-2.err").read_text()
    finally:
        _stop(list(procs.values()))
    got = read_launch(tmp_path).result
    ref = simulate(setup)
    assert got.poses.shape == ref.poses.shape == (201, 2, 3)
    np.testing.assert_allclose(got.poses, ref.poses, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.theta, ref.theta, rtol=0, atol=1e-9)
    for i in (0, 1):  # every cycle, the other robot was a neighbour
        cycles = [e for e in read_events(tmp_path / f"node-{i}.jsonl") if e["event"] == "cycle"]
        assert len(cycles) == 5
        assert all(e["nbrs"] == [1 - i] for e in cycles)


def test_endpoint_flags_resolve_and_bad_ones_are_one_line_errors(tmp_path: Path, capsys) -> None:
    class A:
        listen, listen_port, connect, connect_ports, zenoh_config = None, 7001, ["tcp/10.0.0.2:1,tcp/h:2"], "7002", None

    assert peer_endpoints(A()) == ("tcp/127.0.0.1:7001", ["tcp/10.0.0.2:1", "tcp/h:2", "tcp/127.0.0.1:7002"])
    A.listen = "tcp/127.0.0.2:5"
    with pytest.raises(ValueError, match="--listen ENDPOINT or --listen-port PORT, not both"):
        peer_endpoints(A())
    A.listen_port, A.connect, A.connect_ports, A.listen = None, [], "", None
    with pytest.raises(ValueError, match="no Zenoh endpoint"):
        peer_endpoints(A())
    # the CLI: one line, exit 2
    code = main(["node", "--scenario", "paper-line", "--id", "0", "--listen", "tcp/127.0.0.2:1", "--listen-port", "2"])
    assert code == 2
    err = capsys.readouterr().err
    assert "not both" in err
    assert len(err.strip().splitlines()) == 1
    code = main(["launch", "paper-line", "--listen", "tcp/127.0.0.2:1"])
    assert code == 2
    assert "--listen-host" in capsys.readouterr().err
    code = main(["launch", "paper-line", "--listen-host", "127.0.0.2", "--transport", "inproc"])
    assert code == 2
    assert "--transport zenoh" in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"--listen-host '192\.0\.2\.1' is not an IPv4 address of this computer"):
        free_ports(1, "192.0.2.1")


def test_zenoh_config_modes_and_files(tmp_path: Path) -> None:
    """Defaults stay loopback-style (peer, multicast off); --zenoh-mode and a config file change the session."""

    def get(conf, key):
        return json.loads(conf.get_json(key))

    conf = zenoh_config("tcp/127.0.0.2:7000", ["tcp/127.0.0.3:7000"])
    assert get(conf, "mode") == "peer"
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.2:7000"]
    assert get(zenoh_config(None, ["tcp/127.0.0.3:7447"], mode="client"), "mode") == "client"
    with pytest.raises(ValueError, match="--zenoh-mode must be one of peer, client, router"):
        zenoh_config(None, [], mode="broker")
    f = tmp_path / "zenoh.json5"
    f.write_text('{ mode: "router", connect: { endpoints: ["tcp/127.0.0.5:7447"] }, '
                 'scouting: { multicast: { enabled: false } } }')  # fmt: skip
    conf = zenoh_config("tcp/127.0.0.2:7001", [], config_file=f)
    assert get(conf, "mode") == "router"  # the file's, no flag given
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.5:7447"]  # the file's: no --connect given
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.2:7001"]  # the flag's
    assert get(zenoh_config(None, [], mode="peer", config_file=f), "mode") == "peer"
    f.write_text("{ mode: ")
    with pytest.raises(ValueError, match=r"--zenoh-config .* is not a readable Zenoh config"):
        zenoh_config(None, [], config_file=f)


@pytest.mark.network
def test_launch_on_another_address_binds_only_it_and_reproduces_simulate(tmp_path: Path) -> None:
    """`launch --listen-host 127.0.0.2` (launch_zenoh host=...): every process listens on that address and not on
    127.0.0.1, and the lock-step team it records equals `simulate` to 1e-9."""
    from formation_mpc.runtime.launch import launch_zenoh

    bound: list[tuple[bool, bool]] = []

    def check(team) -> None:  # once before the start, then while the run goes
        if not bound and team.start_time is not None:
            bound.extend((_refused("127.0.0.1", p), not _refused("127.0.0.2", p)) for p in team.ports)

    res = launch_zenoh("paper-line", OV, tmp_path, lockstep=True, pose_every=1, host="127.0.0.2", during=check,
                       ready_timeout_s=120, timeout_s=120)  # fmt: skip
    assert len(bound) == 3  # two nodes and the recorder
    assert all(not_on_1 and on_2 for not_on_1, on_2 in bound), bound
    ref = simulate(TeamSetup.from_scenario(load_scenario("paper-line", OV)))
    assert res.result.poses.shape == ref.poses.shape == (201, 2, 3)
    np.testing.assert_allclose(res.result.poses, ref.poses, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.result.theta, ref.theta, rtol=0, atol=1e-9)
