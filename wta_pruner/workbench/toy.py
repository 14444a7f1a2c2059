"""
The paper's minimal 2D example: GMM, K-means, WTA, WTA + one EM step, WTA + merging.

"Rethinking Training & Inference for Forecasting: Linking Winner-Take-All back to GMMs"
(Wu, Luo, Hariharan, Chao, Campbell) illustrates in its Figure 3 why forecasters trained
with a winner-take-all (WTA) loss rank their modes badly, and what two post-hoc fixes do.
This module reproduces that example on one fixed 2D mixture; it is pure (numpy and torch,
CPU) and deterministic for a seed.

Data. Three well separated Gaussian behaviours with unequal weights (``WEIGHTS``):

- A, weight 0.5, broad and round (std 2.0) at the origin;
- B, weight 0.3, elongated along x (std 1.2 by 0.3) at (8, 0);
- C, weight 0.2, compact (std 0.4) at (1, 7.5).

The heaviest behaviour is also the broadest on purpose: quantisation puts a number of
centres on a behaviour that grows with its spread, so with ``NUM_MODES`` = 9 modes A is
over-segmented into six cells (one central mode and a ring of five), B into two halves
and C into one. Each of A's modes then holds less mass (central about 0.12, ring about
0.07) than B's halves (about 0.15), and the WTA top three by weight are C and the two
halves of B: the most likely behaviour is not among them at all. That is the paper's
"uninformative weights" in its plainest form.

Fits with ``NUM_MODES`` components, each returned as a :class:`ModeFit`:

(b) a GMM (isotropic components) fitted by maximum likelihood with Adam, started as an
    untrained mixture head would be: all means jittered around the data mean, one common
    sigma and uniform weights. It models A's spread with one broad component and leaves
    the other components unused (weight near zero, parked between behaviours) or piled on
    B: as K hypotheses its means are far less diverse than K-means' (mode collapse);
(c) K-means (Lloyd), the best of ``KMEANS_RESTARTS`` k-means++ seedings drawn with the
    seed (restarts make the split 6 / 2 / 1 of A / B / C the rule rather than luck);
(d) the WTA objective by plain gradient descent from the seeding of the kept K-means run:
    per sample the squared distance to the nearest mean (only the winner gets a gradient)
    plus the cross-entropy of the logits on the winner's index, so the weights become the
    winner frequencies. Same objective and start as (c), only the optimiser differs; it
    ends on a fixed point of Lloyd's algorithm, usually K-means' own;
(e) WTA followed by one EM update of the weights: responsibilities
    ``p_k N(x | mu_k, s^2 I) / sum_z p_z N(x | mu_z, s^2 I)`` in log space, new weights the
    mean responsibilities. ``s`` is taken from the WTA modes themselves: the median
    distance from a mode to its nearest other mode, i.e. the scale at which neighbouring
    modes share mass (about 2.7 here);
(f) probability-weighted merging of the WTA modes into ``NUM_MERGED`` = 3 with the
    pruner's own merge: NMS seeds within ``MERGE_RADIUS``, then weighted K-means on the
    modes (centre = sum p_k mu_k / sum p_k over its members, weight = member mass).

Measured over seeds 0-19: the WTA top three miss A in 20 of 20; merging recovers all
three means within 0.18 and the weights within 0.03 in 20 of 20. One EM step keeps the
means, so it can only move mass between neighbouring modes: it moves it from A's ring to
A's central mode (+8 % to +19 %, median +18 %) while each behaviour's total changes by
less than 0.01. That is a near fixed point by construction (WTA weights are the cell
masses, so the mixture already matches the data's mass), and the lift is often too small
to carry A's central mode (about 0.12) past B's halves (about 0.15): the EM top three
cover all three behaviours in only 8 of 20 seeds. Merging, not the EM step, is what
fixes the ranking in this example.
"""

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from wta_pruner.pruner.methods import select
from wta_pruner.workbench.em import responsibilities

