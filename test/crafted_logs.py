"""
MCAP files written record by record, for what a library writer will not produce.

:func:`write_chunked_log` puts given messages into chunks of its own making, one of
which may be a "chunk bomb": a few kilobytes of zstd that decompress to a ForecastArray
of one agent with K = 1 and tens of millions of steps (zeros), as a hostile file would.
"""

import struct

from mcap.data_stream import RecordBuilder
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message,
                          MessageIndex, Schema, Statistics)
from mcap.writer import MCAP0_MAGIC
from wta_pruner.tooling import schemas
import zstandard

ZEROS = bytes(1 << 20)


class CdrBytes:
    """Little-endian CDR written field by field, for layouts no installed type has."""

    def __init__(self) -> None:
        self.data = bytearray(b'\x00\x01\x00\x00')

    def align(self, alignment: int) -> None:
        """Pad to ``alignment``, counted from after the encapsulation header."""
        self.data.extend(b'\x00' * (-(len(self.data) - 4) % alignment))

    def pack(self, layout: str, *values, alignment: int = 1) -> None:
        """Append the values packed little-endian by a struct layout, after aligning."""
        self.align(alignment)
        self.data.extend(struct.pack('<' + layout, *values))

    def string(self, text: str) -> None:
        """Append a string: its length with the NUL, the bytes, the NUL."""
        encoded = text.encode() + b'\x00'
        self.pack('I', len(encoded), alignment=4)
        self.data.extend(encoded)


def bomb_forecast_prefix_and_suffix(num_steps: int, stamp_s: int = 0) -> tuple:
    """
    Return the CDR of a ForecastArray of one K = 1 agent around its 8 * T zero bytes.

    The message is prefix + num_steps * 8 zero bytes + suffix, little-endian CDR.
    """
    out = CdrBytes()
    out.pack('iI', stamp_s, 0, alignment=4)
    out.string('map')
    out.pack('I', 1, alignment=4)
    out.string('bomb')
    out.pack('B', 1)  # agent_type
    out.pack('7d', 0, 0, 0, 0, 0, 0, 1, alignment=8)
    out.pack('IIiI', 1, num_steps, 0, 200_000_000, alignment=4)
    out.pack('I', 2 * num_steps)  # positions: 2T floats of zeros follow
    suffix = struct.pack('<I', 0)  # covariances
    suffix += struct.pack('<If', 1, 1.0)  # probabilities
    suffix += struct.pack('<I', 1) + b'\x00'  # selection ''
    return bytes(out.data), suffix


def _message_record(channel_id: int, sequence: int, log_time: int, data: bytes) -> bytes:
    builder = RecordBuilder()
    Message(channel_id=channel_id, sequence=sequence, log_time=log_time, publish_time=log_time,
            data=data).write(builder)
    return builder.end()


