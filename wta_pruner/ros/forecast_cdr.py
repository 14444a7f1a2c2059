"""
ForecastArray straight between CDR bytes and numpy, for the node's hot path.

rclpy turns a 6.6 MB ForecastArray into Python objects field by field, and a pruned
one back the same way: measured here, that is more time than the pruning itself.
This module reads plain CDR (XCDR1) into numpy arrays of the received bytes (one Python
step per agent, none per mode or value): little-endian, as rmw_fastrtps writes it (views
of the bytes), and big-endian (the same reads, byte-swapped; float arrays are copied to
native order). It writes the output as little-endian CDR from the selected arrays.

Alignment counts from the end of the 4-byte encapsulation header in both byte orders,
so a big-endian message has the layout of its little-endian twin, each value's bytes
reversed. Any other encapsulation (XCDR2, parameter lists, anything else) is refused by
name (:class:`UnsupportedEncapsulation`): this node never hands input to rclpy, whose
generated code reads on, with a warning, past a nested count that does not fit.

The layout follows ``msg_schemas/msg/*.msg``; ``test/test_forecast_cdr.py`` checks it
field by field against rclpy's own serializer, so a change to the messages that this
module does not follow fails there.
"""

from collections import namedtuple
import struct
from typing import List, Optional

import numpy as np

from wta_pruner.ros.conversions import pose_values

CDR_LE = b'\x00\x01'  # encapsulation kind of plain little-endian CDR, as rmw_fastrtps writes
CDR_BE = b'\x00\x00'  # plain big-endian CDR: read too
# The encapsulation kinds this node does not read, by the names the RTPS and DDS-XTypes
# specifications (and Fast CDR) give them.
UNSUPPORTED_ENCAPSULATIONS = {
    b'\x00\x02': 'PL_CDR big-endian (parameter list)',
    b'\x00\x03': 'PL_CDR little-endian (parameter list)',
    b'\x00\x06': 'XCDR2 plain big-endian', b'\x00\x07': 'XCDR2 plain little-endian',
    b'\x00\x08': 'XCDR2 delimited big-endian', b'\x00\x09': 'XCDR2 delimited little-endian',
    b'\x00\x0a': 'XCDR2 parameter list big-endian',
    b'\x00\x0b': 'XCDR2 parameter list little-endian',
}
_HEADER_BYTES = 4  # encapsulation kind (2) and options (2); alignment counts from after it

Time = namedtuple('Time', 'sec nanosec')
Header = namedtuple('Header', 'stamp frame_id')
Point = namedtuple('Point', 'x y z')
Quaternion = namedtuple('Quaternion', 'x y z w')
Pose = namedtuple('Pose', 'position orientation')
Duration = namedtuple('Duration', 'sec nanosec')


# AgentForecast's fields in message order: the attributes of the agents read and written.
AGENT_FIELDS = ('agent_id', 'agent_type', 'current_pose', 'num_modes', 'num_steps',
                'time_step', 'offsets', 'covariances', 'probabilities')


class CdrError(ValueError):
    """Bytes that are not a well-formed plain CDR message of the type read."""


class UnsupportedEncapsulation(CdrError):
    """Bytes in an encapsulation this module does not read (named in the message)."""


class DecodedAgent:
    """One AgentForecast: its fields as the message names them, arrays as float32 views."""

    __slots__ = AGENT_FIELDS

    def __init__(self, agent_id: str, agent_type: int, current_pose: Pose, num_modes: int,
                 num_steps: int, time_step: Duration, offsets: np.ndarray,
                 covariances: np.ndarray, probabilities: np.ndarray) -> None:
        self.agent_id = agent_id
        self.agent_type = agent_type
        self.current_pose = current_pose
        self.num_modes = num_modes
        self.num_steps = num_steps
        self.time_step = time_step
        self.offsets = offsets
        self.covariances = covariances
        self.probabilities = probabilities


class DecodedForecastArray:
    """A ForecastArray read from CDR: header, agents (:class:`DecodedAgent`), selection."""

    __slots__ = ('header', 'agents', 'selection')

    def __init__(self, header: Header, agents: List[DecodedAgent], selection: str) -> None:
        self.header = header
        self.agents = agents
        self.selection = selection


