"""
The node's markers: a MarkerArray of line strips, written as CDR bytes from arrays.

:func:`forecast_markers` and :func:`predicted_objects_markers` draw an output of each
interface: a DELETEALL, then one line strip per kept mode from the agent's current
pose, namespace the agent id, opacity by probability (float64 points: exact at map
coordinates).

rclpy's Marker takes one ``geometry_msgs/Point`` object per point; an output of 64
objects of 6 paths of 80 poses is 31,000 of them. :func:`line_strip_markers` writes the
same MarkerArray (a DELETEALL, then one LINE_STRIP per path) from numpy arrays, every
offset a cumulative sum and every field one scatter, as little-endian CDR (XCDR1, as
rmw_fastrtps writes it), for a raw publisher. The field order is Jazzy's
``visualization_msgs/Marker``; ``test/test_predicted_objects_cdr.py`` checks the bytes
against rclpy's serializer. numpy only: the node loads no compiler to draw.
"""

from typing import Sequence

import numpy as np

from wta_pruner.ros.forecast_cdr import CDR_LE

LINE_STRIP, ADD, DELETEALL = 4, 0, 3  # Marker.type and Marker.action constants
_EMPTY = np.zeros(0, np.uint8)
# Bytes of a Marker from its pose (8-aligned) to its point count: pose 56, scale 24,
# color 16, lifetime 8, frame_locked 1, padding 3; then the count, and the points.
_POSE_TO_COUNT = 108
# From the end of the points (8-aligned) to the end of the Marker: colors (none), the
# texture's resource, header and format, its data and uv_coordinates (none), text,
# mesh_resource, mesh_file (empty), mesh_use_embedded_materials. Empty strings are a
# length word of 1 (the NUL) at these offsets.
_TAIL_BYTES = 73
_TAIL_EMPTY_STRINGS = (4, 20, 28, 44, 52, 60)


def _align4(size):
    return (size + 3) // 4 * 4


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> tuple:
    """Return (index of each element in its range, the range it belongs to), flat."""
    owner = np.repeat(np.arange(lengths.shape[0]), lengths)
    firsts = np.cumsum(lengths) - lengths
    return np.arange(owner.shape[0]) - firsts[owner] + starts[owner], owner


def _write_markers(sec, nanosec, frame_id, texts, text_starts, text_ends, types, actions,
                   ids, scales, colors, points, point_starts) -> np.ndarray:
    """
    Return the CDR bytes (from the origin) of a MarkerArray: no loop over markers.

    Marker m has namespace ``texts[text_starts[m]:text_ends[m]]``, ``types[m]``,
    ``actions[m]``, ``ids[m]``, ``scales[m]`` (scale.x), ``colors[m]`` (r, g, b, a) and
    the points ``points[point_starts[m]:point_starts[m + 1]]`` (x, y, z); the pose is the
    identity, everything else empty.

    Every marker starts 4 bytes past a multiple of 8: the array's count takes the first
    4, and a marker's bytes after its 8-aligned pose are 188 + 24 n long up to the next
    one (4 of them padding). So each marker's padding before its pose follows from its
    own string lengths, and every offset is a cumulative sum.
    """
    count = types.shape[0]
    name_lengths = text_ends - text_starts
    num_points = np.diff(point_starts)
    frame_bytes = _align4(13 + frame_id.shape[0])  # stamp 8, length 4, text and NUL
    name_bytes = _align4(5 + name_lengths)
    pad = (frame_bytes + name_bytes) % 8  # 0 or 4: what aligns the pose to 8
    sizes = frame_bytes + name_bytes + 12 + pad + _POSE_TO_COUNT + 4 + 24 * num_points \
        + _TAIL_BYTES + 3
    starts = 4 + np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    names = starts + frame_bytes
    fields = names + name_bytes  # id, type, action
    poses = fields + 12 + pad
    firsts = poses + _POSE_TO_COUNT + 4  # the first point, or the tail without points
    tails = firsts + 24 * num_points
    size = int(tails[-1]) + _TAIL_BYTES if count else 4
    buffer = np.zeros(size + (-size) % 8, np.uint8)
    octets, words = buffer, buffer.view(np.uint32)
    singles, doubles = buffer.view(np.float32), buffer.view(np.float64)
    words[0] = count
    words[starts >> 2] = sec & 0xFFFFFFFF
    words[(starts >> 2) + 1] = nanosec
    words[(starts >> 2) + 2] = frame_id.shape[0] + 1
    octets[(starts[:, None] + 12 + np.arange(frame_id.shape[0])).ravel()] = np.tile(
        frame_id, count)
    words[names >> 2] = name_lengths + 1
    source, owner = _ranges(text_starts, name_lengths)
    octets[names[owner] + 4 + source - text_starts[owner]] = texts[source]
    words[fields >> 2] = ids & 0xFFFFFFFF
    words[(fields >> 2) + 1] = types
    words[(fields >> 2) + 2] = actions
    doubles[(poses >> 3) + 6] = 1.0  # orientation.w
    doubles[(poses >> 3) + 7] = scales  # scale.x; y, z zero
    singles[((poses + 80) >> 2)[:, None] + np.arange(4)] = colors
    words[(poses + _POSE_TO_COUNT) >> 2] = num_points
    point, owner = _ranges(point_starts[:-1], num_points)
    place = (firsts[owner] >> 3) + 3 * (point - point_starts[owner])
    doubles[place[:, None] + np.arange(3)] = points[point]
    for offset in _TAIL_EMPTY_STRINGS:
        words[(tails + offset) >> 2] = 1
    return buffer[:size]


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
    cdr = _write_markers(*arguments)
    return CDR_LE + b'\x00\x00' + cdr.tobytes()  # the encapsulation header, then CDR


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
