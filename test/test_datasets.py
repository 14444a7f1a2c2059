"""Data set readers, resampling, windows and splits: constructed files, then the real ETH/UCY."""

import math
import pathlib

import numpy as np
import pytest

from wta_pruner.workbench.datasets import (concat_windows, ETH_UCY_SCENES, eth_ucy_split,
                                           make_windows, read_csv_tracks, read_eth_ucy,
                                           resample_track, split_tracks, Track, Windows)

ROOT = pathlib.Path(__file__).resolve().parents[1]
ETH_UCY = ROOT.parent / 'shared' / 'data' / 'eth_ucy'
needs_eth_ucy = pytest.mark.skipif(
    not ETH_UCY.is_dir(),
    reason=f'ETH/UCY data not found at {ETH_UCY} (../shared/data/eth_ucy from the repo root)')


def write(path, text):
    """Write ``text`` to ``path`` and return the path as a string."""
    path.write_text(text)
    return str(path)


def eth_lines(rows):
    """Format (frame, ped, x, y) rows the way the ETH/UCY files do."""
    return ''.join(f'{frame:.1f}\t{ped:.1f}\t{x}\t{y}\n' for frame, ped, x, y in rows)


def line_track(agent_id, start_k, length, step_s=0.4, scene='s', agent_type=1,
               velocity=(1.0, 0.5)):
    """Return a track on the grid k * step_s moving linearly with ``velocity``."""
    times = (start_k + np.arange(length)) * step_s
    positions = np.outer(times, velocity) + [3.0, -2.0]
    return Track(agent_id, agent_type, times, positions, scene)


def samples(tracks):
    """Return the set of (agent_id, rounded time) samples of ``tracks``."""
    return {(track.agent_id, round(t, 6)) for track in tracks for t in track.times}


# --------------------------------------------------------------------------- ETH/UCY reader


def test_read_eth_ucy_times_ids_positions_and_type(tmp_path):
    rows = [(780, 1, 8.46, 3.59), (780, 2, 1.0, 2.0), (790, 1, 9.57, 3.79),
            (790, 2, 1.5, 2.5), (800, 1, 10.0, 4.0), (800, 2, 2.0, 3.0)]
    tracks = read_eth_ucy(write(tmp_path / 'biwi_eth.txt', eth_lines(rows)))
    assert [track.agent_id for track in tracks] == ['biwi_eth/1', 'biwi_eth/2']
    assert all(track.scene == 'biwi_eth' and track.agent_type == 2 for track in tracks)
    np.testing.assert_allclose(tracks[0].times, [31.2, 31.6, 32.0])
    np.testing.assert_array_equal(tracks[0].positions, [[8.46, 3.59], [9.57, 3.79], [10.0, 4.0]])
    np.testing.assert_array_equal(tracks[1].positions, [[1.0, 2.0], [1.5, 2.5], [2.0, 3.0]])
    assert tracks[0].times.dtype == np.float64 and tracks[0].positions.shape == (3, 2)


def test_read_eth_ucy_unsorted_rows_and_integer_frames(tmp_path):
    text = '20\t7\t2.0\t0.0\n0\t7\t0.0\t0.0\n10\t7\t1.0\t0.0\n'
    (track,) = read_eth_ucy(write(tmp_path / 'x.txt', text))
    np.testing.assert_allclose(track.times, [0.0, 0.4, 0.8])
    np.testing.assert_array_equal(track.positions[:, 0], [0.0, 1.0, 2.0])


def test_read_eth_ucy_splits_at_gaps_and_drops_single_samples(tmp_path):
    # Pedestrian 1: frames 0 10 | 40 | 70 80 90 -> two pieces kept, the lone sample dropped.
    # Pedestrian 2: frames 0 10 20 30, no gap -> one track.
    frames_1 = [0, 10, 40, 70, 80, 90]
    rows = [(f, 1, f / 10, 0.0) for f in frames_1]
    rows += [(f, 2, 0.0, f / 10) for f in range(0, 40, 10)]
    tracks = read_eth_ucy(write(tmp_path / 'hotel.txt', eth_lines(rows)))
    assert [track.agent_id for track in tracks] == ['hotel/1', 'hotel/1#1', 'hotel/2']
    np.testing.assert_allclose(tracks[0].times, [0.0, 0.4])
    np.testing.assert_allclose(tracks[1].times, [2.8, 3.2, 3.6])
    np.testing.assert_array_equal(tracks[1].positions[:, 0], [7.0, 8.0, 9.0])
    assert tracks[2].times.size == 4


