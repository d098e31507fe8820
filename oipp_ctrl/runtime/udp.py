"""Plain UDP transport: one little-endian datagram per message.

The catcher binds ``(host, catcher_port)`` and sends to ``(peer_host or host, source_port)``;
the source binds ``(host, source_port)`` and sends to ``(peer_host or host, catcher_port)``.
Defaults keep everything on 127.0.0.1. Sockets are non-blocking; ``poll`` waits with
``select`` and drains the socket. Datagrams that do not parse (wrong magic, version, type or
size, or a type this side does not receive) are dropped and counted in ``malformed``;
``poll`` never raises for them.

Byte layout (all fields little-endian, no padding; offsets in bytes):

====== ==== ====== ==============================================================
offset size type   field
====== ==== ====== ==============================================================
0      4    bytes  magic ``b"OIPP"``
4      1    u8     version = 1
5      1    u8     type: 1 sample, 2 base state, 3 command, 4 impact, 5 object name
6      2    u16    reserved (senders write 0, receivers ignore it)
8      4    i32    seq: sample = sender's seq; command = seq of the answered sample;
                   base = sender's running count; impact, object name = -1
12     8    f64    stamp, s
20     8 n  f64    payload, n values (below)
====== ==== ====== ==============================================================

====== ============ =========================================== ===========
type   message      payload (f64 each)                          total bytes
====== ============ =========================================== ===========
1      sample       x y z (m)                                   44
2      base state   px py (m), vx vy (m/s)                      52
3      command      vx vy (m/s)                                 36
4      impact       x y z (m), time_to_impact (s)               52
5      object name  the name's UTF-8 bytes (0-255), not f64     20-275
====== ============ =========================================== ===========

NaN and inf travel unchanged (IEEE 754 binary64). An object name's stamp is written 0 and not
read; a name that is not valid UTF-8 or holds control characters is malformed.
"""

from __future__ import annotations

import errno
import select
import socket
import struct
import time

import numpy as np

from oipp_ctrl.runtime.transport import (
    MAX_NAME_BYTES,
    BaseState,
    CommandMsg,
    EndpointBase,
    ImpactMsg,
    ObjectName,
    Sample,
    TransportConfig,
    TransportError,
    as_vector,
    check_name,
    check_timeout,
    frozen_vector,
    received_name,
)

MAGIC = b"OIPP"
"""First four bytes of every datagram."""
VERSION = 1
"""Protocol version byte."""
TYPE_SAMPLE, TYPE_BASE, TYPE_COMMAND, TYPE_IMPACT, TYPE_NAME = 1, 2, 3, 4, 5
"""Message type bytes."""

HEADER = struct.Struct("<4sBBHi")
"""magic, version, type, reserved, seq (12 bytes)."""
SAMPLE = struct.Struct("<4sBBHid3d")
"""Header + stamp + x y z (44 bytes)."""
BASE = struct.Struct("<4sBBHid4d")
"""Header + stamp + px py vx vy (52 bytes)."""
COMMAND = struct.Struct("<4sBBHid2d")
"""Header + stamp + vx vy (36 bytes)."""
IMPACT = struct.Struct("<4sBBHid4d")
"""Header + stamp + x y z time_to_impact (52 bytes)."""
NAME = struct.Struct("<4sBBHid")
"""Header + stamp (20 bytes), then the object name's UTF-8 bytes."""

LAYOUTS = {TYPE_SAMPLE: SAMPLE, TYPE_BASE: BASE, TYPE_COMMAND: COMMAND, TYPE_IMPACT: IMPACT}
"""Struct of each message type."""
MAX_DATAGRAM = 512
"""Receive buffer per datagram, bytes (larger datagrams arrive truncated and count as malformed)."""
RECV_BUFFER = 1 << 20
"""Requested SO_RCVBUF, bytes (the kernel may cap it at net.core.rmem_max)."""

_I32_MIN, _I32_MAX = -(1 << 31), (1 << 31) - 1


def _seq(seq: int) -> int:
    seq = int(seq)
    if not _I32_MIN <= seq <= _I32_MAX:
        raise TransportError(f"UDP seq must fit a signed 32-bit integer, got {seq}")
    return seq


def encode(kind: int, seq: int, stamp: float, values: np.ndarray) -> bytes:
    """One datagram of message type ``kind`` (payload ``values`` in the layout's order)."""
    return LAYOUTS[kind].pack(MAGIC, VERSION, kind, 0, _seq(seq), float(stamp), *values.tolist())


def encode_name(name: str) -> bytes:
    """The object-name datagram of ``name`` (:func:`~oipp_ctrl.runtime.transport.check_name`)."""
    return NAME.pack(MAGIC, VERSION, TYPE_NAME, 0, -1, 0.0) + check_name(name).encode("utf-8")


def _decode_name(data: bytes, received: float) -> ObjectName | None:
    if not NAME.size <= len(data) <= NAME.size + MAX_NAME_BYTES:
        return None
    try:
        text = data[NAME.size:].decode("utf-8")
    except UnicodeDecodeError:
        return None
    return received_name(text, received)


def decode(data: bytes, received: float) -> Sample | BaseState | CommandMsg | ImpactMsg | ObjectName | None:
    """The message in ``data``, or None when it is malformed."""
    if len(data) < HEADER.size:
        return None
    magic, version, kind, _reserved, seq = HEADER.unpack_from(data)
    if magic == MAGIC and version == VERSION and kind == TYPE_NAME:
        return _decode_name(data, received)
    layout = LAYOUTS.get(kind)
    if magic != MAGIC or version != VERSION or layout is None or len(data) != layout.size:
        return None
    fields = layout.unpack(data)
    stamp, values = fields[5], fields[6:]
    if kind == TYPE_SAMPLE:
        return Sample(stamp=stamp, position=frozen_vector(values), seq=seq, received=received)
    if kind == TYPE_BASE:
        return BaseState(stamp=stamp, position=frozen_vector(values[:2]), velocity=frozen_vector(values[2:]),
                         received=received)
    if kind == TYPE_COMMAND:
        return CommandMsg(stamp=stamp, velocity=frozen_vector(values), seq=seq, received=received)
    return ImpactMsg(stamp=stamp, point=frozen_vector(values[:3]), time_to_impact=values[3], received=received)


