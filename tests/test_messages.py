"""Wire format, authentication, validation and replay protection of runtime messages; team keys."""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import math
import os
import random
import stat
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_mpc.runtime import keys
from formation_mpc.runtime.messages import (
    HEADER_BYTES,
    MAC_BYTES,
    MAGIC,
    MAX_LISTED,
    POSE_BYTES,
    ROUND_BYTES,
    VERSION,
    Decoder,
    Drop,
    Gate,
    GoalMessage,
    Kind,
    Limits,
    PoseMessage,
    RoundMessage,
    SequenceCounter,
    SwitchMessage,
    encode,
    encode_pose,
    encode_round,
    round_bytes,
    team_id,
)

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
TEAM = "alpha"
TID = team_id(TEAM)
T_SEND = 100.0


def round_msg(seq: int = 1, **kw: object) -> RoundMessage:
    fields: dict[str, object] = {
        "team_id": TID,
        "sender": 3,
        "seq": seq,
        "time": T_SEND,
        "theta": (0.25, 1.5, 0.5, -0.125),
        "leader_pose": (1.0, -2.0, 0.3),
        "x0": (0.5, 0.25, -1.0),
        "cycle": 12,
        "round_index": 39,
    }
    fields.update(kw)
    return RoundMessage(**fields)  # type: ignore[arg-type]


def pose_msg(seq: int = 1, **kw: object) -> PoseMessage:
    fields: dict[str, object] = {
        "team_id": TID,
        "sender": 4,
        "seq": seq,
        "time": T_SEND,
        "pose": (0.1, 0.2, 3.0),
        "inputs": (0.15, -0.5),
    }
    fields.update(kw)
    return PoseMessage(**fields)  # type: ignore[arg-type]


def decoder(**kw: object) -> Decoder:
    return Decoder(TEAM, KEY, 1.0, **kw)  # type: ignore[arg-type]


def resign(data: bytes, key: bytes = KEY) -> bytes:
    """Returns `data` with its MAC recomputed, so that a crafted header/body passes authentication."""
    signed = data[:-MAC_BYTES]
    return signed + hmac.new(key, signed, hashlib.sha256).digest()[:MAC_BYTES]


def patch_header(data: bytes, **kw: object) -> bytes:
    """Returns `data` with header fields replaced and the MAC recomputed."""
    names = ("magic", "version", "kind", "team", "sender", "seq", "time")
    values = dict(zip(names, struct.unpack_from("<4sBBIIQd", data), strict=True))
    values.update(kw)
    return resign(struct.pack("<4sBBIIQd", *values.values()) + data[HEADER_BYTES:])


def only_drop(dec: Decoder, reason: Drop) -> None:
    """Asserts that `dec` counted exactly one drop, for `reason`, and accepted nothing."""
    assert dec.drops[reason] == 1
    assert sum(dec.drops.values()) == 1
    assert dec.accepted == 0


# ---- format -----------------------------------------------------------------------------------------------


def test_round_trip_round_and_pose() -> None:
    dec = decoder()
    r, p = round_msg(seq=7), pose_msg(seq=9)
    br, bp = encode_round(r, KEY), encode_pose(p, KEY)
    assert (len(br), len(bp)) == (ROUND_BYTES, POSE_BYTES) == (260, 86)
    assert br[:4] == MAGIC
    assert br[4] == VERSION
    assert br[5] == Kind.ROUND
    assert bp[5] == Kind.POSE
    assert dec.decode(br, T_SEND + 0.1) == r
    assert dec.decode(bp, T_SEND + 0.1) == p
    assert encode(r, KEY) == br
    assert encode(p, KEY) == bp
    assert dec.accepted == 2
    assert sum(dec.drops.values()) == 0


@pytest.mark.parametrize("listed", [(), (0,), (0, 1, 2, 4, 5, 6, 9, 4_000_000_000), tuple(range(4, 4 + MAX_LISTED))])
def test_round_trip_of_neighbour_lists(listed: tuple[int, ...]) -> None:
    """A ROUND message carries its sender's neighbour list (a u16 count, then u32 ids): 4 bytes per listed id,
    decoded bit-exact, at every length up to MAX_LISTED."""
    dec = decoder()
    msg = round_msg(neighbours=listed, pushed_v=0.5, degree=len(listed))
    data = encode_round(msg, KEY)
    assert len(data) == round_bytes(len(listed)) == 260 + 4 * len(listed)
    assert struct.unpack_from("<H", data, ROUND_BYTES - MAC_BYTES - 2) == (len(listed),)
    out = dec.decode(data, T_SEND)
    assert out == msg
    assert isinstance(out, RoundMessage)
    assert out.neighbours == listed
    assert all(type(j) is int for j in out.neighbours)
    assert Gate(TEAM, KEY).admit(data)


