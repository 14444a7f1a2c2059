"""
autoware_perception_msgs/PredictedObjects straight between CDR bytes and numpy.

rclpy turns a PredictedObjects into one Python object per pose, and back: seconds for
32 objects of 64 paths of 80 poses (``wta_pruner bench``, docs/performance.md). This
module reads plain CDR (XCDR1; little-endian as rmw_fastrtps writes it, or big-endian)
in three steps:

1. :func:`_scan_objects`, one compiled pass that reads only sequence lengths and time
   steps: per object where its parts start, its path count K and first path's pose
   count T, and why it is refused before any pose is read (beyond ``max_agents``,
   ``max_input_modes`` or ``max_mode_steps``, paths of different lengths, paths with
   different time steps). Every count is checked against the bytes left, so a
   truncated message or a count whose items cannot fit ("count bomb") is a
   :class:`~wta_pruner.ros.forecast_cdr.CdrError` at the cost of reading lengths.
   Big-endian bytes are scanned the same way (each length byte-swapped as it is read),
   then :func:`_swap_objects` writes what the scan accepted into a native-order copy
   (every object's head, kinematics and shape, the accepted objects' paths), which the
   next steps read: the limits bound the swap as they bound the reads.
2. :func:`_gather_objects`, a compiled pass over the accepted objects only: path
   (x, y) minus the initial pose (x, y) in float64 (the pipeline's offsets), the
   confidences, the most probable label, and whether every value that is published as
   it came is finite.
3. Per object (a Python step each, none per path or pose), the pipeline's arrays.

The output is written as bytes too (:class:`AutowareOutput`, then one compiled pass,
:func:`_write_objects`): a kept path is the input's bytes, bit for bit; a merged path
is the initial pose's (x, y) plus its offsets in float64, its heading the direction of
travel, its z the initial pose's. What an object carries through (id, existence
probability, classification, initial pose, twist and acceleration with covariances,
shape) is copied as bytes.

Layout facts this relies on, from the CDR alignment rules (offsets count from after the
4-byte encapsulation header in both byte orders; 8-byte values are 8-aligned): every
object after the first starts 8-aligned (it follows the shape's float64 dimensions); its
kinematics (127 float64) start 8-aligned, so its paths start at 4 mod 8, and a path of T
poses is exactly 4 + 56 T + 12 bytes with no padding, leaving the next path at 4 mod 8. The
paths of an object with one T are therefore evenly spaced, and its shape starts at
4 mod 8 in any message. The field lists are the released autoware_msgs 1.x ones
(``test/fixtures/autoware_perception_msgs``); ``test/test_predicted_objects_cdr.py``
checks this module against rclpy's own (de)serialisation of that type, both ways.

Hosts are assumed little-endian (x86-64, aarch64): the arrays are views of the bytes.
The scan stays compiled: a numpy scan with a Python step per object measured 20-27x its
cost at 16-64 objects of 64 x 80 (docs/performance.md).
"""

from collections import namedtuple
import hashlib
from typing import List, Optional

import numba
import numpy as np

from wta_pruner.pruner import validation
from wta_pruner.pruner.kernel_cache import configure_kernel_cache
from wta_pruner.ros.forecast_cdr import (_HEADER_BYTES, _Reader, _TIME, big_endian, CDR_BE,
                                         CDR_LE, CdrError, Duration, Header, Point, Pose,
                                         Quaternion, Time)

configure_kernel_cache()  # before the kernels: a cache numba can write (read-only installs)

UNKNOWN, VEHICLE, PEDESTRIAN, CYCLIST = 0, 1, 2, 3  # AgentForecast.agent_type
# ObjectClassification labels: UNKNOWN 0, CAR 1, TRUCK 2, BUS 3, TRAILER 4, MOTORCYCLE 5,
# BICYCLE 6, PEDESTRIAN 7, ANIMAL 8, HAZARD 9, OVER_DRIVABLE 10, UNDER_DRIVABLE 11.
LABEL_TO_AGENT_TYPE = {1: VEHICLE, 2: VEHICLE, 3: VEHICLE, 4: VEHICLE, 5: VEHICLE,
                       6: CYCLIST, 7: PEDESTRIAN}
AGENT_TYPE_TO_LABEL = {UNKNOWN: 0, VEHICLE: 1, PEDESTRIAN: 7, CYCLIST: 6}
_AGENT_TYPE_OF_LABEL = np.array([LABEL_TO_AGENT_TYPE.get(label, UNKNOWN)
                                 for label in range(256)], dtype=np.int64)

# Sizes in bytes. Kinematics: pose (7) and its covariance (36), twist (6) and its
# covariance (36), acceleration (6) and its covariance (36), all float64.
KINEMATICS_DOUBLES = 127
_KINEMATICS_BYTES = 8 * KINEMATICS_DOUBLES
_POSE_BYTES = 56  # geometry_msgs/Pose: position (3) and orientation (4), float64
_PATH_TAIL_BYTES = 12  # time_step (int32 sec, uint32 nanosec) and float32 confidence
_CLASSIFICATION_BYTES = 8  # uint8 label, 3 padding, float32 probability
# The smallest object: id, existence, no classification, kinematics, no path, shape of
# no point (type, padding, count, dimensions).
MIN_OBJECT_BYTES = 16 + 4 + 4 + _KINEMATICS_BYTES + 4 + 1 + 3 + 4 + 24

# Columns of the per-object records the scanner fills.
(START, CLASSES, KINEMATICS, PATHS, FIRST_PATH, STEPS, STEP_SEC, STEP_NANOSEC, SHAPE,
 POINTS, DIMENSIONS, END, REASON) = range(13)
_COLUMNS = 13

# What the scanner finds wrong with a message, and with an object (REASON).
_OK, _TRUNCATED, _PAST_END = 0, 1, 2
_EXPONENT = np.uint64(0x7FF0000000000000)  # a float64 with these bits set is inf or NaN
_OBJECT_REASONS = (None, validation.TOO_MANY_AGENTS, validation.TOO_MANY_MODES,
                   validation.TOO_MANY_POINTS, validation.RAGGED_PATHS,
                   validation.INCONSISTENT_TIME_STEPS)


