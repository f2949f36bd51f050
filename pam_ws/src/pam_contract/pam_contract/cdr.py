"""sensor_msgs/JointState as the bytes on the wire, read and written without rclpy's message objects.

The two per-period topics (pam/joint_state, pam/valve_command) carry JointState. Taking one as a
Python message object (rmw deserializes it, rclpy converts it into a JointState with its Header,
Time, list of names and three arrays) and publishing one (the conversion back, then the
serialization) is a large share of what a period costs a node (pam_loop_bench prints it beside
its floor, in its "floor on message objects" line; docs/results-log.md). So the loop nodes
subscribe with ``raw=True`` and publish ``bytes``; what goes
over the wire is the same JointState, and any other node (a rig's driver, ``pam_ros2 topic echo``,
a recorder) still sees a plain JointState.

The encoding is the one every ROS 2 middleware uses for these types: a 4-byte encapsulation header,
then classic CDR (XCDR1), little-endian: ``00 01 00 00``, and after it, each primitive aligned to its
size counted from the end of the header; a string is a uint32 length (with its NUL), its bytes
and the NUL; a sequence is a uint32 count and its elements. JointState is

    header.stamp.sec int32, header.stamp.nanosec uint32, header.frame_id string,
    name string[], position float64[], velocity float64[], effort float64[]

:func:`read_joint_state` reads exactly that and raises :class:`NotThisEncoding` for anything else
(big-endian, XCDR2, a truncated buffer, bad UTF-8), for the caller to hand the bytes to rclpy's own
deserializer; :func:`write_joint_state` writes it, with the padding zeroed.
:func:`write_diagnostic_array` writes a node's /diagnostics status (a
diagnostic_msgs/DiagnosticArray) in the same encoding.
"""
from __future__ import annotations

import itertools
import struct

import numpy as np

ENCAPSULATION = b"\x00\x01\x00\x00"       # CDR_LE, no options
_BASE = len(ENCAPSULATION)                # alignment counts from here
_U32 = struct.Struct("<I")
_SIZE_STRIDE = struct.Struct("<II")
STAMP = struct.Struct("<iI")
STAMP_OFFSET = _BASE                      # header.stamp (sec, nanosec) is the first thing after the header


class NotThisEncoding(ValueError):
    """Bytes that are not a complete little-endian XCDR1 JointState."""


def _align(offset: int, size: int) -> int:
    return _BASE + ((offset - _BASE + size - 1) & -size)


def _string(data, o: int, size: int):
    """(the bytes of the string at offset o without its NUL, the offset after it)."""
    o = _align(o, 4)
    (n,) = _U32.unpack_from(data, o)
    o += 4
    if n < 1 or o + n > size or data[o + n - 1] != 0:
        raise NotThisEncoding(f"a string of {n} bytes at {o} in {size} bytes")
    return bytes(data[o:o + n - 1]), o + n


def _header_and_names(data):
    """(sec, nanosec, frame_id as bytes, names, offset after them) of a serialized message that
    begins with a std_msgs/Header and a string[] (JointState, JointTrajectory)."""
    if data[:2] != ENCAPSULATION[:2]:
        raise NotThisEncoding(f"encapsulation {bytes(data[:2]).hex()}, not CDR_LE")
    size = len(data)
    sec, nanosec = STAMP.unpack_from(data, _BASE)
    frame_id, o = _string(data, _BASE + 8, size)
    o = _align(o, 4)
    (count,) = _U32.unpack_from(data, o)
    o += 4
    if count * 5 > size - o:                     # each string takes at least 5 bytes
        raise NotThisEncoding(f"{count} names in {size} bytes")
    names = []
    for _ in range(count):
        name, o = _string(data, o, size)
        names.append(name.decode("utf-8"))
    return sec, nanosec, frame_id, names, o


def read_joint_state(data) -> tuple:
    """(sec, nanosec, names, position, velocity, effort) of a serialized JointState; the arrays
    as tuples of floats. NotThisEncoding for anything :func:`write_joint_state` would not write."""
    sec, nanosec, _, names, *arrays = read_joint_state_framed(data)
    return (sec, nanosec, names, *arrays)


