"""MAVLink 2 signing: with the port's key the link signs everything and works; with a wrong key
it hears nothing it accepts (all frames counted as bad data) and says so."""

from __future__ import annotations

import pytest
from mavpeer import ScriptedAutopilot

from companion.errors import LinkError
from companion.io.config import MavlinkConfig
from companion.io.mavlink_link import MavlinkLink

KEY = bytes(range(1, 33))


def test_signed_link_signs_every_frame():
    peer = ScriptedAutopilot("rover", signing_key=KEY)
    try:
        cfg = MavlinkConfig(connection=f"tcp:127.0.0.1:{peer.port}", signing_key_hex=KEY.hex(),
                            request_streams=False, command_timeout_s=0.3)
        with MavlinkLink.open(cfg, "rover") as link:
            link.wait_connected(5.0)
            link.set_mode("GUIDED")
            assert peer.custom_mode == 15
            got = [m for m in peer.received if m.get_type() != "BAD_DATA"]
            assert got and all(m._signed for m in got)
    finally:
        peer.close()


def test_wrong_key_hears_nothing():
    peer = ScriptedAutopilot("rover", signing_key=KEY)
    try:
        cfg = MavlinkConfig(connection=f"tcp:127.0.0.1:{peer.port}", signing_key_hex=bytes(32).hex(),
                            request_streams=False)
        with MavlinkLink.open(cfg, "rover") as link:
            with pytest.raises(LinkError, match="no autopilot HEARTBEAT"):
                link.wait_connected(1.5)
            assert link.state.bad_data >= 1 and link.state.system_id is None
    finally:
        peer.close()
