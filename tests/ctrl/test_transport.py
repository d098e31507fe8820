"""Catcher <-> source transports: UDP datagrams and ROS 2 topics over Cyclone DDS, loopback only."""

from __future__ import annotations

import itertools
import math
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from oipp_ctrl.runtime import udp
from oipp_ctrl.runtime.transport import (
    BaseState,
    CommandMsg,
    ImpactMsg,
    ObjectName,
    Sample,
    TransportConfig,
    TransportError,
    check_name,
    open_catcher,
    open_source,
)

REPO = Path(__file__).resolve().parents[2]


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _udp_config() -> TransportConfig:
    catcher = _free_udp_port()
    source = _free_udp_port()
    while source == catcher:
        source = _free_udp_port()
    return TransportConfig(kind="udp", host="127.0.0.1", catcher_port=catcher, source_port=source)


def _collect(endpoint, count: int, timeout: float = 3.0) -> list:
    """Poll until ``count`` messages arrived or ``timeout`` s passed."""
    out: list = []
    deadline = time.perf_counter() + timeout
    while len(out) < count and time.perf_counter() < deadline:
        out += endpoint.poll(0.05)
    return out


# --- configuration ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [("kind", "tcp"), ("object_type", "odom"), ("command_type", "ackermann"), ("catcher_port", 0),
     ("source_port", 70000), ("domain_id", 300), ("history_depth", 0), ("base_topic", "")],
)
def test_bad_config_value_names_the_field(field, value):
    with pytest.raises(TransportError, match=f"TransportConfig.{field}"):
        TransportConfig(**{field: value})


def test_missing_cyclonedds_gives_the_install_hint(monkeypatch):
    for name in [m for m in sys.modules if m == "cyclonedds" or m.startswith("cyclonedds.")] + ["cyclonedds"]:
        monkeypatch.setitem(sys.modules, name, None)  # makes `import cyclonedds[.sub]` fail
    monkeypatch.delitem(sys.modules, "oipp_ctrl.runtime.ros2", raising=False)
    with pytest.raises(TransportError, match=r"pip install 'oipp\[ros2\]'"):
        open_catcher(TransportConfig(kind="ros2"))


# --- UDP --------------------------------------------------------------------------------------


def test_udp_round_trip_of_each_message_type_is_exact():
    cfg = _udp_config()
    with open_catcher(cfg) as catcher, open_source(cfg) as source:
        t_send = time.perf_counter()
        source.publish_sample(1234.000000123, np.array([0.1, -1.0 / 3.0, 1e-300]), 41)
        source.publish_base(1234.5, np.array([2.0**-30, -7.25]), np.array([math.pi, -math.e]))
        got = _collect(catcher, 2)
        assert [type(m) for m in got] == [Sample, BaseState]
        sample, base = got
        assert sample.stamp == 1234.000000123 and sample.seq == 41
        assert sample.position.tolist() == [0.1, -1.0 / 3.0, 1e-300]
        assert base.stamp == 1234.5
        assert base.position.tolist() == [2.0**-30, -7.25]
        assert base.velocity.tolist() == [math.pi, -math.e]
        assert t_send < sample.received <= base.received <= time.perf_counter()

        catcher.publish_command(1234.000000123, np.array([2.5, -1e-9]), 41)
        catcher.publish_impact(1234.000000123, np.array([0.3, 0.7, 0.45]), 0.123456789)
        got = _collect(source, 2)
        assert [type(m) for m in got] == [CommandMsg, ImpactMsg]
        command, impact = got
        assert command.stamp == 1234.000000123 and command.seq == 41
        assert command.velocity.tolist() == [2.5, -1e-9]
        assert impact.stamp == 1234.000000123
        assert impact.point.tolist() == [0.3, 0.7, 0.45] and impact.time_to_impact == 0.123456789
        assert catcher.malformed == 0 and source.malformed == 0


def test_udp_keeps_the_order_of_200_back_to_back_samples():
    cfg = _udp_config()
    with open_catcher(cfg) as catcher, open_source(cfg) as source:
        for k in range(200):
            source.publish_sample(0.001 * k, np.array([k, 0.0, 0.0]), k)
            if k % 50 == 0:
                source.publish_base(0.001 * k, np.zeros(2), np.zeros(2))
        got = _collect(catcher, 204)
        samples = [m for m in got if isinstance(m, Sample)]
        assert [m.seq for m in samples] == list(range(200))
        assert [m.position[0] for m in samples] == list(range(200))
        # the base states arrive between the samples they were sent between
        kinds = ["b" if isinstance(m, BaseState) else "s" for m in got]
        assert [i for i, k in enumerate(kinds) if k == "b"] == [1, 52, 103, 154]