@numba.njit(cache=True, nogil=True)
def _align(offset, alignment):  # pragma: no cover (compiled)
    return (offset + alignment - 1) // alignment * alignment


@numba.njit(cache=True, nogil=True)
def _word(words, index, swap):  # pragma: no cover (compiled)
    """Return uint32 ``words[index]`` as int64, its bytes reversed if ``swap``."""
    value = np.int64(words[index])
    if swap:
        value = (((value & 0xFF) << 24) | ((value & 0xFF00) << 8) | ((value >> 8) & 0xFF00)
                 | (value >> 24))
    return value


@numba.njit(cache=True, nogil=True)
def _swap_words(source, target, first, count):  # pragma: no cover (compiled)
    """Write ``count`` uint32 from word ``first`` of ``source`` into ``target``, swapped."""
    for i in range(first, first + count):
        value = np.int64(source[i])
        target[i] = (((value & 0xFF) << 24) | ((value & 0xFF00) << 8)
                     | ((value >> 8) & 0xFF00) | (value >> 24))


@numba.njit(cache=True, nogil=True)
def _swap_quads(source, target, first, count):  # pragma: no cover (compiled)
    """Write ``count`` uint64 from quad ``first`` of ``source`` into ``target``, swapped."""
    bytes_, halves = np.uint64(0x00FF00FF00FF00FF), np.uint64(0x0000FFFF0000FFFF)
    for i in range(first, first + count):  # swaps of bytes, pairs, halves: one bswap
        value = source[i]
        value = ((value & bytes_) << np.uint64(8)) | ((value >> np.uint64(8)) & bytes_)
        value = ((value & halves) << np.uint64(16)) | ((value >> np.uint64(16)) & halves)
        target[i] = (value << np.uint64(32)) | (value >> np.uint64(32))


@numba.njit(cache=True, nogil=True)
def _scan_objects(words, size, offset, records, max_agents, max_modes, max_mode_steps,
                  swap):  # pragma: no cover (compiled)
    """
    Walk the objects from ``offset``, reading only sequence lengths and time steps.

    ``words`` is the message as uint32 from the CDR origin (little-endian; ``swap``: the
    message is big-endian, each word is byte-swapped as it is read), ``size`` its length
    in bytes from there; ``records`` (N, columns) int64 is filled per object. Return
    (status, at): ``_OK`` and the offset after the objects, or what is wrong and where.
    """
    for n in range(records.shape[0]):
        record = records[n]
        record[START] = offset
        if offset + 24 > size:  # object_id, existence_probability, classification count
            return _TRUNCATED, offset
        classes = _word(words, (offset + 20) >> 2, swap)
        o = offset + 24
        if classes * _CLASSIFICATION_BYTES > size - o:
            return _PAST_END, offset + 20
        record[CLASSES] = classes
        o = _align(o + classes * _CLASSIFICATION_BYTES, 8)
        record[KINEMATICS] = o
        o += _KINEMATICS_BYTES
        if o + 4 > size:
            return _TRUNCATED, o
        paths = _word(words, o >> 2, swap)
        o += 4
        if paths * (4 + _PATH_TAIL_BYTES) > size - o:
            return _PAST_END, o - 4
        record[PATHS] = paths
        record[FIRST_PATH] = o
        steps = np.int64(0)
        step_sec = np.int64(0)
        step_nanosec = np.int64(0)
        ragged = False
        differ = False
        for k in range(paths):
            if o + 4 > size:
                return _TRUNCATED, o
            count = _word(words, o >> 2, swap)
            o += 4
            if count > 0:
                o = _align(o, 8)
                if count * _POSE_BYTES > size - o:
                    return _PAST_END, o - 4
                o += count * _POSE_BYTES
            if o + _PATH_TAIL_BYTES > size:
                return _TRUNCATED, o
            sec = _word(words, o >> 2, swap)
            nanosec = _word(words, (o + 4) >> 2, swap)
            if k == 0:
                steps, step_sec, step_nanosec = count, sec, nanosec
            else:
                ragged |= count != steps
                differ |= sec != step_sec or nanosec != step_nanosec
            o += _PATH_TAIL_BYTES
        record[STEPS] = steps
        record[STEP_SEC] = step_sec - (step_sec >> 31) * (np.int64(1) << 32)  # int32
        record[STEP_NANOSEC] = step_nanosec
        record[SHAPE] = o
        o = _align(o + 1, 4)  # type, then the footprint's point count
        if o + 4 > size:
            return _TRUNCATED, o
        points = _word(words, o >> 2, swap)
        o += 4
        if points * 12 > size - o:
            return _PAST_END, o - 4
        record[POINTS] = points
        o = _align(o + 12 * points, 8)
        record[DIMENSIONS] = o
        o += 24
        if o > size:
            return _TRUNCATED, o - 24
        record[END] = o
        offset = o
        if n >= max_agents:  # the order of the pipeline's checks: limits first
            record[REASON] = 1
        elif paths > max_modes:
            record[REASON] = 2
        elif paths * steps > max_mode_steps:
            record[REASON] = 3
        elif ragged:
            record[REASON] = 4
        elif differ:
            record[REASON] = 5
        else:
            record[REASON] = 0
    return _OK, offset


