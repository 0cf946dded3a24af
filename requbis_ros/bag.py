"""ROS 2 bags (rosbag2, MCAP storage) without ROS tools: write them, look inside, export.

    python -m requbis_ros.bag info output/demo            # a bag directory or a .mcap file
    python -m requbis_ros.bag csv output/demo /snake_a/joint_states -o joints.csv
    python -m requbis_ros.bag recover killed_bag/ fixed_bag/   # a bag whose writer was killed

A bag is a directory with ``<name>.mcap`` and ``metadata.yaml`` (rosbag2's bag format,
version 9 as ROS 2 Jazzy writes it), so ``ros2 bag info/play DIR`` read it in a ROS
install and Foxglove opens the ``.mcap``. The MCAP file has the ``ros2`` profile: per
topic a channel (message encoding ``cdr``; metadata ``offered_qos_profiles``, the YAML
list of the publishers' QoS that ``ros2 bag play`` offers again, and ``topic_type_hash``)
and a schema per type (encoding ``ros2msg``: the complete ``.msg`` text,
:mod:`requbis_ros.msgdefs`); messages carry the receive time (log time) and the
publisher's send time (publish time), both wall-clock ns since the epoch; chunks are
zstd-compressed; a ``rosbag2`` metadata record repeats metadata.yaml, as rosbag2 does.

:class:`BagWriter` (no ROS import: the recorder node hands it serialized messages):

- refuses at start (:class:`BagError`, nothing written) a directory that cannot be
  created or written, or one that already holds this bag;
- writes a chunk every ``chunk_bytes`` of messages or when the caller calls
  :meth:`BagWriter.flush` (the recorder does every ``chunk_period``), and rewrites
  metadata.yaml after each chunk, so a writer killed mid-run leaves a file readable up to
  its last complete chunk and a metadata.yaml that names it (:func:`read_info` reads such
  a file to its end; ``recover`` writes a closed copy);
- never runs out of disk while writing: it keeps disk space allocated ahead of the file
  (``fallocate`` with KEEP_SIZE; ``statvfs`` where the file system cannot) for the chunk
  being built and the summary; when that space cannot be had, it stops (:attr:`stopped`
  says why), writes what it holds and the summary into the space it kept, closes the bag
  and gives the rest back: a bag stopped by a full disk is complete up to the stop.
"""

from __future__ import annotations

import argparse
import array
import csv
import ctypes
import errno
import io
import math
import os
import struct
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import yaml

METADATA = "metadata.yaml"
BAG_VERSION = 9  # rosbag2's metadata version of ROS 2 Jazzy
ROS_DISTRO = "jazzy"
INFINITE = {"sec": 9223372036, "nsec": 854775807}  # RMW_DURATION_INFINITE
_FALLOC_FL_KEEP_SIZE, _FALLOC_FL_PUNCH_HOLE = 0x01, 0x02


class BagError(Exception):
    """The bag cannot be written (refused before anything was written)."""


# --- QoS as rosbag2 writes it (metadata version 9) -------------------------------------

_HISTORY = {0: "system_default", 1: "keep_last", 2: "keep_all", 3: "unknown"}
_RELIABILITY = {0: "system_default", 1: "reliable", 2: "best_effort", 3: "unknown",
                4: "best_available"}
_DURABILITY = {0: "system_default", 1: "transient_local", 2: "volatile", 3: "unknown",
               4: "best_available"}
_LIVELINESS = {0: "system_default", 1: "automatic", 2: "manual_by_node", 3: "manual_by_topic",
               4: "unknown", 5: "best_available"}


def _duration(ns: int | None) -> dict:
    if ns is None or ns >= 2**63 - 1 or ns < 0:
        return dict(INFINITE)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def qos_dict(history: int, depth: int, reliability: int, durability: int, liveliness: int,
             deadline_ns=None, lifespan_ns=None, lease_ns=None,
             avoid_ros_namespace_conventions: bool = False) -> dict:
    """One offered QoS profile in rosbag2's metadata form (enum values as rmw numbers them)."""
    return {"history": _HISTORY.get(int(history), "unknown"), "depth": int(depth),
            "reliability": _RELIABILITY.get(int(reliability), "unknown"),
            "durability": _DURABILITY.get(int(durability), "unknown"),
            "deadline": _duration(deadline_ns), "lifespan": _duration(lifespan_ns),
            "liveliness": _LIVELINESS.get(int(liveliness), "unknown"),
            "liveliness_lease_duration": _duration(lease_ns),
            "avoid_ros_namespace_conventions": bool(avoid_ros_namespace_conventions)}


