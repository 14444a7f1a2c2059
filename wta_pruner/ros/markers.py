"""
The node's markers: a MarkerArray of line strips, written as CDR bytes from arrays.

:func:`forecast_markers` and :func:`predicted_objects_markers` draw an output of each
interface: a DELETEALL, then one line strip per kept mode from the agent's current
pose, namespace the agent id, opacity by probability (float64 points: exact at map
coordinates).

rclpy's Marker takes one ``geometry_msgs/Point`` object per point; an output of 64
objects of 6 paths of 80 poses is 31,000 of them. :func:`line_strip_markers` writes the
same MarkerArray (a DELETEALL, then one LINE_STRIP per path) from numpy arrays in one
compiled pass, as little-endian CDR (XCDR1, as rmw_fastrtps writes it), for a raw
publisher. The field order is Jazzy's ``visualization_msgs/Marker``;
``test/test_predicted_objects_cdr.py`` checks the bytes against rclpy's serializer.
"""

from typing import Sequence

import numba
import numpy as np

from wta_pruner.pruner.kernel_cache import configure_kernel_cache
from wta_pruner.ros.forecast_cdr import CDR_LE

configure_kernel_cache()  # before the kernels: a cache numba can write (read-only installs)

LINE_STRIP, ADD, DELETEALL = 4, 0, 3  # Marker.type and Marker.action constants
_EMPTY = np.zeros(0, np.uint8)


@numba.njit(cache=True, nogil=True)
def _align(offset, alignment):  # pragma: no cover (compiled)
    return (offset + alignment - 1) // alignment * alignment


@numba.njit(cache=True, nogil=True)
def _put_string(octets, words, o, text, start, end, write):  # pragma: no cover (compiled)
    o = _align(o, 4)
    length = end - start
    if write:
        words[o >> 2] = length + 1  # with the NUL, which the zeroed buffer has
        octets[o + 4:o + 4 + length] = text[start:end]
    return o + 4 + length + 1


@numba.njit(cache=True, nogil=True)
def _write_markers(octets, words, singles, doubles, write, sec, nanosec, frame_id, texts,
                   text_starts, text_ends, types, actions, ids, scales, colors, points,
                   point_starts):  # pragma: no cover (compiled)
    """
    Write (or with ``write`` false, only measure) a MarkerArray; return its size in bytes.

    ``octets``, ``words``, ``singles``, ``doubles``: views of one zeroed buffer from the
    CDR origin (aligned: the buffer has 8 bytes before it). Marker m has namespace
    ``texts[text_starts[m]:text_ends[m]]``, ``types[m]``, ``actions[m]``,
    ``ids[m]``, ``scales[m]`` (scale.x), ``colors[m]`` (r, g, b, a) and the points
    ``points[point_starts[m]:point_starts[m + 1]]`` (x, y, z); the pose is the identity,
    everything else empty.
    """
    count = types.shape[0]
    if write:
        words[0] = count
    o = 4
    for m in range(count):
        o = _align(o, 4)  # header
        if write:
            words[o >> 2] = sec & 0xFFFFFFFF
            words[(o >> 2) + 1] = nanosec
        o = _put_string(octets, words, o + 8, frame_id, 0, frame_id.shape[0], write)
        o = _put_string(octets, words, o, texts, text_starts[m], text_ends[m], write)
        o = _align(o, 4)
        if write:
            words[o >> 2] = ids[m] & 0xFFFFFFFF
            words[(o >> 2) + 1] = types[m]
            words[(o >> 2) + 2] = actions[m]
        o = _align(o + 12, 8)  # pose: the identity
        if write:
            doubles[(o >> 3) + 6] = 1.0
            doubles[(o >> 3) + 7] = scales[m]  # scale.x; y, z zero
            for c in range(4):
                singles[((o + 80) >> 2) + c] = colors[m, c]
        o += 56 + 24 + 16 + 8 + 1  # pose, scale, color, lifetime, frame_locked
        o = _align(o, 4)
        num_points = point_starts[m + 1] - point_starts[m]
        if write:
            words[o >> 2] = num_points
        o += 4
        if num_points > 0:
            o = _align(o, 8)
            if write:
                base = o >> 3
                for p in range(num_points):
                    for c in range(3):
                        doubles[base + 3 * p + c] = points[point_starts[m] + p, c]
            o += 24 * num_points
        o = _align(o, 4) + 4  # colors: none
        o = _put_string(octets, words, o, texts, 0, 0, write)  # texture_resource
        o = _align(o, 4) + 8  # texture: header stamp
        o = _put_string(octets, words, o, texts, 0, 0, write)  # texture frame_id
        o = _put_string(octets, words, o, texts, 0, 0, write)  # format
        o = _align(o, 4) + 4 + 4  # texture data, uv_coordinates: none
        o = _put_string(octets, words, o, texts, 0, 0, write)  # text
        o = _put_string(octets, words, o, texts, 0, 0, write)  # mesh_resource
        o = _put_string(octets, words, o, texts, 0, 0, write)  # mesh_file.filename
        o = _align(o, 4) + 4 + 1  # mesh_file.data: none; mesh_use_embedded_materials
    return o


