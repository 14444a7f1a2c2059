"""
Trajectory data sets: readers, fixed-step resampling, training windows and splits.

Two file formats are read into :class:`Track` objects, each one agent's positions on a
uniform time grid:

- ETH/UCY text files, ``frame<TAB>ped_id<TAB>x<TAB>y`` (:func:`read_eth_ucy`), already
  sampled every 10 frames (0.4 s);
- generic CSV files with a header naming at least ``t,agent_id,x,y`` (:func:`read_csv_tracks`),
  at any times, linearly resampled onto multiples of the step.

:func:`make_windows` cuts tracks into (history, future) pairs for training and evaluation;
:func:`eth_ucy_split` reads the standard leave-one-scene-out splits and :func:`split_tracks`
makes time or agent splits of any other data. Numpy only: no ROS, no torch.
"""

import csv
from dataclasses import dataclass
import math
from numbers import Integral
import pathlib
import re
from typing import Optional, Sequence

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

AGENT_TYPES = ('unknown', 'vehicle', 'pedestrian', 'cyclist')
AGENT_TYPE_CODES = {name: code for code, name in enumerate(AGENT_TYPES)}
PEDESTRIAN = AGENT_TYPE_CODES['pedestrian']
ETH_UCY_SCENES = ('eth', 'hotel', 'univ', 'zara1', 'zara2')
SPLITS = ('train', 'val', 'test')
CSV_REQUIRED_COLUMNS = ('t', 'agent_id', 'x', 'y')

# Relative tolerance of "one step apart" and of grid alignment, in units of the step.
_STEP_TOLERANCE = 1e-6
_PIECE_SUFFIX = re.compile(r'#\d+$')


@dataclass(frozen=True, eq=False)
class Track:
    """
    One agent's positions on a uniform time grid.

    ``times`` is (L,) seconds spaced by one step, ``positions`` (L, 2) metres. Pieces of
    one agent split at gaps get the ids ``scene/agent``, ``scene/agent#1``, ...
    Equality is identity (the fields hold arrays).
    """

    agent_id: str
    agent_type: int
    times: np.ndarray
    positions: np.ndarray
    scene: str

    def __post_init__(self) -> None:
        """Coerce the arrays to float64 and check that their shapes agree."""
        times = np.asarray(self.times, dtype=np.float64)
        positions = np.asarray(self.positions, dtype=np.float64)
        if times.ndim != 1 or positions.shape != (times.shape[0], 2):
            raise ValueError(
                f'Track {self.agent_id!r}: times must be (L,) and positions (L, 2), got '
                f'{times.shape} and {positions.shape}')
        object.__setattr__(self, 'times', times)
        object.__setattr__(self, 'positions', positions)
        object.__setattr__(self, 'agent_type', int(self.agent_type))
        object.__setattr__(self, 'agent_id', str(self.agent_id))
        object.__setattr__(self, 'scene', str(self.scene))


@dataclass(frozen=True, eq=False)
class Windows:
    """
    Fixed-length (history, future) pairs cut from tracks, stacked over W windows.

    ``history[:, -1]`` is the position at ``now_s``; ``future[:, s]`` is the position
    ``(s + 1) * step_s`` later. ``step_s`` is NaN when it could not be known (no track
    had two samples). Equality is identity (the fields hold arrays).
    """

    history: np.ndarray
    future: np.ndarray
    agent_ids: list
    agent_types: np.ndarray
    scenes: list
    now_s: np.ndarray
    step_s: float


# --------------------------------------------------------------------------- readers


def _read_lines(path) -> list:
    try:
        with open(path, encoding='utf-8-sig') as stream:
            return stream.read().splitlines()
    except UnicodeDecodeError as error:
        raise ValueError(f'{path}: not a UTF-8 text file ({error})') from None


def _is_data_line(line: str) -> bool:
    return bool(line.split('#', 1)[0].strip())


def _data_line_numbers(lines: list) -> np.ndarray:
    """Return the 1-based numbers of the lines np.loadtxt reads (not blank, no comment)."""
    return np.array([number for number, line in enumerate(lines, 1) if _is_data_line(line)],
                    dtype=np.int64)


