"""ROS 2 transport: standard ROS 2 topics through the ``cyclonedds`` Python package.

No ROS install is needed: the message types below are ``cyclonedds`` IDL structs with the
DDS type names ROS 2 uses (``<package>::msg::dds_::<Type>_``), and the DDS topic of a ROS 2
topic ``/a/b`` is ``rt/a/b``. A ROS 2 node on the Cyclone DDS RMW (``rmw_cyclonedds_cpp``)
therefore sees them as ordinary topics, e.g.
``ros2 topic echo /oipp/cmd_vel geometry_msgs/msg/TwistStamped``.

Topics (names from :class:`~oipp_ctrl.runtime.transport.TransportConfig`):

* object (source -> catcher): ``geometry_msgs/msg/PointStamped`` (``object_type="point"``) or
  ``geometry_msgs/msg/PoseStamped`` (``"pose"``: its position is used, orientation written as
  identity);
* base (source -> catcher): ``nav_msgs/msg/Odometry``; ``pose.pose.position.x/y`` and
  ``twist.twist.linear.x/y``, both in the world frame ``header.frame_id`` (``child_frame_id``
  ``"base_link"``, covariances zero);
* command (catcher -> source): ``geometry_msgs/msg/TwistStamped`` (``"twist-stamped"``, stamp
  = the answered sample's) or ``geometry_msgs/msg/Twist`` (``"twist"``: no stamp on the wire,
  received stamp NaN); ``linear.x/y`` in m/s;
* impact (catcher -> source): ``geometry_msgs/msg/PointStamped``, stamp = the sample the
  prediction was made from; ``time_to_impact`` is not on the wire (received as NaN);
* object name (source -> catcher): ``std_msgs/msg/String``, the object the next throws are of;
  a name too long or holding control characters is dropped and counted in ``malformed``.

``seq`` is not on the ROS wire: received commands have ``seq = -1`` and received samples a
counter local to the receiving endpoint (0, 1, 2, ...). Stamps are float seconds on this side
and ``builtin_interfaces/Time`` (int32 sec, uint32 nanosec, rounded to the nearest ns) on the
wire. Every reader and writer is reliable with KeepLast(``history_depth``) history and
volatile durability (a reader only gets what is written after it matched). ``poll`` merges the
readers' messages by source timestamp (each reader keeps its own arrival order).

With ``loopback_only`` (the default) the participant's DDS domain is created with
:data:`LOOPBACK_XML`: only the 127.0.0.1 interface, multicast off, unicast discovery to
127.0.0.1 only. Otherwise Cyclone's defaults or ``$CYCLONEDDS_URI`` apply (lab network).
"""

