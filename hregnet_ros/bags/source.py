"""A rosbag2 bag as replay input: its PointCloud2 stream, its ``/tf_static`` and the ground
truth it carries.

Opening checks the bag, the cloud topic and its message type up front, so a wrong bag fails
with one clear line before any node is started; a bag that breaks part-way (truncated,
corrupt) raises a DataError from :meth:`BagSource.clouds` after the clouds read so far.
An MCAP file cut short (a recorder killed: no summary, no footer) is read in order up to
the cut, as ``ros2 bag`` would need ``reindex`` for; a damaged SQLite bag cannot be opened.
"""
from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import Reader
from rosbags.rosbag2.storage_mcap import McapReader, read_sized

from hregnet_core.errors import DataError
from hregnet_ros.bags import messages as msgs
from hregnet_ros.bags.topics import CLOUD_TOPIC, GROUND_TRUTH_TOPIC, TF_STATIC_TOPIC


class BagSource:
    """The clouds of one PointCloud2 topic of the bag at ``path``.

    ``topic`` None picks the bag's only PointCloud2 topic (or ``/kitti/velodyne_points``).
    Attributes: ``topic``, ``num_clouds`` (as the bag's index says; None for a cut MCAP),
    ``connections``.
    """

    def __init__(self, path: str | Path, topic: str | None = None):
        self.path = Path(path)
        if not self.path.exists():
            raise DataError(f"bag {self.path} does not exist")
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except Exception as exc:  # rosbags raises several kinds for unreadable bags
            self._reader = _open_cut_mcap(self.path, exc)
        self.connections = {c.topic: c for c in self._reader.connections}
        try:
            self.topic = topic or self._default_topic()
            self._cloud = self._cloud_connection()
        except DataError:
            self.close()
            raise
        self.num_clouds = self._cloud.msgcount or None

    def _cloud_connection(self):
        cloud = self.connections.get(self.topic)
        if cloud is None:
            raise DataError(f"bag {self.path} has no topic {self.topic} "
                            f"(topics: {self._topics_with_types()})")
        if cloud.msgtype != msgs.CLOUD_TYPE:
            raise DataError(f"topic {self.topic} in bag {self.path} carries {cloud.msgtype}, "
                            f"not {msgs.CLOUD_TYPE}")
        return cloud

    def close(self) -> None:
        """Close the bag."""
        self._reader.close()

    def __enter__(self) -> BagSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def clouds(self) -> Iterator[tuple[int, bytes]]:
        """Yield ``(header stamp ns, serialized PointCloud2)`` in bag order.

        Raises DataError naming how many clouds were read when the bag breaks part-way.
        """
        store, count = msgs.typestore(), 0
        try:
            for _, _, raw in self._reader.messages(connections=[self._cloud]):
                raw = bytes(raw)
                cloud = store.deserialize_cdr(raw, msgs.CLOUD_TYPE)
                yield msgs.stamp_ns(cloud.header), raw
                count += 1
        except DataError:
            raise
        except Exception as exc:  # truncated chunk, bad CDR, corrupt database page, ...
            raise DataError(f"bag {self.path} is truncated or corrupt after {count} clouds "
                            f"on {self.topic}: {_one_line(exc)}") from None

    def ground_truth(self) -> dict[int, np.ndarray]:
        """``{stamp ns: pose [4, 4]}`` from the bag's ``/kitti/ground_truth`` (empty if none)."""
        truth = self.connections.get(GROUND_TRUTH_TOPIC)
        if truth is None or truth.msgtype != msgs.ODOMETRY_TYPE:
            return {}
        store, poses = msgs.typestore(), {}
        try:
            for _, _, raw in self._reader.messages(connections=[truth]):
                odom = store.deserialize_cdr(bytes(raw), msgs.ODOMETRY_TYPE)
                poses[msgs.stamp_ns(odom.header)] = msgs.odometry_pose(odom)
        except Exception as exc:  # the replay goes on with the poses read before the break
            print(f"hregnet replay: warning: ground truth in {self.path} stops after "
                  f"{len(poses)} poses: {_one_line(exc)}", file=sys.stderr)
        return poses

    def static_transforms(self) -> list[bytes]:
        """The serialized tf2_msgs/TFMessage of the bag's ``/tf_static``, in bag order (empty
        if none): the robot's fixed frames, the LiDAR's mount among them."""
        static = [c for c in self._reader.connections
                  if c.topic == TF_STATIC_TOPIC and c.msgtype == msgs.TF_TYPE]
        if not static:
            return []
        messages = []
        try:
            for _, _, raw in self._reader.messages(connections=static):
                messages.append(bytes(raw))
        except Exception as exc:  # the replay goes on with the transforms read before the break
            print(f"hregnet replay: warning: /tf_static in {self.path} stops after "
                  f"{len(messages)} messages: {_one_line(exc)}", file=sys.stderr)
        return messages

    def _default_topic(self) -> str:
        clouds = sorted(t for t, c in self.connections.items() if c.msgtype == msgs.CLOUD_TYPE)
        if len(clouds) == 1:
            return clouds[0]
        if CLOUD_TOPIC in clouds or not clouds:
            return CLOUD_TOPIC
        raise DataError(f"bag {self.path} has several PointCloud2 topics ({', '.join(clouds)}); "
                        f"choose one with --topic")

    def _topics_with_types(self) -> str:
        topics = sorted(self.connections.items())
        return ", ".join(f"{t} [{c.msgtype}]" for t, c in topics) or "none"


def _open_cut_mcap(path: Path, error: Exception):
    """A reader of the messages before the cut of a truncated MCAP bag, else DataError."""
    files = [path] if path.suffix == ".mcap" else sorted(path.glob("*.mcap"))
    if len(files) != 1:
        raise DataError(f"cannot open bag {path}: {_one_line(error)}")
    reader = _CutMcapReader(files[0])
    try:
        reader.open()
    except Exception:
        raise DataError(f"cannot open bag {path}: {_one_line(error)}") from None
    print(f"hregnet replay: warning: bag {path} is truncated ({_one_line(error)}); "
          f"reading the messages before the cut", file=sys.stderr)
    return reader


class _CutMcapReader(McapReader):
    """rosbags' MCAP reader, opened without the summary and footer that a cut file lacks."""

    def _open(self) -> None:
        if self.bio.read(8) != b"\x89MCAP0\r\n" or self.bio.read(1) != b"\x01":
            raise DataError(f"{self.path} is not an MCAP file")
        read_sized(self.bio)  # the header record
        self.data_start = self.bio.tell()
        self.data_end = self.bio.seek(0, 2)
        try:  # collects the schemas and channels written before the cut
            self.meta_scan()
        except Exception:
            pass
        self.chunks = []  # no index: messages() scans the file in order


def _one_line(exc: Exception) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:300]