def _eth_ucy_syntax_error(path, lines: list) -> ValueError:
    """Find the first line that is not four numbers (only called once parsing failed)."""
    for number, line in enumerate(lines, 1):
        if not _is_data_line(line):
            continue
        fields = line.split('#', 1)[0].split()
        if len(fields) != 4:
            return ValueError(
                f'{path}, line {number}: expected 4 columns (frame, ped_id, x, y), got '
                f'{len(fields)}: {line!r}')
        for column, field in enumerate(fields, 1):
            try:
                float(field)
            except ValueError:
                return ValueError(f'{path}, line {number}, column {column}: {field!r} is '
                                  'not a number')
    return ValueError(f'{path}: cannot be read as frame, ped_id, x, y columns')


def _format_id(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else repr(float(value))


def _check_positive(name: str, value) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f'{name} must be a finite number > 0, got {value!r}')
    return value


def read_eth_ucy(path: str, step_s: float = 0.4, frame_period_s: float = 0.04) -> list:
    """
    Read an ETH/UCY ``frame ped_id x y`` file into pedestrian tracks.

    Columns are whitespace (normally tab) separated numbers; blank lines and ``#``
    comments are skipped. Time is ``frame * frame_period_s``. Consecutive samples of a
    pedestrian must be ``step_s`` apart; a larger gap splits the track into
    ``scene/ped``, ``scene/ped#1``, ... (numbered over the pieces kept), and pieces of
    fewer than 2 samples are dropped. The scene is the file stem. Raises ValueError
    naming the file and line for malformed or non-finite values, a pedestrian seen
    twice in one frame, or samples closer together than ``step_s``.
    """
    step_s = _check_positive('step_s', step_s)
    frame_period_s = _check_positive('frame_period_s', frame_period_s)
    path = pathlib.Path(path)
    scene = path.stem
    lines = _read_lines(path)
    if not any(_is_data_line(line) for line in lines):
        return []
    try:
        table = np.loadtxt(lines, dtype=np.float64, comments='#', ndmin=2)
    except ValueError:
        raise _eth_ucy_syntax_error(path, lines) from None
    if table.shape[1] != 4:
        raise _eth_ucy_syntax_error(path, lines)
    bad = ~np.isfinite(table)
    if bad.any():
        row, column = np.argwhere(bad)[0]
        raise ValueError(f'{path}, line {_data_line_numbers(lines)[row]}, column {column + 1}: '
                         f'{float(table[row, column])} is not a finite number')
    frames, peds, xy = table[:, 0], table[:, 1], table[:, 2:4]
    order = np.lexsort((frames, peds))
    frames, peds, xy = frames[order], peds[order], xy[order]
    times = frames * frame_period_s
    same_ped = peds[1:] == peds[:-1]
    delta = np.diff(times)
    tolerance = _STEP_TOLERANCE * step_s
    duplicate = same_ped & (delta == 0)
    too_close = same_ped & (delta > 0) & (delta < step_s - tolerance)
    for problem, text in ((duplicate, 'appears twice in frame'),
                          (too_close, 'has samples closer than step_s at frame')):
        if problem.any():
            first = np.flatnonzero(problem)[0]
            numbers = _data_line_numbers(lines)[order[first:first + 2]]
            raise ValueError(
                f'{path}, lines {numbers[0]} and {numbers[1]}: pedestrian '
                f'{_format_id(peds[first + 1])} {text} {_format_id(frames[first + 1])} '
                f'(step_s={step_s:g} s, frame_period_s={frame_period_s:g} s)')
    breaks = np.flatnonzero(~same_ped | (delta > step_s + tolerance)) + 1
    bounds = np.concatenate([[0], breaks, [len(times)]])
    tracks, pieces = [], {}
    for start, stop in zip(bounds[:-1], bounds[1:]):
        if stop - start < 2:
            continue
        ped = _format_id(peds[start])
        piece = pieces.get(ped, 0)
        pieces[ped] = piece + 1
        agent_id = f'{scene}/{ped}' + (f'#{piece}' if piece else '')
        tracks.append(Track(agent_id, PEDESTRIAN, times[start:stop], xy[start:stop], scene))
    return tracks


