"""Each message's tag is computed once per receiver: a decoder that trusts its member's gate does not check
again what that gate admitted, and checks in full everything else."""

from __future__ import annotations

import hmac
import os

import pytest

from formation_mpc.runtime import messages
from formation_mpc.runtime.messages import (
    MAX_VERIFIED,
    Decoder,
    Drop,
    Gate,
    MemberKeys,
    RoundMessage,
    encode,
    team_id,
)
from formation_mpc.runtime.transport import InProcBus

BROADCASTER = 4294967040
MEMBERS = [0, 1, 2, BROADCASTER]
TEAM = "t"


def _round(sender: int, seq: int) -> RoundMessage:
    return RoundMessage(team_id(TEAM), sender, seq, 1.0, (0.1, 1.0, 0.2, 0.0), (0.0, 0.0, 0.0), (1.0, 1.0, 0.0), 3, 2)


@pytest.fixture
def keys() -> dict[int, MemberKeys]:
    secret = os.urandom(32)
    return {m: MemberKeys.derive(secret, m, MEMBERS) for m in MEMBERS}


@pytest.fixture
def count_macs(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls = [0]
    inner = messages._mac

    def counted(key: bytes, signed: bytes) -> bytes:
        calls[0] += 1
        return inner(key, signed)

    monkeypatch.setattr(messages, "_mac", counted)
    return calls


@pytest.mark.parametrize("key_len", [16, 32, 63, 64, 65, 200])
@pytest.mark.parametrize("msg_len", [0, 39, 64, 234, 1000])
def test_mac_is_hmac_sha256_truncated(key_len: int, msg_len: int) -> None:
    key, data = os.urandom(key_len), os.urandom(msg_len)
    assert messages._mac(key, data) == hmac.digest(key, data, "sha256")[: messages.MAC_BYTES]
    assert messages._mac(key, data) == messages._mac(key, data)  # from the cached key states


def test_trusting_decoder_checks_each_tag_once_and_still_drops_replays(keys, count_macs) -> None:
    gate = Gate(TEAM, keys[1], goal_sender=BROADCASTER)
    dec = Decoder(TEAM, keys[1], 10.0, goal_sender=BROADCASTER)
    dec.trust(gate)
    data = encode(_round(0, 5), keys[0])
    count_macs[0] = 0
    assert gate.admit(data, 0)
    msg = dec.decode(data, 1.0)
    assert isinstance(msg, RoundMessage)
    assert msg == _round(0, 5)
    assert count_macs[0] == 1  # the gate's
    assert gate.admit(data, 0)  # a replay is authentic: the gate lets it by, the decoder drops it
    assert dec.decode(data, 1.0) is Drop.REPLAY
    assert dec.drops[Drop.REPLAY] == 1
    # bytes the gate did not admit are checked in full (once more, it remembers a message only until it is read)
    count_macs[0] = 0
    assert dec.decode(data, 1.0) is Drop.REPLAY
    assert count_macs[0] == 1


def test_trusting_decoder_rejects_what_its_gate_did_not_admit(keys) -> None:
    gate = Gate(TEAM, keys[1], goal_sender=BROADCASTER)
    dec = Decoder(TEAM, keys[1], 10.0, goal_sender=BROADCASTER)
    dec.trust(gate)
    # member 2 forges a message of member 0 (it has no k_{0,1}; it signs with its own keys, relabelled)
    forged = bytearray(encode(_round(2, 7), keys[2]))
    forged[10:14] = (0).to_bytes(4, "little")
    forged = bytes(forged)
    assert not gate.admit(forged, 0)
    assert gate.rejected[Drop.BAD_MAC] == 1
    assert dec.decode(forged, 1.0) is Drop.BAD_MAC
    assert dec.drops[Drop.BAD_MAC] == 1
    assert dec.last_sequence(0, messages.Kind.ROUND) is None
    # a message the gate admitted for another receiver is not trusted by this one
    other_gate = Gate(TEAM, keys[2], goal_sender=BROADCASTER)
    for_2 = encode(_round(0, 8), keys[0])
    assert other_gate.admit(for_2, 0)
    tampered = for_2[:-1] + bytes([for_2[-1] ^ 1])  # the last tag is the broadcaster's slot: receiver 1's holds
    assert dec.decode(tampered, 1.0) == _round(0, 8)  # (its own slot intact, so still authentic for 1)
    bad_slot = bytearray(for_2)
    bad_slot[messages._SIGNED[messages.Kind.ROUND] + messages.MAC_BYTES * keys[1].slot[0]] ^= 1
    assert dec.decode(bytes(bad_slot), 1.0) is Drop.BAD_MAC


def test_decoder_trusts_only_a_gate_with_its_checks(keys) -> None:
    dec = Decoder(TEAM, keys[1], 10.0, goal_sender=BROADCASTER)
    assert dec.can_trust(Gate(TEAM, keys[1], goal_sender=BROADCASTER))
    assert dec.can_trust(Gate(TEAM, MemberKeys(1, keys[1].members, dict(keys[1].pairs)), goal_sender=BROADCASTER))
    for gate in (
        Gate(TEAM, keys[2], goal_sender=BROADCASTER),  # another member's keys
        Gate("other", keys[1], goal_sender=BROADCASTER),  # another team
        Gate(TEAM, keys[1]),  # GOAL from anyone
        Gate(TEAM, os.urandom(32), goal_sender=BROADCASTER),  # a team key
    ):
        assert not dec.can_trust(gate)
        with pytest.raises(ValueError, match="another team, key or goal sender"):
            dec.trust(gate)
    team_key = os.urandom(32)
    assert Decoder(TEAM, team_key, 10.0).can_trust(Gate(TEAM, team_key))
    assert not Decoder(TEAM, team_key, 10.0).can_trust(Gate(TEAM, os.urandom(32)))


def test_gate_remembers_a_bounded_number_of_unread_messages(keys, count_macs) -> None:
    gate = Gate(TEAM, keys[1], goal_sender=BROADCASTER)
    dec = Decoder(TEAM, keys[1], 10.0, goal_sender=BROADCASTER)
    dec.trust(gate)
    sent = [encode(_round(0, seq), keys[0]) for seq in range(MAX_VERIFIED + 10)]
    for data in sent:
        assert gate.admit(data, 0)
    assert gate._auth.verified is not None
    assert len(gate._auth.verified) == MAX_VERIFIED
    count_macs[0] = 0
    assert all(isinstance(dec.decode(data, 1.0), RoundMessage) for data in sent)
    assert count_macs[0] == 10  # the 10 oldest were forgotten and checked by the decoder
    assert not gate._auth.verified


def test_nodes_on_the_bus_trust_their_gates(keys, count_macs) -> None:
    from formation_mpc.runtime.launch import member_gate
    from formation_mpc.runtime.node import team_decoder
    from formation_mpc.scenario import load_scenario
    from formation_mpc.setup import TeamSetup

    setup = TeamSetup.from_scenario(load_scenario("paper-line"))
    n = setup.n_agents
    members = [*range(n), BROADCASTER]
    secret = os.urandom(32)
    mk = {m: MemberKeys.derive(secret, m, members) for m in members}
    bus = InProcBus()
    trs = {m: bus.connect(m, member_gate(mk[m])) for m in (0, 1)}
    dec = team_decoder(setup, "team", mk[1], lockstep=True, max_age_cycles=2.0, transport=trs[1])
    count_macs[0] = 0
    msg = RoundMessage(team_id("team"), 0, 1, 0.0, (0.1, 1.0, 0.2, 0.0), (0.0, 0.0, 0.0), (1.0, 1.0, 0.0), 0, 0)
    data = encode(msg, mk[0])
    trs[0].publish_round(data)
    assert [dec.decode(d, 0.0) for d in trs[1].receive()] == [msg]
    assert count_macs[0] == (n + 1 - 1) + 1  # the sender's tags, the receiving gate's check; none in the decoder
