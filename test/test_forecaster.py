"""The reference WTA forecaster: loss, training, vehicle speeds, checkpoints, scenes."""

import pickle

import numpy as np
import pytest
import torch

from wta_pruner.workbench.datasets import Track
from wta_pruner.workbench.forecaster import (CheckpointError, ForecasterConfig, load_model,
                                             local_frames, predict, save_model, to_local, to_world,
                                             train_forecaster, wta_loss)
from wta_pruner.workbench.scenes import scene_grid


def vehicle_windows(count, seed, history=20, future=30, step=0.1):
    """Highway traffic at 30-40 m/s: keep lane or change lanes, brake or accelerate."""
    rng = np.random.default_rng(seed)
    t = np.arange(history + future) * step
    speed = rng.uniform(30, 40, count)
    accel = rng.choice([-2.0, 0.0, 2.0], count)
    lateral = rng.choice([-3.5, 0.0, 3.5], count)
    onset = rng.uniform(1.5, 2.5, count)
    along = speed[:, None] * t + 0.5 * accel[:, None] * np.clip(t - onset[:, None], 0, None) ** 2
    across = lateral[:, None] / (1 + np.exp(-3 * (t - onset[:, None] - 1.5)))
    heading = rng.uniform(-np.pi, np.pi, count)
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    xy = np.stack([along * c - across * s, along * s + across * c], -1)
    xy += rng.uniform(-500, 500, (count, 1, 2)) + rng.normal(0, 0.05, xy.shape)
    return xy[:, :history], xy[:, history:]