def resample_track(times, positions, step_s: float, max_gap_s: float) -> list:
    """
    Resample one agent linearly onto multiples of ``step_s``, split at long gaps.

    ``times`` (N,) need not be sorted but must not repeat; ``positions`` is (N, 2).
    Samples more than ``max_gap_s`` apart are never interpolated between: the track is
    split there. Return a list of ``(grid_times (M,), grid_positions (M, 2))``, one per
    piece that covers at least one grid time ``k * step_s``.
    """
    step_s = _check_positive('step_s', step_s)
    max_gap_s = _check_positive('max_gap_s', max_gap_s)
    times = np.asarray(times, dtype=np.float64)
    positions = np.asarray(positions, dtype=np.float64)
    if times.ndim != 1 or positions.shape != (times.shape[0], 2):
        raise ValueError(f'times must be (N,) and positions (N, 2), got {times.shape} and '
                         f'{positions.shape}')
    if not (np.isfinite(times).all() and np.isfinite(positions).all()):
        raise ValueError('times and positions must be finite')
    if times.size == 0:
        return []
    order = np.argsort(times, kind='stable')
    times, positions = times[order], positions[order]
    delta = np.diff(times)
    if (delta == 0).any():
        raise ValueError(f'time {float(times[np.flatnonzero(delta == 0)[0]])!r} appears twice')
    breaks = np.flatnonzero(delta > max_gap_s * (1 + 1e-9)) + 1
    bounds = np.concatenate([[0], breaks, [times.size]])
    pieces = []
    for start, stop in zip(bounds[:-1], bounds[1:]):
        first, last = times[start] / step_s, times[stop - 1] / step_s
        slack = max(_STEP_TOLERANCE, 64 * np.finfo(np.float64).eps * max(abs(first), abs(last)))
        ks = np.arange(math.ceil(first - slack), math.floor(last + slack) + 1)
        if ks.size == 0:
            continue
        grid = ks * step_s
        seg_t = times[start:stop]
        resampled = np.stack([np.interp(grid, seg_t, positions[start:stop, 0]),
                              np.interp(grid, seg_t, positions[start:stop, 1])], axis=1)
        pieces.append((grid, resampled))
    return pieces


def _csv_float_column(path, name: str, values: np.ndarray, line_numbers: np.ndarray,
                      column: int) -> np.ndarray:
    try:
        numbers = values.astype(np.float64)
    except ValueError:
        for index, value in enumerate(values.tolist()):
            try:
                float(value)
            except ValueError:
                raise ValueError(f'{path}, line {line_numbers[index]}, column {column} '
                                 f'({name}): {value!r} is not a number') from None
        raise
    bad = ~np.isfinite(numbers)
    if bad.any():
        index = np.flatnonzero(bad)[0]
        raise ValueError(f'{path}, line {line_numbers[index]}, column {column} ({name}): '
                         f'{str(values[index])!r} is not a finite number')
    return numbers


def _csv_agent_types(path, values: np.ndarray, line_numbers: np.ndarray,
                     column: int) -> np.ndarray:
    """Map integers or names (case-insensitive) to codes 0..3; an empty cell is unknown."""
    unique, inverse = np.unique(np.char.lower(values), return_inverse=True)
    codes = np.empty(unique.size, dtype=np.int64)
    for index, value in enumerate(unique):
        if value == '':
            codes[index] = 0
        elif value in AGENT_TYPE_CODES:
            codes[index] = AGENT_TYPE_CODES[value]
        else:
            try:
                code = float(value)
            except ValueError:
                code = -1.0
            if not (code.is_integer() and 0 <= code < len(AGENT_TYPES)):
                row = np.flatnonzero(inverse == index)[0]
                raise ValueError(
                    f'{path}, line {line_numbers[row]}, column {column} (agent_type): '
                    f'{str(values[row])!r} is not one of 0..3 or {", ".join(AGENT_TYPES)}')
            codes[index] = int(code)
    return codes[inverse.reshape(-1)]