MEANS = np.array([[0.0, 0.0], [8.0, 0.0], [1.0, 7.5]])
COVARIANCES = np.array([
    [[2.0 ** 2, 0.0], [0.0, 2.0 ** 2]],
    [[1.2 ** 2, 0.0], [0.0, 0.3 ** 2]],
    [[0.4 ** 2, 0.0], [0.0, 0.4 ** 2]],
])
WEIGHTS = np.array([0.5, 0.3, 0.2])
NUM_SAMPLES = 2000
NUM_MODES = 9
NUM_MERGED = 3

GMM_STEPS = 600
GMM_LEARNING_RATE = 0.05
GMM_FINAL_LEARNING_RATE = 0.002
WTA_STEPS = 300
WTA_LEARNING_RATE = 1.5
GMM_INIT_JITTER = 0.1
KMEANS_MAX_ITERATIONS = 100
KMEANS_RESTARTS = 5
MERGE_RADIUS = 3.0
MERGE_MAX_ITERATIONS = 20


@dataclass(frozen=True)
class ModeFit:
    """
    K modes: ``means`` (K, 2), ``weights`` (K,) summing to one, isotropic ``sigmas`` (K,).

    ``sigmas`` is None for fits without variances (K-means, WTA and what derives from it).
    """

    means: np.ndarray
    weights: np.ndarray
    sigmas: Optional[np.ndarray] = None


@dataclass(frozen=True)
class ToyResult:
    """Data and every fit of one run of the toy example."""

    seed: int
    samples: np.ndarray
    labels: np.ndarray
    init_means: np.ndarray
    gmm: ModeFit
    kmeans: ModeFit
    wta: ModeFit
    wta_em: ModeFit
    merged: ModeFit
    em_sigma: float


def sample_mixture(num_samples: int, rng: np.random.Generator) -> tuple:
    """Draw ``num_samples`` points (N, 2) of the true mixture and their labels (N,)."""
    labels = rng.choice(len(WEIGHTS), size=num_samples, p=WEIGHTS)
    factors = np.linalg.cholesky(COVARIANCES)
    noise = rng.standard_normal((num_samples, 2))
    samples = MEANS[labels] + np.einsum('nij,nj->ni', factors[labels], noise)
    return samples, labels


