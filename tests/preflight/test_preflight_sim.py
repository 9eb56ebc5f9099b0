"""``companion preflight`` against the real simulator process (``python -m sitl vehicle``) and its camera
(``python -m sitl camera --follow``), over loopback TCP, with the configuration ``companion sim`` writes."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import onnx
import pytest
import yaml
from netutil import free_port
from simproc import control
from onnx import TensorProto, helper, numpy_helper

from companion.config import Config, to_dict
from companion.preflight import cli
from sitl.harness.mission import MissionSpec, daemon_config

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
NET_HW = (28, 42)  # the test network's input size [px]


def _wait_port(port: int, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"process exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"nothing listens on {port} within {timeout_s} s")


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _vehicle(*extra: str) -> tuple[subprocess.Popen, int, int, int]:
    """A simulated rover with two MAVLink ports (the daemon's, the camera's) and its fault control."""
    p1, p2, ctl = free_port(), free_port(), free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl", "vehicle", "--vehicle", "rover", "--mavlink", f"tcpin:127.0.0.1:{p1}",
         "--mavlink", f"tcpin:127.0.0.1:{p2}", "--control", str(ctl), "--log-level", "WARNING", *extra],
        cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for p in (p1, p2, ctl):
            _wait_port(p, proc)
    except Exception:
        _stop(proc)
        raise
    return proc, p1, p2, ctl


@pytest.fixture(scope="module")
def sim():
    """The rover (EKF ready after 1 s) and its camera at the world's start, 160x120 at 10 Hz, mounted as
    the default configuration says (0.2 m ahead of and 0.5 m above the wheels' contact, 10 deg down)."""
    veh, p1, p2, ctl = _vehicle("--ekf-delay-s", "1.0")
    cam_port = free_port()
    cam = subprocess.Popen(
        [sys.executable, "-m", "sitl", "camera", "--follow", f"tcp:127.0.0.1:{p2}", "--port", str(cam_port),
         "--width", "160", "--height", "120", "--rate-hz", "10", "--scenario", "forest", "--seed", "0",
         "--oracle"],  # the truth depth, for the oracle backend's metric mounting check only
        cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        from companion.io.camera import SimStreamSource

        _wait_port(cam_port, cam)
        src = SimStreamSource(f"tcp:127.0.0.1:{cam_port}", Config().camera.T_body_cam(), queue_size=1)
        src.open()
        try:  # the camera's first frame comes once its renderer is compiled (tens of seconds on a fresh install)
            assert src.read(timeout_s=180.0) is not None, "the simulated camera served no frame"
        finally:
            src.close()
        yield {"mavlink": p1, "camera": cam_port, "control": ctl}
    finally:
        _stop(cam)
        _stop(veh)


def _config(tmp_path: Path, mav_port: int, cam_port: int, edit=None, name: str = "config.yaml") -> Path:
    """The configuration ``companion sim`` gives the daemon for a rover mission, edited, as a file."""
    cfg = daemon_config(MissionSpec(vehicle="rover"), mav_port, cam_port)
    d = to_dict(cfg)
    if edit is not None:
        edit(d)
    p = tmp_path / name
    p.write_text(yaml.safe_dump(d, sort_keys=False))
    return p


def _preflight(capsys, path: Path, *extra: str) -> tuple[int, dict[str, dict]]:
    rc = cli.main(["--config", str(path), "--json", *extra])
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] == (rc == 0)
    return rc, {c["name"]: c for c in out["checks"]}


def _short(d: dict) -> None:
    d["preflight"]["observe_s"] = 3.0


def _ground_network(tmp_path: Path) -> Path:
    """A tiny real ONNX network whose output is a ramp growing down the image (the inverse depth of flat
    ground under a level camera: what the mounting check expects) plus 0 x the image."""
    h, w = NET_HW
    ramp = np.repeat(np.linspace(0.5, 2.0, h, dtype=np.float32)[:, None], w, axis=1)[None, None]
    inits = [numpy_helper.from_array(np.zeros((1, 3, 1, 1), np.float32), "w"), numpy_helper.from_array(ramp, "ramp")]
    nodes = [helper.make_node("Conv", ["image", "w"], ["c"]), helper.make_node("Add", ["c", "ramp"], ["depth"])]
    graph = helper.make_graph(nodes, "ground", [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, h, w])],
                              [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, h, w])], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    p = tmp_path / "ground.onnx"
    onnx.save(model, p)
    return p


def _onnx(model_path: str, budget_ms: float = 150.0):
    def edit(d: dict) -> None:
        d["depth"]["backend"] = "onnx"
        d["depth"]["model_path"] = model_path
        d["depth"]["model"]["input_hw"] = list(NET_HW)
        d["depth"]["model"]["providers"] = ["CPU"]
        d["depth"]["model"]["intra_op_threads"] = 1
        d["preflight"]["depth_budget_ms"] = budget_ms
        _short(d)
    return edit


