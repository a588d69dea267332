"""sensor_msgs Image / CompressedImage <-> numpy, for rosbags and rclpy messages alike.

Decoding is duck-typed: any object with the fields of the message works, whether ``data``
is a numpy array (rosbags), an ``array('B')`` (rclpy) or ``bytes``. Encoders build a
message from a class ``factory(msgtype) -> class``; the default is the rosbags typestore,
``c3jepa_ros.nodes.qos.message_class`` gives rclpy classes.

Images come out as RGB ``uint8 [H, W, 3]``; label masks as ``uint8 [H, W]``.
Every failure raises :class:`ImageError` naming the topic and time when they are given.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from c3jepa_ros.data.bag import msg_class

Factory = Callable[[str], type]

# encoding -> (channels, conversion to RGB or None for identity)
_ENCODINGS: dict[str, tuple[int, int | None]] = {
    "rgb8": (3, None),
    "bgr8": (3, cv2.COLOR_BGR2RGB),
    "mono8": (1, cv2.COLOR_GRAY2RGB),
    "8UC1": (1, cv2.COLOR_GRAY2RGB),
    "rgba8": (4, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, cv2.COLOR_BGRA2RGB),
}
_MASK_ENCODINGS = ("mono8", "8UC1")


class ImageError(ValueError):
    """An image message could not be decoded or encoded; names topic and time."""

    def __init__(self, message: str, *, topic: str | None = None, t_ns: int | None = None) -> None:
        where = []
        if topic is not None:
            where.append(f"topic {topic}")
        if t_ns is not None:
            where.append(f"t={t_ns / 1e9:.3f} s")
        super().__init__(f"{message} ({', '.join(where)})" if where else message)
        self.topic, self.t_ns = topic, t_ns


def is_compressed(msg: Any) -> bool:
    """True for a CompressedImage-like message (has ``format``, no ``encoding``)."""
    return hasattr(msg, "format") and not hasattr(msg, "encoding")


def _as_u8(data: Any) -> np.ndarray:
    """Flat uint8 view of numpy / array('B') / bytes / list data without copying if possible."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8) if data.dtype.itemsize == 1 else data.astype(np.uint8).reshape(-1)
    try:
        return np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)
    except TypeError:
        return np.asarray(data, dtype=np.uint8).reshape(-1)


def _check_size(img: np.ndarray, expected_size: tuple[int, int] | None, topic, t_ns) -> None:
    if expected_size is not None and tuple(img.shape[:2]) != tuple(expected_size):
        raise ImageError(f"image size {img.shape[0]}x{img.shape[1]} (HxW) does not match the expected "
                         f"{expected_size[0]}x{expected_size[1]}", topic=topic, t_ns=t_ns)


def _raw_pixels(msg: Any, channels: int, topic, t_ns) -> np.ndarray:
    """[H, W, C] view of an Image's data, honouring row padding in ``step``."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = _as_u8(msg.data)
    if step < w * channels:
        raise ImageError(f"step {step} < width {w} x {channels} channels ({msg.encoding})", topic=topic, t_ns=t_ns)
    if data.size != h * step:
        raise ImageError(f"data length {data.size} != height {h} x step {step} = {h * step} "
                         f"({msg.encoding}, truncated or mislabelled image)", topic=topic, t_ns=t_ns)
    rows = data.reshape(h, step)[:, : w * channels]  # [H, W*C]
    return rows.reshape(h, w, channels)  # [H, W, C]


def decode_image(msg: Any, *, topic: str | None = None, t_ns: int | None = None,
                 expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """RGB ``uint8 [H, W, 3]`` from an Image (rgb8/bgr8/mono8/rgba8/bgra8) or CompressedImage."""
    if is_compressed(msg):
        return decode_compressed(msg, topic=topic, t_ns=t_ns, expected_size=expected_size)
    encoding = str(msg.encoding)
    if encoding not in _ENCODINGS:
        raise ImageError(f"unknown image encoding {encoding!r}; supported: {sorted(_ENCODINGS)}",
                         topic=topic, t_ns=t_ns)
    channels, conversion = _ENCODINGS[encoding]
    pixels = _raw_pixels(msg, channels, topic, t_ns)  # [H, W, C]
    if conversion is None:
        img = np.ascontiguousarray(pixels)  # [H, W, 3]
    else:
        img = cv2.cvtColor(np.ascontiguousarray(pixels), conversion)  # [H, W, 3]
    _check_size(img, expected_size, topic, t_ns)
    return img


def decode_compressed(msg: Any, *, topic: str | None = None, t_ns: int | None = None,
                      expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """RGB ``uint8 [H, W, 3]`` from a CompressedImage (jpeg or png, any image_transport format string)."""
    fmt = str(msg.format).lower()
    if fmt and not any(key in fmt for key in ("jpeg", "jpg", "png")):
        raise ImageError(f"unsupported compressed format {msg.format!r} (jpeg or png)", topic=topic, t_ns=t_ns)
    data = _as_u8(msg.data)
    decoded = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None  # [H, W, 3] BGR
    if decoded is None:
        raise ImageError(f"undecodable {msg.format or 'compressed'} data ({data.size} bytes)", topic=topic, t_ns=t_ns)
    img = cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)  # [H, W, 3]
    _check_size(img, expected_size, topic, t_ns)
    return img


def decode_mask(msg: Any, *, topic: str | None = None, t_ns: int | None = None,
                expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Label mask ``uint8 [H, W]`` from a mono8 Image (or a lossless png CompressedImage)."""
    if is_compressed(msg):
        if "png" not in str(msg.format).lower():
            raise ImageError(f"label masks must be mono8 Image or png, got format {msg.format!r}",
                             topic=topic, t_ns=t_ns)
        mask = cv2.imdecode(_as_u8(msg.data), cv2.IMREAD_GRAYSCALE)  # [H, W]
        if mask is None:
            raise ImageError("undecodable png label mask", topic=topic, t_ns=t_ns)
    else:
        if str(msg.encoding) not in _MASK_ENCODINGS:
            raise ImageError(f"label mask encoding {msg.encoding!r} is not mono8", topic=topic, t_ns=t_ns)
        mask = np.ascontiguousarray(_raw_pixels(msg, 1, topic, t_ns)[:, :, 0])  # [H, W]
    _check_size(mask, expected_size, topic, t_ns)
    return mask