def squared_distances(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Return the squared distances (N, K) between points (N, 2) and centres (K, 2)."""
    return ((points[:, None, :] - centres[None, :, :]) ** 2).sum(axis=-1)


def distortion(samples: np.ndarray, means: np.ndarray) -> float:
    """Return the mean squared distance from each sample to its nearest mean."""
    return float(squared_distances(samples, means).min(axis=1).mean())


def kmeans_plus_plus(samples: np.ndarray, num_modes: int,
                     rng: np.random.Generator) -> np.ndarray:
    """Seed ``num_modes`` centres by k-means++ (D^2 sampling) with ``rng``."""
    centres = [samples[rng.integers(len(samples))]]
    nearest = squared_distances(samples, centres[0][None])[:, 0]
    for _ in range(num_modes - 1):
        centres.append(samples[rng.choice(len(samples), p=nearest / nearest.sum())])
        nearest = np.minimum(nearest, squared_distances(samples, centres[-1][None])[:, 0])
    return np.array(centres)


def weighted_kmeans(points: np.ndarray, masses: np.ndarray, init: np.ndarray,
                    max_iterations: int) -> tuple:
    """
    Run Lloyd's algorithm on weighted points from the centres ``init``.

    Return the centres (M, 2), the mass of each centre's members (M,) and the assignment
    (N,). A centre that loses all its members stays where it was.
    """
    centres = init.astype(np.float64).copy()
    assignment = np.argmin(squared_distances(points, centres), axis=1)
    for _ in range(max_iterations):
        members = np.eye(len(centres))[assignment] * masses[:, None]
        totals = members.sum(axis=0)
        moved = (members.T @ points) / np.maximum(totals, 1e-300)[:, None]
        centres = np.where(totals[:, None] > 0, moved, centres)
        new_assignment = np.argmin(squared_distances(points, centres), axis=1)
        if np.array_equal(new_assignment, assignment):
            break
        assignment = new_assignment
    totals = np.bincount(assignment, weights=masses, minlength=len(centres))
    return centres, totals, assignment


def fit_kmeans(samples: np.ndarray, init: np.ndarray) -> ModeFit:
    """Fit K-means (Lloyd) from ``init``; weights are the cluster frequencies."""
    masses = np.full(len(samples), 1.0 / len(samples))
    centres, weights, _ = weighted_kmeans(samples, masses, init, KMEANS_MAX_ITERATIONS)
    return ModeFit(centres, weights)


def _descend(optimiser, loss_fn, steps: int, final_factor: float = 1.0) -> None:
    """Minimise ``loss_fn()`` for ``steps`` steps, the rate decaying to ``final_factor``."""
    decay = final_factor ** (1.0 / max(steps - 1, 1))
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimiser, gamma=decay)
    for _ in range(steps):
        optimiser.zero_grad()
        loss_fn().backward()
        optimiser.step()
        scheduler.step()


def fit_gmm_gradient_descent(samples: np.ndarray, init_means: np.ndarray,
                             init_sigma: float, steps: int = GMM_STEPS) -> ModeFit:
    """
    Fit an isotropic GMM by maximum likelihood with Adam on means, log-sigmas and logits.

    Start from ``init_means``, every sigma ``init_sigma`` and uniform weights.
    """
    points = torch.as_tensor(samples, dtype=torch.float64)
    means = torch.tensor(init_means, dtype=torch.float64, requires_grad=True)
    log_sigmas = torch.full((len(init_means),), float(np.log(init_sigma)),
                            dtype=torch.float64, requires_grad=True)
    logits = torch.zeros(len(init_means), dtype=torch.float64, requires_grad=True)

    def negative_log_likelihood():
        distances = ((points[:, None, :] - means[None, :, :]) ** 2).sum(dim=-1)
        log_components = (-0.5 * distances * torch.exp(-2.0 * log_sigmas)
                          - 2.0 * log_sigmas - np.log(2.0 * np.pi))
        log_joint = torch.log_softmax(logits, dim=0) + log_components
        return -torch.logsumexp(log_joint, dim=1).mean()

    optimiser = torch.optim.Adam([means, log_sigmas, logits], lr=GMM_LEARNING_RATE)
    _descend(optimiser, negative_log_likelihood, steps,
             GMM_FINAL_LEARNING_RATE / GMM_LEARNING_RATE)
    return ModeFit(means.detach().numpy().copy(),
                   torch.softmax(logits, dim=0).detach().numpy().copy(),
                   torch.exp(log_sigmas).detach().numpy().copy())


def fit_wta(samples: np.ndarray, init_means: np.ndarray, steps: int = WTA_STEPS) -> ModeFit:
    """
    Fit K modes with the winner-take-all loss by plain gradient descent from ``init_means``.

    Per sample the loss is the squared distance to the nearest mean (the winner takes the
    gradient) plus the cross-entropy of the logits on the winner's index. A mean with
    winner frequency w_k moves 2 * WTA_LEARNING_RATE * w_k of the way to its cell's
    centroid per step: a damped Lloyd step, stable while that fraction stays below 2.
    """
    points = torch.as_tensor(samples, dtype=torch.float64)
    means = torch.tensor(init_means, dtype=torch.float64, requires_grad=True)
    logits = torch.zeros(len(init_means), dtype=torch.float64, requires_grad=True)

    def wta_loss():
        distances = ((points[:, None, :] - means[None, :, :]) ** 2).sum(dim=-1)
        winner_distances, winners = distances.min(dim=1)
        classification = torch.nn.functional.cross_entropy(
            logits.expand(len(points), -1), winners)
        return winner_distances.mean() + classification

    _descend(torch.optim.SGD([means, logits], lr=WTA_LEARNING_RATE), wta_loss, steps)
    return ModeFit(means.detach().numpy().copy(),
                   torch.softmax(logits, dim=0).detach().numpy().copy())


def neighbour_sigma(means: np.ndarray) -> float:
    """Return the median distance from each mode to its nearest other mode."""
    distances = np.sqrt(squared_distances(means, means))
    np.fill_diagonal(distances, np.inf)
    return float(np.median(distances.min(axis=1)))


def em_weights(samples: np.ndarray, means: np.ndarray, weights: np.ndarray,
               sigma: float) -> np.ndarray:
    """
    Return the weights (K,) after one EM step with fixed means and isotropic ``sigma``.

    The E-step is the project's own (:func:`wta_pruner.workbench.em.responsibilities`, in log
    space) with each sample as a one-step ground truth; the new weights are the mean
    responsibilities over the samples.
    """
    modes = np.broadcast_to(means[None, :, None, :], (len(samples), len(means), 1, 2))
    prior = np.broadcast_to(weights, (len(samples), len(weights)))
    return responsibilities(modes, prior, None, samples[:, None, :],
                            np.ones((len(samples), 1), dtype=bool), sigma_m=sigma).mean(axis=0)


def merge_modes(means: np.ndarray, weights: np.ndarray, num_merged: int = NUM_MERGED,
                radius: float = MERGE_RADIUS) -> ModeFit:
    """
    Merge K modes into ``num_merged`` by probability-weighted K-means on the modes.

    This is the pruner's own merge (:func:`wta_pruner.pruner.selection.select`) on
    one-step "trajectories": NMS seeds at ``radius``, each mode to its nearest centre, a
    centre the weight-averaged mean of its members and its weight their total mass.
    """
    merged = select(means[None, :, None, :], weights[None], method='merge',
                    num_modes=num_merged, nms_distance=radius,
                    merge_max_iterations=MERGE_MAX_ITERATIONS)
    return ModeFit(merged.positions[0, :, 0, :], merged.probabilities[0])


def run_toy(seed: int = 0) -> ToyResult:
    """
    Draw the data for ``seed`` and run every fit of the example.

    Torch runs on one thread meanwhile (restored afterwards): the tensors are small, and
    intra-op threads only lose time when the CPU is shared.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run_toy(seed)
    finally:
        torch.set_num_threads(threads)