def test_read_eth_ucy_other_step(tmp_path):
    rows = [(f, 1, f, 0.0) for f in (0, 5, 10, 20, 25)]
    tracks = read_eth_ucy(write(tmp_path / 'a.txt', eth_lines(rows)), step_s=0.2)
    assert [track.times.size for track in tracks] == [3, 2]
    with pytest.raises(ValueError, match='closer than step_s'):
        read_eth_ucy(str(tmp_path / 'a.txt'))


def test_read_eth_ucy_empty_file(tmp_path):
    assert read_eth_ucy(write(tmp_path / 'empty.txt', '\n\n')) == []


@pytest.mark.parametrize('text, message', [
    ('0\t1\t1.0\t2.0\n10\t1\t1.0\n', r'bad\.txt, line 2: expected 4 columns'),
    ('0\t1\t1.0\t2.0\n10\t1\tabc\t2.0\n', r'bad\.txt, line 2, column 3: .abc. is not a number'),
    ('0\t1\t1.0\t2.0\n\n10\t1\tnan\t2.0\n', r'bad\.txt, line 3, column 3: .* not a finite'),
    ('0\t1\t1.0\t2.0\n0\t1\t1.0\t2.0\n', r'bad\.txt, lines 1 and 2: pedestrian 1 appears twice'),
    ('0\t1\t1.0\t2.0\n5\t1\t1.0\t2.0\n', r'bad\.txt, lines 1 and 2: .* closer than step_s'),
])
def test_read_eth_ucy_bad_input_names_file_and_line(tmp_path, text, message):
    with pytest.raises(ValueError, match=message):
        read_eth_ucy(write(tmp_path / 'bad.txt', text))


# --------------------------------------------------------------------------- resampling


def test_resample_is_exact_on_linear_motion_at_irregular_times():
    times = np.array([0.13, 0.5, 0.71, 1.3, 1.93])
    positions = np.stack([1.5 * times + 2.0, -0.5 * times], axis=1)
    ((grid, resampled),) = resample_track(times, positions, 0.4, 1.0)
    np.testing.assert_allclose(grid, [0.4, 0.8, 1.2, 1.6])
    np.testing.assert_allclose(resampled, np.stack([1.5 * grid + 2.0, -0.5 * grid], axis=1),
                               atol=1e-12)


def test_resample_sorts_input_and_keeps_grid_points_at_the_ends():
    # 0.1 * 3 and 0.4 * 3 are not exact in binary; the grid still includes both ends.
    times = np.array([1.2000000000000002, 0.30000000000000004 + 0.1, 0.8])
    positions = np.stack([times, times * 0], axis=1)
    ((grid, resampled),) = resample_track(times, positions, 0.4, 1.0)
    np.testing.assert_allclose(grid, [0.4, 0.8, 1.2])
    np.testing.assert_allclose(resampled[:, 0], [0.4, 0.8, 1.2])


def test_resample_splits_only_at_gaps_longer_than_max_gap():
    times = np.array([0.0, 0.4, 0.8, 1.6, 2.0, 3.0, 3.2])  # gaps 0.8 (kept) and 1.0 (split)
    positions = np.stack([times, 2 * times], axis=1)
    pieces = resample_track(times, positions, 0.4, 0.8)
    assert [piece[0].round(6).tolist() for piece in pieces] == [
        [0.0, 0.4, 0.8, 1.2, 1.6, 2.0], [3.2]]
    np.testing.assert_allclose(pieces[0][1][3], [1.2, 2.4])
    # A piece covering no grid time is left out.
    assert [p[0].size for p in resample_track([0.1, 0.3, 5.0, 5.2], np.zeros((4, 2)), 0.4, 1)] \
        == [1]