def test_udp_passes_nan_and_inf_positions_through():
    cfg = _udp_config()
    with open_catcher(cfg) as catcher, open_source(cfg) as source:
        source.publish_sample(1.0, np.array([np.nan, np.inf, -np.inf]), 0)
        (sample,) = _collect(catcher, 1)
        assert np.isnan(sample.position[0]) and sample.position[1] == np.inf and sample.position[2] == -np.inf


def test_an_object_name_must_be_short_printable_text():
    assert check_name("") == "" and check_name("soft frisbee") == "soft frisbee"
    assert check_name("é" * 127) == "é" * 127  # 254 bytes
    with pytest.raises(ValueError, match="at most 255 bytes"):
        check_name("é" * 128)
    with pytest.raises(ValueError, match="control characters"):
        check_name("disc\n")
    with pytest.raises(ValueError, match="must be a str"):
        check_name(b"disc")


def test_udp_object_names_arrive_in_order_between_the_samples():
    cfg = _udp_config()
    with open_catcher(cfg) as catcher, open_source(cfg) as source:
        source.publish_object_name("boomerang")
        source.publish_sample(1.0, np.zeros(3), 0)
        source.publish_object_name("")
        source.publish_object_name("sand can ü")
        got = _collect(catcher, 4)
        assert [type(m) for m in got] == [ObjectName, Sample, ObjectName, ObjectName]
        assert [m.name for m in got if isinstance(m, ObjectName)] == ["boomerang", "", "sand can ü"]
        assert catcher.malformed == 0
        with pytest.raises(ValueError, match="control characters"):
            source.publish_object_name("a\tb")


def test_udp_drops_malformed_object_names():
    cfg = _udp_config()
    head = udp.NAME.pack(b"OIPP", 1, udp.TYPE_NAME, 0, -1, 0.0)
    bad = [head + b"\xff\xfe", head + b"x" * 256, head + b"a\x00b", head[:-1]]
    with open_catcher(cfg) as catcher, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        for data in bad:
            raw.sendto(data, ("127.0.0.1", cfg.catcher_port))
        raw.sendto(head + b"kite", ("127.0.0.1", cfg.catcher_port))
        got = _collect(catcher, 1)
        time.sleep(0.02)
        got += catcher.poll(0.0)
        assert [m.name for m in got] == ["kite"] and catcher.malformed == len(bad)
    with open_source(cfg) as source, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.sendto(head + b"kite", ("127.0.0.1", cfg.source_port))  # names go to the catcher only
        time.sleep(0.02)
        assert source.poll(0.0) == [] and source.malformed == 1


def test_udp_drops_and_counts_malformed_datagrams():
    cfg = _udp_config()
    good = udp.SAMPLE.pack(b"OIPP", 1, udp.TYPE_SAMPLE, 0, 7, 2.0, 1.0, 2.0, 3.0)
    bad = [
        b"XXXX" + good[4:],  # magic
        good[:4] + bytes([2]) + good[5:],  # version
        good[:5] + bytes([9]) + good[6:],  # unknown type
        good[:-8],  # too short for a sample
        good + b"\0",  # too long
        b"OIP",  # shorter than the header
        udp.COMMAND.pack(b"OIPP", 1, udp.TYPE_COMMAND, 0, 7, 2.0, 1.0, 2.0),  # a command sent to the catcher
    ]
    with open_catcher(cfg) as catcher, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        for data in bad:
            raw.sendto(data, ("127.0.0.1", cfg.catcher_port))
        raw.sendto(good, ("127.0.0.1", cfg.catcher_port))
        got = _collect(catcher, 1)
        time.sleep(0.02)
        got += catcher.poll(0.0)
        assert len(got) == 1 and got[0].seq == 7 and got[0].position.tolist() == [1.0, 2.0, 3.0]
        assert catcher.malformed == len(bad)


def test_udp_poll_timeout_returns_an_empty_list():
    cfg = _udp_config()
    with open_catcher(cfg) as catcher:
        t0 = time.perf_counter()
        assert catcher.poll(0.05) == []
        waited = time.perf_counter() - t0
        assert 0.04 <= waited < 1.0
        t0 = time.perf_counter()
        assert catcher.poll(0.0) == []
        assert time.perf_counter() - t0 < 0.04  # no wait: under the 0.05 s timeout above, with slack for load