def pedestrian_windows(count, seed, history=8, future=12, step=0.4):
    rng = np.random.default_rng(seed)
    t = np.arange(history + future) * step
    speed = rng.uniform(0.8, 1.6, count)
    turn = rng.choice([-0.3, 0.0, 0.3], count)
    heading = rng.uniform(-np.pi, np.pi, count)[:, None] + turn[:, None] * np.clip(
        t - 3.0, 0, None)
    velocity = speed[:, None, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    xy = np.cumsum(velocity * step, axis=1) + rng.normal(0, 0.02, (count, history + future, 2))
    return xy[:, :history], xy[:, history:]


SMALL = ForecasterConfig(num_modes=8, hidden=32)


def test_winner_is_the_mode_closest_over_the_whole_horizon():
    target = torch.zeros(1, 3, 2)
    means = torch.zeros(1, 3, 3, 2)
    means[0, 0, :, 0] = 1.0  # 1 m off at every step
    means[0, 1, -1, 0] = 2.5  # exact but for the last step: mean 0.83 m
    means[0, 2, :, 1] = 0.9
    _, winners = wta_loss(target, means, torch.zeros(1, 3, 3, 2), torch.zeros(1, 3, 3),
                          torch.zeros(1, 3))
    assert winners.tolist() == [1]


def test_local_frame_round_trip_and_heading():
    history = np.array([[[0.0, 0.0], [0.0, 1.0], [0.0, 2.0]]])
    origin, rotation = local_frames(history)
    local = to_local(history, origin, rotation)
    np.testing.assert_allclose(local[0, :, 1], 0.0, atol=1e-12)  # motion along local x
    np.testing.assert_allclose(local[0, :, 0], [-2.0, -1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(to_world(local, origin, rotation), history, atol=1e-12)
    standing = np.zeros((1, 3, 2))
    assert np.allclose(local_frames(standing)[1], np.eye(2))


def test_short_training_lowers_the_validation_loss_and_is_deterministic():
    train, val = pedestrian_windows(600, 0), pedestrian_windows(150, 1)
    first = train_forecaster(train, val, SMALL, epochs=6, seed=3, progress=None)
    second = train_forecaster(train, val, SMALL, epochs=6, seed=3, progress=None)
    report = first[2]
    assert min(report.val_loss) < report.val_loss[0] - 0.5
    for a, b in zip(first[0].state_dict().values(), second[0].state_dict().values()):
        assert torch.equal(a, b)
    other = train_forecaster(train, val, SMALL, epochs=2, seed=4, progress=None)[0]
    assert not torch.equal(other.head.bias, first[0].head.bias)


def test_vehicle_speeds_keep_many_modes_alive():
    config = ForecasterConfig(history_steps=20, future_steps=30, step_s=0.1, agent_type=1,
                              hidden=128)
    model, config, report = train_forecaster(vehicle_windows(2000, 0), vehicle_windows(400, 1),
                                             config, epochs=4, seed=0, progress=None)
    assert report.alive_modes >= 32, report.win_counts
    assert not report.warning
    assert config.output_scale > 0.1 and config.input_scale > 1.0
    history, future = vehicle_windows(100, 2)
    positions, covariances, probabilities = predict(model, history)
    final_error = np.linalg.norm(positions[:, :, -1] - future[:, None, -1], axis=-1)
    # Better than constant velocity would do across lane changes and braking.
    assert final_error.min(axis=1).mean() < 3.0
    assert covariances.shape == (100, 64, 30, 3) and np.all(covariances[..., :2] > 0)
    np.testing.assert_allclose(probabilities.sum(axis=1), 1.0, rtol=1e-5)


def test_collapse_is_reported():
    # Every sample has the same future: one mode can win them all.
    history = np.tile(np.arange(8)[None, :, None] * [1.0, 0.0], (200, 1, 1))
    future = np.tile((8 + np.arange(12))[None, :, None] * [1.0, 0.0], (200, 1, 1))
    _, _, report = train_forecaster((history, future), (history[:50], future[:50]),
                                    SMALL, epochs=2, seed=0, progress=None)
    assert report.alive_modes <= 2
    assert 'collapsed' in report.warning


def test_checkpoint_round_trip_and_refusals(tmp_path):
    train, val = pedestrian_windows(200, 0), pedestrian_windows(50, 1)
    model = train_forecaster(train, val, SMALL, epochs=1, seed=0, progress=None)[0]
    folder = tmp_path / 'model'
    save_model(model, str(folder))
    loaded = load_model(str(folder))
    assert loaded.config == model.config
    for got, expected in zip(predict(loaded, val[0][:5]), predict(model, val[0][:5])):
        np.testing.assert_array_equal(got, expected)

    weights = folder / 'weights.npz'
    original = weights.read_bytes()
    weights.write_bytes(original[:-10] + b'0123456789')
    with pytest.raises(CheckpointError, match='do not match the hash'):
        load_model(str(folder))

    class Exploit:
        def __reduce__(self):
            return (print, ('code ran',))
    config_path = folder / 'config.json'
    import hashlib
    import io
    import json

    def with_hash(data):
        weights.write_bytes(data)
        record = json.loads(config_path.read_text())
        record['weights_sha256'] = hashlib.sha256(data).hexdigest()
        config_path.write_text(json.dumps(record))
    # A pickle that would run code, with its hash put into the config: still refused,
    # bare or as an object array inside an npz archive.
    with_hash(pickle.dumps({'x': Exploit()}))
    with pytest.raises(CheckpointError, match='not an npz archive'):
        load_model(str(folder))
    with np.load(io.BytesIO(original)) as saved:
        arrays = {name: saved[name] for name in saved.files}
    first = next(iter(arrays))
    arrays[first] = np.array([Exploit()] * arrays[first].size, dtype=object).reshape(
        arrays[first].shape)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    with_hash(buffer.getvalue())
    with pytest.raises(CheckpointError, match='object, not float32'):
        load_model(str(folder))
    (folder / 'config.json').unlink()
    with pytest.raises(CheckpointError, match='missing config.json'):
        load_model(str(folder))


def test_scene_grid_finds_full_histories_only():
    tracks = [
        Track('a', 2, np.arange(0, 6) * 0.4, np.arange(12.0).reshape(6, 2), 's'),
        Track('b', 2, np.arange(3, 6) * 0.4, np.zeros((3, 2)), 's'),
    ]
    grid = scene_grid(tracks, 0.4)
    assert grid.positions.shape == (2, 6, 2)
    rows, columns = grid.forecast_instants(3)
    assert sorted(zip(rows.tolist(), columns.tolist())) == [(0, 2), (0, 3), (0, 4), (0, 5),
                                                            (1, 5)]
    histories = grid.histories(rows, columns, 3)
    np.testing.assert_allclose(histories[0], tracks[0].positions[0:3])
    np.testing.assert_allclose(grid.velocities()[0, 1], [5.0, 5.0])
