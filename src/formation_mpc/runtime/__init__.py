"""Per-robot runtime: the wire format, team keys, and the transports between robot processes.

Layering: `messages` and `keys` are pure Python (struct, hmac); `transport` defines the `Transport` protocol,
the in-process bus and the fault-injection wrapper; `zenoh_transport` implements the protocol over Eclipse
Zenoh and is imported on demand (``from formation_mpc.runtime.zenoh_transport import ZenohTransport``).
"""

from formation_mpc.runtime.messages import (
    Decoder,
    Drop,
    Kind,
    Limits,
    PoseMessage,
    RoundMessage,
    SequenceCounter,
    encode,
    encode_pose,
    encode_round,
    team_id,
)
from formation_mpc.runtime.transport import FaultyTransport, InProcBus, InProcTransport, Transport, TransportError

__all__ = [
    "Decoder",
    "Drop",
    "FaultyTransport",
    "InProcBus",
    "InProcTransport",
    "Kind",
    "Limits",
    "PoseMessage",
    "RoundMessage",
    "SequenceCounter",
    "Transport",
    "TransportError",
    "encode",
    "encode_pose",
    "encode_round",
    "team_id",
]