class _Dumper(yaml.SafeDumper):
    def ignore_aliases(self, data) -> bool:  # every QoS written out, no &id anchors
        return True


def _dump(data) -> str:
    return yaml.dump(data, Dumper=_Dumper, default_flow_style=False, sort_keys=False)


# --- disk space kept ahead of the file ------------------------------------------------


class _Space:
    """Keeps ``reserve`` bytes of disk allocated past the end of the file."""

    def __init__(self, fd: int, path: Path):
        self.fd, self.path = fd, path
        self.allocated = 0  # file offset up to which blocks are allocated
        self.mode = "fallocate"
        try:
            self._libc = ctypes.CDLL(None, use_errno=True)
            self._libc.fallocate.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int64,
                                             ctypes.c_int64]
        except (OSError, AttributeError):
            self.mode = "statvfs"

    def _fallocate(self, mode: int, offset: int, length: int) -> int:
        if self._libc.fallocate(self.fd, mode, offset, length) == 0:
            return 0
        return ctypes.get_errno()

    def ensure(self, end: int) -> bool:
        """Space for the file to grow to ``end``: True if it is there (kept for us)."""
        if self.mode == "fallocate":
            if end <= self.allocated:
                return True
            err = self._fallocate(_FALLOC_FL_KEEP_SIZE, self.allocated, end - self.allocated)
            if err == 0:
                self.allocated = end
                return True
            if err not in (errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                return False  # ENOSPC, EDQUOT, EFBIG, ...
            self.mode = "statvfs"  # this file system cannot: look at the free space
        st = os.statvfs(self.path.parent)
        size = os.fstat(self.fd).st_size
        return st.f_bavail * st.f_frsize >= max(0, end - size)

    def release(self, size: int) -> None:
        """Give back what was allocated past ``size`` (the final length of the file)."""
        if self.mode == "fallocate" and self.allocated > size:
            self._fallocate(_FALLOC_FL_KEEP_SIZE | _FALLOC_FL_PUNCH_HOLE, size,
                            self.allocated - size)
        try:
            os.ftruncate(self.fd, size)
        except OSError:
            pass
        self.allocated = size


def check_directory(directory: str | os.PathLike) -> Path:
    """Create ``directory`` if needed and check that files can be written in it."""
    path = Path(directory).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise BagError(f"cannot create the bag directory {path}: {e.strerror or e}") from None
    if not path.is_dir():
        raise BagError(f"{path} is not a directory")
    probe = path / f".requbis-write-test-{os.getpid()}"
    try:
        with open(probe, "wb") as f:
            f.write(b"x")
        probe.unlink()
    except OSError as e:
        raise BagError(f"cannot write in the bag directory {path}: {e.strerror or e}") from None
    return path


# --- the MCAP file -------------------------------------------------------------------


class _McapFile:
    """A chunked MCAP writer (MCAP spec v0) whose per-message path is one struct.pack.

    ``mcap.writer.Writer`` spends about 40 us of Python per message (measured here); the
    recorder takes about a thousand a second, so messages are packed here and the
    ``mcap`` record classes write everything else (header, schemas, channels, metadata,
    summary). Schemas and channels go to the data section when registered (a reader of a
    file cut off anywhere has them before their messages); chunks are written only by
    :meth:`flush_chunk`.
    """

    _MSG = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish

    def __init__(self, stream, compression: str, library: str):
        from mcap.data_stream import RecordBuilder
        from mcap.records import Header

        self.stream, self.compression = stream, compression
        if compression == "zstd":
            import zstandard

            self._compress = zstandard.ZstdCompressor(level=3).compress
        elif compression == "lz4":
            import lz4.frame

            self._compress = lz4.frame.compress
        else:
            self._compress = None
        self._rb = RecordBuilder
        self.schemas, self.channels, self.metadata_indexes, self.chunk_indexes = [], [], [], []
        self.channel_counts: dict[int, int] = {}
        self.message_count = 0
        self.start_ns = self.end_ns = 0
        self._chunk = bytearray()
        self._index: dict[int, array.array] = {}
        self._chunk_start = self._chunk_end = 0
        stream.write(b"\x89MCAP0\r\n")
        self._record(Header(profile="ros2", library=library))

    def _record(self, record) -> tuple[int, int]:
        b = self._rb()
        record.write(b)
        data = b.end()
        offset = self.stream.tell()
        self.stream.write(data)
        return offset, len(data)

    def add_schema(self, name: str, data: bytes) -> int:
        from mcap.records import Schema

        schema = Schema(id=len(self.schemas) + 1, name=name, encoding="ros2msg", data=data)
        self._record(schema)
        self.schemas.append(schema)
        return schema.id

    def add_channel(self, topic: str, schema_id: int, metadata: dict) -> int:
        from mcap.records import Channel

        channel = Channel(id=len(self.channels) + 1, topic=topic, message_encoding="cdr",
                          schema_id=schema_id, metadata=metadata)
        self._record(channel)
        self.channels.append(channel)
        self.channel_counts[channel.id] = 0
        return channel.id

    def add_message(self, channel_id: int, sequence: int, log_ns: int, publish_ns: int,
                    data: bytes) -> None:
        chunk = self._chunk
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = array.array("Q")
        index.append(log_ns)
        index.append(len(chunk))
        chunk += self._MSG.pack(0x05, 22 + len(data), channel_id, sequence, log_ns, publish_ns)
        chunk += data
        self.channel_counts[channel_id] += 1
        if not self._chunk_start or log_ns < self._chunk_start:
            self._chunk_start = log_ns
        if log_ns > self._chunk_end:
            self._chunk_end = log_ns

    @property
    def pending(self) -> int:
        return len(self._chunk)

    def flush_chunk(self) -> None:
        """Write the chunk being built (if any) and its message indexes."""
        from mcap.records import ChunkIndex

        if not self._chunk:
            return
        raw = bytes(self._chunk)
        data = self._compress(raw) if self._compress else raw
        comp = self.compression.encode()
        header = struct.pack("<QQQI", self._chunk_start, self._chunk_end, len(raw),
                             zlib.crc32(raw)) + struct.pack("<I", len(comp)) + comp \
            + struct.pack("<Q", len(data))
        start = self.stream.tell()
        self.stream.write(struct.pack("<BQ", 0x06, len(header) + len(data)) + header)
        self.stream.write(data)
        chunk_length = self.stream.tell() - start
        offsets, index_start = {}, self.stream.tell()
        for cid in sorted(self._index):
            entries = self._index[cid]
            if sys.byteorder != "little":
                entries.byteswap()
            body = entries.tobytes()
            offsets[cid] = self.stream.tell()
            self.stream.write(struct.pack("<BQHI", 0x07, 6 + len(body), cid, len(body)) + body)
        self.chunk_indexes.append(ChunkIndex(
            message_start_time=self._chunk_start, message_end_time=self._chunk_end,
            chunk_start_offset=start, chunk_length=chunk_length,
            message_index_offsets=offsets, message_index_length=self.stream.tell() - index_start,
            compression=self.compression, compressed_size=len(data),
            uncompressed_size=len(raw)))
        n = sum(len(v) // 2 for v in self._index.values())
        self.message_count += n
        if not self.start_ns or self._chunk_start < self.start_ns:
            self.start_ns = self._chunk_start
        self.end_ns = max(self.end_ns, self._chunk_end)
        self._chunk = bytearray()
        self._index = {}
        self._chunk_start = self._chunk_end = 0

    def add_metadata(self, name: str, data: dict) -> None:
        from mcap.records import Metadata, MetadataIndex

        offset, length = self._record(Metadata(name=name, metadata=data))
        self.metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def finish(self) -> None:
        """The rest of the messages, then the summary and the footer."""
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset

        self.flush_chunk()
        self._record(DataEnd(data_section_crc=0))
        summary_start = self.stream.tell()
        groups = []
        for opcode, records in ((0x03, self.schemas), (0x04, self.channels)):
            start = self.stream.tell()
            for r in records:
                self._record(r)
            groups.append((opcode, start, self.stream.tell() - start))
        start = self.stream.tell()
        self._record(Statistics(
            message_count=self.message_count, schema_count=len(self.schemas),
            channel_count=len(self.channels), attachment_count=0,
            metadata_count=len(self.metadata_indexes), chunk_count=len(self.chunk_indexes),
            message_start_time=self.start_ns, message_end_time=self.end_ns,
            channel_message_counts=dict(self.channel_counts)))
        groups.append((0x0B, start, self.stream.tell() - start))
        for opcode, records in ((0x08, self.chunk_indexes), (0x0D, self.metadata_indexes)):
            if records:
                start = self.stream.tell()
                for r in records:
                    self._record(r)
                groups.append((opcode, start, self.stream.tell() - start))
        offsets_start = self.stream.tell()
        for opcode, start, length in groups:
            self._record(SummaryOffset(group_opcode=opcode, group_start=start,
                                       group_length=length))
        self._record(Footer(summary_start=summary_start, summary_offset_start=offsets_start,
                            summary_crc=0))
        self.stream.write(b"\x89MCAP0\r\n")


# --- writing --------------------------------------------------------------------------


@dataclass
class _Topic:
    id: int
    name: str
    type: str
    qos: list
    type_hash: str
    count: int = 0  # messages given to the writer
    flushed: int = 0  # of them, in chunks on disk


@dataclass
class BagSummary:
    path: str  # the .mcap file
    directory: str
    bytes: int
    messages: int
    counts: dict = field(default_factory=dict)  # topic -> messages in the bag
    start_ns: int = 0
    end_ns: int = 0
    stopped: str = ""  # why the writer stopped before close ("" = closed normally)

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) * 1e-9


class BagWriter:
    """One rosbag2 bag of one MCAP file (see the module doc)."""

    def __init__(self, directory: str | os.PathLike, name: str = "run", *,
                 chunk_bytes: int = 1 << 20, compression: str = "zstd",
                 library: str = "requbis_ros recorder"):
        if not name or "/" in name or name.startswith("."):
            raise BagError(f"bad bag file name {name!r}")
        if chunk_bytes < 1024:
            raise BagError(f"chunk_bytes must be >= 1024, got {chunk_bytes}")
        if compression not in ("zstd", "lz4", "none"):
            raise BagError(f"compression must be zstd, lz4 or none, got {compression!r}")
        self.directory = check_directory(directory)
        self.path = self.directory / f"{name}.mcap"
        for existing in (self.path, self.directory / METADATA):
            if existing.exists():
                raise BagError(f"{existing} exists: record into another directory or remove "
                               "the old bag")
        self.chunk_bytes = int(chunk_bytes)
        self.compression = "" if compression == "none" else compression
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except OSError as e:
            raise BagError(f"cannot create {self.path}: {e.strerror or e}") from None
        self._raw = io.FileIO(fd, "wb", closefd=True)
        self._stream = io.BufferedWriter(self._raw, buffer_size=1 << 16)
        self._space = _Space(fd, self.path)
        self.topics: dict[str, _Topic] = {}
        self._schemas: dict[str, int] = {}
        self._schema_bytes = 0
        self._pending = 0  # bytes of messages in the chunk being built
        self._chunks = 0
        self.start_ns = self.end_ns = 0  # log times of the messages given
        self._flushed_start = self._flushed_end = 0
        self.stopped = ""  # the reason the writer stopped taking messages
        self.closed = False
        self.dropped = 0  # messages given after the writer stopped
        self._writer = _McapFile(self._stream, self.compression, library)
        if not self._space.ensure(self._reserve()):
            self._abort()
            raise BagError(f"not enough free disk space for a bag in {self.directory} "
                           f"(it keeps {self._reserve() / 1e6:.1f} MB ahead)")
        self._write_metadata(flushed=True)

    # -- size bookkeeping --

    def _summary_estimate(self) -> int:
        n = len(self.topics)
        return (2 * self._schema_bytes + n * 2048 + (self._chunks + 2) * (160 + 24 * n)
                + 3 * (4096 + 600 * n) + 65536)

    def _reserve(self) -> int:
        """Bytes the file may still need: the chunk being built (at most chunk_bytes and a
        message), its message index, and the summary."""
        return self._stream.tell() + 2 * self.chunk_bytes + (1 << 20) + self._summary_estimate()

    # -- the interface --

    def add_topic(self, topic: str, type_name: str, definition: str,
                  qos_profiles: list[dict] | None = None, type_hash: str = "") -> int:
        """Register a topic (once); returns its id for :meth:`write`."""
        if topic in self.topics:
            t = self.topics[topic]
            if t.type != type_name:
                raise ValueError(f"{topic} is already in the bag as {t.type}, not {type_name}")
            return t.id
        if type_name not in self._schemas:
            data = definition.encode()
            self._schemas[type_name] = self._writer.add_schema(type_name, data)
            self._schema_bytes += len(data) + len(type_name) + 32
        qos = list(qos_profiles or [])
        cid = self._writer.add_channel(
            topic, self._schemas[type_name],
            {"offered_qos_profiles": _dump(qos) if qos else "", "topic_type_hash": type_hash})
        self.topics[topic] = _Topic(cid, topic, type_name, qos, type_hash)
        self._by_id = {t.id: t for t in self.topics.values()}
        return cid

    def write(self, topic_id: int, data: bytes, log_ns: int, publish_ns: int,
              sequence: int = 0) -> bool:
        """Add one serialized message; False if the writer has stopped (counted dropped)."""
        if self.stopped:
            self.dropped += 1
            return False
        topic = self._by_id[topic_id]
        size = len(data) + 48
        if self._pending and self._pending + size > self.chunk_bytes:
            self.flush()  # chunks stay within chunk_bytes (the space kept ahead)
            if self.stopped:
                self.dropped += 1
                return False
        if size > self.chunk_bytes and not self._space.ensure(self._reserve() + size):
            self.stop(f"disk full: no space for a message of {size / 1e6:.1f} MB")
            self.dropped += 1
            return False
        self._writer.add_message(topic_id, sequence & 0xFFFFFFFF, log_ns, publish_ns, data)
        topic.count += 1
        if not self.start_ns or log_ns < self.start_ns:
            self.start_ns = log_ns
        self.end_ns = max(self.end_ns, log_ns)
        self._pending += size
        return True

    def flush(self) -> None:
        """Write the chunk being built (and metadata.yaml); stop if the disk is full."""
        if self.stopped or self._pending == 0:
            return
        try:
            # the space for this chunk and the summary was kept at the last flush
            self._writer.flush_chunk()
            self._stream.flush()
            self._chunks += 1
            self._pending = 0
            for t in self.topics.values():
                t.flushed = t.count
            self._flushed_start, self._flushed_end = self.start_ns, self.end_ns
        except OSError as e:
            self._failed(e)
            return
        if not self._space.ensure(self._reserve()):
            st = os.statvfs(self.directory)
            self.stop(f"disk full: {st.f_bavail * st.f_frsize / 1e6:.1f} MB free in "
                      f"{self.directory}, the bag needs {self._reserve() / 1e6:.1f} MB ahead")
            return
        try:
            self._write_metadata(flushed=True)
        except OSError as e:  # its own bytes, beside the space kept in the bag: on a disk
            # that fills just then the bag is closed in that space, metadata.yaml after it
            full = e.errno in (errno.ENOSPC, errno.EDQUOT)
            self.stop(("disk full: " if full else "") + f"cannot write {METADATA}: "
                      f"{e.strerror or e}")

    def stop(self, reason: str) -> BagSummary:
        """Stop taking messages and close the bag (``reason`` is kept in :attr:`stopped`)."""
        if not self.closed:
            self.close()
            self.stopped = reason + (f"; then {self.stopped}" if self.stopped else "")
        return self.summary()

    def close(self) -> BagSummary:
        """Write the rest and the summary, give back the kept space, write metadata.yaml."""
        if self.closed:
            return self.summary()
        self.closed = True
        try:
            info = self._metadata(flushed=False)
            self._writer.add_metadata("rosbag2", {"serialized_metadata": _dump(info).strip(),
                                                  "ROS_DISTRO": ROS_DISTRO})
            self._writer.finish()
            self._stream.flush()
            for t in self.topics.values():
                t.flushed = t.count
            self._flushed_start, self._flushed_end = self.start_ns, self.end_ns
            size = self._raw.tell()
            self._space.release(size)
            os.fsync(self._raw.fileno())
        except OSError as e:
            self._failed(e)
            return self.summary()
        finally:
            try:
                self._stream.close()
            except OSError:
                pass
        self._write_metadata(flushed=True)
        if not self.stopped:
            self.stopped = ""
        return self.summary()

    def _failed(self, e: OSError) -> None:
        """A write failed although the space was kept (e.g. an I/O error): the file stays
        as it is, readable up to its last complete chunk."""
        self.stopped = (f"write failed: {e.strerror or e}; the bag is not closed: readable up to "
                        f"its last complete chunk (python -m requbis_ros.bag recover)")
        self.closed = True
        try:
            self._stream.close()
        except OSError:
            pass

    def _abort(self) -> None:
        try:
            self._stream.close()
        except OSError:
            pass
        try:
            self.path.unlink()
        except OSError:
            pass

    def summary(self) -> BagSummary:
        try:
            size = self.path.stat().st_size
        except OSError:
            size = 0
        return BagSummary(str(self.path), str(self.directory), size,
                          sum(t.flushed for t in self.topics.values()),
                          {t.name: t.flushed for t in self.topics.values()},
                          self._flushed_start, self._flushed_end, self.stopped)

    # -- metadata.yaml --

    def _metadata(self, flushed: bool) -> dict:
        counts = {t.name: (t.flushed if flushed else t.count) for t in self.topics.values()}
        start, end = ((self._flushed_start, self._flushed_end) if flushed
                      else (self.start_ns, self.end_ns))
        return self._metadata_of(counts, start, max(0, end - start), sum(counts.values()))

    def _metadata_of(self, counts: dict, start: int, duration: int, total: int) -> dict:
        return {
            "version": BAG_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": total,
            "topics_with_message_count": [
                {"topic_metadata": {"name": t.name, "type": t.type,
                                    "serialization_format": "cdr",
                                    "offered_qos_profiles": t.qos,
                                    "type_description_hash": t.type_hash},
                 "message_count": counts[t.name]} for t in self.topics.values()],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.path.name],
            "files": [{"path": self.path.name,
                       "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": total}],
            "custom_data": {"writer": "requbis_ros.bag", "chunk_compression": self.compression},
            "ros_distro": ROS_DISTRO,
        }

    def _write_metadata(self, flushed: bool) -> None:
        """metadata.yaml; the YAML is dumped once per set of topics (PyYAML takes tens of
        ms for it) and the numbers are filled into that text."""
        names = [t.name for t in self.topics.values()]
        if getattr(self, "_template_names", None) != names:
            base = 9_100_000_000_000_000_000
            sentinel = {n: base + 3 + i for i, n in enumerate(names)}
            self._template = _dump({"rosbag2_bagfile_information": self._metadata_of(
                sentinel, base, base + 1, base + 2)})
            self._sentinels = [(str(base + 3 + i), n) for i, n in enumerate(names)]
            self._base = base
            self._template_names = names
        counts = {t.name: (t.flushed if flushed else t.count) for t in self.topics.values()}
        start, end = ((self._flushed_start, self._flushed_end) if flushed
                      else (self.start_ns, self.end_ns))
        text = self._template
        for key, name in reversed(self._sentinels):  # longest numbers first: no prefixes
            text = text.replace(key, str(counts[name]))
        text = (text.replace(str(self._base + 2), str(sum(counts.values())))
                .replace(str(self._base + 1), str(max(0, end - start)))
                .replace(str(self._base), str(start)))
        tmp = self.directory / f".{METADATA}.tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, self.directory / METADATA)