def read_csv_tracks(path: str, step_s: float, max_gap_s: Optional[float] = None) -> list:
    """
    Read a CSV of timed positions and resample each agent onto a fixed step.

    The header must name at least ``t,agent_id,x,y`` (seconds, metres; names are
    case-insensitive); other columns are ignored except an optional ``agent_type``
    holding 0..3 or unknown/vehicle/pedestrian/cyclist (an empty cell is unknown), which
    must be constant per agent. Rows may come in any order and at irregular times; each
    agent is linearly resampled onto the times ``k * step_s`` by :func:`resample_track`,
    split where its samples are more than ``max_gap_s`` (default ``2 * step_s``) apart.
    Ids are ``scene/agent_id``, then ``#1``, ``#2``, ... for later pieces; pieces of
    fewer than 2 samples are dropped and the scene is the file stem. Fields must not
    contain line breaks. Raises ValueError naming the file, line and column of a bad
    value, and the lines of a repeated (agent_id, t).
    """
    step_s = _check_positive('step_s', step_s)
    max_gap_s = 2 * step_s if max_gap_s is None else _check_positive('max_gap_s', max_gap_s)
    path = pathlib.Path(path)
    scene = path.stem
    rows = list(csv.reader(_read_lines(path)))
    lengths = np.fromiter(map(len, rows), dtype=np.int64, count=len(rows))
    filled = np.flatnonzero(lengths > 0)
    if filled.size == 0:
        raise ValueError(f'{path}: empty file, expected a header with '
                         f'{",".join(CSV_REQUIRED_COLUMNS)}')
    header = [name.strip().lower() for name in rows[filled[0]]]
    missing = [name for name in CSV_REQUIRED_COLUMNS if name not in header]
    if missing:
        raise ValueError(f'{path}, line {filled[0] + 1}: header lacks column(s) '
                         f'{", ".join(missing)} (found {", ".join(header)})')
    repeated = sorted({name for name in header if header.count(name) > 1 and name})
    if repeated:
        raise ValueError(f'{path}, line {filled[0] + 1}: repeated column(s) '
                         f'{", ".join(repeated)}')
    data = filled[1:]
    wrong = data[lengths[data] != len(header)]
    if wrong.size:
        raise ValueError(f'{path}, line {wrong[0] + 1}: {lengths[wrong[0]]} fields where the '
                         f'header has {len(header)}')
    if data.size == 0:
        return []
    line_numbers = data + 1
    table = np.char.strip(np.array([rows[index] for index in data], dtype=str))
    column = {name: index for index, name in enumerate(header)}
    t, x, y = (_csv_float_column(path, name, table[:, column[name]], line_numbers,
                                 column[name] + 1) for name in ('t', 'x', 'y'))
    ids = table[:, column['agent_id']]
    empty = np.flatnonzero(ids == '')
    if empty.size:
        raise ValueError(f'{path}, line {line_numbers[empty[0]]}, column '
                         f'{column["agent_id"] + 1} (agent_id): empty')
    if 'agent_type' in column:
        types = _csv_agent_types(path, table[:, column['agent_type']], line_numbers,
                                 column['agent_type'] + 1)
    else:
        types = np.zeros(t.size, dtype=np.int64)
    names, first_row, codes = np.unique(ids, return_index=True, return_inverse=True)
    codes = codes.reshape(-1)
    rank = np.empty(names.size, dtype=np.int64)
    rank[np.argsort(first_row, kind='stable')] = np.arange(names.size)
    codes = rank[codes]
    names = names[np.argsort(first_row, kind='stable')]
    order = np.lexsort((t, codes))
    same = codes[order][1:] == codes[order][:-1]
    for problem, text in ((same & (np.diff(t[order]) == 0), 'repeats time t'),
                          (same & (np.diff(types[order]) != 0), 'changes agent_type at t')):
        if problem.any():
            first = np.flatnonzero(problem)[0]
            a, b = order[first], order[first + 1]
            raise ValueError(f'{path}, lines {line_numbers[a]} and {line_numbers[b]}: agent '
                             f'{str(ids[b])!r} {text}={table[b, column["t"]]}')
    bounds = np.concatenate([[0], np.flatnonzero(~same) + 1, [t.size]])
    positions = np.stack([x, y], axis=1)
    tracks = []
    for code, (start, stop) in enumerate(zip(bounds[:-1], bounds[1:])):
        rows_of_agent = order[start:stop]
        pieces = [piece for piece in resample_track(t[rows_of_agent], positions[rows_of_agent],
                                                    step_s, max_gap_s)
                  if piece[0].size >= 2]
        for index, (grid, resampled) in enumerate(pieces):
            agent_id = f'{scene}/{names[code]}' + (f'#{index}' if index else '')
            tracks.append(Track(agent_id, int(types[rows_of_agent[0]]), grid, resampled,
                                scene))
    return tracks


# --------------------------------------------------------------------------- windows


def _check_count(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral) or value < minimum:
        raise ValueError(f'{name} must be an integer >= {minimum}, got {value!r}')
    return int(value)


def _empty_windows(history_steps: int, future_steps: int, step_s: float) -> Windows:
    return Windows(np.zeros((0, history_steps, 2)), np.zeros((0, future_steps, 2)), [],
                   np.zeros(0, dtype=np.uint8), [], np.zeros(0), step_s)


def _round_step(times: np.ndarray) -> float:
    """
    Estimate the step of uniform ``times``, as the shortest decimal within rounding noise.

    So that ``frame * 0.04`` s, or ``k * 0.1`` s at epoch times, give 0.4 and 0.1 s rather
    than 0.39999999999999947 and 0.0999999995.
    """
    estimate = (times[-1] - times[0]) / (times.size - 1)
    noise = 4 * np.finfo(np.float64).eps * (np.abs(times).max() / (times.size - 1) + estimate)
    for digits in range(1, 16):
        rounded = float(f'{estimate:.{digits}g}')
        if abs(rounded - estimate) <= noise:
            return rounded
    return float(estimate)