# ------------------------------------------------------------------------------------------------
def test_every_check_passes_against_the_simulator_with_the_sim_config(sim, tmp_path):
    """Through the ``companion`` command line, as an operator runs it."""
    path = _config(tmp_path, sim["mavlink"], sim["camera"])
    p = subprocess.run([sys.executable, "-m", "companion.cli", "preflight", "--config", str(path)],
                       cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)
    print(p.stdout)
    assert p.returncode == 0, p.stdout + p.stderr
    rows = {line.split()[0]: line.split()[1] for line in p.stdout.splitlines()[2:-1]}
    assert rows == {"link": "PASS", "imu": "PASS", "ekf": "PASS", "timesync": "PASS", "camera": "PASS",
                    "depth_model": "SKIP", "extrinsics": "PASS", "disk": "PASS", "clock": "PASS"}
    assert "depth.backend emulator" in p.stdout and p.stdout.splitlines()[-1] == "PREFLIGHT PASSED"


def test_json_values_against_the_simulator(sim, tmp_path, capsys):
    rc, c = _preflight(capsys, _config(tmp_path, sim["mavlink"], sim["camera"]))
    assert rc == 0
    assert c["link"]["values"] == {"system_id": 1, "vehicle_type": "rover", "autopilot": "ardupilot"}
    assert c["imu"]["values"]["rate_hz"] == pytest.approx(40.0, rel=0.1)  # the rover's 50 Hz loop: 40 Hz at most
    assert c["ekf"]["values"]["flags"] == 0x33F
    assert c["camera"]["values"]["size"] == [160, 120] and c["camera"]["values"]["fps"] == pytest.approx(10.0, rel=0.2)
    assert abs(c["clock"]["values"]["offset_s"]) < 0.5
    assert c["extrinsics"]["values"]["angle_deg"] < 5.0


def test_the_onnx_path_with_a_real_network(sim, tmp_path, capsys):
    net = str(_ground_network(tmp_path))
    rc, c = _preflight(capsys, _config(tmp_path, sim["mavlink"], sim["camera"], _onnx(net)))
    assert c["depth_model"]["status"] == "pass", c["depth_model"]
    assert c["depth_model"]["values"]["provider"] == "CPUExecutionProvider"
    assert len(c["depth_model"]["values"]["latency_ms"]) == 3
    assert c["extrinsics"]["status"] == "pass", c["extrinsics"]  # judged on the network's output
    assert rc == 0, c


@pytest.mark.parametrize("height_m, status", [(0.5, "pass"), (0.8, "fail")])
def test_with_metric_depth_the_mounting_height_is_checked(sim, tmp_path, capsys, height_m, status):
    """The simulator's oracle backend (its true depth, simulation only) is metric: the ground plane must
    lie at the configured mounting height (the camera sits 0.5 m up; a configuration saying 0.8 fails)."""
    def edit(d: dict) -> None:
        d["depth"]["backend"] = "oracle"
        d["camera"]["position_body_m"][2] = -height_m
        _short(d)
    rc, c = _preflight(capsys, _config(tmp_path, sim["mavlink"], sim["camera"], edit))
    ext = c["extrinsics"]
    assert ext["status"] == status, ext
    assert ext["values"]["mounting_height_m"] == pytest.approx(height_m)
    assert ext["values"]["height_est_m"] == pytest.approx(0.5, rel=0.1)
    if status == "fail":
        assert "m below the camera, mounting height 0.800 m" in ext["reason"] and rc == 1
    assert c["depth_model"]["status"] == "skip" and "oracle" in c["depth_model"]["reason"]


def test_a_model_too_slow_for_its_budget_fails(sim, tmp_path, capsys):
    net = str(_ground_network(tmp_path))
    rc, c = _preflight(capsys, _config(tmp_path, sim["mavlink"], sim["camera"], _onnx(net, budget_ms=0.001)))
    assert rc == 1
    assert c["depth_model"]["status"] == "fail"
    assert "> 0.001 ms (preflight.depth_budget_ms)" in c["depth_model"]["reason"]


def test_a_missing_model_file_fails(sim, tmp_path, capsys):
    missing = str(tmp_path / "no_such_model.onnx")
    rc, c = _preflight(capsys, _config(tmp_path, sim["mavlink"], sim["camera"], _onnx(missing)))
    assert rc == 1
    assert c["depth_model"]["status"] == "fail" and "no_such_model.onnx" in c["depth_model"]["reason"]
    assert c["extrinsics"]["status"] == "fail"  # no depth to judge the mounting on


def test_too_little_disk_fails(sim, tmp_path, capsys):
    total_mb = shutil.disk_usage(tmp_path).total / 1e6

    def edit(d: dict) -> None:
        d["preflight"]["recording_dir"] = str(tmp_path)
        d["preflight"]["min_free_disk_mb"] = total_mb + 1.0
        _short(d)
    rc, c = _preflight(capsys, _config(tmp_path, sim["mavlink"], sim["camera"], edit))
    assert rc == 1
    assert c["disk"]["status"] == "fail" and "preflight.min_free_disk_mb" in c["disk"]["reason"]
    assert [n for n, x in c.items() if x["status"] == "fail"] == ["disk"]