# --- reading --------------------------------------------------------------------------


@dataclass
class TopicInfo:
    name: str
    type: str
    count: int = 0
    first_ns: int = 0
    last_ns: int = 0


@dataclass
class BagInfo:
    path: str
    bytes: int
    closed: bool  # the file has its summary (the writer closed it)
    topics: dict  # name -> TopicInfo
    start_ns: int = 0
    end_ns: int = 0
    read_bytes: int = 0  # unclosed: how far the file could be read
    note: str = ""

    @property
    def messages(self) -> int:
        return sum(t.count for t in self.topics.values())

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) * 1e-9


def mcap_path(path: str | os.PathLike) -> Path:
    """The .mcap file of a bag directory (from its metadata.yaml, else the only one) or
    the file itself."""
    p = Path(path)
    if p.is_dir():
        meta = p / METADATA
        if meta.is_file():
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
            files = info.get("relative_file_paths") or []
            if len(files) != 1:
                raise ValueError(f"{meta}: expected one file, got {files}")
            return p / files[0]
        found = sorted(p.glob("*.mcap"))
        if len(found) != 1:
            raise ValueError(f"{p}: no metadata.yaml and {len(found)} .mcap files")
        return found[0]
    if not p.is_file():
        raise FileNotFoundError(f"no bag at {p}")
    return p


