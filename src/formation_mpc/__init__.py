"""formation-mpc: distributed virtual-leader moving formation control with behavior-based MPC.

Implements G. Droge, *Distributed Virtual Leader Moving Formation Control Using Behavior-based MPC*:
unicycle followers tracking an arc-moving virtual leader through the ε-point controller, and a team
that negotiates the leader's motion and the formation's rotation and scale by distributed optimization.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("formation-mpc")
except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
