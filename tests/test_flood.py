"""A flood during a real-time run (loopback only, every loop bounded): a local process sends forged messages on
the team's key expressions as fast as it can while `launch` runs the short paper-line path in wall-clock time.
The flooding process runs at the lowest CPU priority: its busy loop alone takes a whole core of this 2-core
machine from the robots whatever it sends (a flooded run at normal priority, load average 18: 0.27 m mean
formation error, the final waypoint missed, with none of its messages delivered).

* Without the team's link credentials (a keyless process) it gets no session: none of its messages reaches a
  member; lock-step nodes under such a flood reproduce the simulator exactly.
* With a robot's link credentials but not the message keys (an insider link; every other message on that
  robot's key expressions, the rest spread over the others') its forgeries on that robot's key expressions
  reach every other member and are rejected by the gates before queueing, counted, and reported (a
  warning line per member, the launch summary); the members' access control drops the rest on arrival.
"""

from __future__ import annotations

import json
import select
import subprocess
import sys
from pathlib import Path

import pytest

from formation_mpc.runtime.launch import BROADCASTER_ID, ProcessTeam, launch_zenoh
from formation_mpc.runtime.messages import FLOOD_RATE

#: The short real-time path of the runtime tests: two waypoints past obstacle gate A (about 10 s simulated).
RT = ["waypoints.points=[[3.5,0.0],[6.0,0.5]]", "world.duration=20.0"]
#: The same with 4 robots: a wall-clock node needs about 0.15 CPU-s per 0.4 s cycle, so 2 cores carry 4 nodes and
#: the recorder (7 nodes skip most of their gradient rounds as late, flood or not).
RT4 = [*RT, "agents.count=4", "formation.count=4"]

ROGUE = r"""
import itertools, json, os, signal, sys, time
import zenoh
signal.signal(signal.SIGTERM, lambda *a: (_ for _ in ()).throw(KeyboardInterrupt))
from formation_mpc.runtime.zenoh_transport import pose_key, round_key, zenoh_config
ports, seconds, ids, creds = json.loads(sys.argv[1]), float(sys.argv[2]), json.loads(sys.argv[3]), sys.argv[4]
own = int(sys.argv[5])  # the member whose link credentials it has (-1: none)
os.nice(19)  # what is tested is what its messages do to the team, not the share of the 2 cores its loop takes
credentials = None
if creds:
    from formation_mpc.runtime.keys import link_credentials
    credentials = link_credentials(creds)
session = zenoh.open(zenoh_config(None, [f"tcp/127.0.0.1:{p}" for p in ports], credentials=credentials))
pubs = {(i, k): session.declare_publisher(k("team", i), express=True, congestion_control=zenoh.CongestionControl.DROP)
        for i in ids for k in (round_key, pose_key)}
mine = [p for (i, _), p in pubs.items() if i == own]
rest = [p for (i, _), p in pubs.items() if i != own]
# with a link, every other message goes on the key expressions the link may put on (the members' access control
# drops the rest on arrival): what reaches the gates is 4 times a uniform share (2 of 16 key expressions)
order = [p for pair in zip(rest, itertools.cycle(mine)) for p in pair] if mine else rest
time.sleep(1.0)
peers = len(list(session.info.peers_zid()))
print(json.dumps({"event": "flooding", "peers": peers}), flush=True)
junk = [b"FMPC\x03\x01" + os.urandom(226) for _ in range(64)]
sent, t0 = 0, time.monotonic()
try:
    while time.monotonic() - t0 < seconds:
        for pub in order:
            pub.put(junk[sent % 64])
            sent += 1
except KeyboardInterrupt:  # the launch is over: report what was sent
    pass
elapsed = time.monotonic() - t0
print(json.dumps({"event": "done", "sent": sent, "seconds": elapsed, "rate": sent / elapsed, "peers": peers}),
      flush=True)
session.close()
"""