def test_resample_rejects_repeated_times_and_bad_shapes():
    with pytest.raises(ValueError, match='appears twice'):
        resample_track([0.0, 0.4, 0.4], np.zeros((3, 2)), 0.4, 0.8)
    with pytest.raises(ValueError, match=r'\(N, 2\)'):
        resample_track([0.0, 0.4], np.zeros((3, 2)), 0.4, 0.8)
    with pytest.raises(ValueError, match='step_s'):
        resample_track([0.0, 0.4], np.zeros((2, 2)), 0.0, 0.8)
    assert resample_track([], np.zeros((0, 2)), 0.4, 0.8) == []


# --------------------------------------------------------------------------- CSV reader


CSV_TEXT = """\
T, Agent_ID ,x,y,speed,agent_type
1.05,car,1.5,0,9,vehicle
0.1,ped,0,0.1,1,2
0.2,car,0.2,0,9,Vehicle
0.95,ped,0,0.95,1,2
0.45,ped,0,0.45,1,pedestrian
0.6,car,0.6,0,9,1
"""


def test_csv_unsorted_irregular_rows_are_resampled_onto_the_grid(tmp_path):
    tracks = read_csv_tracks(write(tmp_path / 'scene_a.csv', CSV_TEXT), step_s=0.4)
    # Order of first appearance; the car moves x = t up to t = 0.6, then x = 2t - 0.6.
    assert [track.agent_id for track in tracks] == ['scene_a/car', 'scene_a/ped']
    car, ped = tracks
    assert (car.agent_type, ped.agent_type) == (1, 2)
    assert car.scene == ped.scene == 'scene_a'
    np.testing.assert_allclose(car.times, [0.4, 0.8])
    np.testing.assert_allclose(car.positions, [[0.4, 0.0], [1.0, 0.0]])
    np.testing.assert_allclose(ped.times, [0.4, 0.8])
    np.testing.assert_allclose(ped.positions, [[0.0, 0.4], [0.0, 0.8]])


def test_csv_linear_motion_exact_and_default_max_gap(tmp_path):
    # Linear motion sampled at jittered times, with gaps of 0.8 s (= 2 * step, kept) and
    # 0.9 s (> 2 * step, split) with a 0.4 s step.
    times = [0.0, 0.37, 0.81, 1.2, 2.0, 2.9, 3.25, 3.61]
    text = 't,agent_id,x,y\n' + ''.join(f'{t},7,{3 * t + 1},{-t}\n' for t in times)
    path = write(tmp_path / 'lin.csv', text)
    first, second = read_csv_tracks(path, step_s=0.4)
    assert (first.agent_id, second.agent_id, first.agent_type) == ('lin/7', 'lin/7#1', 0)
    np.testing.assert_allclose(first.times, [0.0, 0.4, 0.8, 1.2, 1.6, 2.0])
    np.testing.assert_allclose(second.times, [3.2, 3.6])
    for track in (first, second):
        np.testing.assert_allclose(track.positions[:, 0], 3 * track.times + 1, atol=1e-12)
        np.testing.assert_allclose(track.positions[:, 1], -track.times, atol=1e-12)
    # A smaller max gap splits at 0.8 s too; the piece [2.0] alone is dropped.
    assert [t.times.size for t in read_csv_tracks(path, 0.4, max_gap_s=0.5)] == [4, 2]
    # A larger one bridges every gap.
    assert [t.times.size for t in read_csv_tracks(path, 0.4, max_gap_s=1.0)] == [10]


def test_csv_drops_agents_with_fewer_than_two_grid_samples(tmp_path):
    text = 't,agent_id,x,y\n0.1,a,0,0\n0.3,a,1,1\n0.0,b,0,0\n0.4,b,1,1\n'
    assert [t.agent_id for t in read_csv_tracks(write(tmp_path / 'f.csv', text), 0.4)] == ['f/b']


