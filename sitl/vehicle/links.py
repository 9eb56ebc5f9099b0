"""MAVLink endpoints: ``tcpin:HOST:PORT`` (any number of clients, one channel each),
``udpout:HOST:PORT`` (one channel to a fixed peer), ``udpin:HOST:PORT`` (one channel per peer
that sends to it) and ``pty:PATH`` (one channel on a pseudo-terminal, as an autopilot serves
MAVLink on a UART: the terminal's device is linked at PATH, and a client opens PATH like a serial
port, e.g. ``companion inspect --mavlink PATH,921600``). One I/O thread reads every socket, parses bytes into messages with a parser per
channel, and queues ``(link, message)`` for the simulator loop; sending happens on the simulator's
thread, non-blocking, with a bounded backlog per TCP client.
"""

from __future__ import annotations

import errno
import logging
import os
import queue
import selectors
import socket
import threading
import tty
from dataclasses import dataclass, field
from typing import Any, Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.errors import ContractError, LinkError

log = logging.getLogger(__name__)

MAX_BACKLOG_BYTES = 4 * 1024 * 1024  # a TCP client this far behind is dropped [bytes]


def parse_endpoint(spec: str) -> tuple[str, str, int]:
    """``"tcpin:127.0.0.1:5760"`` -> ``("tcpin", "127.0.0.1", 5760)``, ``"pty:/tmp/ttyAP"`` ->
    ``("pty", "/tmp/ttyAP", 0)``; raises ContractError."""
    if spec.startswith("pty:"):
        path = spec[len("pty:"):]
        if not path:
            raise ContractError(f"MAVLink endpoint pty:PATH needs the path of the link to create, got {spec!r}")
        return "pty", path, 0
    parts = spec.split(":")
    if len(parts) != 3 or parts[0] not in ("tcpin", "udpout", "udpin"):
        raise ContractError("MAVLink endpoint must be tcpin:HOST:PORT, udpout:HOST:PORT, udpin:HOST:PORT or pty:PATH, "
                            f"got {spec!r}")
    try:
        port = int(parts[2])
    except ValueError:
        raise ContractError(f"MAVLink endpoint port must be an integer, got {parts[2]!r} in {spec!r}") from None
    if not 0 <= port <= 65535:
        raise ContractError(f"MAVLink endpoint port must be in 0..65535, got {port} in {spec!r}")
    return parts[0], parts[1], port


class PtyPort:
    """The simulator's side of a pseudo-terminal whose device is linked at ``path``.

    The terminal is raw (no echo, no line editing: a UART's bytes), and the simulator keeps its
    device open too, so a client may open and close it at any time, as a serial port stays
    powered whether or not a companion listens; what it writes while no one reads is dropped once
    the terminal's buffer is full (a UART's overrun).
    """

    def __init__(self, path: str) -> None:
        self.path = path
        self.master_fd, self._device_fd = os.openpty()
        tty.setraw(self._device_fd)
        os.set_blocking(self.master_fd, False)
        self.device = os.ttyname(self._device_fd)
        try:
            if os.path.islink(path):
                os.unlink(path)
            os.symlink(self.device, path)
        except OSError:
            self.close()
            raise

    def fileno(self) -> int:
        return self.master_fd

    def send(self, data: bytes) -> int:
        return os.write(self.master_fd, data)

    def recv(self, n: int) -> bytes:
        return os.read(self.master_fd, n)

    def close(self) -> None:
        if self.master_fd < 0:
            return
        for fd in (self.master_fd, self._device_fd):
            try:
                os.close(fd)
            except OSError:
                pass
        self.master_fd = self._device_fd = -1
        try:
            if os.path.islink(self.path) and os.readlink(self.path) == self.device:
                os.unlink(self.path)
        except OSError:
            pass


