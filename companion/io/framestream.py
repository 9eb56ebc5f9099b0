"""The camera frame stream: wire format, strict decoder and TCP client.

A simulator (or any other frame server) sends frames over TCP; a client may send small control
messages back (a hello, and lockstep acknowledgements). All integers are little-endian.

Frame message (server -> client)::

    offset size  field
    0      4     magic  b"CNFR"
    4      2     version (uint16) = 1
    6      2     header length in bytes (uint16) = 64 for version 1
    8      8     frame_no (uint64)
    16     8     capture stamp [us] on the vehicle's boot clock (uint64), same clock as MAVLink time fields
    24     4     width [px] (uint32)
    28     4     height [px] (uint32)
    32     1     encoding (uint8): 1 = bgr8, 2 = jpeg, 3 = mono8
    33     1     number of attachments (uint8), at most 8
    34     2     reserved, must be 0
    36     4     image payload length in bytes (uint32)
    40     4     fx [px] (float32)        -- intrinsics of the delivered image
    44     4     fy [px] (float32)
    48     4     cx [px] (float32)
    52     4     cy [px] (float32)
    56     4     total length of all attachment blocks in bytes (uint32)
    60     4     CRC-32 of bytes 0..59 (uint32)
    64     ...   image payload, then the attachment blocks

Attachment block::

    0      1     name length n (uint8), 1..32, ASCII [a-z0-9_]
    1      1     dtype (uint8): 1 = float32, 2 = uint8, 3 = uint16
    2      2     reserved, must be 0
    4      4     height (uint32)
    8      4     width (uint32)
    12     4     data length in bytes (uint32) = height * width * itemsize
    16     n     name
    16+n   ...   data, row-major

Known attachments: ``emulator_inv_depth`` (float32 [H, W]: the depth-network *emulator*'s relative
inverse depth; see ``sitl.emulator``) and ``oracle_depth_m`` (float32 [H, W]: ground-truth z-depth
[m], NaN = sky; only for explicitly named upper-bound "oracle" benchmarks).

Client messages (client -> server), 16 bytes each::

    0      4     magic  b"CNCL"
    4      2     version (uint16) = 1
    6      2     kind (uint16): 1 = hello, 2 = ack
    8      8     value (uint64): hello: flags (bit 0 = this client acknowledges frames, i.e. wants
                 lockstep); ack: the frame_no the client has consumed

The decoder is strict: any deviation (bad magic, unknown version or encoding, impossible size, a
payload that does not match its size, an unknown dtype, an oversized message) raises
:class:`~companion.errors.CameraError` naming the field, the expectation and what was found.
"""

from __future__ import annotations

import enum
import logging
import re
import socket
import struct
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.errors import CameraError
from companion.types import CameraIntrinsics

log = logging.getLogger(__name__)

FRAME_MAGIC = b"CNFR"
CLIENT_MAGIC = b"CNCL"
VERSION = 1
HEADER_SIZE = 64
CLIENT_MSG_SIZE = 16

ATTACH_EMULATOR_INV_DEPTH = "emulator_inv_depth"
ATTACH_ORACLE_DEPTH = "oracle_depth_m"

MAX_SIDE_PX = 8192  # largest accepted width or height
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024  # largest accepted image payload
MAX_ATTACHMENTS = 8
MAX_ATTACHMENT_BYTES = 256 * 1024 * 1024  # all attachments of one frame together

_HEADER = struct.Struct("<4sHHQQIIBBHIffffI")  # without the trailing CRC
_CRC = struct.Struct("<I")
_ATT = struct.Struct("<BBHIII")
_CLIENT = struct.Struct("<4sHHQ")
_NAME_RE = re.compile(r"^[a-z0-9_]{1,32}$")

assert _HEADER.size + _CRC.size == HEADER_SIZE
assert _CLIENT.size == CLIENT_MSG_SIZE


class Encoding(enum.IntEnum):
    BGR8 = 1
    JPEG = 2
    MONO8 = 3


_DTYPES: dict[int, np.dtype] = {1: np.dtype("<f4"), 2: np.dtype("u1"), 3: np.dtype("<u2")}
_DTYPE_CODES = {v: k for k, v in _DTYPES.items()}


class ClientMsgKind(enum.IntEnum):
    HELLO = 1
    ACK = 2