def _listing(ids: list[int], count: int | None = None, sender: int = 3) -> bytes:
    """A ROUND message of `sender` whose list holds `ids` (any order) under the count `count` (default: their
    number), with a valid tag: what a key holder could send."""
    base = encode_round(round_msg(sender=sender), KEY)[: ROUND_BYTES - MAC_BYTES - 2]
    n = len(ids) if count is None else count
    return resign(base + struct.pack(f"<H{len(ids)}I", n, *ids) + bytes(MAC_BYTES))


@pytest.mark.parametrize(
    ("ids", "count", "reason"),
    [
        ([1, 2], 3, Drop.BAD_LENGTH),  # a count above what the length holds
        ([1, 2, 5], 2, Drop.BAD_LENGTH),  # ... below it
        (list(range(MAX_LISTED + 1)), None, Drop.BAD_LENGTH),  # more than a ROUND message may list
        ([], 0xFFFF, Drop.BAD_LENGTH),
        ([2, 1], None, Drop.BAD_NEIGHBOURS),  # not ascending
        ([1, 1], None, Drop.BAD_NEIGHBOURS),  # a repeated id
        ([1, 3, 4], None, Drop.BAD_NEIGHBOURS),  # the sender (3) in its own list
        ([3], None, Drop.BAD_NEIGHBOURS),
    ],
)
def test_bad_neighbour_lists_are_dropped_with_their_reason(ids: list[int], count: int | None, reason: Drop) -> None:
    dec = decoder()
    data = _listing(ids, count)
    assert dec.decode(data, T_SEND) is reason
    only_drop(dec, reason)
    assert dec.last_sequence(3, Kind.ROUND) is None
    gate = Gate(TEAM, KEY)  # the gate checks the length (from the count), the decoder the ids
    assert gate.admit(data) is (reason is not Drop.BAD_LENGTH)
    assert gate.rejected[Drop.BAD_LENGTH] == (reason is Drop.BAD_LENGTH)


def test_neighbour_lists_are_validated_when_built() -> None:
    assert round_msg(neighbours=[0, 7]).neighbours == (0, 7)
    for bad, match in [((2, 1), "strictly ascending"), ((1, 3), "other than the sender 3"), ((1, 1), "ascending"),
                       ((True,), "neighbour id"), ((-1,), "neighbour id"), ((2**32,), "neighbour id"),
                       (5, "sequence of agent ids"), (range(MAX_LISTED + 1), "at most 1024")]:  # fmt: skip
        with pytest.raises(ValueError, match=match):
            round_msg(neighbours=bad)


def test_every_kind_decodes_to_the_validated_message_with_the_same_field_types() -> None:
    """The decoder builds messages from wire values without re-running the checks: the result must equal the
    message built (and validated) by its constructor, field by field and type by type, for all four kinds."""
    dec = decoder()
    sent = [
        round_msg(seq=3),
        pose_msg(seq=4),
        SwitchMessage(TID, 2, 5, T_SEND, (0.1, 1.2, 0.5, -0.3), (1.0, -2.0, 0.25), float("nan"), 7, 1),
        GoalMessage(TID, 0xFFFF_FF00, 6, T_SEND, 8, 2, True),
    ]
    for msg in sent:
        out = dec.decode(encode(msg, KEY), T_SEND)
        assert type(out) is type(msg)
        for f in dataclasses.fields(msg):
            a, b = getattr(out, f.name), getattr(msg, f.name)
            assert type(a) is type(b), f.name
            assert a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b)), f.name


def test_round_trip_is_bit_exact_for_awkward_floats() -> None:
    dec = decoder(limits=Limits(gamma_min=1e-300))
    msg = round_msg(theta=(-0.0, 5e-324 * 1e290, 1 / 3, -math.pi), leader_pose=(1e-310, -1e3, math.e))
    out = dec.decode(encode_round(msg, KEY), T_SEND)
    assert isinstance(out, RoundMessage)
    assert out == msg
    assert math.copysign(1.0, out.theta[0]) == -1.0