def read_joint_state_framed(data) -> tuple:
    """(sec, nanosec, header.frame_id as bytes, names, position, velocity, effort): what
    :func:`read_joint_state` reads, and the frame_id (the valve command's trial id)."""
    size = len(data)
    try:
        sec, nanosec, frame_id, names, o = _header_and_names(data)
        arrays = []
        for _ in range(3):
            o = _align(o, 4)
            (count,) = _U32.unpack_from(data, o)
            o += 4
            if count:
                o = _align(o, 8)
            end = o + 8 * count
            if end > size:
                raise NotThisEncoding(f"{count} float64 at {o} in {size} bytes")
            arrays.append(struct.unpack_from(f"<{count}d", data, o))
            o = end
    except (struct.error, UnicodeDecodeError) as exc:
        raise NotThisEncoding(str(exc)) from exc
    return (sec, nanosec, frame_id, names, *arrays)


class _Segments(list):
    """A serialized message's layout as it is written, in order: ("bytes", b) content that does not
    change, ("pad", n) alignment bytes, ("stamp", 8) the header stamp, ("f64", field, count) an
    array's values; ``end`` is the offset after them."""

    def __init__(self, frame_id: str, names, free_frame: bool = False):
        """A std_msgs/Header and a string[] (JointState's name, JointTrajectory's joint_names);
        with ``free_frame`` the header.frame_id is a ("frame", n) segment: n bytes of content
        that change (the valve command's trial id), of the length of ``frame_id``."""
        super().__init__([("bytes", ENCAPSULATION), ("stamp", 8)])
        self.end = _BASE + 8
        if free_frame:
            raw = frame_id.encode("utf-8")
            self.pad(4)
            self.fixed(_U32.pack(len(raw) + 1))
            self.append(("frame", raw))
            self.end += len(raw)
            self.fixed(b"\x00")
        else:
            self.string(frame_id)
        self.pad(4)
        self.fixed(_U32.pack(len(names)))
        for name in names:
            self.string(name)

    def fixed(self, b: bytes) -> None:
        if self[-1][0] == "bytes":           # one run of content bytes, one comparison
            self[-1] = ("bytes", self[-1][1] + b)
        else:
            self.append(("bytes", b))
        self.end += len(b)

    def pad(self, size: int) -> None:
        n = _align(self.end, size) - self.end
        if n:
            self.append(("pad", n))
            self.end += n

    def string(self, text: str) -> None:
        raw = text.encode("utf-8") + b"\x00"
        self.pad(4)
        self.fixed(_U32.pack(len(raw)) + raw)

    def values(self, field: str, count: int) -> None:
        self.append(("f64", field, count))
        self.end += 8 * count

    def render(self, sec: int, nanosec: int, arrays=None):
        """(bytearray, {field: offset of its first value}): the bytes, with these values, padding zeroed."""
        out, offsets = bytearray(), {}
        for seg in self:
            if seg[0] == "bytes":
                out.extend(seg[1])
            elif seg[0] == "pad":
                out.extend(bytes(seg[1]))
            elif seg[0] == "stamp":
                out.extend(STAMP.pack(sec, nanosec))
            elif seg[0] == "frame":
                offsets["frame_id"] = len(out)
                out.extend(seg[1])
            else:
                offsets[seg[1]] = len(out)
                out.extend(struct.pack(f"<{seg[2]}d", *arrays[seg[1]]))
        return out, offsets


def _segments(frame_id: str, names, counts, free_frame: bool = False) -> _Segments:
    """The layout of a JointState with these header.frame_id (of its length, any content, with
    ``free_frame``), names and (position, velocity, effort) lengths: what
    :func:`write_joint_state` writes and :class:`Layout` reads."""
    segs = _Segments(frame_id, names, free_frame)
    for field, count in zip(("position", "velocity", "effort"), counts):
        segs.pad(4)
        segs.fixed(_U32.pack(count))
        if count:
            segs.pad(8)
            segs.values(field, count)
    return segs


def write_joint_state(sec: int, nanosec: int, frame_id: str, names, position, velocity, effort,
                      free_frame: bool = False):
    """(bytearray, offsets): the serialized JointState and the byte offset of each array's first
    element ({"position": .., "velocity": .., "effort": ..}; None for an empty one); with
    ``free_frame`` also that of header.frame_id's first byte ("frame_id"), for content of the
    same length to be written there in place."""
    arrays = {"position": position, "velocity": velocity, "effort": effort}
    segs = _segments(frame_id, names, [len(v) for v in arrays.values()], free_frame)
    out, offsets = segs.render(sec, nanosec, arrays)
    fields = (*arrays, "frame_id") if free_frame else arrays
    return out, {field: offsets.get(field) for field in fields}