def _run_toy(seed: int) -> ToyResult:
    """Run the example for ``seed`` (see :func:`run_toy`)."""
    rng = np.random.default_rng(seed)
    samples, labels = sample_mixture(NUM_SAMPLES, rng)
    kmeans, init_means = None, None
    for _ in range(KMEANS_RESTARTS):
        seeding = kmeans_plus_plus(samples, NUM_MODES, rng)
        fit = fit_kmeans(samples, seeding)
        if kmeans is None or distortion(samples, fit.means) < distortion(samples,
                                                                         kmeans.means):
            kmeans, init_means = fit, seeding
    spread = samples.std(axis=0)
    gmm_init = samples.mean(axis=0) + GMM_INIT_JITTER * spread * rng.standard_normal(
        (NUM_MODES, 2))
    gmm = fit_gmm_gradient_descent(samples, gmm_init, float(spread.mean()))
    wta = fit_wta(samples, init_means)
    sigma = neighbour_sigma(wta.means)
    wta_em = ModeFit(wta.means, em_weights(samples, wta.means, wta.weights, sigma))
    merged = merge_modes(wta.means, wta.weights)
    return ToyResult(seed, samples, labels, init_means, gmm, kmeans, wta, wta_em, merged,
                     sigma)


def _draw_modes(axes, fit: ModeFit, colour: str) -> None:
    """Draw modes sized and shaded by weight, 1-sigma circles, top three ringed."""
    from matplotlib.patches import Circle
    scale = fit.weights / fit.weights.max()
    for k in range(len(fit.weights)):
        if fit.sigmas is not None:
            axes.add_patch(Circle(fit.means[k], fit.sigmas[k], fill=False, color=colour,
                                  alpha=0.15 + 0.85 * scale[k], linewidth=1.2))
    axes.scatter(fit.means[:, 0], fit.means[:, 1], s=30 + 500 * fit.weights, c=colour,
                 alpha=np.clip(0.25 + 0.75 * scale, 0.0, 1.0), edgecolors='black',
                 linewidths=0.5, zorder=3)
    top = np.argsort(-fit.weights, kind='stable')[:3]
    axes.scatter(fit.means[top, 0], fit.means[top, 1], s=80 + 500 * fit.weights[top],
                 facecolors='none', edgecolors='red', linewidths=1.5, zorder=4)
    for k in range(len(fit.weights)):
        if fit.weights[k] >= 0.01:
            axes.annotate(f'{fit.weights[k]:.2f}', fit.means[k], xytext=(5, 5),
                          textcoords='offset points', fontsize=7, zorder=5)


