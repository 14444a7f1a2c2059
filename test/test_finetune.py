"""The paper's one-step EM inside the forecaster: trajectories frozen, weights finetuned."""

import numpy as np
from test_forecaster import pedestrian_windows
import torch

from wta_pruner.workbench.finetune import finetune_em, finetune_for_selection
from wta_pruner.workbench.forecaster import (ForecasterConfig, load_model, predict, save_model,
                                             train_forecaster)


def small_model():
    train, val = pedestrian_windows(600, seed=1), pedestrian_windows(150, seed=2)
    model, _, _ = train_forecaster(train, val, ForecasterConfig(num_modes=8, hidden=32),
                                   epochs=3, progress=None)
    return model, train, val


def test_the_finetune_leaves_trajectories_and_the_model_unchanged(tmp_path):
    model, train, val = small_model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    tuned = finetune_em(model, train, temperature=3.0, hidden=16, epochs=3)
    positions, covariances, probabilities = predict(model, val[0])
    tuned_positions, tuned_covariances, tuned_probabilities = predict(tuned, val[0])
    np.testing.assert_array_equal(tuned_positions, positions)
    np.testing.assert_array_equal(tuned_covariances, covariances)
    assert not np.allclose(tuned_probabilities, probabilities, atol=1e-4)
    np.testing.assert_allclose(tuned_probabilities.sum(axis=1), 1.0, rtol=1e-6)
    # The input model is untouched, and only the EM head differs in the tuned one.
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert model.em_head is None and tuned.config.em_hidden == 16
    assert all(torch.equal(before[k], v) for k, v in tuned.state_dict().items()
               if not k.startswith('em_head'))
    # Saved and loaded, it forecasts its own weights (what forecast then publishes).
    save_model(tuned, str(tmp_path / 'tuned'))
    loaded = load_model(str(tmp_path / 'tuned'))
    np.testing.assert_array_equal(predict(loaded, val[0])[2], tuned_probabilities)


def test_the_finetune_is_the_same_for_a_seed_whatever_ran_before():
    model, train, _ = small_model()
    first = finetune_em(model, train, temperature=3.0, hidden=16, epochs=1, seed=0)
    torch.manual_seed(123)  # the global generator in another state
    torch.rand(7)
    second = finetune_em(model, train, temperature=3.0, hidden=16, epochs=1, seed=0)
    assert all(torch.equal(a, b) for a, b in zip(first.state_dict().values(),
                                                 second.state_dict().values()))


def test_the_chosen_finetune_is_never_worse_than_none_on_validation():
    model, train, val = small_model()
    tuned, record = finetune_for_selection(model, train, val, ['greedy', 'nms'], num_modes=3,
                                           temperatures=(1.0, 10.0), hidden=16, epochs=2)
    table = {row['name']: row['brier_min_fde'] for row in record['candidates']}
    assert list(table) == ['identity', 'temperature 1', 'temperature 10']
    chosen = table[record['chosen']]
    assert all(chosen[m] <= table['identity'][m] for m in ('greedy', 'nms'))
    if record['chosen'] == 'identity':
        assert tuned is model
    assert record['validated_for'] == {'methods': ['greedy', 'nms'], 'num_modes': 3,
                                       'nms_distance_m': 1.0}