HELLO_FLAG_LOCKSTEP = 1


@dataclass(frozen=True, eq=False)
class WireFrame:
    """One decoded frame as it travelled: image, boot-clock stamp, intrinsics and attachments.

    ``image`` is uint8 ``[H, W, 3]`` BGR or ``[H, W]`` grey; ``capture_boot_us`` is the capture time
    on the vehicle's boot clock [us]; ``attachments`` maps names to 2-D arrays ``[H', W']``.
    """

    frame_no: int
    capture_boot_us: int
    image: NDArray[np.uint8]
    fx: float
    fy: float
    cx: float
    cy: float
    attachments: Mapping[str, NDArray] = field(default_factory=dict)

    @property
    def capture_boot_s(self) -> float:
        return self.capture_boot_us * 1e-6

    def intrinsics(self) -> CameraIntrinsics:
        h, w = self.image.shape[:2]
        return CameraIntrinsics(float(self.fx), float(self.fy), float(self.cx), float(self.cy), w, h)


@dataclass(frozen=True)
class FrameHeader:
    frame_no: int
    capture_boot_us: int
    width: int
    height: int
    encoding: Encoding
    n_attachments: int
    payload_len: int
    fx: float
    fy: float
    cx: float
    cy: float
    attachments_len: int

    @property
    def body_len(self) -> int:
        return self.payload_len + self.attachments_len


# ----------------------------------------------------------------------------------------- encode


def encode_frame(
    frame_no: int,
    capture_boot_us: int,
    image: NDArray[np.uint8],
    intrinsics: CameraIntrinsics | tuple[float, float, float, float],
    attachments: Mapping[str, NDArray] | None = None,
    encoding: Encoding = Encoding.BGR8,
    jpeg_quality: int = 90,
) -> bytes:
    """Serialise one frame to bytes.

    ``image``: uint8 ``[H, W, 3]`` BGR for BGR8/JPEG, ``[H, W]`` for MONO8. ``intrinsics``: a
    :class:`CameraIntrinsics` of the same size or ``(fx, fy, cx, cy)`` [px]. ``attachments``: name ->
    2-D float32/uint8/uint16 array. Raises :class:`CameraError` on arguments that would produce a
    frame the decoder rejects.
    """
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise CameraError(f"image must be uint8, got {img.dtype}")
    encoding = Encoding(encoding)
    if encoding == Encoding.MONO8:
        if img.ndim != 2:
            raise CameraError(f"mono8 image must be [H, W], got shape {img.shape}")
    elif img.ndim != 3 or img.shape[2] != 3:
        raise CameraError(f"{encoding.name.lower()} image must be [H, W, 3] BGR, got shape {img.shape}")
    h, w = img.shape[:2]
    _check_size(w, h)
    if isinstance(intrinsics, CameraIntrinsics):
        if (intrinsics.width, intrinsics.height) != (w, h):
            raise CameraError(
                f"intrinsics are {intrinsics.width}x{intrinsics.height} but the image is {w}x{h}"
            )
        fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    else:
        fx, fy, cx, cy = (float(v) for v in intrinsics)
    if not (frame_no >= 0 and capture_boot_us >= 0):
        raise CameraError(f"frame_no and capture stamp must be >= 0, got {frame_no}, {capture_boot_us}")

    if encoding == Encoding.JPEG:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise CameraError("JPEG encoding failed")
        payload = buf.tobytes()
    else:
        payload = np.ascontiguousarray(img).tobytes()

    att_blocks = []
    atts = dict(attachments or {})
    if len(atts) > MAX_ATTACHMENTS:
        raise CameraError(f"at most {MAX_ATTACHMENTS} attachments, got {len(atts)}")
    for name, arr in atts.items():
        att_blocks.append(_encode_attachment(name, arr))
    att_bytes = b"".join(att_blocks)
    head = _HEADER.pack(
        FRAME_MAGIC, VERSION, HEADER_SIZE, int(frame_no), int(capture_boot_us), w, h, int(encoding),
        len(atts), 0, len(payload), fx, fy, cx, cy, len(att_bytes),
    )
    return head + _CRC.pack(zlib.crc32(head)) + payload + att_bytes


