"""A noisy MAVLink link: a TCP proxy on loopback between a client (the daemon) and a MAVLink server
(the built-in simulator, or ArduPilot's SITL on its TCP port) that forwards both ways frame by
frame and injects fuzzed frames between whole frames.

    python -m sitl.harness.link_fuzz --upstream 127.0.0.1:5760 --rate-hz 1500 --summary fuzz.json

prints ``listening on tcp:127.0.0.1:PORT``; point the client there. On SIGTERM/SIGINT it writes what
it injected, by category and direction, to ``--summary``.

Categories (:data:`CATEGORIES`), towards the client unless named otherwise:

- ``garbage``: 10-300 random bytes (MAVLink start bytes included);
- ``bit_flip``, ``truncated``, ``bad_crc``, ``bad_length``: a packed frame with 1-3 bits flipped,
  cut short, its checksum broken, or its length byte changed;
- ``unknown_id``: a MAVLink 2 frame of a message id no dialect defines;
- ``absurd``: a well-formed frame from the autopilot's own ids carrying a value the receiver must
  refuse (NaN or 1e9 m positions, a quaternion of norm 2, NaN or 1000 rad/s IMU, landed state 9,
  GPS fix type 20, latitude 200 deg, a rangefinder whose minimum exceeds its maximum);
- ``wrong_system``: a well-formed, plausible frame from a system id that is not the autopilot's;
- ``replayed``: a genuine frame of the stream (one that carries the autopilot's boot time) sent
  again verbatim at least ``replay_age_s`` after it first passed.

Each frame that cannot parse is followed by as many zeros as a start byte in it could claim
(:func:`resync_pad`): a corrupt length byte then cannot swallow the genuine frames after it, so
every category's count is exact and the genuine stream arrives whole (frames lost to a bad link are
the link-loss fault's business). A receiver pays for noise by the byte (pymavlink's parser makes one
BAD_DATA of every byte outside a frame): the rate of noise a link keeps up with is a figure of the
benchmark, not an assumption.
Towards the server only the categories that need no knowledge of the vehicle are sent
(``TO_SERVER``): from the client's ids, a flood of well-formed commands would be commands.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import random
import select
import signal
import socket
import sys
import threading
import time
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

CATEGORIES = ("garbage", "bit_flip", "truncated", "bad_crc", "bad_length", "unknown_id", "absurd",
              "wrong_system", "replayed")
TO_SERVER = ("garbage", "bit_flip", "truncated", "bad_crc", "bad_length", "unknown_id", "wrong_system")
UNPARSABLE = ("garbage", "bit_flip", "truncated", "bad_crc", "bad_length", "unknown_id")
MAX_FRAME = 280  # the longest MAVLink 2 frame (with a signature) [bytes]
UNIX_EPOCH_US = 1_766_000_000_000_000  # the fuzzed SYSTEM_TIME's Unix time at boot (no wall clock: a seed's frames repeat)
# genuine messages that carry time_boot_ms: the ones worth replaying
STAMPED = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "ATTITUDE", "HIGHRES_IMU", "SYSTEM_TIME",
           "SCALED_IMU", "RAW_IMU", "GLOBAL_POSITION_INT")


def resync_pad(b: bytes) -> bytes:
    """Zeros enough for every start byte in ``b`` to have its claimed frame complete (then fail):
    after ``b`` and the pad a parser is back in step, whatever ``b`` made it expect."""
    need = 0
    for i, c in enumerate(b):
        if c == 0xFD:
            claimed = MAX_FRAME if i + 2 >= len(b) else b[i + 1] + 12 + (13 if b[i + 2] & 1 else 0)
        elif c == 0xFE:
            claimed = MAX_FRAME if i + 1 >= len(b) else b[i + 1] + 8
        else:
            continue
        need = max(need, i + claimed - len(b))
    return bytes(need)


class FrameFuzzer:
    """Makes fuzzed frames. ``observe`` every genuine message first: it learns the autopilot's ids
    and boot time from them and keeps the frames a replay re-sends."""

    def __init__(self, rng: random.Random, categories: tuple[str, ...] = CATEGORIES, replay_age_s: float = 3.0):
        unknown = set(categories) - set(CATEGORIES)
        if unknown:
            raise ValueError(f"unknown fuzz categories {sorted(unknown)}; known: {', '.join(CATEGORIES)}")
        self.rng = rng
        self.categories = tuple(categories)
        self.replay_age_s = replay_age_s
        self.ids: tuple[int, int] | None = None  # the autopilot's (system, component)
        self.boot_ms = 0
        self.imu_type: str | None = None
        self._ring: collections.deque[tuple[float, bytes]] = collections.deque(maxlen=2000)
        self._seq = 0

    def observe(self, msg: Any, now_s: float) -> None:
        mtype = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.ids is None and mtype == "HEARTBEAT" and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
            self.ids = src
        if src != self.ids:
            return
        if mtype in ("HIGHRES_IMU", "SCALED_IMU", "RAW_IMU") and self.imu_type is None:
            self.imu_type = mtype
        if mtype in STAMPED:
            self.boot_ms = max(self.boot_ms, int(getattr(msg, "time_boot_ms", 0) or getattr(msg, "time_usec", 0) // 1000))
            self._ring.append((now_s, bytes(msg.get_msgbuf())))

    def _mav(self, ids: tuple[int, int]) -> mavlink.MAVLink:
        m = mavlink.MAVLink(None, srcSystem=ids[0], srcComponent=ids[1])
        self._seq = (self._seq + 1) % 256
        m.seq = self._seq
        return m

    def _plausible(self, ids: tuple[int, int]) -> bytes:
        r, t = self.rng, self.boot_ms
        msgs = [
            lambda: mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 217, 15, 4, 3),
            lambda: mavlink.MAVLink_local_position_ned_message(t, r.uniform(-50, 50), r.uniform(-50, 50), -1.0, 0.0, 0.0, 0.0),
            lambda: mavlink.MAVLink_attitude_quaternion_message(t, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4),
            lambda: mavlink.MAVLink_system_time_message(UNIX_EPOCH_US + t * 1000, t),  # from the seed alone
            lambda: mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0),
            lambda: mavlink.MAVLink_statustext_message(6, b"fuzz"),
        ]
        return r.choice(msgs)().pack(self._mav(ids))

    def _absurd(self) -> bytes | None:
        if self.ids is None:
            return None
        r, t, nan = self.rng, self.boot_ms, float("nan")
        big = r.choice([nan, math.inf, 1e9])
        msgs = [
            lambda: mavlink.MAVLink_local_position_ned_message(t, big, 0.0, 0.0, 0.0, 0.0, 0.0),
            lambda: mavlink.MAVLink_attitude_quaternion_message(t, r.choice([nan, 1.0]), 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, [0.0] * 4),
            lambda: mavlink.MAVLink_extended_sys_state_message(0, r.randint(5, 255)),
            lambda: mavlink.MAVLink_gps_raw_int_message(t * 1000, r.randint(9, 255), 0, 0, 0, 0, 0, 0, 0, 10),
            lambda: mavlink.MAVLink_home_position_message(int(2e9), 0, 0, 0.0, 0.0, 0.0, [1.0, 0, 0, 0], 0.0, 0.0, 0.0),
            lambda: mavlink.MAVLink_distance_sensor_message(t, 500, 100, 300, 0, 0, mavlink.MAV_SENSOR_ROTATION_PITCH_270, 0),
        ]
        if self.imu_type == "HIGHRES_IMU":
            v = r.choice([nan, 1e3])
            msgs.append(lambda: mavlink.MAVLink_highres_imu_message(t * 1000, 0.0, 0.0, -9.8, v, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0))
        return r.choice(msgs)().pack(self._mav(self.ids))

    def _corrupt(self, kind: str) -> bytes:
        r = self.rng
        if kind == "garbage":
            b = bytearray(r.getrandbits(8) for _ in range(r.randint(10, 300)))
            for _ in range(r.randint(0, 3)):
                b[r.randrange(len(b))] = r.choice([0xFD, 0xFE])
            return bytes(b) + resync_pad(b)
        if kind == "unknown_id":
            msgid = r.randint(60000, 2 ** 24 - 1)
            while msgid in mavlink.mavlink_map:
                msgid = r.randint(60000, 2 ** 24 - 1)
            payload = bytes(r.getrandbits(8) for _ in range(r.randint(1, 40)))
            hdr = bytes([0xFD, len(payload), 0, 0, r.randrange(256), 7, 1]) + msgid.to_bytes(3, "little")
            crc = mavlink.x25crc(hdr[1:] + payload)
            return hdr + payload + crc.crc.to_bytes(2, "little")
        for _ in range(20):
            out = self._broken(kind)
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            if not [m for m in parser.parse_buffer(out) or [] if m.get_type() != "BAD_DATA"]:
                return out
        raise RuntimeError(f"no unparsable {kind} frame in 20 draws")  # a checksum that survives 20 times: a bug

    def _broken(self, kind: str) -> bytes:
        """A plausible frame broken as ``kind`` says. About one in 65536 still parses (its 16-bit
        checksum matches by chance: a CRC-16 collision a real link makes too); :meth:`_corrupt` draws
        again then, so each category's count stays exact."""
        r = self.rng
        b = bytearray(self._plausible(self.ids or (1, 1)))
        if kind == "bit_flip":
            for _ in range(r.randint(1, 3)):
                b[r.randrange(1, len(b))] ^= 1 << r.randrange(8)  # the start byte kept: a frame, not noise
        elif kind == "truncated":
            b = b[: r.randint(1, len(b) - 1)]
        elif kind == "bad_crc":
            b[-1] ^= r.randint(1, 255)
        elif kind == "bad_length":
            b[1] = (b[1] + r.randint(1, 255)) % 256
        return bytes(b) + resync_pad(b)

    def make(self, now_s: float, categories: tuple[str, ...] | None = None) -> tuple[str, bytes] | None:
        """One fuzzed frame of a category drawn from ``categories`` (default: all of this fuzzer's),
        or None when that category has nothing to work with yet (no autopilot seen, nothing old enough)."""
        kind = self.rng.choice(categories or self.categories)
        if kind == "absurd":
            b = self._absurd()
        elif kind == "wrong_system":
            own = self.ids[0] if self.ids else 1
            b = self._plausible((self.rng.choice([s for s in range(2, 250) if s != own]), 1))
        elif kind == "replayed":
            old = [f for t, f in self._ring if now_s - t >= self.replay_age_s]
            b = self.rng.choice(old[-500:]) if old else None
        else:
            b = self._corrupt(kind)
        return None if b is None else (kind, b)


