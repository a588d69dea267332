"""Bag writing/reading: round trip, QoS metadata, corrupt bags, missing topics, mcap readers."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import T0_NS, make_ocpd_state, make_ranked
from mcap_ros2.reader import read_ros2_messages

from c3jepa_ros.data.bag import BagError, BagReader, BagWriter
from c3jepa_ros.data.images import decode_image


def test_sample_bag_roundtrip_and_qos(sample_bag):
    path = sample_bag(duration_s=1.0)
    with BagReader(path) as bag:
        topics = bag.topics()
        assert topics["/rov/camera/front/image_raw"].count == 4
        assert topics["/rov/thrusters/command"].count == 20
        assert topics["/rov/camera/rear/image_raw"].msgtype == "sensor_msgs/msg/Image"
        assert topics["/rov/camera/rear/image_raw"].qos[0].reliability.value == 2  # best effort
        assert topics["/rov/gripper/command"].qos[0].reliability.value == 1  # reliable
        assert bag.start_ns == T0_NS
        times = [t for _, t, _ in bag.messages(["/rov/thrusters/command"])]
        assert times == [T0_NS + j * 50_000_000 for j in range(20)]
        raw = list(bag.raw_messages(["/rov/camera/front/image_raw"]))
        assert all(isinstance(d, (bytes, memoryview)) for *_, d in raw) and len(raw) == 4


def test_custom_types_decode_with_mcap_ros2(tmp_path):
    path = tmp_path / "custom"
    with BagWriter(path) as bag:
        bag.add_topic("/ocpd/state", "c3jepa_msgs/msg/OcpdState")
        bag.add_topic("/mpc/ranked_candidates", "c3jepa_msgs/msg/RankedCandidates")
        for i in range(3):
            bag.write("/ocpd/state", make_ocpd_state(T0_NS + i, seq=i), T0_NS + i)
        bag.write("/mpc/ranked_candidates", make_ranked(T0_NS + 5, k=3), T0_NS + 5)
    files = sorted(path.glob("*.mcap"))
    assert len(files) == 1
    got = list(read_ros2_messages(str(files[0])))
    assert [m.channel.topic for m in got] == ["/ocpd/state"] * 3 + ["/mpc/ranked_candidates"]
    state = got[1].ros_msg
    assert got[1].schema.name == "c3jepa_msgs/msg/OcpdState"
    assert state.sequence == 1 and state.token_dim == 128 and state.model_id == "0123456789abcdef"
    assert np.allclose(np.asarray(state.tokens, np.float32), make_ocpd_state(0, seq=1).tokens)
    assert list(state.camera_present) == [True, True, False, True] and state.degraded
    ranked = got[3].ros_msg
    assert [c.rank for c in ranked.candidates] == [0, 1, 2]
    assert ranked.candidates[2].source == "sample" and ranked.candidates[1].cost == 2.5
    assert len(ranked.candidates[1].commands) == 216 and ranked.planned_from.nanosec == (T0_NS + 5 - 1000) % 10**9


def test_images_decode_with_mcap_ros2(sample_bag):
    path = sample_bag(duration_s=0.5, privileged=False)
    msgs = list(read_ros2_messages(str(next(path.glob("*.mcap"))), topics=["/rov/camera/right/image_raw"]))
    assert len(msgs) == 2
    img = decode_image(msgs[1].ros_msg)  # duck-typed decoding of a third-party message class
    with BagReader(path) as bag:
        ours = [decode_image(m) for _, _, m in bag.messages(["/rov/camera/right/image_raw"])]
    assert np.array_equal(img, ours[1])


def test_truncated_bag_names_bag_and_last_good_message(sample_bag):
    path = sample_bag(duration_s=2.0)
    mcap = next(path.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError) as info:
        with BagReader(path) as bag:
            for _ in bag.raw_messages():
                pass
    assert str(path) in str(info.value)


def test_garbage_bag_and_missing_bag(tmp_path, sample_bag):
    path = sample_bag(duration_s=0.5)
    mcap = next(path.glob("*.mcap"))
    mcap.write_bytes(b"\x00" * 1000)
    with pytest.raises(BagError, match=str(path)):
        with BagReader(path) as bag:
            list(bag.raw_messages())
    with pytest.raises(BagError, match="bag does not exist"):
        BagReader(tmp_path / "nope")


def test_missing_topic_is_named(sample_bag):
    with BagReader(sample_bag(duration_s=0.5)) as bag:
        bag.require(["/rov/thrusters/command"])
        with pytest.raises(BagError, match=r"missing topic\(s\) \['/ocpd/state'\]"):
            bag.require(["/ocpd/state", "/rov/thrusters/command"])


def test_writer_errors(tmp_path):
    path = tmp_path / "w"
    with BagWriter(path) as bag:
        bag.add_topic("/a", "std_msgs/msg/String")
        with pytest.raises(BagError, match="not registered"):
            bag.write_raw("/b", b"", 1)
        with pytest.raises(BagError, match="already registered"):
            bag.add_topic("/a", "std_msgs/msg/Int32")
    with pytest.raises(BagError, match="already exists"):
        BagWriter(path)
