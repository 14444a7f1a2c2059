"""
rosbag2-style MCAP logs: profile ros2, ros2msg schemas, CDR messages, QoS metadata.

:class:`LogWriter` writes what ``ros2 bag record -s mcap`` writes (schemas from the
installed .msg files, see :mod:`wta_pruner.ros.schemas`); :class:`LogReader` reads such
files, from us or from rosbag2, and turns every malformed or truncated file into one
:class:`LogError` with a one-line message.
"""

from dataclasses import dataclass
import os
from typing import Iterable, Iterator, Optional

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from rclpy.serialization import deserialize_message, serialize_message

from wta_pruner.ros import schemas

LIBRARY = 'wta_pruner'
# A duration that rosbag2 (Jazzy) writes for "infinite".
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}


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
        if not os.path.isfile(path):
            raise LogError(f'{path}: no such file')
        try:
            with open(path, 'rb') as stream:
                reader = make_reader(stream)
                header = reader.get_header()
                summary = reader.get_summary()
            if summary is not None:
                self._read_summary(summary)
        except LogError:
            raise
        except _PARSE_ERRORS as error:
            raise LogError(f'{path}: not a readable MCAP file ({self._describe(error)})') from None
        if summary is None:
            raise LogError(f'{path}: MCAP file has no summary (truncated or still being written)')
        self.profile = header.profile

    def _read_summary(self, summary) -> None:
        self._channels = {}
        for channel in summary.channels.values():
            schema = summary.schemas.get(channel.schema_id)
            if channel.message_encoding != 'cdr' or schema is None:
                continue
            problem = schemas.layout_problem(
                schema.name, schema.data.decode('utf-8', errors='replace'))
            if problem:
                raise LogError(f'{self.path}: {channel.topic}: {problem}')
            self._channels[channel.topic] = schemas.full_type_name(schema.name)
        self.message_counts = {}
        if summary.statistics is not None:
            for channel_id, count in summary.statistics.channel_message_counts.items():
                topic = summary.channels[channel_id].topic
                self.message_counts[topic] = self.message_counts.get(topic, 0) + count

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
        try:
            with open(self.path, 'rb') as stream:
                reader = make_reader(stream)
                for schema, channel, message in reader.iter_messages(
                        topics=None if wanted is None else sorted(wanted), log_time_order=True):
                    if channel.topic not in self._channels:
                        continue
                    yield LogMessage(channel.topic, self._channels[channel.topic], message.data,
                                     message.log_time, message.publish_time)
        except _PARSE_ERRORS as error:
            raise LogError(f'{self.path}: corrupt MCAP data ({self._describe(error)})') from None

    def decoded(self, topics: Optional[Iterable[str]] = None) -> Iterator[tuple]:
        """Yield (LogMessage, decoded ROS message) pairs in log-time order."""
        for message in self.messages(topics):
            try:
                yield message, message.decode()
            except Exception as error:  # rclpy raises plain exceptions on bad CDR
                raise LogError(f'{self.path}: message on {message.topic} at '
                               f'{message.log_time_ns} ns does not decode as '
                               f'{message.type_name} ({error})') from None