def _stream_records(f):
    """The records of an MCAP file from its start, to its end or to where it breaks off;
    yields them, then returns (bytes read in full, why it stopped or '')."""
    from mcap.stream_reader import StreamReader

    reader = StreamReader(f, skip_magic=False, emit_chunks=False)
    try:
        yield from reader.records
    except Exception as e:  # noqa: BLE001 - a truncated or damaged tail: report it
        return f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
    return ""


def read_info(path: str | os.PathLike) -> BagInfo:
    """Topics, counts and times of a bag; a bag whose writer did not close it is read
    record by record up to where it breaks off (``note`` says what is missing)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap.records import Channel, Footer, Message, Schema

    file = mcap_path(path)
    size = file.stat().st_size
    with open(file, "rb") as f:
        summary = None
        try:
            summary = make_reader(f).get_summary()
        except (McapError, ValueError, EOFError, OSError, Exception):  # noqa: BLE001
            summary = None
        if summary is not None and summary.statistics is not None:
            schemas = summary.schemas
            topics = {}
            for cid, ch in summary.channels.items():
                sch = schemas.get(ch.schema_id)
                topics[ch.topic] = TopicInfo(ch.topic, sch.name if sch else "",
                                             summary.statistics.channel_message_counts.get(cid, 0))
            st = summary.statistics
            return BagInfo(str(file), size, True, topics, st.message_start_time,
                           st.message_end_time, size)
        f.seek(0)
        schemas, channels, topics = {}, {}, {}
        start = end = 0
        gen = _stream_records(f)
        why = ""
        footer = False
        while True:
            try:
                rec = next(gen)
            except StopIteration as stop:
                why = stop.value or ""
                break
            if isinstance(rec, Schema):
                schemas[rec.id] = rec.name
            elif isinstance(rec, Channel):
                channels[rec.id] = rec.topic
                topics.setdefault(rec.topic, TopicInfo(rec.topic, schemas.get(rec.schema_id, "")))
            elif isinstance(rec, Message):
                t = topics[channels[rec.channel_id]]
                t.count += 1
                t.first_ns = rec.log_time if not t.first_ns else min(t.first_ns, rec.log_time)
                t.last_ns = max(t.last_ns, rec.log_time)
                start = rec.log_time if not start else min(start, rec.log_time)
                end = max(end, rec.log_time)
            elif isinstance(rec, Footer):
                footer = True
        note = ("not closed by its writer (no summary): read record by record"
                + (f"; it breaks off after the last complete record ({why})" if why else ""))
        if footer:
            note = "closed, but its summary could not be read: read record by record"
        return BagInfo(str(file), size, False, topics, start, end, f.tell(), note)


def iter_messages(path: str | os.PathLike, topics=None):
    """(topic, log_ns, publish_ns, decoded message) in the file's order, decoded from the
    bag's own schemas (mcap_ros2); also from a bag that was not closed."""
    from mcap.records import Channel, Message, Schema
    from mcap_ros2.decoder import DecoderFactory

    factory = DecoderFactory()
    wanted = set(topics) if topics else None
    file = mcap_path(path)
    with open(file, "rb") as f:
        schemas, channels, decoders = {}, {}, {}
        for rec in _stream_records(f):
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels[rec.channel_id]
                if wanted is not None and ch.topic not in wanted:
                    continue
                dec = decoders.get(ch.id)
                if dec is None:
                    dec = decoders[ch.id] = factory.decoder_for(ch.message_encoding,
                                                                schemas[ch.schema_id])
                yield ch.topic, rec.log_time, rec.publish_time, dec(rec.data)