def write_chunked_log(path: str, messages, bomb_steps: int = 0, bomb_log_time: int = 0,
                      forecast_topic: str = '/wta_pruner/input/forecasts',
                      chunk_index: bool = True) -> int:
    """
    Write ``messages`` (LogMessage-like: topic, type_name, data, log_time_ns) in a chunk.

    The chunk is uncompressed; with ``bomb_steps``, a zstd chunk follows, holding one
    ForecastArray on ``forecast_topic`` of one agent with K = 1 and T = ``bomb_steps``.
    Without ``chunk_index`` the summary has no chunk index (readers must scan). Return
    the bomb's decompressed size in bytes.
    """
    messages = list(messages)
    types = {m.topic: m.type_name for m in messages}
    if bomb_steps:
        types.setdefault(forecast_topic, 'wta_pruner_msgs/msg/ForecastArray')
    schema_ids = {name: index + 1 for index, name in enumerate(sorted(set(types.values())))}
    channel_ids = {topic: index + 1 for index, topic in enumerate(sorted(types))}
    schema_records = [Schema(id=i, name=name, encoding='ros2msg',
                             data=schemas.ros2msg_schema(name).encode())
                      for name, i in schema_ids.items()]
    channel_records = [Channel(id=i, topic=topic, message_encoding='cdr', metadata={},
                               schema_id=schema_ids[types[topic]])
                       for topic, i in channel_ids.items()]
    chunk_indexes, counts = [], {}
    bomb_size = 0
    with open(path, 'wb') as stream:
        stream.write(MCAP0_MAGIC)
        builder = RecordBuilder()
        Header(profile='ros2', library='test crafted_logs').write(builder)
        for record in schema_records + channel_records:
            record.write(builder)
        stream.write(builder.end())

        def write_chunk(compression, data, uncompressed_size, entries):
            # entries: (channel_id, log_time, offset in the uncompressed chunk)
            start = stream.tell()
            builder = RecordBuilder()
            times = [t for _, t, _ in entries]
            Chunk(compression=compression, data=data, message_start_time=min(times),
                  message_end_time=max(times), uncompressed_crc=0,
                  uncompressed_size=uncompressed_size).write(builder)
            stream.write(builder.end())
            chunk_length = stream.tell() - start
            offsets = {}
            index_start = stream.tell()
            for channel_id in sorted({c for c, _, _ in entries}):
                offsets[channel_id] = stream.tell()
                builder = RecordBuilder()
                MessageIndex(channel_id=channel_id, records=[
                    (t, o) for c, t, o in entries if c == channel_id]).write(builder)
                stream.write(builder.end())
            chunk_indexes.append(ChunkIndex(
                message_start_time=min(times), message_end_time=max(times),
                chunk_start_offset=start, chunk_length=chunk_length,
                message_index_offsets=offsets, message_index_length=stream.tell() - index_start,
                compression=compression, compressed_size=len(data),
                uncompressed_size=uncompressed_size))
            for channel_id, _, _ in entries:
                counts[channel_id] = counts.get(channel_id, 0) + 1

        if messages:
            body, entries = bytearray(), []
            for sequence, m in enumerate(messages):
                entries.append((channel_ids[m.topic], m.log_time_ns, len(body)))
                body += _message_record(channel_ids[m.topic], sequence, m.log_time_ns, m.data)
            write_chunk('', bytes(body), len(body), entries)
        if bomb_steps:
            prefix, suffix = bomb_forecast_prefix_and_suffix(bomb_steps)
            data_size = len(prefix) + 8 * bomb_steps + len(suffix)
            channel_id = channel_ids[forecast_topic]
            # The Message record's header: opcode, length, channel, sequence, times.
            record_head = struct.pack('<BQHIQQ', 0x05, 2 + 4 + 8 + 8 + data_size, channel_id,
                                      0, bomb_log_time, bomb_log_time)
            bomb_size = len(record_head) + data_size
            compressor = zstandard.ZstdCompressor().compressobj(size=bomb_size)
            parts = [compressor.compress(record_head + prefix)]
            left = 8 * bomb_steps
            while left:
                piece = ZEROS[:min(left, len(ZEROS))]
                parts.append(compressor.compress(piece))
                left -= len(piece)
            parts += [compressor.compress(suffix), compressor.flush()]
            write_chunk('zstd', b''.join(parts), bomb_size, [(channel_id, bomb_log_time, 0)])
        builder = RecordBuilder()
        DataEnd(data_section_crc=0).write(builder)
        stream.write(builder.end())
        summary_start = stream.tell()
        builder = RecordBuilder()
        for record in schema_records + channel_records:
            record.write(builder)
        times = [m.log_time_ns for m in messages] + ([bomb_log_time] if bomb_steps else [])
        Statistics(message_count=sum(counts.values()), schema_count=len(schema_records),
                   channel_count=len(channel_records), attachment_count=0, metadata_count=0,
                   chunk_count=len(chunk_indexes), message_start_time=min(times),
                   message_end_time=max(times), channel_message_counts=counts).write(builder)
        for index in chunk_indexes if chunk_index else ():
            index.write(builder)
        Footer(summary_start=summary_start, summary_offset_start=0,
               summary_crc=0).write(builder)
        stream.write(builder.end())
        stream.write(MCAP0_MAGIC)
    return bomb_size
