"""The link over a serial device against the real simulator process: the simulator serves MAVLink
on a pseudo-terminal (``--mavlink pty:PATH``) as an autopilot does on a UART, and the companion
opens ``PATH,921600`` through pymavlink and pyserial, as it opens ``/dev/ttyTHS1,921600`` on a
vehicle."""

from __future__ import annotations

import json

import pytest
from simproc import control, start_vehicle, stop

from companion.io import inspect
from companion.io.config import MavlinkConfig
from companion.io.mavlink_link import MavlinkLink


@pytest.fixture
def rover_on_pty(tmp_path):
    dev = tmp_path / "ttyAP"
    proc, ctl = start_vehicle("rover", [f"pty:{dev}"])
    yield dev, ctl
    stop(proc)
    assert not dev.exists(), "the simulator left its pseudo-terminal link behind"


def test_link_over_a_pseudo_terminal_serial_port(rover_on_pty):
    dev, ctl = rover_on_pty
    with MavlinkLink.open(MavlinkConfig(connection=f"{dev},921600"), "rover") as link:
        assert type(link._conn).__name__ == "mavserial" and link._conn.baud == 921600
        st = link.wait_connected(10.0)
        assert st.vehicle_type == "rover" and st.autopilot == "ardupilot"
        rep = link.wait_streams(20.0)
        rep = link.verify_rates(1.5)
        assert rep.requests[rep.imu_message].verified, rep.requests[rep.imu_message]
        assert rep.requests["LOCAL_POSITION_NED"].verified
        # commands reach the autopilot and are acknowledged over the same wire
        link.set_mode("GUIDED")
        assert control(ctl, {"query": "status"})["status"]["mode"] == "GUIDED"
        link.hold()
        assert control(ctl, {"query": "status"})["status"]["mode"] == "HOLD"


def test_inspect_over_a_pseudo_terminal_serial_port(rover_on_pty, capsys):
    dev, _ = rover_on_pty
    assert inspect.main(["--mavlink", f"{dev},921600", "--duration", "3", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["vehicle_type"] == "rover" and r["autopilot"] == "ardupilot"


def test_a_serial_device_that_is_not_there_is_a_clear_error(tmp_path):
    from companion.errors import LinkError

    with pytest.raises(LinkError, match="ttyNONE"):
        MavlinkLink.open(MavlinkConfig(connection=f"{tmp_path}/ttyNONE,921600"), "rover")


def test_a_pty_endpoint_needs_a_path():
    from companion.errors import ContractError
    from sitl.vehicle.links import parse_endpoint

    assert parse_endpoint("pty:/run/ttyAP") == ("pty", "/run/ttyAP", 0)
    with pytest.raises(ContractError, match="pty:PATH"):
        parse_endpoint("pty:")