def plot_toy(result: ToyResult, path) -> None:
    """Write one PNG with the six panels (a)-(f) of the example to ``path``."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    figure, grid = plt.subplots(2, 3, figsize=(15, 9.5), sharex=True, sharey=True)
    panels = grid.ravel()
    samples = result.samples
    palette = np.array(['tab:blue', 'tab:orange', 'tab:green'])
    panels[0].scatter(samples[:, 0], samples[:, 1], s=3, c=palette[result.labels],
                      alpha=0.35)
    for j in range(len(WEIGHTS)):
        values, vectors = np.linalg.eigh(COVARIANCES[j])
        angle = float(np.degrees(np.arctan2(vectors[1, 1], vectors[0, 1])))
        panels[0].add_patch(Ellipse(MEANS[j], 2 * np.sqrt(values[1]), 2 * np.sqrt(values[0]),
                                    angle=angle, fill=False, color='black', linewidth=1.2))
        panels[0].scatter(*MEANS[j], marker='x', c='black', s=60, zorder=3)
        panels[0].annotate(f'w={WEIGHTS[j]:.1f}', MEANS[j], xytext=(6, 6),
                           textcoords='offset points', fontsize=8)
    panels[0].set_title('(a) data: 3 true components, 1-sigma ellipses')
    fits = [
        (result.gmm, 'tab:purple', f'(b) GMM by gradient descent, K={NUM_MODES}: '
         f'{int((result.gmm.weights < 0.01).sum())} with w < 0.01'),
        (result.kmeans, 'tab:brown', f'(c) K-means, K={NUM_MODES}'),
        (result.wta, 'tab:red', f'(d) WTA by gradient descent, K={NUM_MODES}'),
        (result.wta_em, 'tab:cyan',
         f'(e) WTA + one EM step on weights (sigma={result.em_sigma:.2f})'),
        (result.merged, 'tab:olive', f'(f) WTA merged into {NUM_MERGED}'),
    ]
    for axes, (fit, colour, title) in zip(panels[1:], fits):
        axes.scatter(samples[:, 0], samples[:, 1], s=2, c='0.75', alpha=0.4)
        axes.scatter(MEANS[:, 0], MEANS[:, 1], marker='x', c='black', s=50, zorder=2)
        _draw_modes(axes, fit, colour)
        axes.set_title(title)
    for axes in panels:
        axes.set_aspect('equal')
        axes.grid(alpha=0.3)
    figure.suptitle(f'WTA vs GMM toy (seed {result.seed}); marker size = weight, '
                    'red rings = top 3 by weight')
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)