@numba.njit(cache=True, nogil=True)
def _swap_objects(words, quads, octets, target_words, target_quads, target_octets, records,
                  swap, every_path):  # pragma: no cover (compiled)
    """
    Write the scanned objects into ``target`` in the other byte order, value by value.

    The views are from the CDR origin, as :class:`MessageViews` makes them; ``swap``: the
    source is big-endian (its counts are read swapped). Every field is written but the
    paths of the objects the scan refused (``REASON`` not 0), unless ``every_path``: the
    limits bound what is swapped. Padding is copied: the twin is exact.
    """
    for n in range(records.shape[0]):
        record = records[n]
        start = record[START]
        target_octets[start:start + 16] = octets[start:start + 16]  # object_id
        _swap_words(words, target_words, (start + 16) >> 2, 2)  # existence, class count
        for c in range(record[CLASSES]):
            at = start + 24 + c * _CLASSIFICATION_BYTES
            target_octets[at:at + 4] = octets[at:at + 4]  # label, then 3 padding bytes
            _swap_words(words, target_words, (at + 4) >> 2, 1)
        at = start + 24 + record[CLASSES] * _CLASSIFICATION_BYTES  # padding: 0 or 4 bytes
        target_octets[at:record[KINEMATICS]] = octets[at:record[KINEMATICS]]
        _swap_quads(quads, target_quads, record[KINEMATICS] >> 3, KINEMATICS_DOUBLES)
        _swap_words(words, target_words, (record[KINEMATICS] + _KINEMATICS_BYTES) >> 2, 1)
        if every_path or record[REASON] == 0:
            o = record[FIRST_PATH]
            for _ in range(record[PATHS]):
                count = _word(words, o >> 2, swap)
                _swap_words(words, target_words, o >> 2, 1)
                o += 4  # 8-aligned: paths start at 4 mod 8
                _swap_quads(quads, target_quads, o >> 3, 7 * count)
                o += _POSE_BYTES * count
                _swap_words(words, target_words, o >> 2, 3)  # time step, confidence
                o += _PATH_TAIL_BYTES
        shape = record[SHAPE]  # 4 mod 8: the type, 3 padding bytes, the point count
        target_octets[shape:shape + 4] = octets[shape:shape + 4]
        _swap_words(words, target_words, (shape + 4) >> 2, 1 + 3 * record[POINTS])
        at = shape + 8 + 12 * record[POINTS]  # padding: 0 or 4 bytes
        target_octets[at:record[DIMENSIONS]] = octets[at:record[DIMENSIONS]]
        _swap_quads(quads, target_quads, record[DIMENSIONS] >> 3, 3)


@numba.njit(cache=True, nogil=True)
def _gather_objects(singles, doubles, quads, octets, records, accepted, position_starts,
                    offsets, confidences, best_labels,
                    finite):  # pragma: no cover (compiled)
    """
    Read the accepted objects' paths and check what they carry through.

    ``singles``, ``doubles``, ``quads``, ``octets``: the message as float32, float64,
    uint64 and uint8 from the CDR origin (4 bytes into the buffer, so the 8-byte views
    are not 8-aligned in memory; x86-64 and aarch64 load such values).

    For accepted object ``a`` (record ``accepted[a]``, K paths of T poses):
    ``offsets[position_starts[a]:]`` gets the K * T (x, y) of its paths minus the
    initial pose's (x, y), in float64 (minus 0 where that pose is not finite: then the
    pose is what the pipeline refuses); ``confidences`` its K path confidences, after
    the earlier objects'; ``best_labels[a]`` its most probable classification label
    (ties: the first; none: 0); ``finite[a]`` whether every value published as it came
    is finite: the existence and classification probabilities, the covariances, twist
    and acceleration, the shape, and each pose's z and orientation.
    """
    confidence_start = 0
    for a in range(accepted.shape[0]):
        record = records[accepted[a]]
        ok = np.isfinite(singles[(record[START] + 16) >> 2])
        best = -1
        best_probability = -np.inf
        for c in range(record[CLASSES]):
            at = record[START] + 24 + c * _CLASSIFICATION_BYTES
            probability = singles[(at + 4) >> 2]
            ok &= np.isfinite(probability)
            if best < 0 or probability > best_probability:
                best = c
                best_probability = probability
        best_labels[a] = 0 if best < 0 else octets[record[START] + 24
                                                   + best * _CLASSIFICATION_BYTES]
        kinematics = record[KINEMATICS] >> 3
        for i in range(7, KINEMATICS_DOUBLES):
            ok &= np.isfinite(doubles[kinematics + i])
        points_at = (record[SHAPE] + 8) >> 2  # after type, padding and the count
        for i in range(3 * record[POINTS]):
            ok &= np.isfinite(singles[points_at + i])
        for i in range(3):
            ok &= np.isfinite(doubles[(record[DIMENSIONS] >> 3) + i])
        origin_x = doubles[kinematics]
        origin_y = doubles[kinematics + 1]
        if not (np.isfinite(origin_x) and np.isfinite(origin_y)):
            origin_x = 0.0
            origin_y = 0.0
        num_paths, num_steps = record[PATHS], record[STEPS]
        stride = (_POSE_BYTES * num_steps + 4 + _PATH_TAIL_BYTES) >> 3
        out = position_starts[a]
        for k in range(num_paths):
            first = ((record[FIRST_PATH] + 4) >> 3) + k * stride
            # Any non-finite value among the path's: exponent bits all set (integers, so
            # the loop vectorises). Rare: then which ones, x and y being the pipeline's.
            special = False
            for j in range(first, first + 7 * num_steps):
                special |= (quads[j] & _EXPONENT) == _EXPONENT
            if special:
                for t in range(num_steps):
                    for i in range(2, 7):
                        ok &= np.isfinite(doubles[first + 7 * t + i])
            for t in range(num_steps):
                offsets[out] = doubles[first + 7 * t] - origin_x
                offsets[out + 1] = doubles[first + 7 * t + 1] - origin_y
                out += 2
            confidences[confidence_start + k] = singles[
                (record[FIRST_PATH] + 4 + k * 8 * stride + _POSE_BYTES * num_steps + 8) >> 2]
        confidence_start += num_paths
        finite[a] = ok