def _encode_attachment(name: str, arr: NDArray) -> bytes:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise CameraError(f"attachment name must match [a-z0-9_]{{1,32}}, got {name!r}")
    a = np.asarray(arr)
    if a.ndim != 2:
        raise CameraError(f"attachment {name!r} must be 2-D [H, W], got shape {a.shape}")
    dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
    code = _DTYPE_CODES.get(np.dtype(dt))
    if code is None:
        raise CameraError(f"attachment {name!r} must be float32, uint8 or uint16, got {a.dtype}")
    data = np.ascontiguousarray(a, dtype=_DTYPES[code]).tobytes()
    nb = name.encode("ascii")
    return _ATT.pack(len(nb), code, 0, a.shape[0], a.shape[1], len(data)) + nb + data


def encode_client_msg(kind: ClientMsgKind, value: int) -> bytes:
    """A 16-byte client -> server message (hello with flags, or ack of a frame number)."""
    return _CLIENT.pack(CLIENT_MAGIC, VERSION, int(kind), int(value))


# ----------------------------------------------------------------------------------------- decode


def _check_size(w: int, h: int) -> None:
    if not (0 < w <= MAX_SIDE_PX and 0 < h <= MAX_SIDE_PX):
        raise CameraError(f"frame size must be 1..{MAX_SIDE_PX} px per side, got {w}x{h}")


def decode_header(buf: bytes) -> FrameHeader:
    """Parse and check the fixed 64-byte frame header. Raises :class:`CameraError` when malformed."""
    if len(buf) != HEADER_SIZE:
        raise CameraError(f"frame header must be {HEADER_SIZE} bytes, got {len(buf)}")
    if buf[:4] != FRAME_MAGIC:
        raise CameraError(f"bad frame magic: expected {FRAME_MAGIC!r}, got {bytes(buf[:4])!r} (stream out of sync?)")
    (magic, version, hlen, frame_no, stamp_us, w, h, enc, n_att, reserved, plen, fx, fy, cx, cy,
     alen) = _HEADER.unpack_from(buf, 0)
    if version != VERSION:
        raise CameraError(f"unsupported frame stream version {version}; this decoder reads version {VERSION}")
    if hlen != HEADER_SIZE:
        raise CameraError(f"frame header length field must be {HEADER_SIZE}, got {hlen}")
    (crc,) = _CRC.unpack_from(buf, _HEADER.size)
    if crc != zlib.crc32(buf[: _HEADER.size]):
        raise CameraError("frame header CRC mismatch (corrupted header)")
    if reserved != 0:
        raise CameraError(f"frame header reserved field must be 0, got {reserved}")
    _check_size(w, h)
    try:
        encoding = Encoding(enc)
    except ValueError:
        raise CameraError(f"unknown frame encoding {enc}; known: {[f'{e.value}={e.name.lower()}' for e in Encoding]}") from None
    if n_att > MAX_ATTACHMENTS:
        raise CameraError(f"at most {MAX_ATTACHMENTS} attachments per frame, header says {n_att}")
    if encoding == Encoding.BGR8 and plen != w * h * 3:
        raise CameraError(f"bgr8 payload must be {w}x{h}x3 = {w * h * 3} bytes, header says {plen}")
    if encoding == Encoding.MONO8 and plen != w * h:
        raise CameraError(f"mono8 payload must be {w}x{h} = {w * h} bytes, header says {plen}")
    if encoding == Encoding.JPEG and not (0 < plen <= MAX_PAYLOAD_BYTES):
        raise CameraError(f"jpeg payload must be 1..{MAX_PAYLOAD_BYTES} bytes, header says {plen}")
    if alen > MAX_ATTACHMENT_BYTES or (n_att == 0 and alen != 0) or (n_att > 0 and alen < _ATT.size * n_att):
        raise CameraError(f"attachment section length {alen} bytes is impossible for {n_att} attachment(s)")
    if not all(np.isfinite([fx, fy, cx, cy])) or fx <= 0 or fy <= 0:
        raise CameraError(f"intrinsics must be finite with fx, fy > 0, got fx={fx} fy={fy} cx={cx} cy={cy}")
    return FrameHeader(frame_no, stamp_us, w, h, encoding, n_att, plen, float(fx), float(fy), float(cx),
                       float(cy), alen)


