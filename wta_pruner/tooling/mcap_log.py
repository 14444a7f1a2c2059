"""
rosbag2-style MCAP logs: profile ros2, ros2msg schemas, CDR messages, QoS metadata.

:class:`LogWriter` writes what ``ros2 bag record -s mcap`` writes (schemas from the
installed .msg files, see :mod:`wta_pruner.tooling.schemas`); :class:`LogReader` reads such
files, from us or from rosbag2, and turns every malformed or truncated file into one
:class:`LogError` with a one-line message.

A chunk is decompressed only up to :data:`MAX_CHUNK_BYTES` (what it declares, and
no further whatever its compressed stream holds): a larger chunk is skipped and counted
(:attr:`LogReader.skipped_chunks`), so a small file cannot make a tool hold gigabytes.
"""

from dataclasses import dataclass
import heapq
import io
import os
from typing import Iterable, Iterator, Optional

from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk, StreamReader
from mcap.writer import CompressionType, Writer
from rclpy.serialization import deserialize_message, serialize_message

from wta_pruner.tooling import schemas

LIBRARY = 'wta_pruner'
# Where the clock of every log the tools write starts (the demo's simulation and the
# forecast logs): a fixed stamp, so the same input gives the same log.
LOG_START_NS = 1_700_000_000 * 10 ** 9
# Decompressed bytes of one chunk: above the largest message the node accepts (256
# agents of K = T = 128 with covariances, 84 MB), far above a rosbag2 chunk (768 KiB).
MAX_CHUNK_BYTES = 128 << 20
# A duration that rosbag2 (Jazzy) writes for "infinite".
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}


# What a difference in the forecast or track positions means: a log of before the offsets.
_OLD_LAYOUT_HINT = ('; a log of the old layout, positions in the frame as float32: this '
                    'version has offsets from current_pose and float64 track positions, so '
                    'write the log again with it (wta_pruner simulate, forecast)')


class LogError(Exception):
    """A log that cannot be read or written; the message is one line for the user."""


# The mcap library raises what its parsers meet on damaged bytes: its own McapError,
# but also zstandard.ZstdError, lz4 errors, struct.error, KeyError, ValueError, EOFError
# and more. Every exception while parsing a file is a damaged file.
_PARSE_ERRORS = Exception


def qos_profiles_yaml(reliable: bool = True, depth: int = 1, transient_local: bool = False) -> str:
    """Format ``offered_qos_profiles`` channel metadata in rosbag2 Jazzy's YAML style."""
    def duration(name):
        return f'  {name}:\n    sec: {_INFINITE["sec"]}\n    nsec: {_INFINITE["nsec"]}\n'
    return (
        '- history: keep_last\n'
        f'  depth: {depth}\n'
        f'  reliability: {"reliable" if reliable else "best_effort"}\n'
        f'  durability: {"transient_local" if transient_local else "volatile"}\n'
        + duration('deadline') + duration('lifespan')
        + '  liveliness: automatic\n' + duration('liveliness_lease_duration')
        + '  avoid_ros_namespace_conventions: false\n'
    )


def _bounded_decompress(chunk: Chunk) -> bytes:
    """Decompress a chunk's data, never to more than one byte past what it declares."""
    limit = chunk.uncompressed_size + 1
    if chunk.compression == 'zstd':
        import zstandard
        with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(chunk.data)) as source:
            parts, size = [], 0
            while size < limit:
                part = source.read(min(limit - size, 1 << 20))
                if not part:
                    break
                parts.append(part)
                size += len(part)
        return b''.join(parts)
    if chunk.compression == 'lz4':
        import lz4.frame
        return lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=limit)
    if chunk.compression == '':
        return chunk.data
    raise ValueError(f'unknown chunk compression {chunk.compression!r}')


@dataclass(frozen=True)
class LogMessage:
    """One message of a log: its topic, type, CDR bytes and times (ns)."""

    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int

    def decode(self):
        """Deserialize into an instance of the type's ROS Python class."""
        return deserialize_message(self.data, schemas.message_class(self.type_name))