def probability_colors(probabilities: np.ndarray) -> np.ndarray:
    """Return (M, 4) RGBA of kept modes: orange to red, opacity by probability / the top."""
    probabilities = np.asarray(probabilities, dtype=np.float64)
    top = probabilities.max() if probabilities.size else 1.0
    shade = probabilities / top if top > 0 else np.ones_like(probabilities)
    return np.stack([np.ones_like(shade), 0.6 * (1.0 - shade), np.full_like(shade, 0.1),
                     0.25 + 0.75 * shade], axis=-1)


def line_strip_markers(header, namespaces: Sequence[str], strips_per_namespace: Sequence[int],
                       colors: np.ndarray, points: np.ndarray, point_starts: np.ndarray,
                       line_width_m: float = 0.15) -> bytes:
    """
    Return the CDR bytes of a DELETEALL, then one LINE_STRIP per strip.

    Strips come grouped by namespace: ``strips_per_namespace[i]`` strips in
    ``namespaces[i]``, with ids 0, 1, ... in each; strip s has colour ``colors[s]``
    (RGBA) and the points ``points[point_starts[s]:point_starts[s + 1]]`` (x, y, z
    float64; ``point_starts`` has one entry more than there are strips, the first 0).
    Everything else as a default Marker, pose the identity.
    """
    counts = np.asarray(strips_per_namespace, dtype=np.int64)
    encoded = [text.encode('utf-8') for text in namespaces]
    bounds = np.cumsum([0] + [len(text) for text in encoded]).astype(np.int64)
    texts = np.frombuffer(b''.join(encoded), np.uint8) if encoded else _EMPTY
    group = np.repeat(np.arange(len(counts)), counts)  # each strip's namespace
    num_strips = int(counts.sum())
    marker_ids = np.arange(num_strips) - np.repeat(np.cumsum(counts) - counts, counts)
    # Marker 0 is the DELETEALL: no namespace, no points.
    text_starts = np.concatenate([[0], bounds[group]]).astype(np.int64)
    text_ends = np.concatenate([[0], bounds[group + 1]]).astype(np.int64)
    types = np.concatenate([[0], np.full(num_strips, LINE_STRIP)]).astype(np.int64)
    actions = np.concatenate([[DELETEALL], np.full(num_strips, ADD)]).astype(np.int64)
    ids = np.concatenate([[0], marker_ids]).astype(np.int64)
    scales = np.concatenate([[0.0], np.full(num_strips, line_width_m)])
    rgba = np.concatenate([np.zeros((1, 4)), np.asarray(colors, np.float64).reshape(-1, 4)]
                          ).astype(np.float32)
    point_starts = np.concatenate([[0], np.asarray(point_starts, np.int64)]).astype(np.int64)
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    frame_id = np.frombuffer(header.frame_id.encode('utf-8'), np.uint8)
    arguments = (int(header.stamp.sec), int(header.stamp.nanosec), frame_id, texts,
                 text_starts, text_ends, types, actions, ids, scales, rgba, points,
                 point_starts)
    probe = np.zeros(8, np.uint8)
    size = _write_markers(probe, probe.view(np.uint32), probe.view(np.float32),
                          probe.view(np.float64), False, *arguments)
    # 8 bytes before the CDR origin (the encapsulation header is the last 4 of them), so
    # that the views from the origin are aligned.
    buffer = np.zeros(8 + size + (-size) % 8, np.uint8)
    cdr = buffer[8:]
    _write_markers(cdr, cdr.view(np.uint32), cdr.view(np.float32), cdr.view(np.float64),
                   True, *arguments)
    buffer[4:6] = np.frombuffer(CDR_LE, np.uint8)
    return buffer[4:8 + size].tobytes()