def _address(host: str, port: int, field: str) -> tuple:
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror as err:
        raise TransportError(f"TransportConfig.{field}: cannot resolve {host!r} ({err.strerror})") from None
    family, _, _, _, address = infos[0]
    return family, address


class _UdpEndpoint(EndpointBase):
    """A bound non-blocking UDP socket that receives some message types and sends to a peer."""

    _accepts: tuple[type, ...] = ()

    def __init__(self, config: TransportConfig, bind_port: int, bind_field: str, send_port: int) -> None:
        self.config = config
        """The config it was opened with."""
        self.malformed = 0
        """Datagrams dropped because they did not parse or are not for this side."""
        self.send_failed = 0
        """Datagrams the kernel refused to queue (buffer full, peer's port closed)."""
        family, bind_address = _address(config.host, bind_port, "host")
        peer_field = "peer_host" if config.peer_host else "host"
        _, self._peer = _address(config.peer_host or config.host, send_port, peer_field)
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECV_BUFFER)
            self._sock.bind(bind_address)
        except OSError as err:
            self._sock.close()
            if err.errno == errno.EADDRINUSE:
                raise TransportError(
                    f"UDP port {bind_port} on {config.host} is already in use (TransportConfig.{bind_field}); "
                    "is another endpoint running?"
                ) from None
            raise TransportError(f"cannot bind UDP {config.host}:{bind_port} ({bind_field}): {err.strerror}") from None
        self._sock.setblocking(False)
        self._closed = False

    @property
    def address(self) -> tuple:
        """The locally bound (host, port)."""
        return self._sock.getsockname()

    def _send(self, data: bytes) -> None:
        if self._closed:
            raise TransportError("UDP endpoint is closed")
        try:
            self._sock.sendto(data, self._peer)
        except (BlockingIOError, ConnectionRefusedError):
            self.send_failed += 1
        except OSError as err:
            raise TransportError(f"UDP send to {self._peer} failed: {err.strerror}") from None

    def _drain(self, out: list) -> None:
        sock = self._sock
        while True:
            try:
                data = sock.recv(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:  # an ICMP error reported once on the socket; data may follow
                continue
            except OSError:
                return
            msg = decode(data, time.perf_counter())
            if msg is None or not isinstance(msg, self._accepts):
                self.malformed += 1
            else:
                out.append(msg)

    def poll(self, timeout: float) -> list:
        """Everything received so far, in arrival order.

        Parameters
        ----------
        timeout : float
            Longest wait for the first datagram when none is queued, s.

        Returns
        -------
        list
            The parsed messages (malformed datagrams are counted in ``malformed``, not returned).
        """
        if self._closed:
            return []
        out: list = []
        self._drain(out)
        deadline = time.perf_counter() + check_timeout(timeout)
        while not out:
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            ready, _, _ = select.select([self._sock], [], [], left)
            if ready:
                self._drain(out)
        return out

    def wait_for_peer(self, timeout: float) -> bool:
        """UDP has no connection to wait for: returns True at once."""
        return True

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if not self._closed:
            self._closed = True
            self._sock.close()


class UdpCatcher(_UdpEndpoint):
    """Catcher side: binds ``catcher_port``, receives samples, base states and object names, sends
    commands/impacts."""

    _accepts = (Sample, BaseState, ObjectName)

    def __init__(self, config: TransportConfig) -> None:
        super().__init__(config, config.catcher_port, "catcher_port", config.source_port)

    def publish_command(self, stamp: float, velocity: np.ndarray, seq: int) -> None:
        """Send a command (2,) m/s answering the sample of ``stamp`` s and ``seq``."""
        self._send(encode(TYPE_COMMAND, seq, stamp, as_vector(velocity, 2, "velocity")))

    def publish_impact(self, stamp: float, point: np.ndarray, time_to_impact: float) -> None:
        """Send the predicted impact point (3,) m, ``time_to_impact`` s after ``stamp`` s."""
        values = np.append(as_vector(point, 3, "point"), float(time_to_impact))
        self._send(encode(TYPE_IMPACT, -1, stamp, values))


class UdpSource(_UdpEndpoint):
    """Source side: binds ``source_port``, sends samples and base states, receives commands/impacts."""

    _accepts = (CommandMsg, ImpactMsg)

    def __init__(self, config: TransportConfig) -> None:
        super().__init__(config, config.source_port, "source_port", config.catcher_port)
        self._base_count = 0

    def publish_sample(self, stamp: float, position: np.ndarray, seq: int) -> None:
        """Send an object position (3,) m measured at ``stamp`` s with sequence number ``seq``."""
        self._send(encode(TYPE_SAMPLE, seq, stamp, as_vector(position, 3, "position")))

    def publish_base(self, stamp: float, position: np.ndarray, velocity: np.ndarray) -> None:
        """Send the base position (2,) m and velocity (2,) m/s measured at ``stamp`` s."""
        values = np.concatenate([as_vector(position, 2, "position"), as_vector(velocity, 2, "velocity")])
        self._send(encode(TYPE_BASE, self._base_count & 0x7FFFFFFF, stamp, values))
        self._base_count += 1

    def publish_object_name(self, name: str) -> None:
        """Send the name of the object the next throws are of."""
        self._send(encode_name(name))
