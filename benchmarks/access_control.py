"""What Zenoh's access control costs a member compared with its gate (docs/security.md).

A member's transport (a robot's key file, so the team's access-control rules; no rate limit) receives N puts
of junk from a process holding robot 3's link credentials, twice: on robot 5's key expression, which the access
control denies on arrival, and on robot 3's own, which it lets through to the gate (rejected there as a bad
version). Reported: the receiving process's CPU time (Zenoh's threads included) per case, and per message.
Loopback only, multicast scouting off, explicit endpoints; the sender blocks on congestion so that every put
arrives. The machine is shared: the load average is recorded.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

N = 200_000

SENDER = r"""
import sys, time, zenoh
from formation_mpc.runtime.keys import LinkCredentials, link_credentials
from formation_mpc.runtime.zenoh_transport import round_key, zenoh_config
c = link_credentials(sys.argv[2])
s = zenoh.open(zenoh_config(None, [sys.argv[1]], credentials=LinkCredentials(c.user, c.password, c.users_file)))
time.sleep(1.0)
pub = s.declare_publisher(round_key("team", int(sys.argv[3])), congestion_control=zenoh.CongestionControl.BLOCK)
junk = b"FMPC\x03\x01" + bytes(226)
for _ in range(int(sys.argv[4])):
    pub.put(junk)
time.sleep(0.5)
s.close()
"""


def run() -> dict[str, Any]:
    from formation_mpc.runtime.keys import link_credentials, write_member_files
    from formation_mpc.runtime.launch import BROADCASTER_ID, member_gate
    from formation_mpc.runtime.messages import MemberKeys
    from formation_mpc.runtime.zenoh_transport import ZenohTransport, free_loopback_ports

    secret = os.urandom(32)
    members = [*range(7), BROADCASTER_ID]
    with tempfile.TemporaryDirectory() as tmp:
        files = write_member_files(Path(tmp) / "keys", secret, members)
        ep = f"tcp/127.0.0.1:{free_loopback_ports(1)[0]}"
        keys = MemberKeys.derive(secret, 0, members)
        rx = ZenohTransport("team", 0, ep, [], gate=member_gate(keys), credentials=link_credentials(files[0]),
                            key_rate=math.inf)  # fmt: skip
        env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
        out: dict[str, Any] = {"messages": N}
        try:
            for case, key in (("denied_by_access_control", 5), ("rejected_by_the_gate", 3)):
                before = sum(rx.gate.rejected.values()) if rx.gate else 0
                cpu = time.process_time()
                subprocess.run([sys.executable, "-c", SENDER, ep, str(files[3]), str(key), str(N)], check=True,
                               env=env, timeout=300)  # fmt: skip
                cpu = time.process_time() - cpu
                reached = (sum(rx.gate.rejected.values()) if rx.gate else 0) - before
                out[case] = {"cpu_s": cpu, "us_per_message": 1e6 * cpu / N, "reached_the_gate": reached}
        finally:
            rx.close()
    out["load_average"] = os.getloadavg()
    return out


def print_table(result: dict[str, Any]) -> None:
    print(f"{result['messages']:,} puts from robot 3's link to robot 0 (load average "
          f"{', '.join(f'{x:.1f}' for x in result['load_average'])})")  # fmt: skip
    print(f"{'case':<28}{'CPU [s]':>10}{'µs/message':>12}{'at the gate':>13}")
    for case in ("denied_by_access_control", "rejected_by_the_gate"):
        r = result[case]
        print(f"{case:<28}{r['cpu_s']:>10.2f}{r['us_per_message']:>12.2f}{r['reached_the_gate']:>13,}")


if __name__ == "__main__":
    print_table(run())