def test_fields_are_coerced_to_tuples_of_floats_and_validated() -> None:
    msg = round_msg(theta=[0, 1, 2, 3])
    assert msg.theta == (0.0, 1.0, 2.0, 3.0)
    assert all(type(v) is float for v in msg.theta)
    with pytest.raises(ValueError, match="theta must have 4 entries"):
        round_msg(theta=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="round_index"):
        round_msg(round_index=70000)
    with pytest.raises(ValueError, match="seq"):
        round_msg(seq=-1)
    with pytest.raises(ValueError, match="inputs"):
        pose_msg(inputs=(1.0, "fast"))
    with pytest.raises(ValueError, match="encode_round needs a RoundMessage"):
        encode_round(pose_msg(), KEY)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="at least 16"):
        encode_round(round_msg(), b"short")


def test_team_id_is_a_stable_hash_and_validates_names() -> None:
    assert team_id("alpha") == team_id("alpha")
    assert team_id("alpha") != team_id("beta")
    assert team_id("alpha") == int.from_bytes(hashlib.sha256(b"fmpc-team:alpha").digest()[:4], "little")
    assert team_id(17) == 17
    with pytest.raises(ValueError, match="team name"):
        team_id("a/b")
    with pytest.raises(ValueError, match="out of range"):
        team_id(2**32)


def test_sequence_counter_increases_and_restart_continues_above() -> None:
    first = SequenceCounter()
    a = [first.next() for _ in range(1000)]
    assert a == list(range(a[0], a[0] + 1000))
    restarted = SequenceCounter()  # a node restarted later starts from a later wall-clock time in ns
    assert restarted.next() > a[-1]
    assert SequenceCounter(5).next() == 5


# ---- every drop reason ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "data",
    [b"", b"FMPC", encode_round(round_msg(), KEY)[:-1], encode_round(round_msg(), KEY) + b"\0", None, "FMPC" * 40],
)
def test_bad_length(data: object) -> None:
    dec = decoder()
    assert dec.decode(data, T_SEND) is Drop.BAD_LENGTH
    only_drop(dec, Drop.BAD_LENGTH)


def test_pose_length_under_round_kind_is_bad_length() -> None:
    dec = decoder()
    data = patch_header(encode_pose(pose_msg(), KEY), kind=int(Kind.ROUND))
    assert dec.decode(data, T_SEND) is Drop.BAD_LENGTH
    only_drop(dec, Drop.BAD_LENGTH)


@pytest.mark.parametrize(
    ("header", "reason"),
    [
        ({"magic": b"XMPC"}, Drop.BAD_MAGIC),
        ({"version": VERSION + 1}, Drop.BAD_VERSION),
        ({"version": 6}, Drop.BAD_VERSION),  # a peer from before the neighbour lists
        ({"version": 7}, Drop.BAD_VERSION),
        ({"kind": 9}, Drop.BAD_KIND),
        ({"team": team_id("beta")}, Drop.WRONG_TEAM),
    ],
)
def test_header_drops_even_with_a_valid_mac(header: dict[str, object], reason: Drop) -> None:
    dec = decoder()
    data = patch_header(encode_round(round_msg(), KEY), **header)
    assert dec.decode(data, T_SEND) is reason
    only_drop(dec, reason)


def test_wrong_key_is_bad_mac() -> None:
    dec = decoder()
    assert dec.decode(encode_round(round_msg(), OTHER_KEY), T_SEND) is Drop.BAD_MAC
    assert dec.decode(encode_pose(pose_msg(), OTHER_KEY), T_SEND) is Drop.BAD_MAC
    assert dec.drops[Drop.BAD_MAC] == 2
    assert dec.accepted == 0


@pytest.mark.parametrize(
    "msg",
    [
        round_msg(theta=(0.0, math.nan, 0.5, 0.0)),
        round_msg(leader_pose=(math.inf, 0.0, 0.0)),
        round_msg(x0=(0.0, 0.0, -math.inf)),
        round_msg(time=math.nan),
        pose_msg(inputs=(math.nan, 0.0)),
        pose_msg(time=math.inf),
    ],
)
def test_non_finite(msg: RoundMessage | PoseMessage) -> None:
    dec = decoder()
    assert dec.decode(encode(msg, KEY), T_SEND) is Drop.NON_FINITE
    only_drop(dec, Drop.NON_FINITE)