@pytest.mark.parametrize('text, message', [
    ('t,agent_id,x\n0,a,1\n', r'f\.csv, line 1: header lacks column\(s\) y'),
    ('t,agent_id,x,y,x\n0,a,1,2,3\n', r'repeated column\(s\) x'),
    ('t,agent_id,x,y\n0,a,1,2\n0.4,a,1\n', r'f\.csv, line 3: 3 fields where the header has 4'),
    ('t,agent_id,x,y\n0,a,1,2\n0.4,a,one,2\n', r'f\.csv, line 3, column 3 \(x\): .one.'),
    ('t,agent_id,x,y\n0,a,1,2\ninf,a,1,2\n', r'line 3, column 1 \(t\): .inf. is not a finite'),
    ('t,agent_id,x,y\n0,a,1,2\n0.4,,1,2\n', r'line 3, column 2 \(agent_id\): empty'),
    ('t,agent_id,x,y\n0.4,a,1,2\n0,b,1,2\n0.4,a,3,4\n', r'lines 2 and 4: agent .a. repeats'),
    ('t,agent_id,x,y,agent_type\n0,a,1,2,bus\n', r'line 2, column 5 \(agent_type\): .bus.'),
    ('t,agent_id,x,y,agent_type\n0,a,1,2,4\n', r'line 2, column 5 \(agent_type\): .4.'),
    ('t,agent_id,x,y,agent_type\n0,a,1,2,1\n0.4,a,1,2,cyclist\n', r'changes agent_type'),
    ('\n\n', r'f\.csv: empty file'),
])
def test_csv_bad_input_names_file_line_and_column(tmp_path, text, message):
    with pytest.raises(ValueError, match=message):
        read_csv_tracks(write(tmp_path / 'f.csv', text), step_s=0.4)


def test_csv_header_only_gives_no_tracks(tmp_path):
    assert read_csv_tracks(write(tmp_path / 'f.csv', 't,agent_id,x,y\n'), 0.4) == []


# --------------------------------------------------------------------------- windows


def test_window_counts_contents_and_metadata():
    long = line_track('s/a', 3, 25, agent_type=3)
    short = line_track('s/b', 0, 19)
    exact = Track('u/c', 2, np.arange(20) * 0.4, np.arange(40.0).reshape(20, 2), 'u')
    windows = make_windows([long, short, exact])
    assert isinstance(windows, Windows)
    assert windows.history.shape == (7, 8, 2) and windows.future.shape == (7, 12, 2)
    assert windows.agent_ids == ['s/a'] * 6 + ['u/c']
    assert windows.scenes == ['s'] * 6 + ['u']
    assert windows.agent_types.dtype == np.uint8
    assert windows.agent_types.tolist() == [3] * 6 + [2]
    assert windows.step_s == pytest.approx(0.4)
    for w in range(6):
        np.testing.assert_array_equal(windows.history[w], long.positions[w:w + 8])
        np.testing.assert_array_equal(windows.future[w], long.positions[w + 8:w + 20])
        assert windows.now_s[w] == long.times[w + 7]
    np.testing.assert_array_equal(windows.history[6], exact.positions[:8])
    np.testing.assert_array_equal(windows.future[6], exact.positions[8:])


def test_window_step_is_the_decimal_step_despite_rounding_in_times(tmp_path):
    rows = [(f, 1, 0.0, 0.0) for f in range(780, 1000, 10)]
    eth = read_eth_ucy(write(tmp_path / 'e.txt', eth_lines(rows)))
    assert eth[0].times[1] - eth[0].times[0] != 0.4  # frame * 0.04 is not exact in binary
    assert make_windows(eth).step_s == 0.4
    # Epoch-like times: the grid k * 0.1 near 1.7e9 s carries errors of ~1e-7 s.
    times = 1.7e9 + 0.013 + np.arange(60) * 0.0973
    text = 't,agent_id,x,y\n' + ''.join(f'{t!r},a,{t - 1.7e9},0\n' for t in times.tolist())
    (track,) = read_csv_tracks(write(tmp_path / 'epoch.csv', text), step_s=0.1)
    assert track.times.size == 57  # k = 1700000000.1 .. 1700000005.7 s
    np.testing.assert_allclose(track.positions[:, 0], track.times - 1.7e9, atol=1e-6)
    assert make_windows([track]).step_s == 0.1


@pytest.mark.parametrize('stride, starts', [(1, list(range(7))), (2, [0, 2, 4, 6]),
                                            (3, [0, 3, 6]), (7, [0]), (50, [0])])
def test_window_stride(stride, starts):
    track = line_track('s/a', 0, 10)
    windows = make_windows([track], history_steps=2, future_steps=2, stride=stride)
    assert windows.history.shape[0] == len(starts)
    np.testing.assert_array_equal(windows.history[:, 0], track.positions[starts])
    np.testing.assert_array_equal(windows.future[:, -1], track.positions[np.add(starts, 3)])
    np.testing.assert_allclose(windows.now_s, track.times[np.add(starts, 1)])


