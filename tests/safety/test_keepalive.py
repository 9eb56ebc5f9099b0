"""The PX4 keepalive: hold setpoints in a late control loop's place, for a bounded time only."""

from __future__ import annotations

import pytest

from companion.safety.keepalive import HoldKeepalive
from companion.types import Setpoint


def _keepalive(sent: list, position=(1.0, 2.0, -3.0)):
    def hold(now_s):
        return None if position is None else Setpoint(now_s, position, (0.0, 0.0, 0.0), 0.5, 0)
    return HoldKeepalive(hold, sent.append, period_s=0.1, after_s=0.3, max_s=3.0)


def test_a_short_stall_is_bridged_with_holds_where_the_vehicle_is_and_a_dead_loop_is_not():
    sent: list[Setpoint] = []
    k = _keepalive(sent)
    assert not k.step(5.0)  # the loop never sent: nothing to keep alive
    k.sent(10.0)
    assert not k.step(10.2)  # within three periods: the loop is on time
    assert k.step(10.35) and k.step(10.45)  # late: holds at the vehicle's position, zero velocity
    assert all(sp.position_ned_m == (1.0, 2.0, -3.0) and sp.velocity_ned_m_s == (0.0, 0.0, 0.0) for sp in sent)
    k.sent(10.5)  # the loop is back
    assert not k.step(10.6) and k.episodes == 1
    assert k.step(11.0)  # a second stall
    assert not k.step(13.6)  # 3.1 s after the loop's last setpoint: a dead loop is left to PX4's failsafe
    assert k.episodes == 2 and k.holds_sent == len(sent) == 3


def test_it_stands_down_when_the_loop_stops_commanding_and_sends_nothing_without_a_position():
    sent: list[Setpoint] = []
    k = _keepalive(sent)
    k.sent(1.0)
    k.stand_down()  # an override: the operator has the vehicle
    assert not k.step(1.5) and not sent
    k2 = _keepalive(sent, position=None)
    k2.sent(1.0)
    assert not k2.step(1.5) and not sent


def test_a_keepalive_that_could_outlast_the_autopilots_patience_is_refused():
    with pytest.raises(ValueError):
        HoldKeepalive(lambda t: None, lambda sp: None, period_s=0.1, after_s=3.0, max_s=1.0)