def _common_step(tracks: Sequence[Track]) -> float:
    """Return the step shared by every track, NaN if none has two samples."""
    step_s = math.nan
    for track in tracks:
        if track.times.size < 2:
            continue
        if math.isnan(step_s):
            step_s = _round_step(track.times)
        tolerance = (_STEP_TOLERANCE * step_s
                     + 8 * np.finfo(np.float64).eps * np.abs(track.times).max())
        delta = np.diff(track.times)
        bad = np.flatnonzero(np.abs(delta - step_s) > tolerance)
        if bad.size:
            raise ValueError(
                f'track {track.agent_id!r}: times must be uniformly spaced by the common step '
                f'{step_s:g} s, but t={track.times[bad[0]]:g} -> {track.times[bad[0] + 1]:g}')
    return step_s


def make_windows(tracks: Sequence[Track], history_steps: int = 8, future_steps: int = 12,
                 stride: int = 1) -> Windows:
    """
    Cut every run of ``history_steps + future_steps`` consecutive samples of each track.

    Windows of one track start at samples 0, stride, 2 * stride, ...; tracks shorter
    than one window give none. The tracks must share one uniform step (ValueError
    otherwise), which becomes ``step_s``. With no window at all the arrays are empty
    with shapes (0, H, 2) and (0, T, 2).
    """
    history_steps = _check_count('history_steps', history_steps, 1)
    future_steps = _check_count('future_steps', future_steps, 0)
    stride = _check_count('stride', stride, 1)
    tracks = list(tracks)
    step_s = _common_step(tracks)
    length = history_steps + future_steps
    blocks, ids, scenes, types, nows = [], [], [], [], []
    for track in tracks:
        if track.times.size < length:
            continue
        block = sliding_window_view(track.positions, length, axis=0)[::stride]
        blocks.append(block.transpose(0, 2, 1))
        count = block.shape[0]
        ids.extend([track.agent_id] * count)
        scenes.extend([track.scene] * count)
        types.append(np.full(count, track.agent_type, dtype=np.uint8))
        nows.append(track.times[history_steps - 1::stride][:count])
    if not blocks:
        return _empty_windows(history_steps, future_steps, step_s)
    stacked = np.concatenate(blocks, axis=0)
    return Windows(np.ascontiguousarray(stacked[:, :history_steps]),
                   np.ascontiguousarray(stacked[:, history_steps:]), ids,
                   np.concatenate(types), scenes, np.concatenate(nows), float(step_s))


def concat_windows(list_of_windows: Sequence[Windows]) -> Windows:
    """
    Stack several :class:`Windows` into one, in order.

    They must share the history and future lengths and the step (a NaN step, from an
    empty set, matches any). Raises ValueError for an empty list or a mismatch.
    """
    parts = list(list_of_windows)
    if not parts:
        raise ValueError('concat_windows needs at least one Windows')
    shapes = {(part.history.shape[1], part.future.shape[1]) for part in parts}
    if len(shapes) > 1:
        raise ValueError(f'cannot concatenate windows of different (history, future) lengths '
                         f'{sorted(shapes)}')
    steps = [part.step_s for part in parts if not math.isnan(part.step_s)]
    if steps and not np.allclose(steps, steps[0], rtol=_STEP_TOLERANCE, atol=0):
        raise ValueError(f'cannot concatenate windows of different steps {sorted(set(steps))}')
    return Windows(np.concatenate([part.history for part in parts]),
                   np.concatenate([part.future for part in parts]),
                   [agent_id for part in parts for agent_id in part.agent_ids],
                   np.concatenate([part.agent_types for part in parts]).astype(np.uint8),
                   [scene for part in parts for scene in part.scenes],
                   np.concatenate([part.now_s for part in parts]),
                   float(steps[0]) if steps else math.nan)


# --------------------------------------------------------------------------- splits