class MessageViews:
    """One received message: its bytes and typed views of them from the CDR origin."""

    __slots__ = ('data', 'octets', 'words', 'singles', 'doubles', 'quads', 'size')

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.size = len(data) - _HEADER_BYTES  # from the CDR origin
        self.octets = np.frombuffer(data, np.uint8, self.size, _HEADER_BYTES)
        self.words = np.frombuffer(data, '<u4', self.size // 4, _HEADER_BYTES)
        self.singles = self.words.view('<f4')
        self.doubles = np.frombuffer(data, '<f8', self.size // 8, _HEADER_BYTES)
        self.quads = self.doubles.view('<u8')

    def path_rows(self, record) -> np.ndarray:
        """
        Return an accepted object's paths as (K, 56 T + 16) bytes (a view).

        Each row is one PredictedPath as CDR writes it: pose count, poses, time step,
        confidence (a path of an object with one T has no padding).
        """
        stride = _POSE_BYTES * int(record[STEPS]) + 4 + _PATH_TAIL_BYTES
        return np.ndarray((int(record[PATHS]), stride), np.uint8, self.data,
                          _HEADER_BYTES + int(record[FIRST_PATH]), (stride, 1))


class ObjectSource:
    """One PredictedObject as the output builders read it: the agent fields and its bytes."""

    __slots__ = ('agent_id', 'agent_type', 'current_pose', 'num_modes', 'num_steps',
                 'time_step', 'views', 'record')

    def __init__(self, agent_id: str, agent_type: int, views: MessageViews, record) -> None:
        self.agent_id = agent_id
        self.agent_type = agent_type
        self.views, self.record = views, record
        self.num_modes, self.num_steps = int(record[PATHS]), int(record[STEPS])
        self.time_step = Duration(int(record[STEP_SEC]), int(record[STEP_NANOSEC]))
        values = views.doubles[int(record[KINEMATICS]) >> 3:][:7].tolist()
        self.current_pose = Pose(Point(*values[:3]), Quaternion(*values[3:]))


class _Sources:
    """The objects of a message as :class:`ObjectSource`, made when an output asks."""

    # The decoded message's parts, not the message: no reference cycle, so its megabytes
    # go when the message does, not at the next garbage collection.
    def __init__(self, agent_ids, agent_types, views, records) -> None:
        self._agent_ids, self._agent_types = agent_ids, agent_types
        self._views, self._records = views, records

    def __len__(self) -> int:
        return len(self._agent_ids)

    def __getitem__(self, index: int) -> ObjectSource:
        return ObjectSource(self._agent_ids[index], int(self._agent_types[index]),
                            self._views, self._records[index])


class DecodedPredictedObjects:
    """
    A PredictedObjects read from CDR: the header, the objects, and the pipeline's arrays.

    ``agents[i]`` is object i as an :class:`ObjectSource`; :meth:`agent_batch` gives the
    pipeline's :class:`~wta_pruner.pruner.pipeline.AgentBatch` (offsets from the initial
    pose, float64), with the decoder's rejections. ``selection`` is empty (no field).
    """

    def __init__(self, header: Header, views: MessageViews, records: np.ndarray,
                 agent_ids: List[str], agent_types: np.ndarray, rejections: list,
                 positions: list, probabilities: list) -> None:
        self.header, self.views, self.records = header, views, records
        self.agent_ids, self.agent_types, self.rejections = agent_ids, agent_types, rejections
        self.positions, self.probabilities = positions, probabilities
        self.agents = _Sources(agent_ids, agent_types, views, records)
        self.selection = ''

    def agent_batch(self):
        """Return the pipeline's arrays of the objects (positions are offsets, float64)."""
        from wta_pruner.pruner.pipeline import AgentBatch
        records = self.records
        views = self.views
        kinematics = (records[:, KINEMATICS] >> 3)[:, None] + np.arange(7)
        empty = np.zeros(0, np.float64)
        nanosec = records[:, STEP_NANOSEC]
        # Seconds of each time step; NaN where it is not a normalised Duration.
        step_s = np.where(nanosec < 1_000_000_000, records[:, STEP_SEC] + 1e-9 * nanosec,
                          np.nan)
        return AgentBatch(
            agent_ids=self.agent_ids, num_modes=records[:, PATHS].tolist(),
            num_steps=records[:, STEPS].tolist(), step_s=step_s,
            poses=views.doubles[kinematics].reshape(-1, 7), positions=self.positions,
            covariances=[empty] * len(records), probabilities=self.probabilities,
            agent_types=self.agent_types, rejections=self.rejections)


def _swapped(views: 'MessageViews', records: np.ndarray, start: int, swap: bool,
             every_path: bool = False) -> np.ndarray:
    """
    Return a scanned message in the other byte order, as a read-only uint8 array.

    ``start``: where the objects start (after the header). The paths of the objects the
    scan refused are left zero unless ``every_path``; bytes after the last object too.
    """
    source = np.frombuffer(views.data, np.uint8)
    target = np.zeros(len(source), np.uint8)  # calloc: pages never written cost nothing
    target[:4] = np.frombuffer((CDR_LE if swap else CDR_BE) + bytes(source[2:4]), np.uint8)
    out = MessageViews(target)
    _swap_words(views.words, out.words, 0, 3)  # stamp, frame_id length
    out.octets[12:start - 4] = views.octets[12:start - 4]  # frame_id and padding
    _swap_words(views.words, out.words, (start - 4) >> 2, 1)  # the object count
    _swap_objects(views.words, views.quads, views.octets, out.words, out.quads, out.octets,
                  records, swap, every_path)
    target.flags.writeable = False  # as received bytes are: the kernels' types are theirs
    return target


def _read_header(data: bytes):
    """Return the header, the object count and where the objects start."""
    reader = _Reader(data)
    stamp = Time(*reader.unpack(reader.time, 4))
    header = Header(stamp, reader.string())
    count = reader.count(MIN_OBJECT_BYTES)
    return header, count, reader.offset - _HEADER_BYTES


def _object_ids(views: MessageViews, starts: np.ndarray) -> List[str]:
    """Return the objects' UUIDs as 32 lowercase hex digits, one call for all."""
    text = views.octets[starts[:, None] + np.arange(16)].tobytes().hex()
    return [text[i:i + 32] for i in range(0, len(text), 32)]


_SCAN_ERRORS = {_TRUNCATED: 'message ends at byte {size}, inside an object field at {at}',
                _PAST_END: 'a sequence at byte {at} runs past the end of the {size}-byte '
                           'message'}


def decode_predicted_objects(data: bytes, limits=None) -> DecodedPredictedObjects:
    """
    Read plain CDR PredictedObjects, either byte order; CdrError with where, if malformed.

    :class:`~wta_pruner.ros.forecast_cdr.UnsupportedEncapsulation` (a CdrError) for
    another encapsulation. A big-endian message is scanned as it is (the same scan, its
    counts byte-swapped), then what the scan accepted is written in native order, and
    the rest is read from that: the limits bound the work before anything is swapped.
    ``limits`` has ``max_agents``, ``max_input_modes`` and ``max_mode_steps`` (a
    :class:`~wta_pruner.pruner.pipeline.PruningConfig`; None: its defaults): objects
    beyond them, and objects whose paths differ in length or time step, are rejected
    before any of their poses is read.
    """
    if limits is None:
        from wta_pruner.pruner.pipeline import PruningConfig
        limits = PruningConfig()
    swap = big_endian(data)
    header, count, start = _read_header(data)
    views = MessageViews(data)
    records = np.zeros((count, _COLUMNS), np.int64)
    status, at = _scan_objects(views.words, views.size, start, records,
                               int(limits.max_agents), int(limits.max_input_modes),
                               int(limits.max_mode_steps), swap)
    if status != _OK:
        raise CdrError(_SCAN_ERRORS[status].format(size=len(data), at=at + _HEADER_BYTES))
    if swap:
        views = MessageViews(_swapped(views, records, start, swap))
    reasons = records[:, REASON]
    accepted = np.flatnonzero(reasons == 0)
    values = records[accepted, PATHS] * records[accepted, STEPS]
    position_starts = np.concatenate([[0], np.cumsum(2 * values)])
    offsets = np.empty(int(position_starts[-1]), np.float64)
    confidence_starts = np.concatenate([[0], np.cumsum(records[accepted, PATHS])])
    confidences = np.empty(int(confidence_starts[-1]), np.float32)
    best_labels = np.zeros(len(accepted), np.uint8)
    finite = np.zeros(len(accepted), np.bool_)
    _gather_objects(views.singles, views.doubles, views.quads, views.octets, records, accepted,
                    position_starts, offsets, confidences, best_labels, finite)
    rejections = [_OBJECT_REASONS[code] for code in reasons.tolist()]
    empty = np.zeros(0, np.float64)
    positions = [empty] * count
    probabilities = [empty] * count
    agent_types = np.zeros(count, np.int64)
    agent_types[accepted] = _AGENT_TYPE_OF_LABEL[best_labels]
    # Published as it came, so it must be a probability (NaN included: not one).
    existence = validation.valid_existence_probabilities(
        views.singles[(records[accepted, START] + 16) >> 2])
    for row, index in enumerate(accepted.tolist()):
        positions[index] = offsets[position_starts[row]:position_starts[row + 1]]
        probabilities[index] = confidences[confidence_starts[row]:confidence_starts[row + 1]]
        if not existence[row]:
            rejections[index] = validation.INVALID_EXISTENCE_PROBABILITY
        elif not finite[row]:
            rejections[index] = validation.NON_FINITE_OBJECT
    return DecodedPredictedObjects(header, views, records, _object_ids(views, records[:, START]),
                                   agent_types, rejections, positions, probabilities)


def agent_id_to_uuid_bytes(agent_id: str) -> bytes:
    """
    Return the UUID bytes of an agent id: its 32 lowercase hex digits, else a hash of it.

    Only lowercase hex is read back (what the decoder writes), so ids that differ only in
    case stay different objects. Two ids can map to one UUID (an id and the hex text of
    its hash): :meth:`AutowareOutput.id_rejections` finds them.
    """
    if len(agent_id) == 32 and all(c in '0123456789abcdef' for c in agent_id):
        return bytes.fromhex(agent_id)
    return hashlib.sha256(agent_id.encode('utf-8')).digest()[:16]


def _placed_rows(offsets: np.ndarray, origins: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """
    Return the PredictedPath bytes (N, M, 56 T + 16) of paths given as offsets.

    ``offsets`` (N, M, T, 2) from ``origins`` (N, 3) (x, y, z): placed in float64, heading
    the direction of travel from the origin, z the origin's; ``steps`` (N, 2) each
    object's time step (sec, nanosec). The confidences (the last 4 bytes) are left zero.
    """
    offsets = np.asarray(offsets, dtype=np.float64)
    num_objects, num_paths, num_steps = offsets.shape[:3]
    previous = np.concatenate([np.zeros_like(offsets[:, :, :1]), offsets[:, :, :-1]], axis=2)
    delta = offsets - previous
    heading = 0.5 * np.arctan2(delta[..., 1], delta[..., 0])
    poses = np.zeros(offsets.shape[:3] + (7,), '<f8')
    poses[..., :2] = origins[:, None, None, :2] + offsets
    poses[..., 2] = origins[:, None, None, 2]
    poses[..., 5] = np.sin(heading)
    poses[..., 6] = np.cos(heading)
    pose_bytes = _POSE_BYTES * num_steps
    rows = np.zeros((num_objects, num_paths, pose_bytes + 4 + _PATH_TAIL_BYTES), np.uint8)
    rows[..., :4] = np.frombuffer(_uint32(num_steps), np.uint8)
    rows[..., 4:4 + pose_bytes] = poses.reshape(num_objects, num_paths, -1).view(np.uint8)
    rows[..., 4 + pose_bytes:12 + pose_bytes] = np.ascontiguousarray(
        steps, '<u4').view(np.uint8)[:, None, :]
    return rows


def _uint32(value: int) -> bytes:
    return int(value).to_bytes(4, 'little')


_DEFAULT_SHAPE = (b'\x00' + b'\x00' * 3 + _uint32(0) + b'\x00' * 4 + b'\x00' * 24)

# Columns of an output object's plan: where each part's bytes come from. Sources: the
# input message (offsets from its CDR origin) or the generated bytes. Rows from the
# input: ROWS_AT indexes the input row starts; generated rows lie back to back.
(HEAD_SOURCE, HEAD_AT, HEAD_BYTES, KINEMATICS_SOURCE, KINEMATICS_AT, ROWS_SOURCE, ROWS_AT,
 ROWS, ROW_BYTES, CONFIDENCES_AT, SHAPE_SOURCE, SHAPE_AT, SHAPE_BYTES, ROWS_OUT) = range(14)
_PLAN_COLUMNS = 14
_INPUT, _GENERATED = 0, 1


@numba.njit(cache=True, nogil=True)
def _write_objects(octets, words, singles, offset, source, generated, plans, row_starts,
                   confidences):  # pragma: no cover (compiled)
    """
    Write the objects from ``offset`` on; return where they end.

    ``octets``, ``words``, ``singles``: views of the output from its CDR origin
    (aligned); ``source`` the input message and ``generated`` the generated bytes (uint8,
    from the CDR origin and from 0); ``plans`` (N, columns) say where each object's parts
    come from, and get the output offset of its first row (ROWS_OUT). Every byte is
    written but the padding before the first object's kinematics.
    """
    o = offset
    for n in range(plans.shape[0]):
        plan = plans[n]
        length = plan[HEAD_BYTES]  # object_id, existence, classification: 4-aligned
        at = plan[HEAD_AT]
        if plan[HEAD_SOURCE] == _INPUT:
            octets[o:o + length] = source[at:at + length]
        else:
            octets[o:o + length] = generated[at:at + length]
        o = _align(o + length, 8)
        at = plan[KINEMATICS_AT]
        if plan[KINEMATICS_SOURCE] == _INPUT:
            octets[o:o + _KINEMATICS_BYTES] = source[at:at + _KINEMATICS_BYTES]
        else:
            octets[o:o + _KINEMATICS_BYTES] = generated[at:at + _KINEMATICS_BYTES]
        words[(o + _KINEMATICS_BYTES) >> 2] = plan[ROWS]
        o += _KINEMATICS_BYTES + 4
        plan[ROWS_OUT] = o
        stride = plan[ROW_BYTES]
        for r in range(plan[ROWS]):
            if plan[ROWS_SOURCE] == _INPUT:
                at = row_starts[plan[ROWS_AT] + r]
                octets[o:o + stride] = source[at:at + stride]
            else:
                at = plan[ROWS_AT] + r * stride
                octets[o:o + stride] = generated[at:at + stride]
            singles[(o + stride - 4) >> 2] = confidences[plan[CONFIDENCES_AT] + r]
            o += stride
        length = plan[SHAPE_BYTES]  # starts at 4 mod 8 in both: the same padding
        at = plan[SHAPE_AT]
        if plan[SHAPE_SOURCE] == _INPUT:
            octets[o:o + length] = source[at:at + length]
        else:
            octets[o:o + length] = generated[at:at + length]
        o += length
    return o


class KeptObject:
    """One output object as the pipeline left it: its source and the kept paths."""

    __slots__ = ('source', 'offsets', 'probabilities', 'sources', 'num_steps')

    def __init__(self, source, offsets, probabilities, sources, num_steps) -> None:
        self.source, self.offsets, self.probabilities = source, offsets, probabilities
        self.sources, self.num_steps = sources, num_steps

    @property
    def agent_id(self) -> str:
        """Return the agent id (the UUID as 32 hex digits, or what it is hashed from)."""
        return self.source.agent_id


class EncodedPredictedObjects:
    """An output PredictedObjects: its header, objects and little-endian CDR bytes."""

    __slots__ = ('header', 'agents', 'selection', '_data', '_rows_out')

    def __init__(self, header, agents: List[KeptObject], selection: str) -> None:
        self.header, self.agents, self.selection = header, agents, selection
        self._data = self._rows_out = None

    @property
    def data(self) -> bytes:
        """Return the serialization, as rclpy would publish the message."""
        if self._data is None:
            self._data, self._rows_out = _encode(self.header, self.agents)
        return self._data

    def path_poses(self, index: int) -> np.ndarray:
        """Return object ``index``'s published path poses (M, T, 7) float64 (a view)."""
        data = self.data
        obj = self.agents[index]
        num_paths, num_steps = len(obj.probabilities), obj.num_steps
        stride = _POSE_BYTES * num_steps + 4 + _PATH_TAIL_BYTES
        return np.ndarray((num_paths, num_steps, 7), '<f8', data,
                          _HEADER_BYTES + int(self._rows_out[index]) + 4,
                          (stride, _POSE_BYTES, 8))


def _string(text: str) -> bytes:
    encoded = text.encode('utf-8') + b'\x00'
    return _uint32(len(encoded)) + encoded


class _Generated:
    """Bytes made for the output (not copied from the input), appended as they come."""

    def __init__(self) -> None:
        self.chunks, self.size = [], 0

    def add(self, data) -> int:
        """Append ``data``; return where it starts."""
        at = self.size
        self.chunks.append(data)
        self.size += len(data) if isinstance(data, bytes) else data.nbytes
        return at


def encode_predicted_objects(header, objects: List[KeptObject]) -> bytes:
    """Write PredictedObjects as little-endian CDR from a header and kept objects."""
    return _encode(header, objects)[0]


def _encode(header, objects: List[KeptObject]) -> tuple:
    """
    Return the CDR bytes of PredictedObjects, and where each object's first path is.

    One plan row per object (a Python step each), the paths placed for all objects at
    once per shape, and one compiled pass that writes the message: input bytes where
    the output is the input's (id, classification, kinematics, shape, kept paths).
    """
    prefix = bytearray(_TIME.pack(header.stamp.sec, header.stamp.nanosec)
                       + _string(header.frame_id))
    prefix += b'\x00' * (-len(prefix) % 4) + _uint32(len(objects))
    plans = np.zeros((len(objects), _PLAN_COLUMNS), np.int64)
    generated = _Generated()
    views = next((obj.source.views for obj in objects
                  if isinstance(obj.source, ObjectSource)), None)
    row_starts, placed = [], {}
    confidence_at = input_rows = 0
    for n, obj in enumerate(objects):
        plan, source = plans[n], obj.source
        num_paths, num_steps = len(obj.probabilities), obj.num_steps
        plan[ROWS], plan[ROW_BYTES] = num_paths, _POSE_BYTES * num_steps + 4 + _PATH_TAIL_BYTES
        plan[CONFIDENCES_AT] = confidence_at
        confidence_at += num_paths
        own = isinstance(source, ObjectSource) and source.views is views
        if own:
            record = source.record
            plan[HEAD_AT], plan[KINEMATICS_AT] = record[START], record[KINEMATICS]
            plan[HEAD_BYTES] = 24 + _CLASSIFICATION_BYTES * record[CLASSES]
            plan[SHAPE_AT], plan[SHAPE_BYTES] = record[SHAPE], record[END] - record[SHAPE]
        else:
            head, kinematics, shape = _object_parts(source)
            plan[HEAD_SOURCE] = plan[KINEMATICS_SOURCE] = plan[SHAPE_SOURCE] = _GENERATED
            plan[HEAD_AT], plan[HEAD_BYTES] = generated.add(head), len(head)
            plan[KINEMATICS_AT] = generated.add(kinematics)
            plan[SHAPE_AT], plan[SHAPE_BYTES] = generated.add(shape), len(shape)
        if own and obj.sources is not None and num_steps == source.num_steps:
            # Input paths, bit for bit: the rows of the input (count, poses, time step).
            plan[ROWS_AT] = input_rows
            input_rows += num_paths
            row_starts.append(record[FIRST_PATH] + plan[ROW_BYTES] * np.asarray(
                obj.sources, np.int64))
        elif isinstance(source, _CutSource):  # input poses cut to a bounded type
            plan[ROWS_SOURCE], plan[ROWS_AT] = _GENERATED, generated.add(source.rows)
        else:
            plan[ROWS_SOURCE] = _GENERATED
            placed.setdefault((num_paths, num_steps), []).append(n)
    for rows in _placed_groups(objects, placed):  # all merged paths of one shape at once
        members, block = rows
        at = generated.add(block)
        plans[members, ROWS_AT] = at + np.arange(len(members)) * block[0].nbytes
    confidences = (np.concatenate([obj.probabilities for obj in objects]).astype('<f4')
                   if objects else np.zeros(0, '<f4'))
    source = views.octets if views is not None else _NO_BYTES
    generated_bytes = (np.frombuffer(b''.join(generated.chunks), np.uint8) if generated.size
                       else _NO_BYTES)
    starts = np.concatenate(row_starts) if row_starts else np.zeros(0, np.int64)
    # Objects start 4-aligned: the first after the header, the others after a shape's
    # float64 dimensions, so 8-aligned; a head is 24 + 8 n bytes: only the first object
    # can need 4 bytes of padding before its kinematics.
    padding = (-(len(prefix) + int(plans[0, HEAD_BYTES]))) % 8 if len(plans) else 0
    size = len(prefix) + padding + int(
        (plans[:, HEAD_BYTES] + _KINEMATICS_BYTES + 4 + plans[:, ROWS] * plans[:, ROW_BYTES]
         + plans[:, SHAPE_BYTES]).sum())
    # 8 bytes before the CDR origin (the encapsulation header is the last 4 of them), so
    # that the views from the origin are aligned. The writer fills every byte but that
    # padding.
    buffer = np.empty(8 + size + (-size) % 8, np.uint8)
    cdr = buffer[8:]
    buffer[4:8] = np.frombuffer(CDR_LE + b'\x00\x00', np.uint8)
    cdr[:len(prefix)] = np.frombuffer(bytes(prefix), np.uint8)
    if padding:
        cdr[len(prefix) + int(plans[0, HEAD_BYTES]):][:padding] = 0
    end = _write_objects(cdr, cdr.view(np.uint32), cdr.view(np.float32), len(prefix), source,
                         generated_bytes, plans, starts, confidences)
    if end != size:  # a bug: the plans and the writer disagree
        raise RuntimeError(f'PredictedObjects writer wrote {end} of {size} bytes')
    return buffer[4:8 + size].tobytes(), plans[:, ROWS_OUT].copy()


_NO_BYTES = np.frombuffer(b'\x00', np.uint8)  # (read-only, as the input's view is)


def _placed_groups(objects: List[KeptObject], placed: dict):
    """Yield (members, rows (N, M, stride)) per shape of the paths placed from offsets."""
    for members in placed.values():
        sources = [objects[n].source for n in members]
        origins = np.array([(s.current_pose.position.x, s.current_pose.position.y,
                             s.current_pose.position.z) for s in sources], np.float64)
        steps = np.array([(int(s.time_step.sec) & 0xFFFFFFFF, int(s.time_step.nanosec))
                          for s in sources], np.int64)
        offsets = np.stack([objects[n].offsets for n in members])
        yield np.array(members), _placed_rows(offsets, origins, steps)


class AutowareOutput:
    """
    Build the output as PredictedObjects bytes (the node's ``output`` builder).

    ``path_bound`` and ``pose_bound``: the installed type's bounds of paths per object
    and poses per path (None: unbounded, as the released type).
    """

    def __init__(self, path_bound: Optional[int] = None,
                 pose_bound: Optional[int] = None) -> None:
        self.path_bound, self.pose_bound = path_bound, pose_bound
        self.truncated = 0  # outputs cut to the type's bounds, since start

    @staticmethod
    def id_rejections(agent_ids) -> list:
        """
        Return per agent ``duplicate_object_id`` where its UUID is an earlier agent's, else None.

        An id that is an earlier agent's own is left to the pipeline
        (``duplicate_agent_id``); this finds two ids that map to one UUID.
        """
        owners = {}
        reasons = []
        for agent_id in agent_ids:
            uuid = agent_id_to_uuid_bytes(agent_id)
            owner = owners.setdefault(uuid, agent_id)
            reasons.append(None if owner == agent_id else validation.DUPLICATE_OBJECT_ID)
        return reasons

    def agent(self, source, offsets: np.ndarray, probabilities: np.ndarray,
              covariances: Optional[np.ndarray], sources: Optional[np.ndarray] = None
              ) -> KeptObject:
        """
        Keep one object: its input agent and the kept paths (offsets, M x T x 2).

        Written with the others when the message's bytes are asked for: kept input
        paths as their bytes, merged ones placed from the offsets.
        """
        if self.path_bound is not None and len(probabilities) > self.path_bound:
            self.truncated += 1  # the most probable paths, renormalised
            offsets, probabilities = offsets[:self.path_bound], probabilities[:self.path_bound]
            probabilities = probabilities / np.sum(probabilities, dtype=np.float64)
            sources = None if sources is None else sources[:self.path_bound]
        num_steps = offsets.shape[1]
        if self.pose_bound is not None and num_steps > self.pose_bound:
            self.truncated += 1  # the horizon cut at the bound
            num_steps = self.pose_bound
            offsets = offsets[:, :num_steps]
            if isinstance(source, ObjectSource) and sources is not None:
                return _cut_input_paths(source, offsets, probabilities, sources, num_steps)
        return KeptObject(source, offsets, probabilities, sources, num_steps)

    array = EncodedPredictedObjects


class _CutSource:
    """An input object whose kept paths are cut to a bound: its parts, its own rows."""

    __slots__ = ('agent_id', 'agent_type', 'current_pose', 'time_step', 'parts', 'rows')


def _cut_input_paths(source, offsets, probabilities, sources, num_steps) -> KeptObject:
    """Keep the first ``num_steps`` input poses of the kept paths (a bounded type)."""
    views, record = source.views, source.record
    data = views.data
    start = _HEADER_BYTES + int(record[START])
    kinematics = _HEADER_BYTES + int(record[KINEMATICS])
    cut = _CutSource()
    cut.agent_id, cut.agent_type = source.agent_id, source.agent_type
    cut.current_pose, cut.time_step = source.current_pose, source.time_step
    cut.parts = (data[start:start + 24 + _CLASSIFICATION_BYTES * int(record[CLASSES])],
                 data[kinematics:kinematics + _KINEMATICS_BYTES],
                 data[_HEADER_BYTES + int(record[SHAPE]):_HEADER_BYTES + int(record[END])])
    pose_bytes = _POSE_BYTES * num_steps
    rows = views.path_rows(record)[np.asarray(sources, np.intp)]
    cut.rows = np.concatenate([rows[:, :4 + pose_bytes], rows[:, -12:]], axis=1)
    cut.rows[:, :4] = np.frombuffer(_uint32(num_steps), np.uint8)
    return KeptObject(cut, offsets, probabilities, None, num_steps)


def _object_parts(source) -> tuple:
    """Head, kinematics and shape bytes of an object that is not the input's own."""
    parts = getattr(source, 'parts', None)
    if parts is not None:  # an input object cut to a bound
        return parts
    label = AGENT_TYPE_TO_LABEL.get(int(source.agent_type), 0)
    head = b''.join((agent_id_to_uuid_bytes(source.agent_id), np.float32(1.0).tobytes(),
                     _uint32(1), bytes((label, 0, 0, 0)), np.float32(1.0).tobytes()))
    p, q = source.current_pose.position, source.current_pose.orientation
    kinematics = np.zeros(KINEMATICS_DOUBLES, '<f8')
    kinematics[:7] = (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
    return head, kinematics.tobytes(), _DEFAULT_SHAPE


def swap_byte_order(data: bytes) -> bytes:
    """
    Return PredictedObjects bytes in the other byte order: every value's bytes reversed.

    Its big-endian twin of a little-endian message, and back (tests and benchmarks make
    big-endian input with it; the node reads big-endian, it never writes it).
    """
    from wta_pruner.pruner.pipeline import PruningConfig
    swap = big_endian(data)
    _, count, start = _read_header(data)
    views = MessageViews(data)
    records = np.zeros((count, _COLUMNS), np.int64)
    limits = PruningConfig()
    status, at = _scan_objects(views.words, views.size, start, records, limits.max_agents,
                               limits.max_input_modes, limits.max_mode_steps, swap)
    if status != _OK:
        raise CdrError(_SCAN_ERRORS[status].format(size=len(data), at=at + _HEADER_BYTES))
    return _swapped(views, records, start, swap, every_path=True).tobytes()


# An agent forecast's fields that an output object is made from (a ForecastArray's agent
# has them, and more).
AgentSource = namedtuple('AgentSource', 'agent_id agent_type current_pose time_step')


def compile_kernels() -> None:
    """
    Compile the scanner, the gather and the writer (or load them from numba's cache).

    The node calls this when it starts with PredictedObjects, so that no message pays.
    """
    probe = AgentSource('probe', UNKNOWN, Pose(Point(0.0, 0.0, 0.0),
                                               Quaternion(0.0, 0.0, 0.0, 1.0)), Duration(0, 0))
    probe = AutowareOutput().agent(probe, np.zeros((1, 1, 2)), np.ones(1), None)
    data = encode_predicted_objects(Header(Time(0, 0), ''), [probe])
    decode_predicted_objects(swap_byte_order(data))  # the big-endian path's kernels
    decoded = decode_predicted_objects(data)
    kept = AutowareOutput().agent(decoded.agents[0], np.zeros((1, 1, 2)), np.ones(1), None,
                                  np.zeros(1, np.int64))
    encode_predicted_objects(decoded.header, [kept])