def test_udp_poll_wakes_up_when_a_datagram_arrives():
    cfg = _udp_config()
    with open_catcher(cfg) as catcher, open_source(cfg) as source:
        timer = threading.Timer(0.05, source.publish_sample, (1.0, np.zeros(3), 3))
        t0 = time.perf_counter()
        timer.start()
        got = catcher.poll(2.0)
        waited = time.perf_counter() - t0
        timer.join()
        assert [m.seq for m in got] == [3] and 0.04 <= waited < 0.5


def test_udp_port_in_use_is_a_transport_error():
    cfg = _udp_config()
    with open_catcher(cfg), pytest.raises(TransportError, match=f"{cfg.catcher_port}.*already in use"):
        open_catcher(cfg)


def test_udp_layout_sizes_match_the_documented_table():
    assert udp.HEADER.size == 12
    assert (udp.SAMPLE.size, udp.BASE.size, udp.COMMAND.size, udp.IMPACT.size) == (44, 52, 36, 52)
    data = udp.encode(udp.TYPE_COMMAND, -1, 0.5, np.array([1.0, -2.0]))
    assert data == b"OIPP" + struct.pack("<BBHi", 1, 3, 0, -1) + struct.pack("<3d", 0.5, 1.0, -2.0)


# --- ROS 2 over Cyclone DDS (loopback only) ---------------------------------------------------

_domain_counter = itertools.count()


@pytest.fixture
def ros2_config() -> TransportConfig:
    """A loopback ROS 2 config on a fresh domain id and fresh topic names (no cross-talk)."""
    pytest.importorskip("cyclonedds", reason="the ROS 2 transport needs the optional extra oipp[ros2]")
    n = next(_domain_counter)
    prefix = f"/oipp_test_{os.getpid()}_{n}"
    return TransportConfig(
        kind="ros2", domain_id=1 + (os.getpid() * 7 + n) % 200, loopback_only=True,
        object_topic=f"{prefix}/object", base_topic=f"{prefix}/base",
        command_topic=f"{prefix}/cmd_vel", impact_topic=f"{prefix}/impact",
    )


def _connected(catcher, source) -> None:
    assert source.wait_for_peer(5.0) and catcher.wait_for_peer(5.0)


def test_ros2_round_trip_of_each_message_type(ros2_config):
    with open_catcher(ros2_config) as catcher, open_source(ros2_config) as source:
        _connected(catcher, source)
        source.publish_sample(12.5, np.array([0.1, -1.0 / 3.0, np.nan]), 99)
        source.publish_base(12.25, np.array([1.5, -2.0]), np.array([0.25, -0.125]))
        got = _collect(catcher, 2)
        assert sorted(type(m).__name__ for m in got) == ["BaseState", "Sample"]
        sample = next(m for m in got if isinstance(m, Sample))
        base = next(m for m in got if isinstance(m, BaseState))
        assert sample.stamp == 12.5 and sample.seq == 0  # seq is not on the ROS wire: a local counter
        assert sample.position[:2].tolist() == [0.1, -1.0 / 3.0] and np.isnan(sample.position[2])
        assert sample.received > 0
        assert base.stamp == 12.25
        assert base.position.tolist() == [1.5, -2.0] and base.velocity.tolist() == [0.25, -0.125]

        catcher.publish_command(12.5, np.array([2.5, -0.5]), 7)
        catcher.publish_impact(12.5, np.array([0.3, 0.7, 0.45]), 0.25)
        got = _collect(source, 2)
        command = next(m for m in got if isinstance(m, CommandMsg))
        impact = next(m for m in got if isinstance(m, ImpactMsg))
        assert command.stamp == 12.5 and command.seq == -1 and command.velocity.tolist() == [2.5, -0.5]
        assert impact.stamp == 12.5 and impact.point.tolist() == [0.3, 0.7, 0.45]
        assert math.isnan(impact.time_to_impact)  # PointStamped cannot carry it


def test_ros2_object_names_on_a_string_topic(ros2_config):
    from cyclonedds.pub import DataWriter
    from cyclonedds.topic import Topic

    from oipp_ctrl.runtime.ros2 import String

    with open_catcher(ros2_config) as catcher, open_source(ros2_config) as source:
        _connected(catcher, source)
        source.publish_object_name("boomerang")
        (got,) = _collect(catcher, 1)
        assert isinstance(got, ObjectName) and got.name == "boomerang" and got.received > 0
        # a foreign writer's name with a control character is dropped and counted
        topic = Topic(source._participant, "rt" + ros2_config.object_name_topic, String, qos=source.qos)
        writer = DataWriter(source._participant, topic, qos=source.qos)
        deadline = time.perf_counter() + 3.0
        while not writer.get_matched_subscriptions() and time.perf_counter() < deadline:
            time.sleep(0.005)
        writer.write(String(data="bad\nname"))
        source.publish_object_name("kite")
        got = _collect(catcher, 1)
        while catcher.malformed == 0 and time.perf_counter() < deadline:  # the two writers' order may differ
            got += catcher.poll(0.05)
        assert [m.name for m in got] == ["kite"] and catcher.malformed == 1
        for entity in (writer, topic):
            entity.__del__()


