"""The per-robot runtime over Zenoh: bytes on the wire, loopback latency, processes sustained.

1. Payload per round per agent: our ROUND message (θ, leader estimate, x_0, indices; header and a 16-byte
   HMAC tag included) against what a trajectory-sharing distributed MPC sends per round for the same horizon:
   H = horizon / dt = 80 predicted states of 3 float64 (1,920 B), or states and inputs (80 × 5 × 8 = 3,200 B),
   before any header or authentication. Per cycle too (40 ROUNDs + 4 POSEs + 1 SWITCH).
2. Latency publish → receive between two Zenoh peers on loopback (two processes, multicast scouting off): the
   sender publishes real ROUND messages at 250 Hz; the receiver, blocking in `ZenohTransport.wait` as a node
   does, decodes each (HMAC check included) and stamps CLOCK_MONOTONIC (shared by the processes of a Linux
   host); p50 / p99 / max of receive − send over the samples.
3. Node processes sustained at the scenario's round rate (paper-line: 40 rounds per 0.4 s = 100 Hz): N real
   time `formation-mpc node` processes plus the recorder (`launch_zenoh`, range graph of an N-robot line) for
   a few cycles; the fraction of expected neighbour ROUND messages that arrived before their round deadline
   (1 − missing / Σ_cycles |neighbours| × rounds). N = 2, 4, 6, 8, 12, 16, ...; "sustained" = ≥ 95 % arrived;
   the sweep stops at the first N that fails. Every node logs its process CPU time (Zenoh threads included).
The machine is shared: the load average is recorded with each N.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np

from formation_mpc.runtime.launch import launch_zenoh
from formation_mpc.runtime.messages import (
    HEADER_BYTES,
    MAC_BYTES,
    POSE_BYTES,
    SWITCH_BYTES,
    RoundMessage,
    encode_round,
    round_bytes,
    team_id,
)
from formation_mpc.runtime.zenoh_transport import ZenohTransport, free_loopback_ports, loopback_endpoint
from formation_mpc.scenario import load_scenario

LATENCY_SAMPLES = 2000
LATENCY_HZ = 250.0
SWEEP = (2, 4, 6, 8, 12, 16, 20, 24, 32)
SUSTAINED = 0.95
CYCLES = 8  # per N (3.2 s of team time)
BUDGET_S = 200.0  # stop the sweep before starting an N once this much wall time is spent

RECEIVER = textwrap.dedent(
    """
    import json, sys, time
    from formation_mpc.runtime.messages import Decoder, RoundMessage
    from formation_mpc.runtime.zenoh_transport import ZenohTransport, loopback_endpoint
    key = bytes.fromhex(sys.argv[1]); listen, connect, n = int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    tr = ZenohTransport("bench", 2, loopback_endpoint(listen), [loopback_endpoint(connect)])
    dec = Decoder("bench", key, 1e9)
    got = {}
    print("READY", flush=True)
    end = time.monotonic() + 60.0  # never outlive the benchmark
    last = time.monotonic() + 20.0  # until the first message; then stop 2 s after the last one (some may be lost)
    while len(got) < n and time.monotonic() < min(end, last + 2.0):
        tr.wait(0.01)
        for data in tr.receive():
            msg = dec.decode(data, 0.0)
            if isinstance(msg, RoundMessage):
                got[msg.round_index + 65536 * msg.cycle] = time.monotonic_ns()
                last = time.monotonic()
    tr.close()
    print(json.dumps(got), flush=True)
    """
)


def payload() -> dict[str, Any]:
    """Bytes per round and per cycle, ours against trajectory sharing (paper-line's horizon and rounds)."""
    scn = load_scenario("paper-line")
    steps = round(scn.mpc.horizon / scn.mpc.dt)
    rounds = scn.optimizer.rounds
    # a robot in the middle of the line of 7 lists its 6 neighbours (4 B each)
    msg = RoundMessage(team_id("bench"), 1, 1, 0.0, (0.0, 1.0, 0.5, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, 0,
                       neighbours=(0, 2, 3, 4, 5, 6))  # fmt: skip
    ours = len(encode_round(msg, bytes(32)))
    assert ours == round_bytes(6)
    traj_states = steps * 3 * 8
    traj_full = steps * (3 + 2) * 8
    per_cycle = rounds * ours + 4 * POSE_BYTES + SWITCH_BYTES
    return {
        "horizon_steps": steps,
        "rounds_per_cycle": rounds,
        "round_message_bytes": ours,
        "round_body_bytes": ours - HEADER_BYTES - MAC_BYTES,
        "header_and_mac_bytes": HEADER_BYTES + MAC_BYTES,
        "trajectory_states_bytes": traj_states,
        "trajectory_states_inputs_bytes": traj_full,
        "ratio_states": traj_states / ours,
        "ratio_states_inputs": traj_full / ours,
        "ours_per_cycle_bytes": per_cycle,
        "trajectory_states_per_cycle_bytes": rounds * traj_states,
        "trajectory_states_inputs_per_cycle_bytes": rounds * traj_full,
    }


def latency(samples: int = LATENCY_SAMPLES, hz: float = LATENCY_HZ) -> dict[str, Any]:
    """Publish → receive latency of ROUND messages between two Zenoh peer processes on loopback."""
    key = os.urandom(32)
    pa, pb = free_loopback_ports(2)
    tx = ZenohTransport("bench", 1, loopback_endpoint(pa), [])
    rx = subprocess.Popen([sys.executable, "-c", RECEIVER, key.hex(), str(pb), str(pa), str(samples)],
                          stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)  # fmt: skip
    try:
        assert rx.stdout is not None
        if rx.stdout.readline().strip() != "READY":
            raise RuntimeError("latency receiver did not start")
        end = time.monotonic() + 20.0
        while 2 not in tx.alive_peers():
            if time.monotonic() > end:
                raise RuntimeError("latency receiver not seen within 20 s")
            time.sleep(0.01)
        time.sleep(0.3)
        sent: dict[int, int] = {}
        period = 1.0 / hz
        t_next = time.monotonic()
        for k in range(samples):
            msg = RoundMessage(team_id("bench"), 1, k + 1, 0.0, (0.0, 1.0, 0.5, 0.0), (0.0, 0.0, 0.0),
                               (0.0, 0.0, 0.0), k // 65536, k % 65536)  # fmt: skip
            data = encode_round(msg, key)
            sent[k] = time.monotonic_ns()
            tx.publish_round(data)
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
        out, _ = rx.communicate(timeout=30)
        got = {int(k): v for k, v in json.loads(out.strip().splitlines()[-1]).items()}
    finally:
        if rx.poll() is None:
            rx.kill()
            rx.wait(timeout=10)
        tx.close()
    lat = np.array([(got[k] - sent[k]) * 1e-6 for k in sorted(got) if k in sent])
    return {
        "samples": samples,
        "received": int(lat.size),
        "rate_hz": hz,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "max_ms": float(lat.max()),
        "mean_ms": float(lat.mean()),
    }


def sustain(n: int, out: Path) -> dict[str, Any]:
    """N real-time node processes (+ recorder) for CYCLES cycles; fraction of neighbour messages in time."""
    ov = [f"agents.count={n}", f"formation.count={n}", f"world.duration={CYCLES * 0.4}"]
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    res = launch_zenoh("paper-line", ov, out, ready_timeout_s=150, timeout_s=60)
    wall = time.perf_counter() - t0
    expected = missing = 0
    cpu = []
    for i in range(n):
        ev = res.events[i]
        rounds = load_scenario("paper-line").optimizer.rounds
        expected += sum(len(e["nbrs"]) for e in ev if e["event"] == "cycle") * rounds
        missing += next(e for e in ev if e["event"] == "done")["missing"]
        start = next(e for e in ev if e["event"] == "start")
        end = next((e for e in ev if e["event"] == "cpu"), None)
        if end is not None:
            cpu.append((end["cpu_s"] - start["cpu_s"]) / max(1e-9, end["wall"] - start["start_time"]))
    arrived = 1.0 - missing / expected if expected else float("nan")
    return {
        "n": n,
        "expected_messages": expected,
        "missing": missing,
        "arrived_fraction": arrived,
        "sustained": bool(arrived >= SUSTAINED),
        "cpu_per_node": float(np.mean(cpu)) if cpu else None,
        "reached_cycles": res.summary["cycles"],
        "launch_wall_s": wall,
        "load_average_1min_before": load0,
    }


def run() -> dict[str, Any]:
    t_start = time.perf_counter()
    result: dict[str, Any] = {
        "name": "runtime_zenoh",
        "config": {
            "latency_samples": LATENCY_SAMPLES,
            "latency_hz": LATENCY_HZ,
            "sweep": list(SWEEP),
            "sustained_fraction": SUSTAINED,
            "cycles_per_n": CYCLES,
            "round_rate_hz": 100.0,
        },
        "payload": payload(),
        "latency": latency(),
        "sweep": [],
    }
    with tempfile.TemporaryDirectory(prefix="fmpc-bench-") as tmp:
        for n in SWEEP:
            if time.perf_counter() - t_start > BUDGET_S:
                result["stopped"] = f"time budget: N = {n} not tried"
                break
            row = sustain(n, Path(tmp) / f"n{n}")
            result["sweep"].append(row)
            if not row["sustained"]:
                result["stopped"] = f"N = {n} not sustained"
                break
    ok = [r["n"] for r in result["sweep"] if r["sustained"]]
    result["max_sustained_n"] = max(ok) if ok else 0
    return result


def print_table(result: dict[str, Any]) -> None:
    p = result["payload"]
    print(f"payload per round per agent (H = {p['horizon_steps']} steps, {p['rounds_per_cycle']} rounds per cycle)")
    print(f"  ours: ROUND message            {p['round_message_bytes']:6d} B  ({p['round_body_bytes']} B body with 6 "
          f"neighbours listed + {p['header_and_mac_bytes']} B header and HMAC tag)")  # fmt: skip
    print(f"  trajectory sharing, states     {p['trajectory_states_bytes']:6d} B  ({p['ratio_states']:.1f}x ours; "
          "payload only)")  # fmt: skip
    print(f"  trajectory sharing, + inputs   {p['trajectory_states_inputs_bytes']:6d} B  "
          f"({p['ratio_states_inputs']:.1f}x ours; payload only)")  # fmt: skip
    print(
        f"  per cycle: ours {p['ours_per_cycle_bytes']} B (40 ROUND + 4 POSE + 1 SWITCH); trajectory "
        f"{p['trajectory_states_per_cycle_bytes']} / {p['trajectory_states_inputs_per_cycle_bytes']} B"
    )
    la = result["latency"]
    print(f"latency publish -> receive, 2 Zenoh peer processes on loopback, {la['received']}/{la['samples']} "
          f"ROUND messages at {la['rate_hz']:.0f} Hz: p50 {la['p50_ms']:.3f} ms, p99 {la['p99_ms']:.3f} ms, "
          f"max {la['max_ms']:.2f} ms")  # fmt: skip
    print("node processes at 100 Hz rounds (N nodes + 1 recorder), neighbour ROUND messages before their deadline:")
    print(f"  {'N':>3} {'expected':>9} {'missing':>8} {'arrived':>8} {'sustained':>9} {'CPU/node':>8} "
          f"{'launch s':>8} {'load':>5}")  # fmt: skip
    for r in result["sweep"]:
        cpu = f"{100 * r['cpu_per_node']:.0f} %" if r["cpu_per_node"] is not None else "-"
        print(f"  {r['n']:>3} {r['expected_messages']:>9} {r['missing']:>8} {100 * r['arrived_fraction']:>7.1f}% "
              f"{'yes' if r['sustained'] else 'NO':>9} {cpu:>8} {r['launch_wall_s']:>8.1f} "
              f"{r['load_average_1min_before']:>5.2f}")  # fmt: skip
    print(
        f"  largest N sustained (>= {100 * result['config']['sustained_fraction']:.0f} % in time): "
        f"{result['max_sustained_n']}" + (f"; {result['stopped']}" if result.get("stopped") else "")
    )


if __name__ == "__main__":
    r = run()
    print_table(r)