# No ``from __future__ import annotations`` here: cyclonedds resolves the IDL field annotations
# at run time and cannot resolve string annotations such as "str".
import heapq
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from cyclonedds.core import DDSException, InstanceState, Policy, Qos, ReadCondition, SampleState, ViewState, WaitSet
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float64, int32, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from oipp_ctrl.runtime.transport import (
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

LOOPBACK_XML = (
    '<CycloneDDS><Domain id="any"><General><Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces>'
    "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
    '<Peers><Peer address="127.0.0.1"/></Peers></Discovery></Domain></CycloneDDS>'
)
"""Cyclone DDS configuration of ``loopback_only``: 127.0.0.1 only, no multicast (also usable as
``CYCLONEDDS_URI`` of a ROS 2 node on this machine that should talk to a loopback endpoint)."""
BASE_CHILD_FRAME = "base_link"
"""``child_frame_id`` written on the base Odometry."""
ACK_WAIT = 0.3
"""Longest wait on close for the readers to acknowledge what was written, s."""
TAKE_BATCH = 256
"""Samples taken per ``take`` call, messages."""


# --- ROS 2 message types (the DDS names ROS 2 gives them) -----------------------------------


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    """builtin_interfaces/msg/Time."""

    sec: int32 = 0
    """Whole seconds, s."""
    nanosec: uint32 = 0
    """Nanoseconds past ``sec``, 0..999999999 ns."""


@dataclass
class String(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    """std_msgs/msg/String."""

    data: str = ""


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    """std_msgs/msg/Header."""

    stamp: Time = field(default_factory=Time)
    """Time stamp."""
    frame_id: str = ""
    """Coordinate frame of the data."""


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    """geometry_msgs/msg/Point, m."""

    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    """geometry_msgs/msg/Vector3 (m/s for linear, rad/s for angular velocity)."""

    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    """geometry_msgs/msg/Quaternion (identity by default)."""

    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0
    w: float64 = 1.0


@dataclass
class PointStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PointStamped_"):
    """geometry_msgs/msg/PointStamped."""

    header: Header = field(default_factory=Header)
    point: Point = field(default_factory=Point)


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    """geometry_msgs/msg/Pose."""

    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    """geometry_msgs/msg/PoseStamped."""

    header: Header = field(default_factory=Header)
    pose: Pose = field(default_factory=Pose)


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    """geometry_msgs/msg/Twist."""

    linear: Vector3 = field(default_factory=Vector3)
    angular: Vector3 = field(default_factory=Vector3)


@dataclass
class TwistStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TwistStamped_"):
    """geometry_msgs/msg/TwistStamped."""

    header: Header = field(default_factory=Header)
    twist: Twist = field(default_factory=Twist)


def _zero_covariance() -> list[float]:
    return [0.0] * 36


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    """geometry_msgs/msg/PoseWithCovariance (row-major 6x6 covariance)."""

    pose: Pose = field(default_factory=Pose)
    covariance: array[float64, 36] = field(default_factory=_zero_covariance)


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    """geometry_msgs/msg/TwistWithCovariance (row-major 6x6 covariance)."""

    twist: Twist = field(default_factory=Twist)
    covariance: array[float64, 36] = field(default_factory=_zero_covariance)


@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    """nav_msgs/msg/Odometry."""

    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)
    twist: TwistWithCovariance = field(default_factory=TwistWithCovariance)


# --- conversions ----------------------------------------------------------------------------


def dds_topic(ros_topic: str) -> str:
    """The DDS topic name of a ROS 2 topic: ``/oipp/object`` -> ``rt/oipp/object``."""
    return "rt/" + ros_topic.strip("/")


def to_time(stamp: float) -> Time:
    """Float seconds -> ``builtin_interfaces/Time``, rounded to the nearest ns.

    Raises
    ------
    ValueError
        When ``stamp`` is not finite or its seconds do not fit int32.
    """
    stamp = float(stamp)
    if not math.isfinite(stamp):
        raise ValueError(f"a ROS 2 stamp must be finite, got {stamp}")
    sec, nanosec = divmod(round(stamp * 1e9), 1_000_000_000)
    if not -(1 << 31) <= sec < (1 << 31):
        raise ValueError(f"stamp {stamp} s does not fit builtin_interfaces/Time (int32 seconds)")
    return Time(sec=sec, nanosec=nanosec)


def from_time(t: Time) -> float:
    """``builtin_interfaces/Time`` -> float seconds."""
    return (t.sec * 1_000_000_000 + t.nanosec) / 1e9


def wire_stamp(stamp: float) -> float:
    """The float seconds the far side receives for ``stamp`` s (rounded to the nearest ns).

    ``wire_stamp(wire_stamp(s)) == wire_stamp(s)``: a stamp echoed back (a command answering a
    sample) arrives equal to ``wire_stamp`` of the original, so pair by it, not by ``s``.
    """
    return from_time(to_time(stamp))


# --- DDS domains shared by the endpoints of one process --------------------------------------

_domains_lock = threading.Lock()
_domains: dict[int, list] = {}  # domain id -> [Domain or None, loopback_only, users]


def _acquire_domain(domain_id: int, loopback_only: bool) -> None:
    with _domains_lock:
        entry = _domains.get(domain_id)
        if entry is not None:
            if entry[1] != loopback_only:
                raise TransportError(
                    f"DDS domain {domain_id} is already open in this process with loopback_only={entry[1]}; "
                    "use the same loopback_only for every endpoint of a domain"
                )
            entry[2] += 1
            return
        domain = None
        if loopback_only:
            try:
                domain = Domain(domain_id, LOOPBACK_XML)
            except DDSException as err:
                raise TransportError(
                    f"cannot create the loopback DDS domain {domain_id} (is it already open in this process "
                    f"with another configuration?): {err}"
                ) from None
        _domains[domain_id] = [domain, loopback_only, 1]


def _release_domain(domain_id: int) -> None:
    with _domains_lock:
        entry = _domains.get(domain_id)
        if entry is None:
            return
        entry[2] -= 1
        if entry[2] <= 0:
            del _domains[domain_id]
            if entry[0] is not None:
                _delete(entry[0])


def _delete(entity: object) -> None:
    """Delete a cyclonedds entity now (its ``__del__`` is the package's only delete, idempotent)."""
    entity.__del__()


# --- endpoints ------------------------------------------------------------------------------


class _Ros2Endpoint(EndpointBase):
    """One DomainParticipant with reliable KeepLast readers/writers and a WaitSet over the readers."""

    def __init__(self, config: TransportConfig) -> None:
        self.config = config
        """The config it was opened with."""
        self.qos = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(config.history_depth))
        """QoS of every topic, reader and writer."""
        self._entities: list = []  # created order; deleted in reverse
        self._readers: list[tuple[DataReader, Callable]] = []
        self._writers: list[DataWriter] = []
        self._closed = False
        self.malformed = 0
        """Messages dropped because they could not be used (an object name :func:`check_name` refuses)."""
        _acquire_domain(config.domain_id, config.loopback_only)
        try:
            self._participant = DomainParticipant(config.domain_id)
            self._entities.append(self._participant)
            self._waitset = WaitSet(self._participant)
            self._entities.append(self._waitset)
        except DDSException as err:
            self.close()
            raise TransportError(f"cannot create a DDS participant in domain {config.domain_id}: {err}") from None

    def _topic(self, ros_topic: str, data_type: type) -> Topic:
        topic = Topic(self._participant, dds_topic(ros_topic), data_type, qos=self.qos)
        self._entities.append(topic)
        return topic

    def _add_writer(self, ros_topic: str, data_type: type) -> DataWriter:
        try:
            writer = DataWriter(self._participant, self._topic(ros_topic, data_type), qos=self.qos)
        except DDSException as err:
            self.close()
            raise TransportError(f"cannot create a DDS writer on {ros_topic}: {err}") from None
        self._entities.append(writer)
        self._writers.append(writer)
        return writer

    def _add_reader(self, ros_topic: str, data_type: type, convert: Callable) -> None:
        try:
            reader = DataReader(self._participant, self._topic(ros_topic, data_type), qos=self.qos)
            self._entities.append(reader)
            condition = ReadCondition(reader, SampleState.Any | ViewState.Any | InstanceState.Any)
            self._entities.append(condition)
            self._waitset.attach(condition)
        except DDSException as err:
            self.close()
            raise TransportError(f"cannot create a DDS reader on {ros_topic}: {err}") from None
        self._readers.append((reader, convert))

    def _take(self) -> list:
        batches = []
        for reader, convert in self._readers:
            batch = []
            while True:
                taken = reader.take(TAKE_BATCH)
                received = time.perf_counter()
                for msg in taken:
                    info = msg.sample_info
                    if not info.valid_data:
                        continue
                    converted = convert(msg, received)
                    if converted is None:
                        self.malformed += 1
                    else:
                        batch.append((info.source_timestamp, converted))
                if len(taken) < TAKE_BATCH:
                    break
            if batch:
                batches.append(batch)
        if not batches:
            return []
        if len(batches) == 1:
            return [m for _, m in batches[0]]
        return [m for _, m in heapq.merge(*batches, key=lambda item: item[0])]

    def poll(self, timeout: float) -> list:
        """Everything received so far, merged over the readers by source time stamp.

        Parameters
        ----------
        timeout : float
            Longest wait for the first message when none is queued, s.

        Returns
        -------
        list
            The received messages (possibly empty).
        """
        if self._closed:
            return []
        out = self._take()
        deadline = time.perf_counter() + check_timeout(timeout)
        while not out:
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            self._waitset.wait(max(1, int(left * 1e9)))
            out = self._take()
        return out

    def wait_for_peer(self, timeout: float) -> bool:
        """Wait until every writer of this endpoint has matched at least one reader.

        Parameters
        ----------
        timeout : float
            Longest wait, s.

        Returns
        -------
        bool
            True when matched (messages written from now on reach the peer), False on timeout.
        """
        deadline = time.perf_counter() + check_timeout(timeout)
        while True:
            if all(writer.get_matched_subscriptions() for writer in self._writers):
                return True
            if time.perf_counter() >= deadline:
                return False
            time.sleep(0.005)

    def close(self) -> None:
        """Wait briefly for acknowledgements, delete the DDS entities, release the domain (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for writer in self._writers:
            try:
                writer.wait_for_acks(duration(seconds=ACK_WAIT))
            except DDSException:
                pass
        for entity in reversed(self._entities):
            _delete(entity)
        self._entities.clear()
        self._readers.clear()
        self._writers.clear()
        _release_domain(self.config.domain_id)

    def _check_open(self) -> None:
        if self._closed:
            raise TransportError("ROS 2 endpoint is closed")

    def _header(self, stamp: float) -> Header:
        return Header(stamp=to_time(stamp), frame_id=self.config.frame_id)


class Ros2Catcher(_Ros2Endpoint):
    """Catcher side: reads the object, base and object-name topics, writes the command and impact topics."""

    def __init__(self, config: TransportConfig) -> None:
        super().__init__(config)
        self._sample_count = 0
        object_type = PointStamped if config.object_type == "point" else PoseStamped
        self._add_reader(config.object_topic, object_type, self._object_to_sample)
        self._add_reader(config.base_topic, Odometry, _odometry_to_base)
        self._add_reader(config.object_name_topic, String, _string_to_name)
        self._command_stamped = config.command_type == "twist-stamped"
        self._command = self._add_writer(config.command_topic, TwistStamped if self._command_stamped else Twist)
        self._impact = self._add_writer(config.impact_topic, PointStamped)

    def _object_to_sample(self, msg: PointStamped | PoseStamped, received: float) -> Sample:
        p = msg.point if isinstance(msg, PointStamped) else msg.pose.position
        seq = self._sample_count
        self._sample_count += 1
        return Sample(stamp=from_time(msg.header.stamp), position=frozen_vector((p.x, p.y, p.z)), seq=seq,
                      received=received)

    def publish_command(self, stamp: float, velocity: np.ndarray, seq: int) -> None:
        """Write a command (2,) m/s answering the sample of ``stamp`` s (``seq`` is not on the wire)."""
        self._check_open()
        vx, vy = as_vector(velocity, 2, "velocity").tolist()
        twist = Twist(linear=Vector3(vx, vy, 0.0))
        self._command.write(TwistStamped(header=self._header(stamp), twist=twist) if self._command_stamped else twist)

    def publish_impact(self, stamp: float, point: np.ndarray, time_to_impact: float) -> None:
        """Write the predicted impact point (3,) m stamped ``stamp`` s (``time_to_impact`` is not on the wire)."""
        self._check_open()
        x, y, z = as_vector(point, 3, "point").tolist()
        self._impact.write(PointStamped(header=self._header(stamp), point=Point(x, y, z)))


def _odometry_to_base(msg: Odometry, received: float) -> BaseState:
    p, v = msg.pose.pose.position, msg.twist.twist.linear
    return BaseState(stamp=from_time(msg.header.stamp), position=frozen_vector((p.x, p.y)),
                     velocity=frozen_vector((v.x, v.y)), received=received)


def _string_to_name(msg: String, received: float) -> ObjectName | None:
    return received_name(msg.data, received)


def _command_to_msg(msg: TwistStamped | Twist, received: float) -> CommandMsg:
    if isinstance(msg, TwistStamped):
        stamp, lin = from_time(msg.header.stamp), msg.twist.linear
    else:
        stamp, lin = math.nan, msg.linear
    return CommandMsg(stamp=stamp, velocity=frozen_vector((lin.x, lin.y)), seq=-1, received=received)


def _impact_to_msg(msg: PointStamped, received: float) -> ImpactMsg:
    p = msg.point
    return ImpactMsg(stamp=from_time(msg.header.stamp), point=frozen_vector((p.x, p.y, p.z)), time_to_impact=math.nan,
                     received=received)


class Ros2Source(_Ros2Endpoint):
    """Source side: writes the object and base topics, reads the command and impact topics."""

    def __init__(self, config: TransportConfig) -> None:
        super().__init__(config)
        self._object_point = config.object_type == "point"
        self._object = self._add_writer(config.object_topic, PointStamped if self._object_point else PoseStamped)
        self._base = self._add_writer(config.base_topic, Odometry)
        self._name = self._add_writer(config.object_name_topic, String)
        command_type = TwistStamped if config.command_type == "twist-stamped" else Twist
        self._add_reader(config.command_topic, command_type, _command_to_msg)
        self._add_reader(config.impact_topic, PointStamped, _impact_to_msg)

    def publish_sample(self, stamp: float, position: np.ndarray, seq: int) -> None:
        """Write an object position (3,) m measured at ``stamp`` s (``seq`` is not on the wire)."""
        self._check_open()
        x, y, z = as_vector(position, 3, "position").tolist()
        header = self._header(stamp)
        if self._object_point:
            self._object.write(PointStamped(header=header, point=Point(x, y, z)))
        else:
            self._object.write(PoseStamped(header=header, pose=Pose(position=Point(x, y, z))))

    def publish_base(self, stamp: float, position: np.ndarray, velocity: np.ndarray) -> None:
        """Write the base position (2,) m and velocity (2,) m/s measured at ``stamp`` s as Odometry."""
        self._check_open()
        px, py = as_vector(position, 2, "position").tolist()
        vx, vy = as_vector(velocity, 2, "velocity").tolist()
        self._base.write(Odometry(
            header=self._header(stamp),
            child_frame_id=BASE_CHILD_FRAME,
            pose=PoseWithCovariance(pose=Pose(position=Point(px, py, 0.0))),
            twist=TwistWithCovariance(twist=Twist(linear=Vector3(vx, vy, 0.0))),
        ))

    def publish_object_name(self, name: str) -> None:
        """Write the name of the object the next throws are of (:func:`check_name`)."""
        self._check_open()
        self._name.write(String(data=check_name(name)))