def test_ros2_echoed_stamp_pairs_with_wire_stamp(ros2_config):
    from oipp_ctrl.runtime.ros2 import wire_stamp

    stamp = 1712345678.0 + 1.0 / 120.0  # not a whole number of ns
    with open_catcher(ros2_config) as catcher, open_source(ros2_config) as source:
        _connected(catcher, source)
        source.publish_sample(stamp, np.zeros(3), 0)
        (sample,) = _collect(catcher, 1)
        assert sample.stamp == wire_stamp(stamp) and abs(sample.stamp - stamp) < 1e-6
        catcher.publish_command(sample.stamp, np.zeros(2), sample.seq)
        (command,) = _collect(source, 1)
        assert command.stamp == wire_stamp(stamp)
        catcher.close()
        with pytest.raises(TransportError, match="closed"):
            catcher.publish_command(sample.stamp, np.zeros(2), sample.seq)


def test_ros2_messages_have_ros_type_names_and_cdr_layout():
    pytest.importorskip("cyclonedds", reason="the ROS 2 transport needs the optional extra oipp[ros2]")
    from oipp_ctrl.runtime import ros2

    assert ros2.dds_topic("/oipp/cmd_vel") == "rt/oipp/cmd_vel"
    assert ros2.PointStamped.__idl_typename__ == "geometry_msgs::msg::dds_::PointStamped_"
    assert ros2.Odometry.__idl_typename__ == "nav_msgs::msg::dds_::Odometry_"
    assert ros2.Time.__idl_typename__ == "builtin_interfaces::msg::dds_::Time_"
    header = ros2.Header(stamp=ros2.Time(5, 7), frame_id="world")
    msg = ros2.PointStamped(header=header, point=ros2.Point(1.0, 2.0, 3.0))
    # CDR little endian as ROS 2 writes it: sec, nanosec, frame_id (length incl. NUL), pad to 8, x y z
    cdr_le = b"\x00\x01\x00\x00"
    expected = cdr_le + struct.pack("<iII", 5, 7, 6) + b"world\x00" + bytes(6) + struct.pack("<3d", 1, 2, 3)
    assert msg.serialize() == expected
    # Odometry, empty frame names: header 8 + 5, pad 3, child_frame_id 5, pad 3, 7 + 36 + 6 + 36 doubles
    assert len(ros2.Odometry().serialize()) == 4 + 13 + 3 + 5 + 3 + 85 * 8


def test_ros2_a_plain_dds_reader_on_the_rt_topic_sees_the_samples(ros2_config):
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    from oipp_ctrl.runtime.ros2 import PointStamped

    with open_source(ros2_config) as source:  # creates the loopback domain the plain participant joins
        participant = DomainParticipant(ros2_config.domain_id)
        topic = Topic(participant, "rt" + ros2_config.object_topic, PointStamped, qos=source.qos)
        reader = DataReader(participant, topic, qos=source.qos)
        deadline = time.perf_counter() + 3.0
        while not source._object.get_matched_subscriptions() and time.perf_counter() < deadline:
            time.sleep(0.005)
        source.publish_sample(2.5, np.array([1.0, 2.0, 3.0]), 0)
        got = []
        while not got and time.perf_counter() < deadline:
            got = reader.take(10)
            time.sleep(0.005)
        assert len(got) == 1 and (got[0].point.x, got[0].point.y, got[0].point.z) == (1.0, 2.0, 3.0)
        header = got[0].header
        assert header.frame_id == "world" and (header.stamp.sec, header.stamp.nanosec) == (2, 500_000_000)
        for entity in (reader, topic, participant):
            entity.__del__()