def _flood(team: ProcessTeam, rogue: list[subprocess.Popen], creds_of: int | None, seconds: float) -> None:
    if rogue:
        return
    ids = [*range(team.n), BROADCASTER_ID]
    creds = "" if creds_of is None else str(team.key_files[creds_of])
    own = -1 if creds_of is None else creds_of
    cmd = [sys.executable, "-c", ROGUE, json.dumps(team.ports), str(seconds), json.dumps(ids), creds, str(own)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rogue.append(p)
    # wait (at most 30 s) until it floods: a short lock-step team could otherwise finish before the rogue has its
    # publishers, and a flood that never started would prove nothing
    assert p.stdout is not None
    ready, _, _ = select.select([p.stdout], [], [], 30.0)
    assert ready, "the rogue did not start flooding within 30 s"
    p.stdout.readline()  # its {"event": "flooding", ...} line


def _finish(rogue: list[subprocess.Popen]) -> dict:
    p = rogue[0]
    try:
        out, err = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
    lines = [json.loads(x) for x in out.splitlines() if x.startswith("{")]
    assert lines, err
    return lines[-1]


def _launch(tmp: Path, creds_of: int | None = None, seconds: float = 0.0, overrides: list[str] = RT):
    rogue: list[subprocess.Popen] = []

    def during(team: ProcessTeam) -> None:
        if seconds:
            _flood(team, rogue, creds_of, seconds)

    try:
        res = launch_zenoh("paper-line", overrides, tmp, ready_timeout_s=90, timeout_s=150, during=during)
    finally:
        for p in rogue:
            if p.poll() is None:
                p.terminate()
    return res, (_finish(rogue) if rogue else None)


@pytest.mark.network
def test_a_keyless_flood_at_full_rate_reaches_nobody(tmp_path: Path) -> None:
    """Real time, the short paper-line path with 4 robots (a team 2 cores carry, as in the other wall-clock
    tests), a keyless process flooding at its full rate the whole run: it gets no session, not one of its messages
    reaches a member, and the team reaches both waypoints with a mean formation error within the real-time
    tests' bound of the simulator's (0.05 m). The flood's only effect is the CPU its loop takes from the robots
    (the lock-step test below shows what the team computes is unchanged). Measured on a 2-core machine at load
    average 1-12, 4 robots: mean formation error 0.0003-0.021 m flooded (four launches, the rogue at
    92,000-610,000 messages/s) against 0.0000 and 0.0007 m undisturbed and 0.0030 m simulated."""
    from formation_mpc.io import summarize
    from formation_mpc.scenario import load_scenario
    from formation_mpc.sim import TeamSetup, simulate

    flooded, rogue = _launch(tmp_path / "flood", seconds=25.0, overrides=RT4)
    s = flooded.summary
    ref = summarize(simulate(TeamSetup.from_scenario(load_scenario("paper-line", RT4))))
    print("flooded", s["formation_mean_distance_m"], "sim", ref["formation_mean_distance_m"], "rogue", rogue)
    # it did flood: had its messages arrived, every second of them would be a flood at a member (the rate depends
    # on the CPU it gets at nice 19: 200,000-800,000 messages/s measured on an idle machine, 19,000-54,000 at
    # load average 40)
    assert rogue["rate"] > FLOOD_RATE
    assert rogue["peers"] == 0  # no member gave it a session
    assert flooded.security["rejected"] == 0  # so nothing of it arrived anywhere
    assert all(m["admitted"] > 100 for m in flooded.security["members"].values())  # the team's own traffic did
    assert s["final_waypoint_reached"]
    assert abs(s["formation_mean_distance_m"] - ref["formation_mean_distance_m"]) < 0.05


@pytest.mark.network
def test_a_keyless_flood_changes_nothing_in_lock_step(tmp_path: Path) -> None:
    """Lock-step nodes under the same full-rate keyless flood reproduce `simulate` (every sample that arrived to
    1e-9, every θ): the flood has no effect at all on what the team computes."""
    import numpy as np

    from formation_mpc.scenario import load_scenario
    from formation_mpc.sim import TeamSetup, simulate

    ov = ["agents.count=3", "formation.count=3", "world.duration=1.2"]
    rogue: list[subprocess.Popen] = []

    def during(team: ProcessTeam) -> None:
        _flood(team, rogue, None, 30.0)

    try:
        res = launch_zenoh("paper-line", ov, tmp_path, lockstep=True, pose_every=1, ready_timeout_s=90,
                           timeout_s=120, during=during)  # fmt: skip
    finally:
        for p in rogue:
            if p.poll() is None:
                p.terminate()
    stats = _finish(rogue)
    assert stats["peers"] == 0
    assert stats["rate"] > FLOOD_RATE  # (as above)
    assert res.security["rejected"] == 0
    ref = simulate(TeamSetup.from_scenario(load_scenario("paper-line", ov)))
    assert res.heard.mean() > 0.5
    np.testing.assert_allclose(res.result.poses[res.heard], ref.poses[res.heard], rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.result.theta, ref.theta, rtol=0, atol=1e-9)


@pytest.mark.network
def test_a_flood_over_a_team_link_is_rejected_counted_and_reported(tmp_path: Path) -> None:
    """With robot 3's link credentials the rogue floods every member's key expressions (GOAL's too; every other
    message on robot 3's): the access control of each member drops on arrival all but robot 3's, so robot 3 itself
    (which ignores its own key expressions) rejects nothing; the others' gates reject the flood on robot 3's,
    count and report it.

    How many messages a second arrive depends on the CPU the rogue gets (it runs at nice 19): the assertions are
    what a gate guarantees whatever the rate. A gate counts its rejections in windows of at least 1 s, each
    starting at a rejection; a window with more than FLOOD_RATE of them is a flood (`floods`), and the reported
    peak is at least every window's count / length. So a member that saw a flood reports a peak above FLOOD_RATE,
    and, since its windows lie within the rogue's flood (which goes on until the launch is over) but for up to
    1 s at either end, its peak is at least its rejections / (the flood's seconds + 2): its average rate over the
    flood. (Not rejections / floods: windows of at most FLOOD_RATE rejections add rejections but no flood.)

    Measured at load averages 23-40, two runs (the rogue sending 7,200 and 9,400 messages/s for 72 and 50 s):
    every member but robot 3 rejected 6,400-8,000 messages in 13-17 floods, peak 325-468 /s against an average of
    102-135 /s over the flood (rejections / floods: 390-590, above the member's peak at 11 of the 12); the CI run's peak
    was 320 /s. With a uniform share on robot 3's key expressions, at load average 25-33, the members rejected
    110 /s at most: no flood."""
    flooded, rogue = _launch(tmp_path / "flood", creds_of=3, seconds=600.0)  # until the launch is over
    sec = flooded.security
    members = sec["members"]
    per_member = {m: (sum(g["rejected"].values()), g["floods"], g["peak_rejected_per_s"]) for m, g in members.items()}
    print("flooded", flooded.summary["formation_mean_distance_m"], "rogue", rogue,
          {k: v for k, v in sec.items() if k != "members"}, per_member)  # fmt: skip
    assert rogue["peers"] > 0  # it has a link this time
    for i in (0, 1, 2, 4, 5, 6):  # every member but robot 3 saw a flood: more than FLOOD_RATE rejections in 1 s
        assert members[str(i)]["floods"] > 0, i
        assert sum(members[str(i)]["rejected"].values()) > FLOOD_RATE, i
    assert sec["rejected"] == sum(sum(g["rejected"].values()) for g in members.values())
    assert sec["floods"] == sum(g["floods"] for g in members.values())
    assert sec["peak_rejected_per_s"] == max(g["peak_rejected_per_s"] for g in members.values())
    assert sec["peak_rejected_per_s"] > FLOOD_RATE
    flood_s = rogue["seconds"]
    for name, g in members.items():
        rejected = sum(g["rejected"].values())
        if g["floods"] > 0:
            assert g["peak_rejected_per_s"] > FLOOD_RATE, name
        # the peak is reported to 0.1 messages/s
        assert g["peak_rejected_per_s"] + 0.05 >= rejected / (flood_s + 2.0), (name, g, flood_s)
    assert flooded.summary["rejected_messages"] == sec["rejected"]
    assert members["3"]["rejected"] == {}  # nothing on the other members' key expressions got through
    for i in (0, 1, 2, 4, 5, 6):
        err = (tmp_path / "flood" / "nodes" / f"node-{i}.err").read_text()
        assert "warning: flood" in err
    # the run goes on (its quality is not bounded: the flood costs every member CPU; measured on 2 shared cores
    # at 91,000 messages/s: final waypoint reached, mean formation error 0.13 m)
    assert flooded.summary["cycles"] > 10
