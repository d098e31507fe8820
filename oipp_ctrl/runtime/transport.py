"""Transport between the online catcher and its data source (motion capture + robot base).

The catcher side (:class:`CatcherEndpoint`, used by ``oipp serve``) receives object position
samples (:class:`Sample`, 120 Hz), measured base states (:class:`BaseState`) and, between
throws, the name of the object about to be thrown (:class:`ObjectName`: whose landed throws
the few-shot adaptation learns from), and publishes one base velocity command
(:class:`CommandMsg`) per sample plus the predicted impact point (:class:`ImpactMsg`). The
source side (:class:`SourceEndpoint`, used by ``oipp replay`` or a lab bridge) does the
opposite. Two implementations share this API:

* ``kind="udp"`` (:mod:`oipp_ctrl.runtime.udp`): a small little-endian datagram protocol
  for labs whose motion-capture streamer is not ROS;
* ``kind="ros2"`` (:mod:`oipp_ctrl.runtime.ros2`): ROS 2 topics (``geometry_msgs`` /
  ``nav_msgs`` / ``std_msgs``) through the ``cyclonedds`` Python package, without a ROS install (optional
  extra ``pip install 'oipp[ros2]'``).

World frame z-up, SI units. ``received`` on every message is ``time.perf_counter()`` when it
was read off the socket / DDS reader (0.0 on the sending side), so ``received`` minus a
``perf_counter()`` taken at the sender gives the one-way latency when both run in one process.
This module does not import ``cyclonedds``.
"""

from __future__ import annotations

import importlib
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Protocol, Self

import numpy as np

KINDS = ("udp", "ros2")
"""Transport implementations :func:`open_catcher` / :func:`open_source` know."""
OBJECT_TYPES = ("point", "pose")
"""Wire types of the object topic (ROS 2): PointStamped or PoseStamped."""
COMMAND_TYPES = ("twist-stamped", "twist")
"""Wire types of the command topic (ROS 2): TwistStamped or Twist."""
MAX_DOMAIN_ID = 232
"""Largest DDS domain id whose default RTPS ports (7400 + 250 id + ...) fit in 16 bits."""

ROS2_EXTRA_MESSAGE = "ROS 2 transport needs the optional extra: pip install 'oipp[ros2]'"
"""The error text when ``kind="ros2"`` is asked for and ``cyclonedds`` is not installed."""


class TransportError(RuntimeError):
    """A transport cannot be opened or used (missing extra, port in use, bad config value)."""


@dataclass(frozen=True)
class Sample:
    """One motion-capture measurement of the object's position."""

    stamp: float
    """Motion-capture time stamp, s."""
    position: np.ndarray
    """(3,) object position in the world frame, m; NaN/inf are passed through unchanged."""
    seq: int
    """Sender's sequence number (ROS 2: a counter local to the receiving endpoint)."""
    received: float
    """``time.perf_counter()`` when it was read off the transport, s (0.0 on the sending side)."""


@dataclass(frozen=True)
class BaseState:
    """One measurement of the robot base's planar state."""

    stamp: float
    """Measurement time stamp, s."""
    position: np.ndarray
    """(2,) base position (x, y) in the world frame, m."""
    velocity: np.ndarray
    """(2,) base velocity (x, y) in the world frame, m/s."""
    received: float
    """``time.perf_counter()`` when it was read off the transport, s (0.0 on the sending side)."""


@dataclass(frozen=True)
class ObjectName:
    """The object the next throws are of (an operator's or a classifier's word; empty: none named)."""

    name: str
    """Its name, at most :data:`MAX_NAME_BYTES` bytes of UTF-8."""
    received: float
    """``time.perf_counter()`` when it was read off the transport, s (0.0 on the sending side)."""


MAX_NAME_BYTES = 255
"""Longest object name on the wire, bytes of UTF-8."""


def check_name(name: object) -> str:
    """``name`` if it is a str of at most :data:`MAX_NAME_BYTES` bytes of UTF-8 without control characters.

    Raises
    ------
    ValueError
        Naming what is wrong with it.
    """
    if not isinstance(name, str):
        raise ValueError(f"an object name must be a str, got {type(name).__name__}")
    if len(name.encode("utf-8")) > MAX_NAME_BYTES:
        raise ValueError(f"an object name must be at most {MAX_NAME_BYTES} bytes of UTF-8, got {name[:20]!r}...")
    if any(not c.isprintable() for c in name):
        raise ValueError(f"an object name must not hold control characters, got {name!r}")
    return name


def received_name(text: str, received: float) -> ObjectName | None:
    """The :class:`ObjectName` of a name read off a transport, or None where :func:`check_name`
    refuses it (the endpoint counts it malformed)."""
    try:
        return ObjectName(check_name(text), received)
    except ValueError:
        return None