def compile_kernels() -> None:
    """Compile the writer (or load it from numba's cache); the node calls it at start."""
    from wta_pruner.ros.forecast_cdr import Header, Time
    line_strip_markers(Header(Time(0, 0), ''), ['a'], [1], np.ones((1, 4)), np.zeros((1, 3)),
                       [0, 1])


def _strips(header, agents, num_paths, points, probabilities, line_width_m) -> bytes:
    """Write the strips of every agent: its (M, T + 1, 3) points and (M,) probabilities."""
    namespaces = [agent.agent_id for agent in agents]
    colors = [probability_colors(p) for p in probabilities]
    lengths = [np.full(m, strip.shape[1]) for m, strip in zip(num_paths, points)]
    starts = np.concatenate([[0]] + lengths).cumsum()
    return line_strip_markers(header, namespaces, num_paths,
                              np.concatenate(colors) if colors else np.zeros((0, 4)),
                              np.concatenate([s.reshape(-1, 3) for s in points])
                              if points else np.zeros((0, 3)), starts, line_width_m)


def forecast_markers(output, line_width_m: float = 0.15) -> bytes:
    """
    Return the MarkerArray bytes of a ForecastArray output: a strip per kept mode.

    ``output`` is an :class:`~wta_pruner.ros.forecast_cdr.EncodedForecastArray` or a
    ForecastArray; each strip runs from the current pose through the mode's steps.
    """
    from wta_pruner.ros.conversions import float32_values, forecast_positions
    points, probabilities = [], []
    for agent in output.agents:
        positions = forecast_positions(agent)
        start = agent.current_pose.position
        strips = np.zeros((positions.shape[0], positions.shape[1] + 1, 3))
        strips[:, 0, :2] = (start.x, start.y)
        strips[:, 1:, :2] = positions
        points.append(strips)
        probabilities.append(float32_values(agent.probabilities))
    return _strips(output.header, output.agents, [len(p) for p in probabilities], points,
                   probabilities, line_width_m)


def predicted_objects_markers(output, line_width_m: float = 0.15) -> bytes:
    """
    Return the MarkerArray bytes of a PredictedObjects output: a strip per path.

    ``output`` is an :class:`~wta_pruner.ros.predicted_objects_cdr.EncodedPredictedObjects`;
    each strip starts at the initial pose and runs through the published poses (z
    included); namespace the object id, id the path's rank.
    """
    points, probabilities = [], []
    for index, obj in enumerate(output.agents):
        poses = output.path_poses(index)
        start = obj.source.current_pose.position
        strips = np.empty((poses.shape[0], poses.shape[1] + 1, 3), np.float64)
        strips[:, 0] = (start.x, start.y, start.z)
        strips[:, 1:] = poses[..., :3]
        points.append(strips)
        probabilities.append(obj.probabilities)
    return _strips(output.header, output.agents, [len(p) for p in points], points,
                   probabilities, line_width_m)