def decode_body(header: FrameHeader, body: bytes | memoryview) -> WireFrame:
    """Decode the image payload and attachments that follow ``header``. Raises :class:`CameraError`."""
    body = memoryview(body)
    if len(body) != header.body_len:
        raise CameraError(f"frame body must be {header.body_len} bytes, got {len(body)}")
    w, h = header.width, header.height
    payload = body[: header.payload_len]
    image: NDArray[np.uint8]
    if header.encoding == Encoding.BGR8:
        image = np.frombuffer(payload, dtype=np.uint8).reshape(h, w, 3).copy()
    elif header.encoding == Encoding.MONO8:
        image = np.frombuffer(payload, dtype=np.uint8).reshape(h, w).copy()
    else:
        decoded = cv2.imdecode(np.frombuffer(payload, dtype=np.uint8), cv2.IMREAD_COLOR)
        if decoded is None:
            raise CameraError(f"jpeg payload of frame {header.frame_no} does not decode")
        if decoded.shape[:2] != (h, w):
            raise CameraError(f"jpeg decodes to {decoded.shape[1]}x{decoded.shape[0]}, header says {w}x{h}")
        image = np.asarray(decoded, dtype=np.uint8)
    atts: dict[str, NDArray] = {}
    off = header.payload_len
    end = header.body_len
    for i in range(header.n_attachments):
        if end - off < _ATT.size:
            raise CameraError(f"attachment {i} header truncated: {end - off} bytes left, need {_ATT.size}")
        nlen, code, reserved, ah, aw, dlen = _ATT.unpack_from(body, off)
        off += _ATT.size
        if reserved != 0:
            raise CameraError(f"attachment {i} reserved field must be 0, got {reserved}")
        if code not in _DTYPES:
            raise CameraError(f"attachment {i} has unknown dtype code {code}; known: 1=float32 2=uint8 3=uint16")
        if not (1 <= nlen <= 32) or end - off < nlen:
            raise CameraError(f"attachment {i} name length {nlen} is impossible")
        try:
            name = bytes(body[off : off + nlen]).decode("ascii")
        except UnicodeDecodeError:
            raise CameraError(f"attachment {i} name is not ASCII") from None
        if not _NAME_RE.match(name):
            raise CameraError(f"attachment {i} name must match [a-z0-9_]{{1,32}}, got {name!r}")
        if name in atts:
            raise CameraError(f"attachment {name!r} appears twice in frame {header.frame_no}")
        off += nlen
        dt = _DTYPES[code]
        _check_size(aw, ah)
        if dlen != ah * aw * dt.itemsize:
            raise CameraError(
                f"attachment {name!r} must be {ah}x{aw}x{dt.itemsize} = {ah * aw * dt.itemsize} bytes, "
                f"header says {dlen}"
            )
        if end - off < dlen:
            raise CameraError(f"attachment {name!r} truncated: {end - off} bytes left, need {dlen}")
        arr = np.frombuffer(body[off : off + dlen], dtype=dt).reshape(ah, aw).astype(dt.newbyteorder("="))
        off += dlen
        atts[name] = arr
    if off != end:
        raise CameraError(f"{end - off} unexpected trailing byte(s) after the attachments of frame {header.frame_no}")
    return WireFrame(header.frame_no, header.capture_boot_us, image, header.fx, header.fy, header.cx,
                     header.cy, atts)


def decode_frame(buf: bytes | memoryview) -> WireFrame:
    """Decode one complete frame message (header + body). Raises :class:`CameraError` when malformed."""
    mv = memoryview(buf)
    if len(mv) < HEADER_SIZE:
        raise CameraError(f"frame message must be at least {HEADER_SIZE} bytes, got {len(mv)}")
    header = decode_header(bytes(mv[:HEADER_SIZE]))
    return decode_body(header, mv[HEADER_SIZE:])


def decode_client_msg(buf: bytes) -> tuple[ClientMsgKind, int]:
    """Decode a 16-byte client message -> (kind, value). Raises :class:`CameraError` when malformed."""
    if len(buf) != CLIENT_MSG_SIZE:
        raise CameraError(f"client message must be {CLIENT_MSG_SIZE} bytes, got {len(buf)}")
    magic, version, kind, value = _CLIENT.unpack(buf)
    if magic != CLIENT_MAGIC:
        raise CameraError(f"bad client message magic: expected {CLIENT_MAGIC!r}, got {magic!r}")
    if version != VERSION:
        raise CameraError(f"unsupported client message version {version}; expected {VERSION}")
    try:
        return ClientMsgKind(kind), int(value)
    except ValueError:
        raise CameraError(f"unknown client message kind {kind}; known: 1=hello 2=ack") from None