@dataclass(frozen=True)
class CommandMsg:
    """One base velocity command, the catcher's answer to one :class:`Sample`."""

    stamp: float
    """Stamp of the Sample it answers, s (NaN where the wire format cannot carry it: ROS 2 ``twist``)."""
    velocity: np.ndarray
    """(2,) commanded base velocity (x, y) in the world frame, m/s."""
    seq: int
    """Seq of the Sample it answers (-1 where the wire format cannot carry it: ROS 2)."""
    received: float
    """``time.perf_counter()`` when it was read off the transport, s (0.0 on the sending side)."""


@dataclass(frozen=True)
class ImpactMsg:
    """The predicted impact point, published by the catcher after a sample."""

    stamp: float
    """Stamp of the Sample the prediction was made from, s."""
    point: np.ndarray
    """(3,) predicted impact point in the world frame, m."""
    time_to_impact: float
    """Predicted time from ``stamp`` to the impact, s (NaN where the wire cannot carry it: ROS 2)."""
    received: float
    """``time.perf_counter()`` when it was read off the transport, s (0.0 on the sending side)."""


@dataclass(frozen=True)
class TransportConfig:
    """Which transport to use and where; both sides of a link use the same config."""

    kind: str = "udp"
    """``"udp"`` or ``"ros2"``."""
    host: str = "127.0.0.1"
    """UDP: address both sides bind to (and send to unless ``peer_host`` is set)."""
    catcher_port: int = 47800
    """UDP: port the catcher listens on (samples, base states)."""
    source_port: int = 47801
    """UDP: port the source/replay listens on (commands, impacts)."""
    domain_id: int = 0
    """ROS 2 / DDS domain id (``ROS_DOMAIN_ID``), 0..232."""
    object_topic: str = "/oipp/object"
    """ROS 2 topic of the object position: geometry_msgs/msg/PointStamped (or PoseStamped)."""
    object_type: str = "point"
    """``"point"`` (PointStamped) or ``"pose"`` (PoseStamped, its position is used)."""
    base_topic: str = "/oipp/base"
    """ROS 2 topic of the base state: nav_msgs/msg/Odometry (pose and twist in the world frame)."""
    command_topic: str = "/oipp/cmd_vel"
    """ROS 2 topic of the velocity command: geometry_msgs/msg/TwistStamped (or Twist)."""
    command_type: str = "twist-stamped"
    """``"twist-stamped"`` (TwistStamped) or ``"twist"`` (plain Twist: no stamp on the wire)."""
    impact_topic: str = "/oipp/impact"
    """ROS 2 topic of the predicted impact point: geometry_msgs/msg/PointStamped."""
    object_name_topic: str = "/oipp/object_name"
    """ROS 2 topic of the name of the object about to be thrown: std_msgs/msg/String."""
    frame_id: str = "world"
    """ROS 2 ``header.frame_id`` written on every stamped message."""
    loopback_only: bool = True
    """DDS: bind 127.0.0.1 with multicast off (tests, CI, benchmarks); False: Cyclone's
    defaults or ``$CYCLONEDDS_URI`` (lab network)."""
    history_depth: int = 100
    """DDS reliable KeepLast depth of every reader and writer, messages."""
    peer_host: str = ""
    """UDP: address to send to when the other side is on another machine; empty: ``host``."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise TransportError(f"TransportConfig.kind must be one of {KINDS}, got {self.kind!r}")
        if self.object_type not in OBJECT_TYPES:
            raise TransportError(f"TransportConfig.object_type must be one of {OBJECT_TYPES}, got {self.object_type!r}")
        if self.command_type not in COMMAND_TYPES:
            raise TransportError(
                f"TransportConfig.command_type must be one of {COMMAND_TYPES}, got {self.command_type!r}"
            )
        for name in ("catcher_port", "source_port"):
            port = getattr(self, name)
            if not isinstance(port, int) or not 1 <= port <= 65535:
                raise TransportError(f"TransportConfig.{name} must be a port 1..65535, got {port!r}")
        if self.catcher_port == self.source_port:
            raise TransportError(
                f"TransportConfig.catcher_port and source_port must differ, both are {self.source_port}"
            )
        if not isinstance(self.domain_id, int) or not 0 <= self.domain_id <= MAX_DOMAIN_ID:
            raise TransportError(f"TransportConfig.domain_id must be 0..{MAX_DOMAIN_ID}, got {self.domain_id!r}")
        if not isinstance(self.history_depth, int) or self.history_depth < 1:
            raise TransportError(f"TransportConfig.history_depth must be an int >= 1, got {self.history_depth!r}")
        if not self.host:
            raise TransportError("TransportConfig.host must not be empty")
        for name in ("object_topic", "base_topic", "command_topic", "impact_topic", "object_name_topic"):
            topic = getattr(self, name)
            if not topic or topic.strip("/") == "" or any(c.isspace() for c in topic) or "//" in topic:
                raise TransportError(f"TransportConfig.{name} must be a ROS 2 topic name like '/oipp/x', got {topic!r}")


class CatcherEndpoint(Protocol):
    """The catcher's side of the link: samples and base states in, commands and impacts out."""

    def poll(self, timeout: float) -> list[Sample | BaseState | ObjectName]:
        """Everything received so far, in arrival order.

        Parameters
        ----------
        timeout : float
            Longest wait for the first message when none is queued, s (0: do not wait).

        Returns
        -------
        list of Sample, BaseState or ObjectName
            Possibly empty (nothing arrived within ``timeout``).
        """
        ...

    def publish_command(self, stamp: float, velocity: np.ndarray, seq: int) -> None:
        """Send a base velocity command (2,) m/s answering the sample of ``stamp`` s and ``seq``."""
        ...

    def publish_impact(self, stamp: float, point: np.ndarray, time_to_impact: float) -> None:
        """Send the predicted impact point (3,) m, ``time_to_impact`` s after ``stamp`` s."""
        ...

    def close(self) -> None:
        """Release sockets / DDS entities (idempotent)."""
        ...

    def __enter__(self) -> Self: ...

    def __exit__(self, *exc: object) -> None: ...