def test_the_camera_absent_fails(sim, tmp_path, capsys):
    rc, c = _preflight(capsys, _config(tmp_path, sim["mavlink"], free_port(), _short))
    assert rc == 1
    assert c["camera"]["status"] == "fail" and "cannot open the camera" in c["camera"]["reason"]
    assert c["link"]["status"] == "pass" and c["imu"]["status"] == "pass"


def test_an_imu_too_slow_for_the_vio_fails(sim, tmp_path, capsys):
    assert control(sim["control"], {"fault": "imu_rate", "factor": 0.25, "duration_s": 60})["ok"]
    try:
        rc, c = _preflight(capsys, _config(tmp_path, sim["mavlink"], sim["camera"], _short))
    finally:
        control(sim["control"], {"fault": "clear"})
    assert rc == 1
    assert c["imu"]["status"] == "fail"
    assert "< 30 Hz (vio.imu.min_rate_hz)" in c["imu"]["reason"] and c["imu"]["values"]["rate_hz"] < 15.0


class PtyBridge:
    """A pseudo-terminal whose other end is a TCP connection to the simulator: what a UART wired to the
    autopilot looks like to the daemon (pyserial opens the terminal; its baud rate is not simulated)."""

    def __init__(self, port: int) -> None:
        import pty
        import threading

        self.master, slave = pty.openpty()
        self.name = os.ttyname(slave)
        self.slave = slave  # kept open so the terminal stays while the daemon reopens it
        self.sock = socket.create_connection(("127.0.0.1", port))
        self._stop = threading.Event()
        self.threads = [threading.Thread(target=self._up, daemon=True), threading.Thread(target=self._down, daemon=True)]
        for t in self.threads:
            t.start()

    def _up(self) -> None:  # terminal -> simulator
        import select

        while not self._stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.1)
            if r:
                try:
                    data = os.read(self.master, 4096)
                    self.sock.sendall(data)
                except OSError:
                    return

    def _down(self) -> None:  # simulator -> terminal
        self.sock.settimeout(0.1)
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except socket.timeout:
                continue
            except OSError:
                return
            if not data:
                return
            try:
                os.write(self.master, data)
            except OSError:
                return

    def close(self) -> None:
        self._stop.set()
        for t in self.threads:
            t.join(2.0)
        self.sock.close()
        os.close(self.master)
        os.close(self.slave)


def test_over_a_serial_link_at_921600(tmp_path, capsys):
    """The vehicle example's kind of connection (a serial device with its baud rate) through a
    pseudo-terminal bridged to a fresh simulator."""
    pytest.importorskip("serial", reason="pyserial is needed for serial links")
    veh, p1, _, _ = _vehicle("--ekf-delay-s", "1.0")
    bridge = PtyBridge(p1)
    try:
        def edit(d: dict) -> None:
            d["mavlink"]["connection"] = f"{bridge.name},921600"
            _short(d)
        rc, c = _preflight(capsys, _config(tmp_path, 0, free_port(), edit))
    finally:
        bridge.close()
        _stop(veh)
    for name in ("link", "imu", "ekf", "timesync", "clock"):
        assert c[name]["status"] == "pass", c[name]
    assert c["camera"]["status"] == "fail" and rc == 1  # no camera in this test


def test_no_autopilot_at_the_address_fails(tmp_path, capsys):
    rc, c = _preflight(capsys, _config(tmp_path, free_port(), free_port(), _short), "--timeout", "2")
    assert rc == 1
    assert c["link"]["status"] == "fail" and "tcp:127.0.0.1:" in c["link"]["reason"]
    for name in ("imu", "ekf", "timesync", "clock"):
        assert c[name]["status"] == "fail" and c[name]["reason"].startswith("not measured: no autopilot link")


def test_an_unhealthy_ekf_fails(tmp_path, capsys):
    veh, p1, _, _ = _vehicle("--ekf-delay-s", "600")  # the simulated EKF stays without GPS aiding
    try:
        rc, c = _preflight(capsys, _config(tmp_path, p1, free_port(), _short))
    finally:
        _stop(veh)
    assert rc == 1
    assert c["ekf"]["status"] == "fail" and "lacks" in c["ekf"]["reason"]
    assert c["link"]["status"] == "pass"
    # no GPS: the autopilot has no UTC to compare the system clock with; it says so and passes
    assert c["clock"]["status"] == "pass" and "not compared" in c["clock"]["reason"]


@pytest.mark.parametrize("edit, named", [
    (lambda d: d["camera"].update(colour="red"), "camera: unknown key(s) ['colour']"),
    (lambda d: d["preflight"].update(observe_s=-1.0), "observe_s must be > 0"),
    (lambda d: d["mavlink"].update(baud="fast"), "mavlink.baud"),
])
def test_a_bad_config_exits_2_naming_the_key(tmp_path, edit, named):
    path = _config(tmp_path, 1, 1, edit)
    p = subprocess.run([sys.executable, "-m", "companion.cli", "preflight", "--config", str(path)],
                       cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stdout + p.stderr
    assert named in p.stderr and "Traceback" not in p.stderr


def test_a_missing_config_file_exits_2(tmp_path):
    p = subprocess.run([sys.executable, "-m", "companion.cli", "preflight", "--config", str(tmp_path / "none.yaml")],
                       cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "cannot read config file" in p.stderr