def encapsulation_name(kind: bytes) -> str:
    """Return the name of a 2-byte encapsulation kind, with its hex digits."""
    name = {CDR_LE: 'plain CDR little-endian', CDR_BE: 'plain CDR big-endian',
            **UNSUPPORTED_ENCAPSULATIONS}.get(bytes(kind), 'unknown')
    return f'{bytes(kind).hex(" ")} ({name})'


def big_endian(data: bytes) -> bool:
    """
    Return whether bytes of plain CDR are big-endian (else little-endian).

    CdrError when there is no encapsulation header; :class:`UnsupportedEncapsulation`
    when it is one this module does not read.
    """
    if len(data) < _HEADER_BYTES:
        raise CdrError(f'{len(data)} bytes: no encapsulation header')
    kind = bytes(data[:2])
    if kind not in (CDR_LE, CDR_BE):
        raise UnsupportedEncapsulation(f'encapsulation {encapsulation_name(kind)} is not '
                                       'plain CDR')
    return kind == CDR_BE


_UINT32 = struct.Struct('<I')
_TIME = struct.Struct('<iI')
_POSE = struct.Struct('<7d')
_SIZES_AND_STEP = struct.Struct('<IIiI')
# The reader's layouts per byte order (the writer writes little-endian only).
_LAYOUTS = {order: tuple(struct.Struct(order + layout.format[1:])
                         for layout in (_UINT32, _TIME, _POSE, _SIZES_AND_STEP))
            for order in '<>'}


class _Reader:
    """Sequential reads with CDR alignment and bounds checks, in the message's byte order."""

    def __init__(self, data: bytes) -> None:
        self.swapped = big_endian(data)
        order = '>' if self.swapped else '<'
        self.uint32, self.time, self.pose, self.sizes_and_step = _LAYOUTS[order]
        self.float32 = np.dtype(order + 'f4')
        self.data = data
        self.offset = _HEADER_BYTES
        self.size = len(data)

    def align(self, alignment: int) -> None:
        self.offset += -(self.offset - _HEADER_BYTES) % alignment

    def unpack(self, layout: struct.Struct, alignment: int) -> tuple:
        self.align(alignment)
        end = self.offset + layout.size
        if end > self.size:
            raise CdrError(f'message ends at byte {self.size}, inside a field at '
                           f'{self.offset}')
        values = layout.unpack_from(self.data, self.offset)
        self.offset = end
        return values

    def count(self, item_bytes: int) -> int:
        (count,) = self.unpack(self.uint32, 4)
        if count * item_bytes > self.size - self.offset:
            raise CdrError(f'a sequence of {count} items at byte {self.offset} runs past the '
                           f'end of the {self.size}-byte message')
        return count

    def string(self) -> str:
        # As rclpy reads a string: a missing NUL terminator is tolerated, the text ends
        # at its first NUL (a C string), and bytes that are not UTF-8 become U+FFFD.
        length = self.count(1)
        start, self.offset = self.offset, self.offset + length
        text = self.data[start:self.offset]
        cut = text.find(b'\x00')
        if cut >= 0:
            text = text[:cut]
        return bytes(text).decode('utf-8', errors='replace')

    def uint8(self) -> int:
        if self.offset >= self.size:
            raise CdrError(f'message ends at byte {self.size}, inside a field')
        value = self.data[self.offset]
        self.offset += 1
        return value

    def float32s(self) -> np.ndarray:
        count = self.count(4)  # the count is 4-aligned, and so are the floats after it
        values = np.frombuffer(self.data, dtype=self.float32, count=count, offset=self.offset)
        self.offset += 4 * count
        if self.swapped:  # native order, bit for bit (NaN payloads too)
            values = values.byteswap().view('<f4')
        return values