def test_ros2_poll_wakes_up_when_a_sample_arrives(ros2_config):
    with open_catcher(ros2_config) as catcher, open_source(ros2_config) as source:
        _connected(catcher, source)
        timer = threading.Timer(0.05, source.publish_sample, (1.0, np.zeros(3), 0))
        t0 = time.perf_counter()
        timer.start()
        got = catcher.poll(2.0)
        waited = time.perf_counter() - t0
        timer.join()
        assert len(got) == 1 and 0.04 <= waited < 0.5
        t0 = time.perf_counter()
        assert catcher.poll(0.05) == []
        assert 0.04 <= time.perf_counter() - t0 < 1.0


def test_ros2_pose_stamped_object_variant(ros2_config):
    from dataclasses import replace

    cfg = replace(ros2_config, object_type="pose")
    with open_catcher(cfg) as catcher, open_source(cfg) as source:
        _connected(catcher, source)
        source.publish_sample(3.0, np.array([1.0, 2.0, 3.0]), 0)
        (sample,) = _collect(catcher, 1)
        assert sample.position.tolist() == [1.0, 2.0, 3.0] and sample.stamp == 3.0
    # a PointStamped source does not match a PoseStamped catcher (different DDS types)
    with open_catcher(cfg) as catcher, open_source(ros2_config) as source:
        assert not source.wait_for_peer(0.3)


def test_ros2_plain_twist_command_variant(ros2_config):
    from dataclasses import replace

    cfg = replace(ros2_config, command_type="twist")
    with open_catcher(cfg) as catcher, open_source(cfg) as source:
        _connected(catcher, source)
        catcher.publish_command(5.0, np.array([-1.0, 0.5]), 12)
        (command,) = _collect(source, 1)
        assert command.velocity.tolist() == [-1.0, 0.5]
        assert command.seq == -1 and math.isnan(command.stamp)  # Twist has no header


def test_ros2_delivers_100_of_100_samples_sent_every_ms(ros2_config):
    with open_catcher(ros2_config) as catcher, open_source(ros2_config) as source:
        _connected(catcher, source)
        for k in range(100):
            source.publish_sample(0.001 * k, np.array([k, 0.0, 0.0]), k)
            time.sleep(0.001)
        got = _collect(catcher, 100)
        assert [m.position[0] for m in got] == list(range(100))
        assert [m.seq for m in got] == list(range(100))


def test_ros2_stamps_round_trip_to_the_nanosecond(ros2_config):
    from oipp_ctrl.runtime.ros2 import from_time, to_time

    t = to_time(-0.25)
    assert (t.sec, t.nanosec) == (-1, 750_000_000)
    t = to_time(1.9999999996)
    assert (t.sec, t.nanosec) == (2, 0)
    nanoseconds = [1, 999_999_999, 1_000_000_001, 42_123_456_789, 86_400_000_000_007]
    with open_catcher(ros2_config) as catcher, open_source(ros2_config) as source:
        _connected(catcher, source)
        for k, ns in enumerate(nanoseconds):
            assert round(from_time(to_time(ns / 1e9)) * 1e9) == ns
            source.publish_sample(ns / 1e9, np.zeros(3), k)
        got = _collect(catcher, len(nanoseconds))
        assert [round(m.stamp * 1e9) for m in got] == nanoseconds


_CHILD_SOURCE = """
import sys
import numpy as np
from oipp_ctrl.runtime.transport import TransportConfig, open_source
domain, prefix = int(sys.argv[1]), sys.argv[2]
cfg = TransportConfig(kind="ros2", domain_id=domain, loopback_only=True, object_topic=prefix + "/object",
                      base_topic=prefix + "/base", command_topic=prefix + "/cmd_vel", impact_topic=prefix + "/impact")
with open_source(cfg) as source:
    if not source.wait_for_peer(10.0):
        sys.exit("the catcher was not discovered")
    for k in range(20):
        source.publish_sample(0.01 * k, np.array([k, -k, 0.5 * k]), k)
"""


def test_ros2_two_processes_talk_over_the_loopback_config(ros2_config):
    prefix = ros2_config.object_topic.rsplit("/", 1)[0]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    env.pop("CYCLONEDDS_URI", None)
    with open_catcher(ros2_config) as catcher:
        child = subprocess.Popen([sys.executable, "-c", _CHILD_SOURCE, str(ros2_config.domain_id), prefix],
                                 cwd=REPO, env=env, stderr=subprocess.PIPE, text=True)
        try:
            got = _collect(catcher, 20, timeout=15.0)
            _, err = child.communicate(timeout=15.0)
        finally:
            child.kill()
        assert child.returncode == 0, err
    assert [m.position.tolist() for m in got] == [[k, -k, 0.5 * k] for k in range(20)]
    assert [m.stamp for m in got] == [0.01 * k for k in range(20)]
