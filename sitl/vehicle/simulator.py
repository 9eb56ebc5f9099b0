"""The simulator: a fixed-step physics loop with the autopilot, IMU, sensors and MAVLink.

Time: ``sim_s`` is the simulator's monotonic clock since start; ``boot_s`` is the autopilot's
boot clock (restarts at 0 on an autopilot reboot), which MAVLink timestamps and
:class:`sitl.truth.VehicleTruth` use. The truth's local NED is the simulator origin (``home``),
which is also the EKF origin: the vehicle starts there.

Order within one step of ``1 / physics_rate_hz``: apply queued faults; handle the MAVLink input
queued so far; autopilot + dynamics; IMU; every sensor's ``step(truth)``; send due messages.
With ``lockstep`` the loop runs as fast as it can and a sensor may block in ``step`` (time then
waits for it); otherwise it paces itself to ``speedup`` x wall-clock time. Physics and sensor
noise are deterministic per seed (one ``numpy`` Generator, drawn in a fixed order every step);
what clients send, and when, is the only outside influence.
"""

from __future__ import annotations

import collections
import logging
import math
import random
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from companion.errors import ContractError
from sitl.harness.link_fuzz import UNPARSABLE, FrameFuzzer
from sitl.truth import SimSensor, VehicleTruth
from sitl.vehicle.autopilot import Autopilot, EkfTiming
from sitl.vehicle.ekf_error import EkfError, EkfErrorConfig
from sitl.vehicle.dynamics import TerrainFn
from sitl.vehicle.faults import REBOOT_SILENCE_S, ControlServer, FaultState, validate_fault
from sitl.vehicle.geo import GeoOrigin
from sitl.vehicle.imu import ImuModel, ImuNoiseConfig
from sitl.vehicle.links import LinkSet
from sitl.vehicle.mavlink_server import MavlinkServer
from sitl.vehicle.params import ParamStore

log = logging.getLogger(__name__)

DEFAULT_HOME = (-35.363262, 149.165237, 584.0)  # ArduPilot SITL's default location (lat, lon deg, alt m AMSL)