def eth_ucy_split(root: str, scene: str) -> dict:
    """
    Read the leave-one-scene-out split of ETH/UCY for ``scene``.

    ``root`` holds one folder per scene of :data:`ETH_UCY_SCENES`, each with ``train/``,
    ``val/`` and ``test/`` folders of ``.txt`` files. Return ``{'train': [...], 'val':
    [...], 'test': [...]}`` with the tracks of every file of each folder, read in file
    name order with :func:`read_eth_ucy` exactly as the folders give them. Raises
    ValueError for an unknown scene and FileNotFoundError for a missing folder or a
    folder without ``.txt`` files.
    """
    if scene not in ETH_UCY_SCENES:
        raise ValueError(f'unknown ETH/UCY scene {scene!r}: expected one of '
                         f'{", ".join(ETH_UCY_SCENES)}')
    root = pathlib.Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f'ETH/UCY data folder {root} does not exist (expected '
                                f'subfolders {", ".join(ETH_UCY_SCENES)})')
    result = {}
    for split in SPLITS:
        folder = root / scene / split
        if not folder.is_dir():
            raise FileNotFoundError(f'ETH/UCY split folder {folder} does not exist')
        files = sorted(folder.glob('*.txt'))
        if not files:
            raise FileNotFoundError(f'ETH/UCY split folder {folder} has no .txt files')
        result[split] = [track for path in files for track in read_eth_ucy(str(path))]
    all_ids = [track.agent_id for tracks in result.values() for track in tracks]
    if len(set(all_ids)) != len(all_ids):
        raise ValueError(f'{root / scene}: two files share a name, so agent ids repeat')
    return result


def _check_fractions(fractions) -> np.ndarray:
    fractions = np.asarray(fractions, dtype=np.float64)
    if (fractions.shape != (3,) or not np.isfinite(fractions).all() or (fractions < 0).any()
            or abs(fractions.sum() - 1) > 1e-9):
        raise ValueError(f'fractions must be three numbers >= 0 (train, val, test) summing '
                         f'to 1, got {fractions.tolist()}')
    return fractions


def _split_by_time(tracks: list, fractions: np.ndarray) -> dict:
    result = {split: [] for split in SPLITS}
    spans = {}
    for track in tracks:
        if track.times.size:
            low, high = spans.get(track.scene, (math.inf, -math.inf))
            spans[track.scene] = (min(low, track.times[0]), max(high, track.times[-1]))
    cumulative = np.cumsum(fractions)[:2]
    for track in tracks:
        if track.times.size == 0:
            continue
        low, high = spans[track.scene]
        cuts = np.searchsorted(track.times, low + cumulative * (high - low), side='left')
        bounds = np.concatenate([[0], cuts, [track.times.size]])
        for split, start, stop in zip(SPLITS, bounds[:-1], bounds[1:]):
            if stop - start >= 2:
                result[split].append(Track(track.agent_id, track.agent_type,
                                           track.times[start:stop],
                                           track.positions[start:stop], track.scene))
    return result


def _split_by_agent(tracks: list, fractions: np.ndarray, seed: int) -> dict:
    keys = [_PIECE_SUFFIX.sub('', track.agent_id) for track in tracks]
    agents = sorted(set(keys))
    permuted = np.random.default_rng(seed).permutation(len(agents))
    cuts = np.round(np.cumsum(fractions)[:2] * len(agents)).astype(np.int64)
    assignment = np.searchsorted(cuts, np.arange(len(agents)), side='right')
    split_of = {agents[index]: SPLITS[assignment[rank]]
                for rank, index in enumerate(permuted)}
    result = {split: [] for split in SPLITS}
    for key, track in zip(keys, tracks):
        result[split_of[key]].append(track)
    return result


def split_tracks(tracks: Sequence[Track], by: str = 'time', fractions=(0.7, 0.15, 0.15),
                 seed: int = 0) -> dict:
    """
    Split tracks into ``{'train': [...], 'val': [...], 'test': [...]}``.

    ``by='time'``: each scene's time axis, from its first to its last sample, is cut into
    consecutive spans of the given fractions (a sample at a cut goes to the later span);
    tracks crossing a cut are cut there, keep their agent id, and pieces of fewer than
    2 samples are dropped. ``by='agent'``: whole agents (the pieces ``id``, ``id#1``, ...
    of one agent stay together) are dealt out by a permutation seeded with ``seed``,
    ``round(fraction * count)`` of them to train and to val, the rest to test. Tracks
    keep their input order within a split; the result is deterministic for a seed.
    """
    fractions = _check_fractions(fractions)
    tracks = list(tracks)
    if by == 'time':
        return _split_by_time(tracks, fractions)
    if by == 'agent':
        return _split_by_agent(tracks, fractions, seed)
    raise ValueError(f"by must be 'time' or 'agent', got {by!r}")