class Layout:
    """One layout of a serialized JointState (header.frame_id, names, the three array lengths),
    read in one struct unpack: :meth:`read` gives (sec, nanosec, position, velocity, effort) of
    bytes of exactly this layout (padding bytes may hold anything, as rclpy's serializer leaves
    them), None for any other bytes. What it gives is what :func:`read_joint_state` gives for the
    same bytes; the per-period readers try it first (a few microseconds less per message here) and
    hand anything else to :func:`read_joint_state`.  With ``free_frame`` the header.frame_id
    is any content of the length of ``frame_id``: :meth:`read_framed` gives it too, as bytes."""

    __slots__ = ("names", "_struct", "_fixed_at", "_fixed", "_spans", "_frame_at")

    def __init__(self, frame_id: str, names, counts, free_frame: bool = False):
        self.names = list(names)
        fmt, fixed_at, fixed, spans, n = ["<"], [], [], {}, 0
        self._frame_at = None
        for seg in _segments(frame_id, self.names, counts, free_frame):
            if seg[0] == "frame":
                fmt.append(f"{len(seg[1])}s")
                self._frame_at = n
                n += 1
            elif seg[0] == "bytes":
                fmt.append(f"{len(seg[1])}s")
                fixed_at.append(n)
                fixed.append(seg[1])
                n += 1
            elif seg[0] == "pad":
                fmt.append(f"{seg[1]}x")
            elif seg[0] == "stamp":
                fmt.append("iI")
                n += 2
            else:
                fmt.append(f"{seg[2]}d")
                spans[seg[1]] = (n, n + seg[2])
                n += seg[2]
        self._struct = struct.Struct("".join(fmt))
        self._fixed_at, self._fixed = tuple(fixed_at), tuple(fixed)
        empty = (n, n)
        self._spans = tuple(spans.get(f, empty) for f in ("position", "velocity", "effort"))

    def _unpack(self, data):
        if len(data) != self._struct.size:
            return None
        v = self._struct.unpack(data)
        for i, b in zip(self._fixed_at, self._fixed):
            if v[i] != b:
                return None
        return v

    def unpack(self, data):
        """Every value of bytes of exactly this layout, in the struct's order (sec and nanosec at
        1 and 2, a field's first value at :meth:`at`), None for any other bytes: the per-period
        readers' one call."""
        return self._unpack(data)

    def at(self, field: str) -> int:
        """Where :meth:`unpack`'s values hold ``field``'s first value ("position", "velocity",
        "effort"), or the frame_id bytes ("frame_id", a ``free_frame`` layout)."""
        if field == "frame_id":
            return self._frame_at
        return self._spans[("position", "velocity", "effort").index(field)][0]

    def read(self, data):
        v = self._unpack(data)
        if v is None:
            return None
        (p0, p1), (v0, v1), (e0, e1) = self._spans
        return v[1], v[2], v[p0:p1], v[v0:v1], v[e0:e1]

    def read_framed(self, data):
        """(sec, nanosec, frame_id bytes, position, velocity, effort) of bytes of this layout (a
        ``free_frame`` one), None for any other bytes."""
        v = self._unpack(data)
        if v is None:
            return None
        (p0, p1), (v0, v1), (e0, e1) = self._spans
        return v[1], v[2], v[self._frame_at], v[p0:p1], v[v0:v1], v[e0:e1]


# -- trajectory_msgs/JointTrajectory: the reference of a trial ---------------------------------
# header (stamp, frame_id), joint_names string[], points JointTrajectoryPoint[]; a point is
# positions, velocities, accelerations, effort float64[] and time_from_start (int32 sec, uint32
# nanosec).  A reference's points hold one position, velocity and acceleration each and no effort:
# such a point takes 56 bytes when it starts 4 bytes past an 8-byte boundary (and so does the next
# one), 60 bytes when it starts on one (only the first can, depending on the header's length).
_POINT_FIELDS = ("n_positions", "positions", "n_velocities", "velocities", "n_accelerations", "accelerations",
                 "n_effort", "sec", "nanosec")
_POINT_FORMATS = ("<u4", "<f8", "<u4", "<f8", "<u4", "<f8", "<u4", "<i4", "<u4")


def _point_dtype(offsets, itemsize):
    return np.dtype({"names": list(_POINT_FIELDS), "formats": list(_POINT_FORMATS), "offsets": list(offsets),
                     "itemsize": itemsize})