class LogWriter:
    """Write messages to a new rosbag2-style MCAP file; use as a context manager."""

    def __init__(self, path: str, compression: str = 'zstd') -> None:
        directory = os.path.dirname(os.path.abspath(path))
        os.makedirs(directory, exist_ok=True)
        try:
            self._stream = open(path, 'wb')
        except OSError as error:
            raise LogError(f'{path}: cannot write ({error.strerror})') from error
        self.path = path
        kinds = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                 'none': CompressionType.NONE}
        self._writer = Writer(self._stream, compression=kinds[compression])
        self._writer.start(profile='ros2', library=LIBRARY)
        self._schemas = {}
        self._channels = {}
        self._sequence = 0
        self.counts = {}

    def channel(self, topic: str, type_name: str, qos_yaml: Optional[str] = None) -> int:
        """Return the channel id of ``topic``; register schema and channel on first use."""
        key = (topic, type_name)
        if key in self._channels:
            return self._channels[key]
        name = schemas.full_type_name(type_name)
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(
                name=name, encoding='ros2msg',
                data=schemas.ros2msg_schema(name).encode('utf-8'))
        metadata = {'offered_qos_profiles': qos_yaml or qos_profiles_yaml(),
                    'topic_type_hash': schemas.type_hash(name)}
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding='cdr', schema_id=self._schemas[name],
            metadata=metadata)
        self._channels[key] = channel_id
        return channel_id

    def write_serialized(self, topic: str, type_name: str, data: bytes, log_time_ns: int,
                         publish_time_ns: Optional[int] = None,
                         qos_yaml: Optional[str] = None) -> None:
        """Append CDR bytes received at ``log_time_ns`` (sent at ``publish_time_ns``)."""
        channel_id = self.channel(topic, type_name, qos_yaml)
        self._sequence += 1
        self._writer.add_message(
            channel_id=channel_id, log_time=int(log_time_ns), data=bytes(data),
            publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
            sequence=self._sequence)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def write(self, topic: str, message, log_time_ns: int,
              publish_time_ns: Optional[int] = None) -> None:
        """Serialize a ROS message and append it."""
        self.write_serialized(topic, schemas.type_name_of(message), serialize_message(message),
                              log_time_ns, publish_time_ns)

    def close(self) -> None:
        """Write the summary and footer, and close the file."""
        if self._stream.closed:
            return
        self._writer.finish()
        self._stream.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.close()