def flatten(msg, prefix: str = "") -> dict:
    """A decoded message as {'header.stamp.sec': 1, 'position.0': 0.1, ...}."""
    out: dict = {}
    slots = getattr(msg, "__slots__", None)
    if slots is not None and not isinstance(msg, (str, bytes)):
        for name in slots:
            out.update(flatten(getattr(msg, name), f"{prefix}{name}."))
        return out
    if isinstance(msg, (list, tuple)) or hasattr(msg, "tolist"):
        items = msg.tolist() if hasattr(msg, "tolist") else msg
        for i, item in enumerate(items):
            out.update(flatten(item, f"{prefix}{i}."))
        return out
    if isinstance(msg, bytes):
        msg = msg.hex()
    out[prefix.rstrip(".")] = msg
    return out


def export_csv(path: str | os.PathLike, topic: str, out) -> int:
    """Write one topic as CSV (log and publish time in s, then every field); returns rows."""
    rows = []
    for _, log_ns, pub_ns, msg in iter_messages(path, [topic]):
        row = {"log_time_s": f"{log_ns * 1e-9:.9f}", "publish_time_s": f"{pub_ns * 1e-9:.9f}"}
        row.update(flatten(msg))
        rows.append(row)
    if not rows:
        names = sorted(read_info(path).topics)
        if topic not in names:
            raise ValueError(f"no topic {topic} in the bag; topics: {', '.join(names)}")
    columns: dict = {}
    for row in rows:
        for key in row:
            columns.setdefault(key, None)
    writer = csv.DictWriter(out, fieldnames=list(columns), restval="")
    writer.writeheader()
    writer.writerows(rows)
    return len(rows)


