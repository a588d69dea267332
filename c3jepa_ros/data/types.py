"""One source of truth for message types: the rosbags Jazzy typestore plus msg_defs/msg.

Bags written offline by the project carry exactly the types the live topics use, because
both come from the same ``.msg`` files: colcon generates the rclpy classes from them and
this module registers them into the rosbags typestore.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

MSG_PACKAGE = "c3jepa_msgs"
CUSTOM_TYPES = ("OcpdState", "Candidate", "RankedCandidates")


def _ament_share_dirs() -> list[Path]:
    try:
        from ament_index_python.packages import get_package_share_directory
    except ImportError:  # no ROS installation at all: only the source tree can serve
        return []
    found = []
    for package, sub in ((MSG_PACKAGE, "msg"), ("c3jepa_ros", "msg_defs/msg")):
        try:
            found.append(Path(get_package_share_directory(package)) / sub)
        except (LookupError, OSError, ValueError):  # not indexed, or no AMENT_PREFIX_PATH
            pass
    return found


def msg_dir() -> Path:
    """Directory holding the c3jepa_msgs ``.msg`` files.

    Looked up in order: $C3JEPA_MSG_DIR, the source tree (``msg_defs/msg`` next to the
    package), then the share directories of an installed c3jepa_msgs or c3jepa_ros found
    through the ament index (a colcon or apt workspace).
    """
    candidates = []
    if os.environ.get("C3JEPA_MSG_DIR"):
        candidates.append(Path(os.environ["C3JEPA_MSG_DIR"]))
    candidates.append(Path(__file__).resolve().parents[2] / "msg_defs" / "msg")
    for candidate in [*candidates, *_ament_share_dirs()]:
        if (candidate / "OcpdState.msg").is_file():
            return candidate
    raise FileNotFoundError(
        "c3jepa_msgs .msg files not found; looked in " + ", ".join(str(c) for c in candidates)
        + " and the ament index (is AMENT_PREFIX_PATH set?)"
    )


@functools.lru_cache(maxsize=1)
def typestore() -> Typestore:
    """The ROS 2 Jazzy typestore with the c3jepa_msgs types registered (cached)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    directory = msg_dir()
    for name in CUSTOM_TYPES:
        text = (directory / f"{name}.msg").read_text()
        types.update(get_types_from_msg(text, f"{MSG_PACKAGE}/msg/{name}"))
    store.register(types)
    return store


def msgdef_text(msgtype: str) -> str:
    """The raw ``.msg`` text of a c3jepa_msgs type, e.g. ``c3jepa_msgs/msg/OcpdState``."""
    package, _, name = msgtype.split("/")
    if package != MSG_PACKAGE:
        raise KeyError(msgtype)
    return (msg_dir() / f"{name}.msg").read_text()