@dataclass
class SimulatorConfig:
    vehicle: str = "copter"  # 'rover' or 'copter'
    autopilot: str = "ardupilot"  # 'ardupilot' or 'px4' (sitl.vehicle.px4: a PX4 copter on the link)
    px4_streams: str = "onboard"  # PX4's default streams of a MAVLink instance in this mode: 'onboard' or 'normal'
    endpoints: list[str] = field(default_factory=lambda: ["tcpin:127.0.0.1:5760"])  # MAVLink endpoints
    speedup: float = 1.0  # real-time factor (ignored in lockstep)
    lockstep: bool = False  # run as fast as possible; sensors may block
    seed: int = 0  # seed of every random draw
    home: tuple[float, float, float] = DEFAULT_HOME  # start point and origin (lat deg, lon deg, alt m AMSL)
    ekf_delay_s: float = 3.0  # boot to EKF ready (flags 0x33F) [s]; ArduPilot SITL takes about 40
    physics_rate_hz: float = 400.0  # fixed physics step rate [Hz]
    control: tuple[str, int] | None = None  # fault-injection control socket (host, port)
    yaw_deg: float = 0.0  # initial heading [deg]
    # SYSTEM_TIME's unix time at sim_s = 0 [s]; None: the host's clock when the simulator is made (as
    # ArduPilot SITL's GPS: the host's time at start plus simulated time), so a companion's clock check agrees
    unix_start_s: float | None = None
    gps_noise_m: float = 0.2  # GPS_RAW_INT horizontal white noise, 1 sigma [m]
    imu: ImuNoiseConfig = field(default_factory=ImuNoiseConfig)
    # how the EKF's estimate errs (ArduPilot SITL's sizes by default; EkfErrorConfig(ideal=True): none)
    ekf_error: EkfErrorConfig = field(default_factory=EkfErrorConfig)
    wait_for_client: bool = False  # like ArduPilot SITL: time starts when the first client connects (tcpin/udpin)
    # a downward rangefinder (DISTANCE_SENSOR, orientation PITCH_270, like ArduPilot SITL's RNGFND1_TYPE
    # 100) reading up to this range [m]; 0 = none fitted (the stream is then DENIED, as on ArduPilot)
    rangefinder_max_m: float = 0.0
    rangefinder_noise_m: float = 0.02  # white noise of its reading, 1 sigma [m]

    def validate(self) -> None:
        if self.vehicle not in ("rover", "copter"):
            raise ContractError(f"vehicle must be 'rover' or 'copter', got {self.vehicle!r}")
        if self.autopilot not in ("ardupilot", "px4"):
            raise ContractError(f"autopilot must be 'ardupilot' or 'px4', got {self.autopilot!r}")
        if self.autopilot == "px4" and self.vehicle != "copter":
            raise ContractError(f"the PX4 flavour simulates a copter only, got vehicle {self.vehicle!r}")
        if self.px4_streams not in ("onboard", "normal"):
            raise ContractError(f"px4_streams must be 'onboard' or 'normal', got {self.px4_streams!r}")
        if not (math.isfinite(self.speedup) and 0 < self.speedup <= 1000):
            raise ContractError(f"speedup must be in (0, 1000], got {self.speedup}")
        if not (math.isfinite(self.ekf_delay_s) and 0 <= self.ekf_delay_s <= 600):
            raise ContractError(f"ekf_delay_s must be in [0, 600] s, got {self.ekf_delay_s}")
        if not 50 <= self.physics_rate_hz <= 2000:
            raise ContractError(f"physics_rate_hz must be in [50, 2000], got {self.physics_rate_hz}")
        self.ekf_error.validate()
        lat, lon, _ = self.home
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise ContractError(f"home must be lat in [-90, 90], lon in [-180, 180], got {self.home}")