LIM = Limits(world_bound=50.0, gamma_min=0.1, gamma_max=5.0, v_max=2.0, omega_max=3.0, angle_bound=100.0)


@pytest.mark.parametrize(
    "msg",
    [
        round_msg(theta=(0.0, 0.0, 0.5, 0.0)),  # γ = 0
        round_msg(theta=(0.0, -1.0, 0.5, 0.0)),  # γ < 0
        round_msg(theta=(0.0, 0.05, 0.5, 0.0)),  # γ below gamma_min
        round_msg(theta=(0.0, 6.0, 0.5, 0.0)),  # γ above gamma_max
        round_msg(theta=(1e9, 1.0, 0.5, 0.0)),  # |Ψ| huge
        round_msg(theta=(0.0, 1.0, -2.5, 0.0)),  # |v_l| > v_max
        round_msg(theta=(0.0, 1.0, 0.5, 3.5)),  # |ω_l| > omega_max
        round_msg(leader_pose=(0.0, 51.0, 0.0)),  # beyond the world bound
        round_msg(leader_pose=(0.0, 0.0, -1e6)),  # |ψ_l| huge
        round_msg(x0=(-60.0, 0.0, 0.0)),
        round_msg(pushed_v=-1.0),  # a running sum of positive weights
        pose_msg(pose=(0.0, 0.0, 200.0)),
        pose_msg(pose=(1e5, 0.0, 0.0)),
        pose_msg(inputs=(2.5, 0.0)),
        pose_msg(inputs=(0.0, -4.0)),
    ],
)
def test_out_of_range(msg: RoundMessage | PoseMessage) -> None:
    dec = decoder(limits=LIM)
    assert dec.decode(encode(msg, KEY), T_SEND) is Drop.OUT_OF_RANGE
    only_drop(dec, Drop.OUT_OF_RANGE)


def test_limits_edges_are_accepted() -> None:
    dec = decoder(limits=LIM)
    msg = round_msg(theta=(100.0, 5.0, -2.0, 3.0), leader_pose=(50.0, -50.0, -100.0))
    assert dec.decode(encode(msg, KEY), T_SEND) == msg


@pytest.mark.parametrize(
    ("now", "max_future_s"),
    [(T_SEND + 1.0001, None), (T_SEND - 1.0001, None), (T_SEND - 0.01, 0.0), (math.nan, None), (None, None)],
)
def test_stale(now: float, max_future_s: float | None) -> None:
    dec = decoder(max_future_s=max_future_s)
    assert dec.decode(encode_round(round_msg(), KEY), now) is Drop.STALE
    only_drop(dec, Drop.STALE)


def test_age_window_edges_are_accepted() -> None:
    dec = Decoder(TEAM, KEY, 0.5, max_future_s=0.25)
    assert isinstance(dec.decode(encode_round(round_msg(seq=1, time=10.0), KEY), 10.5), RoundMessage)
    assert isinstance(dec.decode(encode_round(round_msg(seq=2, time=10.25), KEY), 10.0), RoundMessage)


def test_replay_of_same_and_older_sequence() -> None:
    dec = decoder()
    data5 = encode_round(round_msg(seq=5), KEY)
    assert isinstance(dec.decode(data5, T_SEND), RoundMessage)
    assert dec.decode(data5, T_SEND) is Drop.REPLAY
    assert dec.decode(encode_round(round_msg(seq=4), KEY), T_SEND) is Drop.REPLAY
    assert isinstance(dec.decode(encode_round(round_msg(seq=6), KEY), T_SEND), RoundMessage)
    assert dec.drops[Drop.REPLAY] == 2
    assert dec.accepted == 2
    assert dec.last_sequence(3, Kind.ROUND) == 6


def test_replay_windows_are_per_sender_and_per_kind() -> None:
    dec = decoder()
    assert isinstance(dec.decode(encode_round(round_msg(seq=10, sender=1), KEY), T_SEND), RoundMessage)
    assert isinstance(dec.decode(encode_round(round_msg(seq=3, sender=2), KEY), T_SEND), RoundMessage)
    assert isinstance(dec.decode(encode_pose(pose_msg(seq=3, sender=1), KEY), T_SEND), PoseMessage)
    assert dec.accepted == 3