class LogReader:
    """Read a rosbag2-style MCAP file; every read error becomes a :class:`LogError`."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._skipped = {}  # chunks over MAX_CHUNK_BYTES left out of messages(): size by key
        if not os.path.isfile(path):
            raise LogError(f'{path}: {self._not_a_file(path)}')
        try:
            with open(path, 'rb') as stream:
                reader = make_reader(stream)
                header = reader.get_header()
                summary = reader.get_summary()
            if summary is not None:
                self._read_summary(summary)
        except _PARSE_ERRORS as error:
            raise LogError(f'{path}: not a readable MCAP file ({self._describe(error)})') from None
        if summary is None:
            raise LogError(f'{path}: MCAP file has no summary (truncated or still being written)')
        self.profile = header.profile

    def _read_summary(self, summary) -> None:
        self._summary = summary
        self._channels = {}
        self._schema_differences = {}
        for channel in summary.channels.values():
            schema = summary.schemas.get(channel.schema_id)
            if channel.message_encoding != 'cdr' or schema is None:
                continue
            type_name = schemas.full_type_name(schema.name)
            self._channels[channel.topic] = type_name
            difference = self._schema_difference(schema, type_name)
            if difference:
                self._schema_differences[channel.topic] = difference
        self.message_counts = {}
        if summary.statistics is not None:
            for channel_id, count in summary.statistics.channel_message_counts.items():
                topic = summary.channels[channel_id].topic
                self.message_counts[topic] = self.message_counts.get(topic, 0) + count

    @staticmethod
    def _not_a_file(path: str) -> str:
        if os.path.isdir(path):
            return 'is a directory, not an MCAP file'
        if os.path.exists(path):  # a FIFO, device or socket, such as /dev/stdin on a pipe
            return ('not a regular file (MCAP logs are read by seeking: save a pipe or '
                    'device to a file first)')
        return 'no such file'

    @staticmethod
    def _schema_difference(schema, type_name: str) -> Optional[str]:
        # Messages are decoded with the installed type: a log written with other fields
        # would be read as garbage, or fail inside rclpy with no useful reason.
        if schema.encoding != 'ros2msg':
            return None
        try:
            return schemas.schema_difference(
                bytes(schema.data).decode('utf-8', errors='replace'), type_name)
        except schemas.UnknownMessageType:
            return None  # not installed: refused when something needs its class

    @staticmethod
    def _describe(error: Exception) -> str:
        text = str(error).strip().splitlines()
        return f'{type(error).__name__}: {text[0]}' if text else type(error).__name__

    @property
    def topics(self) -> dict:
        """Map topic name to 'pkg/msg/Type' for every CDR channel."""
        return dict(self._channels)

    def messages(self, topics: Optional[Iterable[str]] = None) -> Iterator[LogMessage]:
        """Yield messages in log-time order, optionally only those of ``topics``."""
        wanted = None if topics is None else set(topics)
        unknown = set() if wanted is None else wanted - set(self._channels)
        if unknown:
            raise LogError(f'{self.path}: no topic {", ".join(sorted(unknown))} in the log '
                           f'(has {", ".join(sorted(self._channels)) or "none"})')
        for topic in sorted(self._channels if wanted is None else wanted):
            if topic in self._schema_differences:
                difference = self._schema_differences[topic]
                raise LogError(f'{self.path}: topic {topic} was written with other fields than '
                               f'the installed {self._channels[topic]} ({difference})'
                               + _OLD_LAYOUT_HINT * ('positions in the log' in difference))
        summary = self._summary
        channels = {channel_id: channel.topic for channel_id, channel in summary.channels.items()
                    if channel.topic in self._channels
                    and (wanted is None or channel.topic in wanted)}
        try:
            with open(self.path, 'rb') as stream:
                records = (self._indexed_messages(stream, channels) if summary.chunk_indexes
                           else self._linear_messages(stream, channels))
                for message in records:
                    topic = channels[message.channel_id]
                    yield LogMessage(topic, self._channels[topic], message.data,
                                     message.log_time, message.publish_time)
        except _PARSE_ERRORS as error:
            raise LogError(f'{self.path}: corrupt MCAP data ({self._describe(error)})') from None

    def _indexed_messages(self, stream, channels: dict) -> Iterator[Message]:
        """Yield messages of ``channels`` in log-time order, chunk by chunk via the index."""
        # As the mcap reader orders them: a chunk is opened when its first log time comes
        # up; ties go by chunk offset, then by place in the chunk.
        queue = []
        for index in self._summary.chunk_indexes:
            if index.message_index_offsets and not set(index.message_index_offsets) & set(
                    channels):
                continue  # the index says none of the wanted channels is in it
            queue.append((index.message_start_time, index.chunk_start_offset, -1, index))
        heapq.heapify(queue)
        while queue:
            log_time, offset, position, item = heapq.heappop(queue)
            if position >= 0:
                yield item
                continue
            if item.uncompressed_size > MAX_CHUNK_BYTES:
                self._skip_chunk(offset, item.uncompressed_size)
                continue
            stream.seek(item.chunk_start_offset)
            chunk = next(StreamReader(stream, skip_magic=True, emit_chunks=True).records)
            if not isinstance(chunk, Chunk):
                raise ValueError(f'the index points at a {type(chunk).__name__}, not a chunk')
            for position, record in enumerate(self._chunk_records(chunk, offset)):
                if isinstance(record, Message) and record.channel_id in channels:
                    heapq.heappush(queue, (record.log_time, offset, position, record))

    def _linear_messages(self, stream, channels: dict) -> Iterator[Message]:
        """Yield messages of ``channels`` of a file without a chunk index, by log time."""
        found = []
        for number, record in enumerate(StreamReader(stream, emit_chunks=True).records):
            inner = ([record] if not isinstance(record, Chunk)
                     else self._chunk_records(record, ('record', number)))
            found += [r for r in inner if isinstance(r, Message) and r.channel_id in channels]
        found.sort(key=lambda message: message.log_time)
        yield from found

    @property
    def skipped_chunks(self) -> int:
        """Count the chunks (each once) that reading left out: over MAX_CHUNK_BYTES."""
        return len(self._skipped)

    @property
    def skipped_chunk_bytes(self) -> int:
        """Return the decompressed bytes those chunks declare."""
        return sum(self._skipped.values())

    def _skip_chunk(self, key, size: int) -> None:
        self._skipped[key] = size

    def _chunk_records(self, chunk: Chunk, key) -> list:
        """Return a chunk's records, decompressed to at most MAX_CHUNK_BYTES; [] if larger."""
        if chunk.uncompressed_size > MAX_CHUNK_BYTES:
            self._skip_chunk(key, chunk.uncompressed_size)
            return []
        data = _bounded_decompress(chunk)
        if len(data) != chunk.uncompressed_size:
            raise ValueError(f'a chunk declares {chunk.uncompressed_size} bytes and holds '
                             f'{"more" if len(data) > chunk.uncompressed_size else len(data)}')
        return breakup_chunk(Chunk(compression='', data=data,
                                   message_start_time=chunk.message_start_time,
                                   message_end_time=chunk.message_end_time,
                                   uncompressed_crc=0, uncompressed_size=len(data)))

    def decoded(self, topics: Optional[Iterable[str]] = None) -> Iterator[tuple]:
        """Yield (LogMessage, decoded ROS message) pairs in log-time order."""
        for message in self.messages(topics):
            try:
                yield message, message.decode()
            except Exception as error:  # rclpy raises plain exceptions on bad CDR
                text = str(error).splitlines()[0] if str(error) else type(error).__name__
                if 'error not set' in text:  # what rclpy says when the CDR layer said nothing
                    text = 'a length or field runs past the end of the message'
                raise LogError(f'{self.path}: message on {message.topic} at '
                               f'{message.log_time_ns} ns does not decode as '
                               f'{message.type_name} ({text})') from None
