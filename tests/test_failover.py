"""Deconflict's active/standby election, its fencing epochs and the replicated drone state (pure),
and the link agent's refusal of a deposed active's commands."""

from __future__ import annotations

import math

import numpy as np

from services.common.auth import command_seq, drone_key, sign
from services.common.schemas import Command, Waypoint
from services.deconflict.failover import (
    CLAIM_PERIOD_S,
    CLAIM_WAIT_S,
    REHEAR_S,
    ZENOH_DEFAULT_LEASE_S,
    Failover,
    Rehear,
    decode_state,
    encode_state,
    paused,
)
from services.deconflict.intent import Intent
from services.deconflict.policy import DroneState, Pair
from services.drone_link.agent import CommandGate

T0 = 1_800_000_000.0


def test_one_claims_after_the_wait_the_others_stand_by_and_the_oldest_takes_over() -> None:
    a, b = Failover("a-1", T0), Failover("b-2", T0)
    a.on_member("b-2", True)
    b.on_member("a-1", True)
    assert a.decide(T0 + 0.5, "g") == ("standby", None)  # it may not have heard a claim yet
    kind, claim = a.decide(T0 + CLAIM_WAIT_S + 0.1, "g")
    assert kind == "claim" and claim.instance == "a-1" and a.active
    assert b.decide(T0 + CLAIM_WAIT_S + 0.1, "g")[0] == "standby"  # b is younger: it waits
    b.on_claim(claim)
    assert b.decide(T0 + 5, "g")[0] == "standby" and a.decide(T0 + 5, "g")[0] == "active"
    # a is killed: its token goes, b claims with a newer epoch at once.
    b.on_member("a-1", False)
    kind, newer = b.decide(T0 + 5.1, "g")
    assert kind == "claim" and newer.epoch > claim.epoch
    # a wakes from a freeze (its token back): it hears b's claim and stands down.
    a.on_claim(newer)
    assert a.decide(T0 + 6, "g") == ("deposed", None) and not a.active
    assert a.decide(T0 + 6.5, "g")[0] == "standby"  # b holds it and lives


def test_an_incumbent_keeps_the_group_when_an_older_name_joins() -> None:
    b = Failover("b-2", T0)
    kind, claim = b.decide(T0 + CLAIM_WAIT_S + 0.1, "g")
    assert kind == "claim"
    b.on_member("a-1", True)  # a restarted member with a smaller name
    assert b.decide(T0 + 3, "g")[0] == "active"
    a = Failover("a-1", T0 + 3)
    a.on_member("b-2", True)
    a.on_claim(claim)
    assert a.decide(T0 + 6, "g")[0] == "standby"


def test_a_partition_heals_to_the_newer_epoch() -> None:
    a, b = Failover("a-1", T0), Failover("b-2", T0)
    _, ca = a.decide(T0 + 2, "g")
    _, cb = b.decide(T0 + 3, "g")  # cut off from a, b claimed too
    assert cb.epoch > ca.epoch
    a.on_claim(cb)
    b.on_claim(ca)
    assert a.decide(T0 + 4, "g")[0] == "deposed" and b.decide(T0 + 4, "g")[0] == "active"


def test_the_link_agent_refuses_a_deposed_epoch_but_not_an_operator() -> None:
    key = drone_key("m", "d1")
    gate = CommandGate("d1", key)

    def cmd(t: float, epoch: int, kind: str = "hold") -> Command:
        return sign(Command(id=f"c{t}", drone="d1", seq=command_seq(t), t=t, expires=t + 5, type=kind,
                            epoch=epoch), key)

    old, new = command_seq(T0 - 100), command_seq(T0 - 1)
    assert gate.check(cmd(T0, old), T0) is None
    assert gate.check(cmd(T0 + 1, new), T0 + 1) is None
    assert gate.check(cmd(T0 + 2, old), T0 + 2) == "fenced"  # the deposed active, even newer seq
    assert gate.check(cmd(T0 + 2.5, old, "heartbeat"), T0 + 2.5) == "fenced"  # its heartbeats too
    assert gate.check(cmd(T0 + 3, 0), T0 + 3) is None  # an operator's command carries none
    assert gate.check(cmd(T0 + 4, command_seq(T0 + 3600)), T0 + 4) == "future"  # would fence all


def test_a_drone_state_survives_the_wire() -> None:
    st = DroneState(level="manoeuvring", since=T0, last_risk_t=T0 + 1,
                    manoeuvre_start=Waypoint(lat=47.4, lon=8.5, alt_m=600.0), reference_heading=90.0,
                    resume_waypoint=1, return_target=Waypoint(lat=47.41, lon=8.5, alt_m=600.0), leg=1,
                    plan=Intent(np.array([[47.4, 8.5, 600.0], [47.401, 8.5, 600.0]]), 8.0, "resolution"),
                    plan_cost=3.5, way_back_clear_since=None,
                    pairs=[Pair("4B1A2F", 1, 0.3, 900.0, 10.0, 20.0, 30.0, 40.0, -25.0, 12.0, 5.0, True, 20.0)])
    back = decode_state(encode_state(st))
    assert back.level == "manoeuvring" and back.manoeuvre_start == st.manoeuvre_start
    assert back.last_imminent_t == -math.inf and back.plan_t == -math.inf  # infinities kept
    assert np.array_equal(back.plan.points, st.plan.points) and back.plan.kind == "resolution"
    assert back.pairs == st.pairs and back.return_target == st.return_target
    assert encode_state(back) == encode_state(st)


def test_a_pause_past_most_of_the_lease_holds_the_active() -> None:
    """Past 0.7 of the lease the router may have dropped the member's token and a standby
    claimed: the woken active must not speak before it has heard its group (a GC pause or a
    late cycle well within the lease must not cost a cycle)."""
    assert not paused(0.5, 1.0)
    assert paused(0.75, 1.0)
    assert not paused(5.0, None) and paused(0.75 * ZENOH_DEFAULT_LEASE_S, None)


def test_a_woken_active_holds_until_the_fabric_has_delivered_since_it_woke() -> None:
    """Time alone ends no hold: a session the router dropped during the freeze comes back in
    its own time, and a successor's claim can reach the woken active only after that. Messages
    stamped before the wake (queued during the freeze) prove nothing."""
    hold = Rehear(woke_t=T0, woke_mono=100.0)
    assert hold.holding(100.0 + REHEAR_S + 5.0)  # nothing heard since the wake: still holding
    hold.heard(T0 - 0.2, 106.0)  # stamped during the freeze
    assert hold.holding(107.0) and hold.back_mono is None
    hold.heard(T0 + 6.1, 106.1)  # the fabric again
    assert hold.holding(106.1 + 2 * CLAIM_PERIOD_S - 0.01)  # a successor's next claim may still come
    assert not hold.holding(106.1 + 2 * CLAIM_PERIOD_S)


def test_a_hold_lasts_at_least_the_rehear_time() -> None:
    hold = Rehear(woke_t=T0, woke_mono=100.0)
    hold.heard(T0 + 0.01, 100.01)  # the fabric at once
    assert hold.holding(100.0 + REHEAR_S - 0.01)
    assert not hold.holding(100.0 + REHEAR_S)