# ------------------------------------------------------------------ encoders
def _data_for(cls: type, buf: np.ndarray) -> Any:
    # rosbags dataclasses carry __msgtype__ and want numpy; rclpy setters take bytes fastest.
    return np.ascontiguousarray(buf).reshape(-1) if hasattr(cls, "__msgtype__") else buf.tobytes()


def make_header(t_ns: int, frame_id: str = "", factory: Factory = msg_class) -> Any:
    """std_msgs/Header stamped ``t_ns`` built from ``factory``'s classes."""
    time_cls = factory("builtin_interfaces/msg/Time")
    stamp = time_cls(sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))
    return factory("std_msgs/msg/Header")(stamp=stamp, frame_id=frame_id)


def encode_image(rgb: np.ndarray, t_ns: int, frame_id: str = "", *, encoding: str = "rgb8",
                 factory: Factory = msg_class) -> Any:
    """sensor_msgs/Image (rgb8 or bgr8) from RGB ``uint8 [H, W, 3]``."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ImageError(f"encode_image needs uint8 [H, W, 3], got {rgb.dtype} {rgb.shape}")
    if encoding == "rgb8":
        buf = rgb
    elif encoding == "bgr8":
        buf = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    else:
        raise ImageError(f"encode_image supports rgb8/bgr8, not {encoding!r}")
    cls = factory("sensor_msgs/msg/Image")
    h, w = rgb.shape[:2]
    return cls(header=make_header(t_ns, frame_id, factory), height=h, width=w, encoding=encoding,
               is_bigendian=0, step=w * 3, data=_data_for(cls, buf))


def encode_mask(mask: np.ndarray, t_ns: int, frame_id: str = "", *, factory: Factory = msg_class) -> Any:
    """mono8 sensor_msgs/Image from a label mask ``uint8 [H, W]``."""
    mask = np.asarray(mask)
    if mask.dtype != np.uint8 or mask.ndim != 2:
        raise ImageError(f"encode_mask needs uint8 [H, W], got {mask.dtype} {mask.shape}")
    cls = factory("sensor_msgs/msg/Image")
    h, w = mask.shape
    return cls(header=make_header(t_ns, frame_id, factory), height=h, width=w, encoding="mono8",
               is_bigendian=0, step=w, data=_data_for(cls, mask))


def encode_compressed(rgb: np.ndarray, t_ns: int, frame_id: str = "", *, fmt: str = "jpeg",
                      quality: int = 90, factory: Factory = msg_class) -> Any:
    """sensor_msgs/CompressedImage (``format`` "jpeg" or "png") from RGB ``uint8 [H, W, 3]``."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ImageError(f"encode_compressed needs uint8 [H, W, 3], got {rgb.dtype} {rgb.shape}")
    if fmt not in ("jpeg", "png"):
        raise ImageError(f"compressed format must be jpeg or png, not {fmt!r}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ImageError(f"OpenCV failed to encode {fmt}")
    cls = factory("sensor_msgs/msg/CompressedImage")
    return cls(header=make_header(t_ns, frame_id, factory), format=fmt, data=_data_for(cls, buf))