class Simulator:
    """A simulated ArduPilot-like vehicle.

    Use in-process::

        sim = Simulator(SimulatorConfig(vehicle="copter", endpoints=["tcpin:127.0.0.1:0"], speedup=5))
        sim.start()                      # background thread; sim.endpoints gives bound ports
        ...
        sim.stop()

    or without any sockets: ``sim.run_for(10.0)`` steps in the caller's thread. ``terrain`` is a
    ``terrain_down_m(north_m, east_m) -> down_m`` callback (flat ground at 0 when None).
    """

    def __init__(self, config: SimulatorConfig, terrain: TerrainFn | None = None) -> None:
        config.validate()
        self.config = config
        self.dt_s = 1.0 / config.physics_rate_hz
        self.rng = np.random.default_rng(config.seed)
        px4 = None
        if config.autopilot == "px4":
            from sitl.vehicle import px4
        self.params = px4.Px4ParamStore(config.vehicle) if px4 else ParamStore(config.vehicle)
        self.origin = GeoOrigin(*config.home)
        self.faults = FaultState()
        self.sim_s = 0.0
        self.steps = 0
        self._sensors: list[SimSensor] = []
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._control: ControlServer | None = None
        self._gps_noise = np.zeros(3)
        self._rf_noise = 0.0
        self.links: LinkSet | None = None
        autopilot_cls = px4.Px4Autopilot if px4 else Autopilot
        self.autopilot = autopilot_cls(config.vehicle, self.params, self.origin, EkfTiming(config.ekf_delay_s), terrain,
                                       self._mission_items, EkfError(config.ekf_error, config.seed))
        if config.yaw_deg:
            self.autopilot.model.place(0.0, 0.0, math.radians(config.yaw_deg))
        self.imu = ImuModel(self.rng, config.imu)
        self.server = px4.Px4MavlinkServer(self, None) if px4 else MavlinkServer(self, None)
        self.error: BaseException | None = None
        # link_flood: the fuzzer of the malformed frames, what it sent by category, frames owed
        self._flood: FrameFuzzer | None = None
        self.flood_sent: collections.Counter[str] = collections.Counter()
        self._flood_owed = 0.0

    def _mission_items(self) -> list[Any]:
        return self.server.mission.mission()

    # ------------------------------------------------------------ API
    @property
    def boot_s(self) -> float:
        """Autopilot boot clock [s]."""
        return self.autopilot.boot_s

    @property
    def endpoints(self) -> list[str]:
        """Endpoints as bound (``tcpin:127.0.0.1:0`` becomes the real port)."""
        return self.links.bound if self.links else []

    @property
    def control_port(self) -> int | None:
        return self._control.port if self._control else None

    def add_sensor(self, sensor: SimSensor) -> None:
        """Call ``sensor.step(truth)`` after every physics step (and ``close()`` at stop)."""
        with self._lock:
            self._sensors.append(sensor)

    def truth(self) -> VehicleTruth:
        """The true state now (a snapshot; safe from any thread)."""
        with self._lock:
            return self._truth()

    def _truth(self) -> VehicleTruth:
        s = self.autopilot.truth
        return VehicleTruth(self.boot_s, s.position_ned_m.copy(), s.velocity_ned_m_s.copy(), s.R_world_body.copy(),
                            s.gyro_rad_s.copy(), s.specific_force_m_s2.copy(), self.autopilot.clock_offset_s)

    def inject(self, request: dict[str, Any]) -> None:
        """Queue a fault (see :mod:`sitl.vehicle.faults`); applied at the next step."""
        self.faults.pending.put(validate_fault(request))

    def request_reboot(self) -> None:
        self.faults.pending.put({"fault": "reboot"})

    def status(self) -> dict[str, Any]:
        with self._lock:
            a = self.autopilot
            p = a.truth.position_ned_m
            return {
                "sim_s": self.sim_s, "boot_s": a.boot_s, "vehicle": self.config.vehicle, "mode": a.mode_name, "armed": a.armed,
                "landed_state": a.landed_state, "ekf_flags": a.ekf_flags(), "truth_ned_m": [float(x) for x in p],
                "faults": self.faults.summary(self.sim_s), "ignored_messages": self.server.ignored,
                "ekf_error": a.ekf_error.snapshot(),  # truth: how the estimate errs now
                "clock_offset_s": a.clock_offset_s, "flood_sent": dict(self.flood_sent),
            }

    def gps_global(self) -> tuple[float, float, float]:
        """GPS fix: truth + glitch offset + noise, as (lat deg, lon deg, alt m AMSL)."""
        p = self.autopilot.truth.position_ned_m + self._gps_noise
        if self.faults.gps_glitching(self.sim_s):
            p = p + np.asarray(self.faults.gps_glitch_offset_m)
        return self.origin.to_global(float(p[0]), float(p[1]), float(p[2]))

    def rangefinder_m(self) -> float | None:
        """The downward rangefinder's reading [m] (None when none is fitted): the distance along the
        body's down axis to the terrain (locally flat), plus noise; beyond its range it reads its maximum
        (as ArduPilot reports out-of-range readings)."""
        cfg = self.config
        if cfg.rangefinder_max_m <= 0:
            return None
        st = self.autopilot.truth
        p = st.position_ned_m
        ground = 0.0 if self.autopilot.terrain is None else float(self.autopilot.terrain(float(p[0]), float(p[1])))
        height = ground - float(p[2])
        cos_tilt = float(st.R_world_body[2, 2])  # body z . world down
        if cos_tilt < 0.2:
            return cfg.rangefinder_max_m
        return float(min(max(height / cos_tilt + self._rf_noise, 0.0), cfg.rangefinder_max_m))

    # ------------------------------------------------------------ stepping
    def step(self) -> None:
        """One physics step (with MAVLink I/O if started)."""
        with self._lock:
            self._apply_faults()
            self.server.process_inbox()
            st = self.autopilot.step(self.dt_s)
            self.sim_s = self.steps * self.dt_s + self.dt_s
            self.steps += 1
            f = self.faults
            self.imu.fault_bias = ((f.imu_gyro_bias_rad_s, f.imu_accel_bias_m_s2) if f.imu_biased(self.sim_s) else None)
            self.imu.step(self.dt_s, st.gyro_rad_s, st.specific_force_m_s2)
            if self.steps % max(1, int(round(0.2 / self.dt_s))) == 0:  # GPS noise at 5 Hz
                self._gps_noise = self.rng.normal(0.0, 1.0, 3) * np.array([self.config.gps_noise_m, self.config.gps_noise_m, 2 * self.config.gps_noise_m])
            if self.config.rangefinder_max_m > 0 and self.steps % max(1, int(round(0.05 / self.dt_s))) == 0:
                self._rf_noise = float(self.rng.normal(0.0, self.config.rangefinder_noise_m))  # 20 Hz
            sensors = list(self._sensors)
            truth = self._truth() if sensors else None
            self.server.flush_events()
            self.server.tick()
            self._flood_links()
        for sensor in sensors:
            sensor.step(truth)  # type: ignore[arg-type]

    def run_for(self, duration_s: float) -> None:
        """Step ``duration_s`` of simulated time in the caller's thread (no pacing)."""
        n = int(round(duration_s / self.dt_s))
        for _ in range(n):
            self.step()

    def run_until(self, predicate: Callable[["Simulator"], bool], max_s: float) -> bool:
        """Step in the caller's thread until ``predicate(sim)`` or ``max_s`` simulated seconds."""
        end = self.sim_s + max_s
        while self.sim_s < end:
            self.step()
            if predicate(self):
                return True
        return False

    def _apply_faults(self) -> None:
        f = self.faults
        while not f.pending.empty():
            req = f.pending.get_nowait()
            kind = req["fault"]
            now = self.sim_s
            log.warning("fault at sim %.3f s: %s", now, req)
            if kind == "imu_dropout":
                f.imu_dropout_until_s = now + req["duration_s"]
            elif kind == "imu_rate":
                f.imu_rate_factor = float(req["factor"])
                f.imu_rate_until_s = now + req["duration_s"]
            elif kind == "link_loss":
                f.link_loss_until_s = now + req["duration_s"]
            elif kind == "gps_glitch":
                f.gps_glitch_offset_m = tuple(req["offset_m"])  # type: ignore[assignment]
                f.gps_glitch_until_s = now + req["duration_s"]
            elif kind == "ekf_reset":
                self.autopilot.ekf_reset(tuple(req["offset_m"]))  # type: ignore[arg-type]
            elif kind == "reboot":
                f.rebooting_until_s = now + REBOOT_SILENCE_S
                self.autopilot.reboot()
                self.server.reboot()
            elif kind == "clock_jump":
                self.autopilot.clock_offset_s += float(req["offset_s"])
            elif kind == "imu_bias":
                f.imu_gyro_bias_rad_s = tuple(req["gyro_rad_s"])  # type: ignore[assignment]
                f.imu_accel_bias_m_s2 = tuple(req["accel_m_s2"])  # type: ignore[assignment]
                f.imu_bias_until_s = now + req["duration_s"]
            elif kind == "link_flood":
                f.flood_rate_hz = float(req["rate_hz"])
                f.flood_until_s = now + req["duration_s"]
                self._flood = FrameFuzzer(random.Random(int(req.get("seed", 1))), UNPARSABLE + ("absurd", "wrong_system"))
                self._flood_owed = 0.0
            elif kind == "clear":
                f.imu_dropout_until_s = f.imu_rate_until_s = f.link_loss_until_s = f.gps_glitch_until_s = -1.0
                f.imu_bias_until_s = f.flood_until_s = -1.0
        self.autopilot.gps_glitch = f.gps_glitching(self.sim_s)

    def _flood_links(self) -> None:
        """While a link_flood lasts: its share of malformed frames this step, on every link (the
        fuzzer's categories that need no replayed stream: unparsable, absurd values, other systems)."""
        f, fz = self.faults, self._flood
        if fz is None or not f.flooding(self.sim_s) or f.link_down(self.sim_s) or self.links is None:
            return
        links = self.links.active_links()
        if not links:
            return
        fz.ids = (links[0].tx.srcSystem, links[0].tx.srcComponent)
        fz.boot_ms = int(self.autopilot.stamp_boot_s * 1000)
        self._flood_owed += f.flood_rate_hz * self.dt_s
        while self._flood_owed >= 1.0:
            self._flood_owed -= 1.0
            made = fz.make(self.sim_s)
            if made is None:
                continue
            kind, data = made
            self.flood_sent[kind] += 1
            for lk in links:
                lk.write(data)

    # ------------------------------------------------------------ threads
    def open(self) -> None:
        """Open the MAVLink endpoints and the control socket (no time passes yet)."""
        if self.links is not None:
            return
        self.links = LinkSet(self.config.endpoints, self.server.on_new_link)
        self.server.links = self.links
        if self.config.control is not None:
            self._control = ControlServer(self.config.control[0], self.config.control[1], self.inject, self.status)
        self.links.start()
        log.info("%s simulator on %s%s", self.config.vehicle, ", ".join(self.links.bound),
                 f", control on {self.config.control[0]}:{self._control.port}" if self._control else "")

    def start(self) -> None:
        """Open the endpoints and run the loop in a background thread."""
        self.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sitl-vehicle", daemon=True)
        self._thread.start()

    def run(self) -> None:
        """Open the endpoints and run the loop in this thread until :meth:`stop`."""
        self.open()
        self._run()

    def _wait_for_client(self) -> None:
        assert self.links is not None
        while not self._stop.is_set():
            if any(lk.kind == "tcp" or lk.name.startswith("udpin-peer") for lk in self.links.active_links()):
                log.info("first client connected: time starts")
                return
            self._stop.wait(0.01)

    def _run(self) -> None:
        if self.config.wait_for_client and self.steps == 0:
            self._wait_for_client()
        speed = self.config.speedup
        t0 = time.monotonic()
        sim0 = self.sim_s
        try:
            while not self._stop.is_set():
                if self.config.lockstep:
                    self.step()
                    if self.steps % 400 == 0:
                        time.sleep(0)  # let the I/O thread in
                    continue
                target = sim0 + (time.monotonic() - t0) * speed
                n = 0
                while self.sim_s + self.dt_s <= target and n < 2000:
                    self.step()
                    n += 1
                if n >= 2000:  # cannot keep up: do not try to catch up forever
                    t0, sim0 = time.monotonic(), self.sim_s
                lag = (self.sim_s + self.dt_s - target) / speed
                time.sleep(min(max(lag, 0.0005), 0.01))
        except BaseException as exc:  # noqa: BLE001 - recorded for the owner, then re-raised
            self.error = exc
            log.exception("simulator loop failed")
            raise

    def stop(self) -> None:
        """Stop the loop, close the sensors (``close()`` must release a sensor blocked in
        ``step()``; a sensor may still see one more ``step`` after it), then the sockets."""
        self._stop.set()
        for s in self._sensors:
            try:
                s.close()
            except Exception as exc:  # a sensor failing to close must not hide the others
                log.warning("sensor close failed: %s", exc)
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                log.warning("simulator loop still running 5 s after stop (a sensor blocked in step?)")
        if self._control is not None:
            self._control.close()
        if self.links is not None:
            self.links.close()

    def __enter__(self) -> "Simulator":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