def test_empty_windows_have_the_right_shapes():
    windows = make_windows([line_track('s/a', 0, 5)], history_steps=3, future_steps=4)
    assert windows.history.shape == (0, 3, 2) and windows.future.shape == (0, 4, 2)
    assert windows.agent_ids == [] and windows.scenes == []
    assert windows.agent_types.shape == (0,) and windows.now_s.shape == (0,)
    assert windows.step_s == pytest.approx(0.4)
    nothing = make_windows([])
    assert nothing.history.shape == (0, 8, 2) and nothing.future.shape == (0, 12, 2)
    assert math.isnan(nothing.step_s)


def test_windows_reject_non_uniform_tracks_mixed_steps_and_bad_counts():
    gap = Track('s/g', 0, [0.0, 0.4, 1.2, 1.6], np.zeros((4, 2)), 's')
    with pytest.raises(ValueError, match="'s/g'.*uniformly spaced"):
        make_windows([gap], history_steps=1, future_steps=1)
    with pytest.raises(ValueError, match="'s/b'"):
        make_windows([line_track('s/a', 0, 5), line_track('s/b', 0, 5, step_s=0.1)])
    for keyword in ({'history_steps': 0}, {'future_steps': -1}, {'stride': 0},
                    {'stride': 1.5}):
        with pytest.raises(ValueError, match=next(iter(keyword))):
            make_windows([line_track('s/a', 0, 5)], **keyword)


def test_concat_windows_keeps_order_and_checks_compatibility():
    first = make_windows([line_track('s/a', 0, 6)], 2, 2)
    second = make_windows([line_track('s/b', 10, 5, agent_type=2)], 2, 2)
    empty = make_windows([], 2, 2)
    both = concat_windows([first, empty, second])
    assert both.history.shape == (5, 2, 2) and both.future.shape == (5, 2, 2)
    assert both.agent_ids == ['s/a'] * 3 + ['s/b'] * 2
    assert both.agent_types.tolist() == [1, 1, 1, 2, 2] and both.agent_types.dtype == np.uint8
    np.testing.assert_array_equal(both.history[3:], second.history)
    np.testing.assert_allclose(both.now_s, np.concatenate([first.now_s, second.now_s]))
    assert both.step_s == pytest.approx(0.4)
    assert math.isnan(concat_windows([empty, empty]).step_s)
    with pytest.raises(ValueError, match='lengths'):
        concat_windows([first, make_windows([line_track('s/a', 0, 6)], 3, 2)])
    with pytest.raises(ValueError, match='steps'):
        concat_windows([first, make_windows([line_track('s/a', 0, 6, step_s=0.1)], 2, 2)])
    with pytest.raises(ValueError, match='at least one'):
        concat_windows([])


# --------------------------------------------------------------------------- splits


def test_time_split_cuts_the_time_axis_into_consecutive_spans():
    # Scene 's' spans t = 0 .. 8.0 (k = 0 .. 20); cuts at 5.6 and 6.8.
    tracks = [line_track('s/a', 0, 21), line_track('s/b', 2, 5), line_track('s/c', 13, 8),
              line_track('s/d', 17, 2)]
    parts = split_tracks(tracks, by='time')
    assert set(parts) == {'train', 'val', 'test'}
    spans = {name: [(t.times[0], t.times[-1]) for t in part] for name, part in parts.items()}
    assert max(high for _, high in spans['train']) < 5.6 - 1e-9
    assert min(low for low, _ in spans['val']) >= 5.6 - 1e-9
    assert max(high for _, high in spans['val']) < 6.8 - 1e-9
    assert min(low for low, _ in spans['test']) >= 6.8 - 1e-9
    assert [t.agent_id for t in parts['train']] == ['s/a', 's/b']
    assert [t.agent_id for t in parts['val']] == ['s/a', 's/c']
    assert [t.agent_id for t in parts['test']] == ['s/a', 's/c', 's/d']
    # Every sample lands in exactly one split, except pieces shorter than 2 samples:
    # s/c has k = 13 (train, alone) dropped.
    got = [samples(part) for part in parts.values()]
    assert sum(map(len, got)) == len(set.union(*got))
    assert samples(tracks) - set.union(*got) == {('s/c', 5.2)}
    # Positions travel with their times.
    a_val = parts['val'][0]
    np.testing.assert_array_equal(a_val.positions, tracks[0].positions[14:17])
    assert split_tracks(tracks, by='time', seed=5)['val'][0].times.tolist() == \
        a_val.times.tolist()


