"""Message definitions: the Livox CustomMsg/CustomPoint `.msg` texts and ROS2 definition text for
every type we write.

- `CustomMsg.msg` / `CustomPoint.msg` (this folder) hold the public layout of the Livox driver
  messages; livox_ros_driver (ROS1) and livox_ros_driver2 (ROS2) use the same layout, so the same
  two texts are registered under both package names.
- `livox_types()` returns them as a rosbags `Typesdict` (via `get_types_from_msg`), and
  `register_livox_types(typestore)` adds them to a rosbags typestore that lacks them (a recording
  without stored definitions, or a test writing fixtures).
- `msgdef(name, ros_version=2)` returns the concatenated definition text (the format MCAP schemas
  and `mcap_ros2.writer.Writer.register_msgdef` use), generated with rosbags'
  `typestore.generate_msgdef` from the ROS2 Humble store (ROS1 Noetic for ros_version=1) with the
  Livox types added.
"""
from __future__ import annotations

import functools
from pathlib import Path

_HERE = Path(__file__).resolve().parent

LIVOX_PACKAGES = ("livox_ros_driver", "livox_ros_driver2")
LIVOX_CUSTOM_MSG_TYPES = tuple(f"{p}/msg/CustomMsg" for p in LIVOX_PACKAGES)


@functools.lru_cache(maxsize=None)
def msg_text(name: str) -> str:
    """The text of one `.msg` file shipped in this folder, e.g. msg_text("CustomMsg")."""
    path = _HERE / f"{name}.msg"
    try:
        return path.read_text()
    except OSError as exc:  # pragma: no cover - packaging error
        raise FileNotFoundError(f"message definition {path} is missing from the installation") from exc


def livox_msg_texts() -> dict[str, str]:
    """{"livox_ros_driver/msg/CustomMsg": text, ".../CustomPoint": text, ...} for both drivers."""
    out = {}
    for pkg in LIVOX_PACKAGES:
        for name in ("CustomMsg", "CustomPoint"):
            out[f"{pkg}/msg/{name}"] = msg_text(name)
    return out


def livox_types() -> dict:
    """The Livox message types as a rosbags Typesdict (for `typestore.register`)."""
    from rosbags.typesys import get_types_from_msg  # noqa: PLC0415 - optional heavy import

    types: dict = {}
    for name, text in livox_msg_texts().items():
        types.update(get_types_from_msg(text, name))
    return types


def register_livox_types(typestore) -> list[str]:
    """Add the Livox types that `typestore` lacks; returns the names added."""
    missing = {k: v for k, v in livox_types().items() if k not in typestore.types}
    if missing:
        typestore.register(missing)
    return sorted(missing)


@functools.lru_cache(maxsize=4)
def typestore(ros_version: int = 2):
    """A rosbags typestore (ROS2 Humble or ROS1 Noetic) with the Livox types registered."""
    from rosbags.typesys import Stores, get_typestore  # noqa: PLC0415

    store = get_typestore(Stores.ROS2_HUMBLE if ros_version == 2 else Stores.ROS1_NOETIC)
    register_livox_types(store)
    return store


@functools.lru_cache(maxsize=None)
def msgdef(name: str, ros_version: int = 2) -> str:
    """Concatenated definition text of a message type (ROS2 `pkg/msg/Name` or ROS1 `pkg/Name`).

    Raises KeyError naming the type when neither rosbags nor our schemas know it.
    """
    from ..messages import normalize_type  # noqa: PLC0415 - avoid an import cycle

    full = normalize_type(name)
    store = typestore(ros_version)
    if full not in store.types:
        raise KeyError(f"no message definition known for {name!r}; known types include "
                       "sensor_msgs/msg/*, geometry_msgs/msg/*, nav_msgs/msg/* and the Livox CustomMsg")
    text, _md5 = store.generate_msgdef(full, ros_version=ros_version)
    return text


__all__ = ["LIVOX_PACKAGES", "LIVOX_CUSTOM_MSG_TYPES", "msg_text", "livox_msg_texts", "livox_types",
           "register_livox_types", "typestore", "msgdef"]