def decode_forecast_array(data: bytes) -> DecodedForecastArray:
    """
    Read a plain CDR ForecastArray, either byte order; CdrError with where it went wrong.

    :class:`UnsupportedEncapsulation` (a CdrError) for another encapsulation.
    """
    reader = _Reader(data)
    stamp = Time(*reader.unpack(reader.time, 4))
    header = Header(stamp, reader.string())
    agents = []
    for _ in range(reader.count(1)):
        agent_id = reader.string()
        agent_type = reader.uint8()
        values = reader.unpack(reader.pose, 8)
        pose = Pose(Point(*values[:3]), Quaternion(*values[3:]))
        num_modes, num_steps, step_sec, step_nanosec = reader.unpack(reader.sizes_and_step, 4)
        agents.append(DecodedAgent(agent_id, agent_type, pose, num_modes, num_steps,
                                   Duration(step_sec, step_nanosec), reader.float32s(),
                                   reader.float32s(), reader.float32s()))
    return DecodedForecastArray(header, agents, reader.string())


class OutputAgent:
    """
    A pruned AgentForecast to encode: the source agent's fields and the kept arrays.

    ``offsets`` (M, T, 2) are from the source's current_pose, as the pipeline keeps them.
    """

    __slots__ = AGENT_FIELDS

    def __init__(self, source, offsets: np.ndarray, probabilities: np.ndarray,
                 covariances: Optional[np.ndarray], sources: Optional[np.ndarray] = None
                 ) -> None:
        self.agent_id = source.agent_id
        self.agent_type = int(source.agent_type)
        self.current_pose = source.current_pose
        self.time_step = source.time_step
        self.num_modes, self.num_steps = offsets.shape[:2]
        self.offsets = np.ascontiguousarray(offsets, dtype='<f4').ravel()
        self.covariances = (np.zeros(0, '<f4') if covariances is None
                            else np.ascontiguousarray(covariances, dtype='<f4').ravel())
        self.probabilities = np.ascontiguousarray(probabilities, dtype='<f4').ravel()


class EncodedForecastArray:
    """An output ForecastArray as arrays (header, agents, selection) and its CDR bytes."""

    __slots__ = ('header', 'agents', 'selection', '_data')

    def __init__(self, header, agents: List[OutputAgent], selection: str) -> None:
        self.header = header
        self.agents = agents
        self.selection = selection
        self._data = None

    @property
    def data(self) -> bytes:
        """Return the little-endian CDR serialization, as rclpy would publish it."""
        if self._data is None:
            self._data = encode_forecast_array(self.header, self.agents, self.selection)
        return self._data


class _Writer:
    """Chunks of a CDR stream, with the alignment padding between them."""

    def __init__(self) -> None:
        self.chunks = [CDR_LE + b'\x00\x00']
        self.offset = 0  # from after the encapsulation header

    def put(self, data: bytes, alignment: int = 1) -> None:
        padding = -self.offset % alignment
        if padding:
            self.chunks.append(b'\x00' * padding)
        self.chunks.append(data)
        self.offset += padding + len(data)

    def string(self, text: str) -> None:
        encoded = text.encode('utf-8') + b'\x00'
        self.put(_UINT32.pack(len(encoded)), 4)
        self.put(encoded)

    def float32s(self, values: np.ndarray) -> None:
        self.put(_UINT32.pack(values.size), 4)
        self.put(values.tobytes())


def encode_forecast_array(header, agents, selection: str) -> bytes:
    """Write a ForecastArray as little-endian CDR from a header and :class:`OutputAgent`."""
    writer = _Writer()
    writer.put(_TIME.pack(header.stamp.sec, header.stamp.nanosec), 4)
    writer.string(header.frame_id)
    writer.put(_UINT32.pack(len(agents)), 4)
    for agent in agents:
        writer.string(agent.agent_id)
        writer.put(bytes((agent.agent_type,)))
        writer.put(_POSE.pack(*pose_values(agent.current_pose)), 8)
        writer.put(_SIZES_AND_STEP.pack(agent.num_modes, agent.num_steps, agent.time_step.sec,
                                        agent.time_step.nanosec), 4)
        writer.float32s(agent.offsets)
        writer.float32s(agent.covariances)
        writer.float32s(agent.probabilities)
    writer.string(selection)
    return b''.join(writer.chunks)
