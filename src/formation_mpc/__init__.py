"""formation-mpc: distributed virtual-leader moving formation control with behavior-based MPC.

Implements G. Droge, *Distributed Virtual Leader Moving Formation Control Using Behavior-based MPC*:
unicycle followers tracking an arc-moving virtual leader through the ε-point controller, and a team
that negotiates the leader's motion and the formation's rotation and scale by distributed optimization.
"""

import os
from importlib.metadata import PackageNotFoundError, version

# numba's OpenMP threads spin between parallel calls by default; on a robot's shared cores (or a loaded
# machine) that spinning makes a 0.3 ms kernel call take 15 ms. Sleep instead, unless the user chose.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

try:
    __version__ = version("formation-mpc")
except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