class FuzzProxy:
    """Forward ``listen`` <-> ``upstream`` (one client at a time), injecting ``rate_hz`` fuzzed frames a
    second towards the client and ``to_server_rate_hz`` towards the server. ``counts[direction]``
    counts what was injected; ``forwarded[direction]`` the genuine frames passed on."""

    def __init__(self, upstream: tuple[str, int], rate_hz: float, seed: int = 1, to_server_rate_hz: float = 0.0,
                 categories: tuple[str, ...] = CATEGORIES, max_frames: int | None = None, listen_port: int = 0):
        self.upstream = upstream
        self.rates = {"to_client": float(rate_hz), "to_server": float(to_server_rate_hz)}
        self.max_frames = max_frames
        rng = random.Random(seed)
        self.fuzzer = FrameFuzzer(rng, categories)
        self.server_categories = tuple(c for c in categories if c in TO_SERVER)
        self.counts = {d: collections.Counter() for d in self.rates}
        self.forwarded = collections.Counter()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sock = socket.create_server(("127.0.0.1", listen_port))
        self.port = self._sock.getsockname()[1]
        self._threads: list[threading.Thread] = []

    def start(self) -> None:
        t = threading.Thread(target=self._accept_loop, name="fuzz-accept", daemon=True)
        t.start()
        self._threads.append(t)

    def injected(self) -> int:
        with self._lock:
            return sum(sum(c.values()) for c in self.counts.values())

    def summary(self) -> dict[str, Any]:
        with self._lock:
            return {"injected": {d: dict(c) for d, c in self.counts.items()},
                    "forwarded": dict(self.forwarded), "rates_hz": dict(self.rates),
                    "autopilot_ids": list(self.fuzzer.ids) if self.fuzzer.ids else None}

    def close(self) -> None:
        self._stop.set()
        self._sock.close()
        for t in self._threads:
            t.join(timeout=2.0)

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._sock.accept()
            except OSError:
                return
            try:
                up = socket.create_connection(self.upstream, timeout=5.0)
            except OSError:
                client.close()
                continue
            for s in (client, up):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            pair = threading.Event()
            for src, dst, d in ((up, client, "to_client"), (client, up, "to_server")):
                t = threading.Thread(target=self._pump, args=(src, dst, d, pair), name=f"fuzz-{d}", daemon=True)
                t.start()
                self._threads.append(t)
            pair.wait()  # one client at a time: the next connection waits until this pair ends
            for s in (client, up):
                s.close()

    def _due(self, d: str, t0: float) -> int:
        with self._lock:
            n = int(self.rates[d] * (time.monotonic() - t0)) - sum(self.counts[d].values())
            if self.max_frames is not None:
                n = min(n, self.max_frames - sum(sum(c.values()) for c in self.counts.values()))
            return max(n, 0)

    def _pump(self, src: socket.socket, dst: socket.socket, d: str, done: threading.Event) -> None:
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        t0 = time.monotonic()
        cats = None if d == "to_client" else self.server_categories
        try:
            while not self._stop.is_set() and not done.is_set():
                ready, _, _ = select.select([src], [], [], 0.02)
                out = bytearray()
                if ready:
                    data = src.recv(65536)
                    if not data:
                        break
                    now = time.monotonic()
                    for msg in parser.parse_buffer(data) or []:
                        out += msg.get_msgbuf()
                        with self._lock:
                            self.forwarded[d] += 1
                            if d == "to_client":
                                self.fuzzer.observe(msg, now)
                for _ in range(self._due(d, t0)):
                    with self._lock:
                        made = self.fuzzer.make(time.monotonic(), cats)
                        if made is None:
                            break
                        self.counts[d][made[0]] += 1
                    out += made[1]
                if out:
                    dst.sendall(out)
        except OSError:
            pass
        finally:
            done.set()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl.harness.link_fuzz", description=__doc__.split("\n\n")[0])
    ap.add_argument("--upstream", required=True, help="HOST:PORT of the MAVLink server (TCP)")
    ap.add_argument("--listen-port", type=int, default=0, help="local port for the client (0: any free one)")
    ap.add_argument("--rate-hz", type=float, default=1000.0, help="fuzzed frames a second towards the client")
    ap.add_argument("--to-server-rate-hz", type=float, default=0.0, help="fuzzed frames a second towards the server")
    ap.add_argument("--categories", default=",".join(CATEGORIES), help="comma-separated subset of: " + ", ".join(CATEGORIES))
    ap.add_argument("--max-frames", type=int, default=None, help="stop injecting after this many (both directions)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--summary", default=None, help="write the injected counts here (JSON) on exit")
    a = ap.parse_args(argv)
    host, _, port = a.upstream.rpartition(":")
    try:
        proxy = FuzzProxy((host or "127.0.0.1", int(port)), a.rate_hz, a.seed, a.to_server_rate_hz,
                          tuple(c for c in a.categories.split(",") if c), a.max_frames, a.listen_port)
    except ValueError as e:
        print(f"link_fuzz: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    proxy.start()
    print(f"listening on tcp:127.0.0.1:{proxy.port}", flush=True)
    while not stop.wait(0.5):
        pass
    summary = proxy.summary()
    proxy.close()
    if a.summary:
        with open(a.summary, "w") as f:
            json.dump(summary, f, indent=1)
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