class SourceEndpoint(Protocol):
    """The motion-capture / robot side (replay): samples and base states out, commands in."""

    def publish_sample(self, stamp: float, position: np.ndarray, seq: int) -> None:
        """Send an object position (3,) m measured at ``stamp`` s with sequence number ``seq``."""
        ...

    def publish_base(self, stamp: float, position: np.ndarray, velocity: np.ndarray) -> None:
        """Send the base position (2,) m and velocity (2,) m/s measured at ``stamp`` s."""
        ...

    def publish_object_name(self, name: str) -> None:
        """Send the name of the object the next throws are of (:func:`check_name`)."""
        ...

    def poll(self, timeout: float) -> list[CommandMsg | ImpactMsg]:
        """Everything received so far, in arrival order; waits up to ``timeout`` s for the first."""
        ...

    def close(self) -> None:
        """Release sockets / DDS entities (idempotent)."""
        ...

    def __enter__(self) -> Self: ...

    def __exit__(self, *exc: object) -> None: ...


class EndpointBase(ABC):
    """Context-manager plumbing shared by the endpoint implementations."""

    @abstractmethod
    def close(self) -> None:
        """Release the sockets / DDS entities."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def as_vector(value: object, size: int, name: str) -> np.ndarray:
    """``value`` as a float64 vector of ``size`` elements (NaN/inf kept).

    Raises
    ------
    ValueError
        When it does not hold exactly ``size`` numbers.
    """
    vec = np.asarray(value, dtype=np.float64).reshape(-1)
    if vec.shape != (size,):
        raise ValueError(f"{name} must have {size} elements, got shape {np.shape(value)}")
    return vec


def frozen_vector(values: tuple[float, ...] | list[float]) -> np.ndarray:
    """A read-only float64 array of the received values (messages are immutable)."""
    vec = np.array(values, dtype=np.float64)
    vec.setflags(write=False)
    return vec


def check_timeout(timeout: float) -> float:
    """``timeout`` as a float >= 0, s (negative or NaN -> 0: do not wait)."""
    timeout = float(timeout)
    return timeout if timeout > 0 and not math.isnan(timeout) else 0.0


def _ros2_module():
    try:
        return importlib.import_module("oipp_ctrl.runtime.ros2")
    except ModuleNotFoundError as err:
        if err.name is not None and err.name.split(".")[0] == "cyclonedds":
            raise TransportError(ROS2_EXTRA_MESSAGE) from None
        raise


def open_catcher(config: TransportConfig) -> CatcherEndpoint:
    """Open the catcher's endpoint of the configured transport.

    Parameters
    ----------
    config : TransportConfig
        Transport kind and addresses / topics.

    Returns
    -------
    CatcherEndpoint
        Also a context manager (``with open_catcher(cfg) as ep: ...``).

    Raises
    ------
    TransportError
        Missing optional extra, port in use, DDS domain cannot be created.
    """
    if config.kind == "udp":
        from oipp_ctrl.runtime.udp import UdpCatcher

        return UdpCatcher(config)
    return _ros2_module().Ros2Catcher(config)


def open_source(config: TransportConfig) -> SourceEndpoint:
    """Open the source's (motion capture / replay) endpoint of the configured transport.

    Parameters
    ----------
    config : TransportConfig
        Transport kind and addresses / topics.

    Returns
    -------
    SourceEndpoint
        Also a context manager.

    Raises
    ------
    TransportError
        Missing optional extra, port in use, DDS domain cannot be created.
    """
    if config.kind == "udp":
        from oipp_ctrl.runtime.udp import UdpSource

        return UdpSource(config)
    return _ros2_module().Ros2Source(config)