def test_forget_reopens_the_window() -> None:
    dec = decoder()
    data = encode_round(round_msg(seq=5), KEY)
    dec.decode(data, T_SEND)
    dec.forget(3)
    assert dec.last_sequence(3, Kind.ROUND) is None
    assert dec.decode(data, T_SEND) == round_msg(seq=5)


# ---- state changes only for authentic, valid messages -----------------------------------------------------


def test_forged_message_leaves_replay_state_unchanged() -> None:
    dec = decoder()
    # A forger tries to push the window to the end of u64 so every later real message would look like a replay.
    forged = encode_round(round_msg(seq=2**64 - 1), OTHER_KEY)
    assert dec.decode(forged, T_SEND) is Drop.BAD_MAC
    assert dec.last_sequence(3, Kind.ROUND) is None
    forged_same_seq = encode_round(round_msg(seq=1, theta=(3.0, 2.0, 1.0, 0.0)), OTHER_KEY)
    assert dec.decode(forged_same_seq, T_SEND) is Drop.BAD_MAC
    assert dec.decode(encode_round(round_msg(seq=1), KEY), T_SEND) == round_msg(seq=1)
    assert dec.drops[Drop.BAD_MAC] == 2


@pytest.mark.parametrize(
    "bad",
    [
        round_msg(seq=100, theta=(0.0, math.nan, 0.0, 0.0)),
        round_msg(seq=100, theta=(0.0, -1.0, 0.0, 0.0)),
        round_msg(seq=100, time=T_SEND - 50.0),
        round_msg(seq=100, team_id=team_id("beta")),
    ],
)
def test_invalid_authentic_message_leaves_replay_state_unchanged(bad: RoundMessage) -> None:
    dec = decoder()
    assert isinstance(dec.decode(encode_round(bad, KEY), T_SEND), Drop)
    assert dec.last_sequence(3, Kind.ROUND) is None
    assert dec.decode(encode_round(round_msg(seq=50), KEY), T_SEND) == round_msg(seq=50)


def test_decoder_argument_errors() -> None:
    with pytest.raises(ValueError, match="at least 16"):
        Decoder(TEAM, b"0123456789", 1.0)
    with pytest.raises(ValueError, match="max_age_s"):
        Decoder(TEAM, KEY, 0.0)
    with pytest.raises(ValueError, match="max_future_s"):
        Decoder(TEAM, KEY, 1.0, max_future_s=-1.0)
    with pytest.raises(ValueError, match="gamma_min"):
        Limits(gamma_min=2.0, gamma_max=1.0)
    with pytest.raises(ValueError, match=r"Limits\.world_bound"):
        Limits(world_bound=math.inf)


# ---- robustness: arbitrary input never raises and never yields an unauthenticated message -----------------

VALID = (
    encode_round(round_msg(seq=1), KEY),
    encode_pose(pose_msg(seq=1), KEY),
    encode_round(round_msg(seq=2, neighbours=(0, 1, 5, 6)), KEY),
)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_raise(data: bytes) -> None:
    out = decoder().decode(data, T_SEND)
    assert isinstance(out, Drop)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(VALID), st.data())
