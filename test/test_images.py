"""Image / CompressedImage / mask codecs, with rosbags and rclpy messages."""

from __future__ import annotations

import array

import cv2
import numpy as np
import pytest
from conftest import ROS_UNUSABLE, frame_pattern, mask_pattern

from c3jepa_ros.data.bag import header, msg_class
from c3jepa_ros.data.images import (
    ImageError,
    decode_image,
    decode_mask,
    encode_compressed,
    encode_image,
    encode_mask,
)

T = 1_234_500_000_000


def raw_image(encoding: str, h: int, w: int, step: int, data) -> object:
    return msg_class("sensor_msgs/msg/Image")(header=header(T), height=h, width=w, encoding=encoding,
                                              is_bigendian=0, step=step, data=np.asarray(data, np.uint8))


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8"])
def test_color_roundtrip_rosbags(encoding):
    img = frame_pattern(2, 5, (6, 9))
    msg = encode_image(img, T, "cam", encoding=encoding)
    assert msg.encoding == encoding and msg.step == 27 and msg.header.stamp.sec == 1234
    assert np.array_equal(decode_image(msg), img)
    if encoding == "bgr8":
        assert np.array_equal(msg.data.reshape(6, 9, 3), img[..., ::-1])


def test_mono8_becomes_gray_rgb_and_row_padding_is_skipped():
    h, w, step = 3, 4, 6  # 2 padding bytes per row
    data = np.arange(h * step, dtype=np.uint8)
    img = decode_image(raw_image("mono8", h, w, step, data))
    assert img.shape == (3, 4, 3)
    expected = data.reshape(h, step)[:, :w]
    for c in range(3):
        assert np.array_equal(img[..., c], expected)


def test_bytes_and_array_data_decode_like_numpy():
    img = frame_pattern(1, 1, (4, 5))
    for data in (img.tobytes(), array.array("B", img.tobytes()), list(img.reshape(-1))):
        msg = raw_image("rgb8", 4, 5, 15, [0])
        msg.data = data
        assert np.array_equal(decode_image(msg), img)


def test_png_is_lossless_and_jpeg_is_close():
    img = frame_pattern(3, 9, (16, 24))
    png = encode_compressed(img, T, fmt="png")
    assert png.format == "png" and np.array_equal(decode_image(png), img)
    jpeg = encode_compressed(img, T, fmt="jpeg", quality=95)
    out = decode_image(jpeg)
    assert out.shape == img.shape and np.abs(out.astype(int) - img).mean() < 4
    # image_transport's format strings are understood too
    jpeg.format = "rgb8; jpeg compressed bgr8"
    assert decode_image(jpeg).shape == img.shape


def test_mask_roundtrip_and_png_mask():
    mask = mask_pattern(0, 3, (8, 12))
    msg = encode_mask(mask, T)
    assert msg.encoding == "mono8"
    assert np.array_equal(decode_mask(msg), mask)
    ok, buf = cv2.imencode(".png", mask)
    comp = msg_class("sensor_msgs/msg/CompressedImage")(header=header(T), format="png", data=buf.reshape(-1))
    assert np.array_equal(decode_mask(comp), mask)


def test_unknown_encoding_names_topic_and_time():
    msg = raw_image("yuv422", 2, 2, 4, np.zeros(8))
    with pytest.raises(ImageError, match=r"unknown image encoding 'yuv422'.*topic /cam.*t=1234\.500 s"):
        decode_image(msg, topic="/cam", t_ns=T)


def test_data_length_mismatch():
    msg = raw_image("rgb8", 4, 4, 12, np.zeros(47))
    with pytest.raises(ImageError, match=r"data length 47 != height 4 x step 12 = 48.*topic /cam"):
        decode_image(msg, topic="/cam", t_ns=T)
    with pytest.raises(ImageError, match="step 5 < width 4"):
        decode_image(raw_image("rgb8", 1, 4, 5, np.zeros(5)))


def test_wrong_size_against_expected():
    msg = encode_image(frame_pattern(0, 0, (6, 8)), T)
    with pytest.raises(ImageError, match=r"image size 6x8 \(HxW\) does not match the expected 6x9.*t=1234\.500"):
        decode_image(msg, topic="/cam", t_ns=T, expected_size=(6, 9))
    with pytest.raises(ImageError, match="does not match"):
        decode_mask(encode_mask(np.zeros((6, 8), np.uint8), T), expected_size=(8, 6))


def test_undecodable_and_unsupported_compressed():
    comp = msg_class("sensor_msgs/msg/CompressedImage")
    garbage = comp(header=header(T), format="jpeg", data=np.frombuffer(b"not a jpeg at all", np.uint8))
    with pytest.raises(ImageError, match=r"undecodable jpeg data \(17 bytes\).*topic /c"):
        decode_image(garbage, topic="/c", t_ns=T)
    good = encode_compressed(frame_pattern(0, 0, (8, 8)), T, fmt="png")
    good.data = good.data[: len(good.data) // 2]  # truncated in transit
    with pytest.raises(ImageError, match="undecodable"):
        decode_image(good)
    webp = comp(header=header(T), format="webp", data=np.zeros(4, np.uint8))
    with pytest.raises(ImageError, match="unsupported compressed format 'webp'"):
        decode_image(webp)
    with pytest.raises(ImageError, match="not mono8"):
        decode_mask(encode_image(frame_pattern(0, 0, (2, 2)), T))


def test_encoders_reject_bad_arrays():
    with pytest.raises(ImageError, match=r"uint8 \[H, W, 3\]"):
        encode_image(np.zeros((4, 4), np.uint8), T)
    with pytest.raises(ImageError, match=r"uint8 \[H, W\]"):
        encode_mask(np.zeros((4, 4, 3), np.uint8), T)
    with pytest.raises(ImageError, match="jpeg or png"):
        encode_compressed(np.zeros((4, 4, 3), np.uint8), T, fmt="bmp")


@pytest.mark.skipif(ROS_UNUSABLE is not None, reason=f"rclpy not usable: {ROS_UNUSABLE}")
def test_rclpy_messages_encode_and_decode():
    from c3jepa_ros.nodes.qos import message_class

    img = frame_pattern(1, 4, (10, 14))
    msg = encode_image(img, T, "front", factory=message_class)
    assert type(msg).__module__.startswith("sensor_msgs.msg")
    assert isinstance(msg.data, array.array)  # rclpy stores uint8[] as array('B')
    assert msg.header.stamp.sec == 1234 and msg.header.stamp.nanosec == 500_000_000
    assert np.array_equal(decode_image(msg), img)
    comp = encode_compressed(img, T, fmt="png", factory=message_class)
    assert np.array_equal(decode_image(comp), img)
    mask = mask_pattern(2, 2, (10, 14))
    assert np.array_equal(decode_mask(encode_mask(mask, T, factory=message_class)), mask)
