"""load_recording: grid, zero-order-hold controls, privileged topics, drops and errors."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import CAMERAS, T0_NS, frame_pattern, gripper_value, mask_pattern, thruster_value

from c3jepa_ros.data.bag import BagError, BagWriter, header
from c3jepa_ros.data.images import ImageError, encode_image
from c3jepa_ros.data.recording import load_recording
from c3jepa_ros.data.types import typestore

MS = 1_000_000


def test_full_recording_arrays(sample_bag):
    rec = load_recording(sample_bag(duration_s=2.0))
    T = 8
    assert rec.images.shape == (T, 4, 24, 32, 3) and rec.images.dtype == np.uint8
    assert rec.present.shape == (T, 4) and rec.present.all()
    assert rec.stamps.dtype == np.int64 and list(rec.stamps) == [T0_NS + k * 250 * MS for k in range(T)]
    for k in (0, 5):
        for v in range(4):
            assert np.array_equal(rec.images[k, v], frame_pattern(v, k, (24, 32)))
            assert np.array_equal(rec.masks[k, v], mask_pattern(v, k, (24, 32)))
    assert rec.controls.shape == (T, 18) and rec.controls.dtype == np.float32
    # zero-order hold on log time: the command at exactly stamp_k counts (log time <= stamp)
    for k in range(T):
        j = k * 5
        expected = np.concatenate([thruster_value(j), gripper_value(j)]).astype(np.float32)
        assert np.allclose(rec.controls[k], expected)
    assert rec.visibility.shape == (T, 4, 2) and np.allclose(rec.visibility[3, 2], [0.2, 0.3])
    assert rec.vehicle_pose.shape == (T, 7) and np.allclose(rec.vehicle_pose[2, :3], [0.10, 0.0, -1.0])
    assert np.allclose(rec.target_pose[0], [5.0, 0, -1.0, 1, 0, 0, 0])
    assert rec.phases == ["approach"] * 4 + ["grasp"] * 4 and rec.behaviour == "pick"
    assert rec.stats["partial_sets"] == 0 and rec.stats["sets_off_grid"] == 0
    assert rec.stats["grid_missing"] == 0 and rec.stats["masks_missing"] == 0
    assert rec.cameras == CAMERAS and rec.image_size == (24, 32)


def test_controls_between_commands_hold_the_last_one(sample_bag):
    # With the state grid shifted 30 ms past the commands, the held command is the one before.
    path = sample_bag(duration_s=1.0, command_hz=10.0)
    rec = load_recording(path, state_dt=0.25)
    # commands every 100 ms: at t=0.25 s the latest is j=2 (t=0.2 s)
    assert np.allclose(rec.controls[1, :12], thruster_value(2))
    assert np.allclose(rec.controls[3, :12], thruster_value(7))


def test_without_privileged(sample_bag):
    rec = load_recording(sample_bag(duration_s=1.0, privileged=False))
    assert rec.masks is None and rec.visibility is None and rec.vehicle_pose is None and rec.phases is None
    rec2 = load_recording(sample_bag(duration_s=1.0), privileged=False)
    assert rec2.masks is None


@pytest.mark.parametrize("fmt", ["png", "jpeg"])
def test_compressed_cameras(sample_bag, fmt):
    rec = load_recording(sample_bag(duration_s=1.0, compressed=fmt))
    ref = frame_pattern(1, 2, (24, 32))
    if fmt == "png":
        assert np.array_equal(rec.images[2, 1], ref)
    else:
        assert np.abs(rec.images[2, 1].astype(int) - ref).mean() < 6
    assert rec.present.all()


def test_dropped_camera_frame_is_partial_not_silent(sample_bag):
    rec = load_recording(sample_bag(duration_s=2.0, drop={"rear": {3}, "front": {6}}))
    assert rec.images.shape[0] == 8
    assert not rec.present[3, 3] and rec.present[3, :3].all()
    assert not rec.present[6, 0] and rec.present[6, 1:].all()
    assert rec.present.sum() == 8 * 4 - 2
    assert not rec.images[3, 3].any()  # absent camera: zeros
    assert rec.stats["partial_sets"] == 2
    assert rec.stats["camera_missing_states"] == {"front": 1, "right": 0, "bottom": 0, "rear": 1}
    assert rec.stats["sync"]["missing"] == [1, 0, 0, 1]
    assert not rec.mask_present[3, 3] and rec.stats["masks_missing"] == 0


def test_whole_missing_state_and_off_grid_sets_are_counted(sample_bag):
    # all cameras lose frame 4: that grid point has no set at all
    rec = load_recording(sample_bag(duration_s=2.0, drop={c: {4} for c in CAMERAS}))
    assert rec.stats["grid_missing"] == 1 and not rec.present[4].any()
    assert rec.stamps[4] == T0_NS + 4 * 250 * MS
    # cameras at 8 Hz on a 4 Hz grid: every second set falls off the grid
    rec8 = load_recording(sample_bag(duration_s=1.0, camera_hz=8.0), state_dt=0.25, slop=0.05)
    assert rec8.images.shape[0] == 4 and rec8.stats["sets"] == 8 and rec8.stats["sets_off_grid"] == 4


def test_missing_topics_are_named(sample_bag):
    path = sample_bag(duration_s=0.5)
    with pytest.raises(BagError, match=r"missing camera topic\(s\) \['/rov/camera/left/image_raw \(or "
                                       r"/rov/camera/left/image_raw/compressed\)'\]"):
        load_recording(path, cameras=("front", "left"))


def test_missing_command_topic_is_named(tmp_path):
    path = tmp_path / "nocmd"
    with BagWriter(path) as bag:
        bag.add_topic("/rov/camera/front/image_raw", "sensor_msgs/msg/Image", "sensor")
        bag.write("/rov/camera/front/image_raw", encode_image(frame_pattern(0, 0, (4, 4)), T0_NS), T0_NS)
    with pytest.raises(BagError, match=r"missing topic\(s\) \['/rov/gripper/command', '/rov/thrusters/command'\]"):
        load_recording(path, cameras=("front",))
    rec = load_recording(path, cameras=("front",), require_controls=False)
    assert rec.controls.shape == (1, 18) and not rec.controls.any()  # before any command: zeros


def test_wrong_size_names_topic_and_time(sample_bag):
    with pytest.raises(ImageError, match=r"does not match the expected 20x32.*topic /rov/camera/front/image_raw.*"
                                         r"t=1000\.000 s"):
        load_recording(sample_bag(duration_s=0.5), expected_size=(20, 32))


def test_bad_encoding_and_bad_command_width(tmp_path):
    types = typestore().types
    img_cls = types["sensor_msgs/msg/Image"]
    f64 = types["std_msgs/msg/Float64MultiArray"]
    layout = types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    t = T0_NS + 250 * MS
    path = tmp_path / "bad_enc"
    with BagWriter(path) as bag:
        for topic in ("/rov/thrusters/command", "/rov/gripper/command"):
            bag.add_topic(topic, "std_msgs/msg/Float64MultiArray")
        bag.add_topic("/rov/camera/front/image_raw", "sensor_msgs/msg/Image", "sensor")
        msg = img_cls(header=header(t), height=2, width=2, encoding="yuv422", is_bigendian=0, step=4,
                      data=np.zeros(8, np.uint8))
        bag.write("/rov/camera/front/image_raw", msg, t)
    with pytest.raises(ImageError, match=r"unknown image encoding 'yuv422'.*/rov/camera/front/image_raw.*t=1000\.250"):
        load_recording(path, cameras=("front",))
    path = tmp_path / "bad_cmd"
    with BagWriter(path) as bag:
        bag.add_topic("/rov/thrusters/command", "std_msgs/msg/Float64MultiArray")
        bag.add_topic("/rov/gripper/command", "std_msgs/msg/Float64MultiArray")
        bag.add_topic("/rov/camera/front/image_raw", "sensor_msgs/msg/Image", "sensor")
        bag.write("/rov/camera/front/image_raw", encode_image(frame_pattern(0, 0, (4, 4)), t), t)
        bag.write("/rov/thrusters/command", f64(layout=layout, data=np.zeros(11)), t + 1)
    with pytest.raises(BagError, match=r"command has 11 channels, expected 12.*topic /rov/thrusters/command"):
        load_recording(path, cameras=("front",))
    with pytest.raises(ValueError, match="at least one camera"):
        load_recording(path, cameras=())