@dataclass(eq=False)
class Link:
    """One MAVLink channel (a TCP client, the udpout peer, or one udpin peer).

    ``streams`` maps message id -> [interval_s, next_due_s] for this channel, as ArduPilot keeps
    message intervals per channel.
    """

    name: str
    sock: socket.socket | PtyPort
    peer: tuple[str, int] | None
    kind: str
    tx: Any = None
    rx: Any = None
    streams: dict[int, list[float]] = field(default_factory=dict)
    backlog: bytearray = field(default_factory=bytearray)
    closed: bool = False
    bytes_in: int = 0
    bad_frames: int = 0

    def __post_init__(self) -> None:
        self.tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx.robust_parsing = True

    def write(self, data: bytes) -> None:
        if self.closed:
            return
        try:
            if self.kind == "tcp":
                self.backlog += data
                n = self.sock.send(self.backlog)
                del self.backlog[:n]
                if len(self.backlog) > MAX_BACKLOG_BYTES:
                    log.warning("%s: client %d bytes behind: dropped", self.name, len(self.backlog))
                    self.close()
            elif self.kind == "pty":
                self.sock.send(data)  # a full terminal drops the rest, as a UART overruns
            else:
                assert self.peer is not None
                self.sock.sendto(data, self.peer)
        except BlockingIOError:
            pass
        except OSError as exc:
            if self.kind == "tcp" and exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK):
                log.info("%s: send failed (%s): closing", self.name, exc)
                self.close()

    def flush(self) -> None:
        if self.backlog and not self.closed:
            self.write(b"")

    def close(self) -> None:
        """Mark closed and shut the TCP connection down; the reader thread releases the socket."""
        if self.closed:
            return
        self.closed = True
        if self.kind == "tcp":
            try:
                self.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass


class LinkSet:
    """Opens the endpoints and runs the reader thread.

    ``inbox`` receives ``(link, message)``; ``on_new_link(link)`` is called (reader thread) for each
    new channel. Raises LinkError when an endpoint cannot be opened.
    """

    def __init__(self, specs: list[str], on_new_link: Callable[[Link], None]) -> None:
        self.inbox: "queue.Queue[tuple[Link, Any]]" = queue.Queue()
        self._on_new_link = on_new_link
        self._sel = selectors.DefaultSelector()
        self._listeners: list[socket.socket] = []
        self._ptys: list[PtyPort] = []
        self._lock = threading.Lock()
        self.links: list[Link] = []
        self.bound: list[str] = []
        self._udp_peers: dict[tuple[int, tuple[str, int]], Link] = {}
        self._stop = threading.Event()
        try:
            for spec in specs:
                self._open(*parse_endpoint(spec))
        except OSError as exc:
            self.close()
            raise LinkError(f"cannot open MAVLink endpoint: {exc}") from exc
        self._thread = threading.Thread(target=self._run, name="sitl-mavlink-io", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _open(self, kind: str, host: str, port: int) -> None:
        if kind == "pty":
            pty_port = PtyPort(host)
            self._ptys.append(pty_port)
            link = Link(f"pty:{host}", pty_port, None, "pty")
            self._sel.register(pty_port, selectors.EVENT_READ, ("pty", link))
            self._add(link)
            self.bound.append(f"pty:{host}")
            log.info("MAVLink on pseudo-terminal %s -> %s", host, pty_port.device)
        elif kind == "tcpin":
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, port))
            s.listen(8)
            s.setblocking(False)
            self._listeners.append(s)
            self._sel.register(s, selectors.EVENT_READ, ("listen", s))
            self.bound.append(f"tcpin:{host}:{s.getsockname()[1]}")
        elif kind == "udpin":
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((host, port))
            s.setblocking(False)
            self._sel.register(s, selectors.EVENT_READ, ("udpin", s))
            self.bound.append(f"udpin:{host}:{s.getsockname()[1]}")
        else:  # udpout
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("0.0.0.0" if host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
            s.setblocking(False)
            link = Link(f"udpout:{host}:{port}", s, (host, port), "udp")
            self._sel.register(s, selectors.EVENT_READ, ("udpout", link))
            self._add(link)
            self.bound.append(f"udpout:{host}:{port}")

    def _add(self, link: Link) -> None:
        with self._lock:
            self.links.append(link)
        log.info("MAVLink channel open: %s", link.name)
        self._on_new_link(link)

    def active_links(self) -> list[Link]:
        with self._lock:
            self.links = [lk for lk in self.links if not lk.closed]
            return list(self.links)

    def _release_closed(self) -> None:
        for key in list(self._sel.get_map().values()):
            what, obj = key.data
            if what == "tcp" and obj.closed:
                self._drop(obj)

    def _drop(self, link: Link) -> None:
        link.closed = True
        try:
            self._sel.unregister(link.sock)
        except (KeyError, ValueError):
            pass
        try:
            link.sock.close()
        except OSError:
            pass

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._release_closed()
                events = self._sel.select(timeout=0.1)
            except (OSError, ValueError) as exc:
                log.error("MAVLink reader: select failed (%s); retrying", exc)
                self._stop.wait(0.05)
                continue
            for key, _ in events:
                what, obj = key.data
                try:
                    if what == "listen":
                        conn, addr = obj.accept()
                        conn.setblocking(False)
                        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                        link = Link(f"tcp:{addr[0]}:{addr[1]}", conn, addr, "tcp")
                        self._sel.register(conn, selectors.EVENT_READ, ("tcp", link))
                        self._add(link)
                    elif what == "tcp":
                        data = obj.sock.recv(65536)
                        if not data:
                            log.info("MAVLink channel closed by peer: %s", obj.name)
                            self._drop(obj)
                            continue
                        self._parse(obj, data)
                    elif what == "udpout":
                        data, _ = obj.sock.recvfrom(65536)
                        self._parse(obj, data)
                    elif what == "pty":
                        self._parse(obj, obj.sock.recv(65536))
                    elif what == "udpin":
                        data, addr = obj.recvfrom(65536)
                        lk = self._udp_peers.get((obj.fileno(), addr))
                        if lk is None:
                            lk = Link(f"udpin-peer:{addr[0]}:{addr[1]}", obj, addr, "udp")
                            self._udp_peers[(obj.fileno(), addr)] = lk
                            self._add(lk)
                        self._parse(lk, data)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError as exc:
                    if what == "tcp":
                        log.info("MAVLink channel %s failed (%s): closed", obj.name, exc)
                        self._drop(obj)
                    else:
                        log.info("MAVLink %s socket error ignored: %s", what, exc)
                except Exception as exc:  # the reader must outlive any single bad event
                    log.error("MAVLink reader: %s on %s ignored: %s", type(exc).__name__, what, exc)

    def _parse(self, link: Link, data: bytes) -> None:
        link.bytes_in += len(data)
        try:
            msgs = link.rx.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises bare exceptions on some malformed input
            link.bad_frames += 1
            log.info("%s: unparseable bytes dropped (%s)", link.name, exc)
            return
        for m in msgs:
            if m.get_type() in ("BAD_DATA", "UNKNOWN"):
                link.bad_frames += 1
                log.debug("%s: bad frame dropped: %s", link.name, getattr(m, "reason", m.get_type()))
                continue
            self.inbox.put((link, m))

    def close(self) -> None:
        self._stop.set()
        if hasattr(self, "_thread") and self._thread.is_alive():
            self._thread.join(timeout=1.0)
        for lk in list(self.links):
            lk.close()
            if lk.kind == "tcp":
                try:
                    lk.sock.close()
                except OSError:
                    pass
        for s in self._listeners:
            try:
                s.close()
            except OSError:
                pass
        for pty_port in self._ptys:
            try:
                self._sel.unregister(pty_port)
            except (KeyError, ValueError):
                pass
            pty_port.close()
        for key in list(self._sel.get_map().values()):
            try:
                key.fileobj.close()  # type: ignore[union-attr]
            except OSError:
                pass
        self._sel.close()