def test_truncations_are_bad_length(valid: bytes, data: st.DataObject) -> None:
    cut = data.draw(st.integers(0, len(valid) - 1))
    assert decoder().decode(valid[:cut], T_SEND) is Drop.BAD_LENGTH


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(VALID), st.lists(st.integers(0, 8 * ROUND_BYTES - 1), min_size=1, max_size=8, unique=True))
def test_bit_flips_never_yield_a_message(valid: bytes, bits: list[int]) -> None:
    buf = bytearray(valid)
    for bit in bits:
        buf[(bit // 8) % len(buf)] ^= 1 << (bit % 8)
    out = decoder().decode(bytes(buf), T_SEND)
    # A flip set can cancel out (same byte and bit twice via the modulo); only then may it decode, to the original.
    if bytes(buf) == valid:
        assert not isinstance(out, Drop)
    else:
        assert isinstance(out, Drop)


def test_seeded_mutation_loop_10k() -> None:
    rng = random.Random(20240611)
    dec = decoder()
    counts: dict[Drop, int] = dict.fromkeys(Drop, 0)
    restored = 0
    for _ in range(10_000):
        buf = bytearray(rng.choice(VALID))
        op = rng.randrange(5)
        if op == 0:  # flip bits
            for _ in range(rng.randint(1, 4)):
                buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)
        elif op == 1:  # overwrite a byte
            buf[rng.randrange(len(buf))] = rng.randrange(256)
        elif op == 2:  # truncate
            del buf[rng.randrange(len(buf)) :]
        elif op == 3:  # extend
            buf += rng.randbytes(rng.randint(1, 40))
        else:  # entirely random, sometimes with a plausible header
            buf = bytearray(rng.randbytes(rng.choice((ROUND_BYTES, POSE_BYTES, rng.randrange(200)))))
            if rng.random() < 0.5 and len(buf) >= 6:
                buf[0:6] = MAGIC + bytes((VERSION, rng.choice((1, 2))))
        out = dec.decode(bytes(buf), T_SEND)
        if bytes(buf) in VALID:  # a mutation that restored the original (e.g. overwrite with the same value)
            restored += 1
            continue
        assert isinstance(out, Drop)
        counts[out] += 1
    # Only restored originals may be accepted, each at most once (then they are replays).
    assert dec.accepted <= min(restored, len(VALID))
    # The mutations reach the MAC check and each structural check.
    for reason in (Drop.BAD_MAC, Drop.BAD_LENGTH, Drop.BAD_MAGIC, Drop.BAD_VERSION, Drop.BAD_KIND, Drop.WRONG_TEAM):
        assert counts[reason] > 0, reason


# ---- keys -------------------------------------------------------------------------------------------------


def test_key_file_hex_and_raw(tmp_path: os.PathLike[str]) -> None:
    key = bytes(range(100, 124))
    hex_file = os.path.join(tmp_path, "k.hex")
    with open(hex_file, "w") as f:
        f.write("  " + key.hex().upper() + "\n")
    assert keys.load_key_file(hex_file) == key
    raw_file = os.path.join(tmp_path, "k.bin")
    raw = b"\x00\xff" + bytes(range(200, 220))
    with open(raw_file, "wb") as f:
        f.write(raw)
    assert keys.load_key_file(raw_file) == raw


def test_key_file_too_short_or_unreadable(tmp_path: os.PathLike[str]) -> None:
    short = os.path.join(tmp_path, "short")
    with open(short, "w") as f:
        f.write("00112233445566778899aabbccddee\n")  # 15 bytes in hex
    with pytest.raises(keys.TeamKeyError, match="15 bytes, need at least 16"):
        keys.load_key_file(short)
    with pytest.raises(keys.TeamKeyError, match="cannot read team key file"):
        keys.load_key_file(os.path.join(tmp_path, "missing"))


def test_key_from_env() -> None:
    key = bytes(range(16))
    assert keys.key_from_env({keys.ENV_VAR: key.hex()}) == key
    assert keys.key_from_env({}) is None
    with pytest.raises(keys.TeamKeyError, match="hex"):
        keys.key_from_env({keys.ENV_VAR: "not hex at all"})
    with pytest.raises(keys.TeamKeyError, match="8 bytes"):
        keys.key_from_env({keys.ENV_VAR: "00" * 8})


def test_load_team_key_prefers_file_then_env(tmp_path: os.PathLike[str]) -> None:
    path = os.path.join(tmp_path, "team.key")
    file_key = keys.generate_key(path)
    env = {keys.ENV_VAR: (b"e" * 16).hex()}
    assert keys.load_team_key(path, env) == file_key
    assert keys.load_team_key(None, env) == b"e" * 16
    with pytest.raises(keys.TeamKeyError, match="no team key"):
        keys.load_team_key(None, {})


def test_generate_key_mode_0600_and_round_trip(tmp_path: os.PathLike[str]) -> None:
    path = os.path.join(tmp_path, "team.key")
    old_umask = os.umask(0)  # even with a permissive umask the file must be owner-only
    try:
        key = keys.generate_key(path)
    finally:
        os.umask(old_umask)
    assert len(key) == 32
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert keys.load_key_file(path) == key
    assert keys.generate_key(os.path.join(tmp_path, "other.key")) != key
    with pytest.raises(keys.TeamKeyError, match="exists"):
        keys.generate_key(path)
    os.chmod(path, 0o644)
    new_key = keys.generate_key(path, overwrite=True)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert keys.load_key_file(path) == new_key != key
    # A key written by generate_key authenticates messages end to end.
    dec = Decoder(TEAM, keys.load_key_file(path), 1.0)
    assert dec.decode(encode_round(round_msg(), new_key), T_SEND) == round_msg()