# ----------------------------------------------------------------------------------------- socket


def recv_exact(sock: socket.socket, n: int) -> bytes:
    """Read exactly ``n`` bytes. Raises :class:`CameraError` when the peer closes mid-way.

    Socket timeouts propagate as :class:`TimeoutError` so callers can poll.
    """
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:], n - got)
        if k == 0:
            raise CameraError(
                "frame stream closed by the server" if got == 0 else f"frame stream closed after {got} of {n} bytes"
            )
        got += k
    return bytes(buf)


def parse_tcp_uri(uri: str) -> tuple[str, int]:
    """``tcp:HOST:PORT`` (or ``tcp://HOST:PORT``) -> (host, port). Raises :class:`CameraError`."""
    m = re.match(r"^tcp:(?://)?([^:/]+):(\d{1,5})$", uri.strip())
    if not m or not (0 < int(m.group(2)) < 65536):
        raise CameraError(f"frame stream address must look like 'tcp:127.0.0.1:5600', got {uri!r}")
    return m.group(1), int(m.group(2))


class FrameStreamClient:
    """Blocking TCP client of a frame server: connect, optionally declare lockstep, receive, ack.

    Not thread-safe for concurrent receives; :meth:`ack` may be called from another thread.
    """

    def __init__(self, uri: str, lockstep: bool = False, connect_timeout_s: float = 2.0):
        self.host, self.port = parse_tcp_uri(uri)
        self.uri = uri
        self.lockstep = lockstep
        self.connect_timeout_s = connect_timeout_s
        self._sock: socket.socket | None = None
        self._header: bytes = b""

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def connect(self) -> None:
        """Open the connection and send the hello. Raises :class:`CameraError` when refused."""
        self.close()
        try:
            s = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        except OSError as e:
            raise CameraError(f"cannot connect to frame server {self.host}:{self.port}: {e}") from e
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            s.sendall(encode_client_msg(ClientMsgKind.HELLO, HELLO_FLAG_LOCKSTEP if self.lockstep else 0))
        except OSError as e:
            s.close()
            raise CameraError(f"frame server {self.host}:{self.port} closed during hello: {e}") from e
        self._sock = s
        self._header = b""

    def receive(self, timeout_s: float) -> WireFrame | None:
        """Next frame, or None if none arrived within ``timeout_s``.

        Raises :class:`CameraError` when the stream closes or a frame is malformed (the connection is
        closed then: after a malformed frame the byte stream cannot be trusted to be in sync).
        """
        s = self._sock
        if s is None:
            raise CameraError("frame stream is not connected")
        try:
            s.settimeout(timeout_s)
            if len(self._header) < HEADER_SIZE:
                # a timeout inside the header keeps what was read, so polling never desyncs the stream
                while len(self._header) < HEADER_SIZE:
                    chunk = s.recv(HEADER_SIZE - len(self._header))
                    if not chunk:
                        raise CameraError("frame stream closed by the server")
                    self._header += chunk
            header = decode_header(self._header)
            # the body of a frame whose header arrived is read to the end (no polling split)
            s.settimeout(max(timeout_s, 5.0))
            body = recv_exact(s, header.body_len)
            self._header = b""
            return decode_body(header, body)
        except (TimeoutError, socket.timeout):
            if len(self._header) < HEADER_SIZE:
                return None
            self.close()
            raise CameraError("frame stream stalled in the middle of a frame") from None
        except CameraError:
            self.close()
            raise
        except OSError as e:
            self.close()
            raise CameraError(f"frame stream from {self.host}:{self.port} failed: {e}") from e

    def ack(self, frame_no: int) -> None:
        """Tell the server that ``frame_no`` was consumed (lockstep). Errors close the connection."""
        s = self._sock
        if s is None:
            return
        try:
            s.sendall(encode_client_msg(ClientMsgKind.ACK, frame_no))
        except OSError as e:
            log.warning("frame stream: ack of frame %d failed: %s", frame_no, e)

    def close(self) -> None:
        s, self._sock = self._sock, None
        self._header = b""
        if s is not None:
            try:
                s.close()
            except OSError:
                pass
