"""rosbag2 bags in MCAP storage: writing serialised messages, reading them back.

The bag format is the rosbags library's (metadata.yaml + one .mcap file, rosbag2 version 9),
which `ros2 bag info/play`, Foxglove and PlotJuggler read.  Message definitions come from
rosbags' ROS 2 Jazzy type store; a type that store lacks is added from the package's ``.msg``
file found under AMENT_PREFIX_PATH (``share/<pkg>/msg/<Type>.msg``).  No serialisation is
written by hand: the recorder stores the CDR bytes as they came off the wire, and
:func:`read_bag` turns them back into rclpy messages with rclpy's own deserialiser.
"""
from __future__ import annotations

import contextlib
import os
import re
from pathlib import Path

from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from pam_core import durable, yaml_input
from pam_tools.introspection import import_message_type

BAG_VERSION = 9


def _msg_file(type_name: str) -> Path | None:
    pkg, kind, name = type_name.split("/")
    for prefix in filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)):
        p = Path(prefix) / "share" / pkg / kind / f"{name}.msg"
        if p.is_file():
            return p
    return None


def ensure_type(typestore, type_name: str, _depth: int = 0) -> None:
    """Make ``type_name`` (and what it uses) known to ``typestore``; KeyError when impossible."""
    if type_name in typestore.fielddefs:
        return
    if _depth > 16:
        raise KeyError(f"{type_name}: nesting too deep")
    path = _msg_file(type_name)
    if path is None:
        raise KeyError(f"{type_name}: not in the type store and no .msg file under AMENT_PREFIX_PATH")
    types = get_types_from_msg(path.read_text(), type_name)
    for fields in types.values():
        for dep in _referenced_types(fields):
            if dep not in types:
                ensure_type(typestore, dep, _depth + 1)
    typestore.register(types)


def _referenced_types(fields) -> set:
    """Message types a parsed definition refers to (rosbags' field tuples, nested)."""
    out = set()

    def walk(node):
        if isinstance(node, str):
            if re.fullmatch(r"[A-Za-z0-9_]+/msg/[A-Za-z0-9_]+", node):
                out.add(node)
        elif isinstance(node, (tuple, list)):
            for item in node:
                walk(item)
        elif hasattr(node, "__iter__") and not isinstance(node, (bytes, dict)):
            for item in node:
                walk(item)
    walk(fields)
    return out


class BagWriter:
    """A rosbag2 (MCAP) directory being written: topics added as they are found, then messages.

    ``add_topic(topic, type_name, qos)`` takes rosbags ``Qos`` tuples (the publishers' offered
    QoS, stored in metadata.yaml so that `ros2 bag play` can offer the same).  The rosbags writer
    writes its own files; every ``OSError`` of it (a full disk) comes out as
    :class:`~pam_core.durable.WriteFailed` naming the file (``<bag>/<name>.mcap`` for the messages,
    ``<bag>/metadata.yaml`` at close), and PAM_WRITE_FAULTS can fail each message and the close."""

    def __init__(self, path: str, typestore=None):
        self.path = str(path)
        self.mcap_path = os.path.join(self.path, os.path.basename(os.path.normpath(self.path)) + ".mcap")
        self.typestore = typestore or get_typestore(Stores.ROS2_JAZZY)
        self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        self._connections = {}
        self.counts = {}
        with self._writes(self.mcap_path):
            self._writer.open()

    @staticmethod
    @contextlib.contextmanager
    def _writes(path: str):
        """A block of the rosbags writer writing ``path``: fault injection, then its OSError as
        WriteFailed (the file the error names, else ``path``)."""
        try:
            durable.check(path)
            yield
        except durable.WriteFailed:
            raise
        except OSError as exc:
            raise durable.WriteFailed(exc.filename or path, exc) from exc

    @property
    def topics(self) -> dict:
        return {t: c.msgtype for t, c in self._connections.items()}

    def add_topic(self, topic: str, type_name: str, qos=()) -> None:
        if topic in self._connections:
            return
        ensure_type(self.typestore, type_name)
        with self._writes(self.mcap_path):
            self._connections[topic] = self._writer.add_connection(topic, type_name, typestore=self.typestore,
                                                                   offered_qos_profiles=list(qos))
        self.counts[topic] = 0

    def write(self, topic: str, t_ns: int, data: bytes) -> None:
        with self._writes(self.mcap_path):
            self._writer.write(self._connections[topic], int(t_ns), bytes(data))
        self.counts[topic] += 1

    def close(self) -> None:
        """Finish the .mcap (summary, index) and write metadata.yaml.  Idempotent."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            with self._writes(os.path.join(self.path, "metadata.yaml")):
                writer.close()


def bag_info(path: str) -> dict:
    """What `ros2 bag info` shows: duration, start, and per topic its type and message count."""
    meta_path = Path(path) / "metadata.yaml"
    meta = {}
    if meta_path.is_file():
        with open(meta_path, encoding="utf-8", errors="replace") as fh:
            doc = yaml_input.load(fh, where=str(meta_path))
        meta = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
        if not isinstance(meta, dict):
            raise yaml_input.YamlInputError(f"{meta_path}: no rosbag2_bagfile_information mapping")
    with Reader(path) as reader:
        topics = {}
        for c in reader.connections:
            entry = topics.setdefault(c.topic, {"type": c.msgtype, "count": 0})
            entry["count"] += c.msgcount
        return {"path": str(path), "storage": meta.get("storage_identifier", "mcap"),
                "duration_ns": reader.duration, "start_ns": reader.start_time,
                "message_count": reader.message_count, "topics": topics}


def read_bag(path: str, topics=None) -> dict:
    """{topic: [(t_ns, msg), ...]} with rclpy messages, in recording order."""
    from rclpy.serialization import deserialize_message

    out = {}
    with Reader(path) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        classes = {c.id: import_message_type(c.msgtype) for c in conns}
        for c in conns:
            out.setdefault(c.topic, [])
        for conn, t_ns, raw in reader.messages(connections=conns):
            out[conn.topic].append((t_ns, deserialize_message(bytes(raw), classes[conn.id])))
    return out


def info_main(argv=None) -> int:
    """pam_bag_info BAG_DIR: what `ros2 bag info` prints (that command is not installable here)."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: pam_bag_info BAG_DIR", file=sys.stderr)
        return 2
    try:
        info = bag_info(args[0])
    except Exception as exc:   # rosbags raises its own errors for a missing or broken bag
        print(f"pam_bag_info: {args[0]}: {exc}", file=sys.stderr)
        return 2
    print(f"Files:     {info['path']}\nStorage:   {info['storage']}\n"
          f"Duration:  {info['duration_ns'] / 1e9:.3f} s\nStart:     {info['start_ns']} ns\n"
          f"Messages:  {info['message_count']}\nTopics:")
    width = max((len(t) for t in info["topics"]), default=0)
    for topic, entry in sorted(info["topics"].items()):
        print(f"  {topic:<{width}}  {entry['type']:<40s} {entry['count']:>8d}")
    return 0