def test_time_split_sample_at_a_cut_goes_to_the_later_span():
    track = line_track('s/a', 0, 11, step_s=1.0)  # t = 0 .. 10, cuts at exactly 5 and 7
    parts = split_tracks([track], by='time', fractions=(0.5, 0.2, 0.3))
    assert [part[0].times.tolist() for part in parts.values()] == [
        [0.0, 1.0, 2.0, 3.0, 4.0], [5.0, 6.0], [7.0, 8.0, 9.0, 10.0]]


def test_time_split_uses_each_scene_span_and_zero_fractions():
    tracks = [line_track('p/a', 0, 10, scene='p'), line_track('q/a', 100, 10, scene='q')]
    parts = split_tracks(tracks, by='time', fractions=(0.5, 0.0, 0.5))
    assert parts['val'] == []
    assert [t.scene for t in parts['train']] == ['p', 'q']
    assert [t.times.size for t in parts['train']] == [5, 5]
    assert [t.times.size for t in parts['test']] == [5, 5]


def test_agent_split_is_disjoint_complete_seeded_and_keeps_pieces_together():
    tracks = [line_track(f's/{i}', 0, 3) for i in range(20)]
    tracks.insert(5, line_track('s/3#1', 10, 3))
    parts = split_tracks(tracks, by='agent', seed=3)
    ids = {name: {t.agent_id.split('#')[0] for t in part} for name, part in parts.items()}
    assert [len(ids[name]) for name in ('train', 'val', 'test')] == [14, 3, 3]
    assert not (ids['train'] & ids['val'] or ids['train'] & ids['test']
                or ids['val'] & ids['test'])
    assert sum(len(part) for part in parts.values()) == len(tracks)
    home = [name for name, part in parts.items() for t in part if t.agent_id.startswith('s/3')]
    assert len(home) == 2 and home[0] == home[1]
    # Input order is kept inside a split, whole Track objects are passed through.
    for part in parts.values():
        assert [tracks.index(t) for t in part] == sorted(tracks.index(t) for t in part)
    again = split_tracks(list(reversed(tracks)), by='agent', seed=3)
    assert {n: {t.agent_id for t in p} for n, p in again.items()} == \
        {n: {t.agent_id for t in p} for n, p in parts.items()}
    others = [split_tracks(tracks, by='agent', seed=seed)['test'] for seed in range(4, 9)]
    assert any({t.agent_id for t in other} != {t.agent_id for t in parts['test']}
               for other in others)


def test_split_rejects_bad_arguments():
    tracks = [line_track('s/a', 0, 5)]
    with pytest.raises(ValueError, match="'time' or 'agent'"):
        split_tracks(tracks, by='scene')
    for fractions in ((0.5, 0.5), (0.8, 0.3, -0.1), (0.5, 0.2, 0.2)):
        with pytest.raises(ValueError, match='fractions'):
            split_tracks(tracks, fractions=fractions)


# --------------------------------------------------------------------------- ETH/UCY splits


def make_split_tree(root, scene='zara1'):
    """Write a tiny leave-one-out tree for ``scene`` under ``root``."""
    rows = eth_lines([(f, 1, f / 10, 0.0) for f in range(0, 30, 10)])
    for split, stems in (('train', ['b_train', 'a_train']), ('val', ['a_val']),
                         ('test', ['crowds_zara01'])):
        (root / scene / split).mkdir(parents=True)
        for stem in stems:
            (root / scene / split / f'{stem}.txt').write_text(rows)
        (root / scene / split / 'notes.md').write_text('not data')


def test_eth_ucy_split_reads_every_file_of_each_folder(tmp_path):
    make_split_tree(tmp_path)
    parts = eth_ucy_split(str(tmp_path), 'zara1')
    assert {name: [t.agent_id for t in part] for name, part in parts.items()} == {
        'train': ['a_train/1', 'b_train/1'], 'val': ['a_val/1'], 'test': ['crowds_zara01/1']}