_POINT_ON_8 = _point_dtype((0, 8, 16, 24, 32, 40, 48, 52, 56), 60)       # starting on an 8-byte boundary
_POINT_OFF_8 = _point_dtype((0, 4, 12, 20, 28, 36, 44, 48, 52), 56)      # starting 4 bytes past one
_POINT_COUNTS = {"n_positions": 1, "n_velocities": 1, "n_accelerations": 1, "n_effort": 0}


def _point_dtypes(n: int):
    """(on 8, off 8) point layouts of ``n`` joints: n positions, velocities and accelerations each
    (an arm's reference); for one joint today's :data:`_POINT_ON_8`, :data:`_POINT_OFF_8`.  A
    point ends 4 bytes past an 8-byte boundary whatever n, so every point after the first is
    "off 8"."""
    if n == 1:
        return _POINT_ON_8, _POINT_OFF_8
    sub = f"({n},)<f8"
    formats = ("<u4", sub, "<u4", sub, "<u4", sub, "<u4", "<i4", "<u4")

    def dtype(start: int):
        at, offsets = 0, []
        for field in _POINT_FIELDS:
            size = 8 * n if field in ("positions", "velocities", "accelerations") else 4
            align = 8 if size > 4 else 4
            at += -(start + at) % align
            offsets.append(at)
            at += size
        return np.dtype({"names": list(_POINT_FIELDS), "formats": list(formats), "offsets": offsets,
                         "itemsize": at})
    return dtype(0), dtype(4)


def _point_counts(n: int) -> dict:
    return {"n_positions": n, "n_velocities": n, "n_accelerations": n, "n_effort": 0}


def write_trajectory(sec: int, nanosec: int, frame_id: str, joint_names, positions, velocities, accelerations,
                     tfs_sec, tfs_nanosec) -> bytes:
    """A serialized JointTrajectory whose point i holds positions[i], velocities[i],
    accelerations[i] (one each for one joint name; a row of one value per joint for several: an
    arm's), no effort, and time_from_start (tfs_sec[i], tfs_nanosec[i]); built from the arrays at
    once (what rclpy makes of the same message, padding zeroed)."""
    n = len(positions)
    head = _Segments(frame_id, joint_names)
    head.pad(4)
    head.fixed(_U32.pack(n))
    first = 1 if n and (head.end - _BASE) % 8 == 0 else 0
    parts = [bytes(head.render(sec, nanosec)[0])]
    on_8, off_8 = _point_dtypes(len(joint_names))
    counts = _point_counts(len(joint_names))
    for dtype, rows in ((on_8, slice(0, first)), (off_8, slice(first, n))):
        points = np.zeros(rows.stop - rows.start, dtype=dtype)        # padding zeroed
        for field, values in (("positions", positions), ("velocities", velocities),
                              ("accelerations", accelerations), ("sec", tfs_sec), ("nanosec", tfs_nanosec)):
            points[field] = np.asarray(values)[rows]
        for field, count in counts.items():
            points[field] = count
        parts.append(points.tobytes())
    return b"".join(parts)


def write_float64_multi_array(dims, values) -> bytes:
    """A serialized std_msgs/Float64MultiArray: layout.dim the (label, size, stride) of ``dims``,
    layout.data_offset 0 and data the float64 ``values`` (flattened in C order), written at once:
    what rclpy makes of the same message, padding zeroed (rclpy's own conversion takes each of the
    data's values through Python, about 45 ns apiece)."""
    out = bytearray(ENCAPSULATION)
    out += _U32.pack(len(dims))

    def pad(size: int) -> None:
        out.extend(bytes(_align(len(out), size) - len(out)))

    for label, size, stride in dims:
        raw = label.encode("utf-8") + b"\x00"
        pad(4)
        out += _U32.pack(len(raw)) + raw
        pad(4)
        out += _SIZE_STRIDE.pack(size, stride)
    data = np.ascontiguousarray(values, dtype="<f8").reshape(-1)
    pad(4)
    out += _SIZE_STRIDE.pack(0, len(data))              # data_offset, then the data's count
    if len(data):
        pad(8)
        out += data.tobytes()
    return bytes(out)