def recover(src: str | os.PathLike, dst_dir: str | os.PathLike, name: str = "run") -> BagSummary:
    """A closed copy of a bag (e.g. one whose writer was killed): every message up to
    where the file breaks off, with its topics' types, definitions and QoS."""
    from mcap.records import Channel, Message, Schema

    file = mcap_path(src)
    out = BagWriter(dst_dir, name, library="requbis_ros.bag recover")
    with open(file, "rb") as f:
        schemas, ids = {}, {}
        for rec in _stream_records(f):
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                sch = schemas.get(rec.schema_id)
                qos = yaml.safe_load(rec.metadata.get("offered_qos_profiles") or "[]") or []
                ids[rec.id] = out.add_topic(rec.topic, sch.name if sch else "",
                                            sch.data.decode() if sch else "", qos,
                                            rec.metadata.get("topic_type_hash", ""))
            elif isinstance(rec, Message):
                out.write(ids[rec.channel_id], rec.data, rec.log_time, rec.publish_time,
                          rec.sequence)
    return out.close()


# --- the command line -----------------------------------------------------------------


def _fmt_time(ns: int) -> str:
    if not ns:
        return "-"
    ms = ns % 10**9 // 10**6
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(ns * 1e-9)) + f".{ms:03d}"


def print_info(info: BagInfo, out=sys.stdout) -> None:
    print(f"file:     {info.path}", file=out)
    print(f"size:     {info.bytes / 1e6:.2f} MB" + ("" if info.closed else
          f" (read {info.read_bytes / 1e6:.2f} MB)"), file=out)
    print(f"closed:   {'yes' if info.closed else 'no: ' + info.note}", file=out)
    print(f"start:    {_fmt_time(info.start_ns)}", file=out)
    print(f"end:      {_fmt_time(info.end_ns)}", file=out)
    print(f"duration: {info.duration_s:.3f} s", file=out)
    print(f"messages: {info.messages}", file=out)
    width = max([len(t) for t in info.topics] + [5])
    print(f"\n{'topic':<{width}}  {'count':>8}  {'rate/s':>8}  type", file=out)
    for name in sorted(info.topics):
        t = info.topics[name]
        rate = t.count / info.duration_s if info.duration_s > 0 else math.nan
        print(f"{name:<{width}}  {t.count:>8}  {rate:>8.1f}  {t.type}", file=out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m requbis_ros.bag", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("info", help="topics, counts, duration")
    p.add_argument("bag", help="a bag directory or its .mcap file")
    p = sub.add_parser("csv", help="one topic as CSV")
    p.add_argument("bag")
    p.add_argument("topic")
    p.add_argument("-o", "--output", help="CSV file (default, or -: standard output)")
    p = sub.add_parser("recover", help="a closed copy of a bag whose writer did not close it")
    p.add_argument("bag")
    p.add_argument("out_dir")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "info":
            print_info(read_info(args.bag))
        elif args.cmd == "csv":
            if args.output and args.output != "-":
                with open(args.output, "w", newline="", encoding="utf-8") as f:
                    n = export_csv(args.bag, args.topic, f)
                print(f"{n} messages of {args.topic} written to {args.output}", file=sys.stderr)
            else:
                export_csv(args.bag, args.topic, sys.stdout)
        elif args.cmd == "recover":
            s = recover(args.bag, args.out_dir)
            print(f"{s.messages} messages of {len(s.counts)} topics written to {s.path}")
    except (OSError, ValueError, BagError) as e:
        print(f"bag: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