def test_eth_ucy_split_errors(tmp_path):
    with pytest.raises(ValueError, match='eth, hotel, univ, zara1, zara2'):
        eth_ucy_split(str(tmp_path), 'zara3')
    assert ETH_UCY_SCENES == ('eth', 'hotel', 'univ', 'zara1', 'zara2')
    with pytest.raises(FileNotFoundError, match='nowhere.*does not exist'):
        eth_ucy_split(str(tmp_path / 'nowhere'), 'eth')
    make_split_tree(tmp_path)
    with pytest.raises(FileNotFoundError, match=r'eth[/\\]train'):
        eth_ucy_split(str(tmp_path), 'eth')
    for path in (tmp_path / 'zara1' / 'val').glob('*.txt'):
        path.unlink()
    with pytest.raises(FileNotFoundError, match=r'val has no \.txt files'):
        eth_ucy_split(str(tmp_path), 'zara1')


# --------------------------------------------------------------------------- real ETH/UCY

# (pedestrians, 20-sample windows) from the table of shared/data/eth_ucy/README.md. Counted
# with stride 1 and the gap rule, every count matches. The README also says some ETH and
# hotel tracks have 30-70 frame gaps, but this copy of the files has none: every pedestrian
# advances by exactly 10 frames, so each one is a single track and the gap rule changes no
# count here (the constructed tests above exercise it).
README_TABLE = {
    'biwi_eth': (360, 364), 'biwi_hotel': (389, 1197), 'crowds_zara01': (148, 2356),
    'crowds_zara02': (204, 5910), 'crowds_zara03': (137, 2488), 'students001': (415, 14295),
    'students003': (434, 10039), 'uni_examples': (118, 621),
}


@needs_eth_ucy
@pytest.mark.parametrize('stem', sorted(README_TABLE))
def test_real_window_counts_match_readme(stem):
    pedestrians, expected = README_TABLE[stem]
    tracks = read_eth_ucy(str(ETH_UCY / 'all_data' / f'{stem}.txt'))
    assert len(tracks) == pedestrians
    assert all('#' not in track.agent_id for track in tracks)
    windows = make_windows(tracks, history_steps=8, future_steps=12, stride=1)
    assert windows.history.shape == (expected, 8, 2)
    assert windows.future.shape == (expected, 12, 2)
    assert windows.step_s == pytest.approx(0.4)
    assert np.isfinite(windows.history).all() and np.isfinite(windows.future).all()


@needs_eth_ucy
def test_real_hotel_first_windows_are_the_file_rows():
    tracks = read_eth_ucy(str(ETH_UCY / 'all_data' / 'biwi_hotel.txt'))
    windows = make_windows(tracks)
    table = np.loadtxt(ETH_UCY / 'all_data' / 'biwi_hotel.txt')
    ped = int(windows.agent_ids[0].split('/')[1])
    rows = table[table[:, 1] == ped]
    rows = rows[np.argsort(rows[:, 0])]
    np.testing.assert_array_equal(windows.history[0], rows[:8, 2:])
    np.testing.assert_array_equal(windows.future[0], rows[8:20, 2:])
    assert windows.now_s[0] == pytest.approx(rows[7, 0] * 0.04)


@needs_eth_ucy
def test_real_eth_split_is_leave_one_scene_out():
    parts = eth_ucy_split(str(ETH_UCY), 'eth')
    scenes = {name: sorted({t.scene for t in part}) for name, part in parts.items()}
    others = ['biwi_hotel', 'crowds_zara01', 'crowds_zara02', 'crowds_zara03', 'students001',
              'students003', 'uni_examples']
    assert scenes['train'] == [f'{stem}_train' for stem in others]
    assert scenes['val'] == [f'{stem}_val' for stem in others]
    assert scenes['test'] == ['biwi_eth']
    assert len(parts['test']) == 360
    assert make_windows(parts['test']).history.shape[0] == 364
    ids = [t.agent_id for part in parts.values() for t in part]
    assert len(ids) == len(set(ids))
    # The val files continue the train files in time, scene by scene.
    for stem in others:
        train_end = max(t.times[-1] for t in parts['train'] if t.scene == f'{stem}_train')
        val_start = min(t.times[0] for t in parts['val'] if t.scene == f'{stem}_val')
        assert val_start > train_end