def read_trajectory(data):
    """(sec, nanosec, frame_id, joint_names, positions, velocities, accelerations, tfs_sec,
    tfs_nanosec) of a serialized JointTrajectory whose every point holds one position, velocity
    and acceleration per joint name and no effort (the arrays as numpy arrays, read at once: of
    shape (points,) for one joint name, (points, joints) for several); None when a point holds
    anything else (for the caller to hand the bytes to rclpy's deserializer).
    NotThisEncoding for bytes that are not a little-endian XCDR1 message of that shape."""
    size = len(data)
    try:
        sec, nanosec, frame_id, names, o = _header_and_names(data)
        frame_id = frame_id.decode("utf-8")
        o = _align(o, 4)
        (n,) = _U32.unpack_from(data, o)
        o += 4
    except (struct.error, UnicodeDecodeError) as exc:
        raise NotThisEncoding(str(exc)) from exc
    first = 1 if n and (o - _BASE) % 8 == 0 else 0
    if not names:
        return None                 # no joint: the general path decides
    on_8, off_8 = _point_dtypes(len(names))
    if size < o + first * on_8.itemsize + (n - first) * off_8.itemsize:
        return None                 # points of other sizes: the general path decides
    # (bytes after the last point are not read, as by rclpy's deserializer: its own serializer
    # leaves some, about 8 per point of a reference)
    blocks = [np.frombuffer(data, dtype=on_8, count=first, offset=o),
              np.frombuffer(data, dtype=off_8, count=n - first, offset=o + first * on_8.itemsize)]
    for block in blocks:
        for field, count in _point_counts(len(names)).items():
            if len(block) and not (block[field] == count).all():
                return None
    columns = [np.concatenate([b[f] for b in blocks]) for f in ("positions", "velocities", "accelerations")]
    times = [np.concatenate([b[f] for b in blocks]).astype(np.int64) for f in ("sec", "nanosec")]
    return (sec, nanosec, frame_id, names, *columns, *times)


# -- diagnostic_msgs/DiagnosticArray: a node's /diagnostics status ------------------------------
# header (stamp, frame_id), status DiagnosticStatus[]; a status is level (a byte), name, message,
# hardware_id (strings) and values KeyValue[] (key, value: strings).  Written as one struct format
# (boundaries counted from the end of the encapsulation header, as every alignment here):
# a string that starts on a 4-byte boundary is "I<n>s" (its length n with the NUL, its bytes,
# struct adds the NUL), or "I<m>s" with m = n rounded up to 4 where a 4-byte field follows it (its
# padding, zeroed, in the same field).
_PAD_FORMATS = ("", "x", "2x", "3x")


def _strings(texts, padded_last: bool):
    """(format, values, bytes past a 4-byte boundary after them) of consecutive strings starting on
    a 4-byte boundary; ``padded_last``: the last one padded too (a 4-byte field follows it).  A
    string holds its text up to a first NUL, as rclpy's serializer takes it."""
    texts = list(texts)
    raws = "\0".join(texts).encode("utf-8").split(b"\0")      # one encoding for all of them
    if len(raws) != len(texts):                                   # a NUL in one of them
        raws = [t.encode("utf-8").partition(b"\0")[0] for t in texts]
    sizes = [len(raw) + 1 for raw in raws]
    counts = [(n + 3) & -4 for n in sizes]                       # each padded to 4 bytes
    end = 0
    if raws and not padded_last:
        counts[-1] = sizes[-1]
        end = sizes[-1] & 3
    return ("I%ds" * len(counts)) % tuple(counts), itertools.chain.from_iterable(zip(sizes, raws)), end


def write_diagnostic_array(sec: int, nanosec: int, frame_id: str, statuses) -> bytes:
    """A serialized DiagnosticArray of ``statuses``, each (level, name, message, hardware_id,
    values) with ``values`` (key, value) strings: what rclpy makes of the same message (padding
    zeroed), the strings up to a first NUL as rclpy takes them. UnicodeEncodeError for text UTF-8
    cannot hold (a lone surrogate: rclpy's serializer refuses it too), struct.error for a level
    that is not a byte or a stamp that is not (int32, uint32) (which rclpy's would wrap round)."""
    statuses = list(statuses)
    frame_fmt, frame_values, _ = _strings((frame_id,), True)
    formats, values = ["<4siI", frame_fmt, "I"], [ENCAPSULATION, sec, nanosec, *frame_values, len(statuses)]
    at = 0                  # bytes past a 4-byte boundary where the next status starts
    for level, name, message, hardware_id, pairs in statuses:
        pairs = list(pairs)
        head_fmt, head_values, _ = _strings((name, message, hardware_id), True)
        pairs_fmt, pairs_values, end = _strings(itertools.chain.from_iterable(pairs), False)
        formats += ["B", _PAD_FORMATS[-(at + 1) & 3], head_fmt, "I", pairs_fmt]
        values += [level, *head_values, len(pairs), *pairs_values]
        at = end if pairs else 0
    return struct.pack("".join(formats), *values)
