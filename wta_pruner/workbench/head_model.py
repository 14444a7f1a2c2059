"""
The EM head as a torch module, for training; the node serves its weights without torch.

:class:`ProbabilityHead` is the two-layer MLP of :mod:`wta_pruner.pruner.em_head`
(correction d_k added to log p_k, shared by all modes) with torch's autograd, trained by
:mod:`wta_pruner.workbench.em_fit` with :func:`soft_cross_entropy`. Its state dict has
the names and shapes of :func:`~wta_pruner.pruner.em_head.weight_shapes`:
:meth:`ProbabilityHead.to_head` gives the :class:`~wta_pruner.pruner.em_head.EmHead`
that is saved and served, :meth:`ProbabilityHead.from_head` the module back. No ROS.
"""

import numpy as np
import torch
from torch import nn

from wta_pruner.pruner.em_head import EmHead, HeadConfig


class ProbabilityHead(nn.Module):
    """Two-layer MLP shared across modes: correction d_k added to log p_k."""

    def __init__(self, config: HeadConfig) -> None:
        super().__init__()
        self.config = config
        self.mlp = nn.Sequential(nn.Linear(config.num_features, config.hidden), nn.ReLU(),
                                 nn.Linear(config.hidden, 1))
        with torch.no_grad():
            # Start at the identity: zero correction gives back the original weights.
            self.mlp[2].weight.zero_()
            self.mlp[2].bias.zero_()

    def forward(self, features: torch.Tensor, log_probabilities: torch.Tensor) -> torch.Tensor:
        """Map (N, K, F) features and (N, K) log-weights to new logits (N, K)."""
        return log_probabilities + self.mlp(features)[..., 0]

    def to_head(self) -> EmHead:
        """Return the head as inference uses it: the config and float32 copies of weights."""
        return EmHead(self.config, {name: tensor.detach().cpu().numpy().astype(np.float32)
                                    for name, tensor in self.state_dict().items()})

    @classmethod
    def from_head(cls, head: EmHead) -> 'ProbabilityHead':
        """Return a module with ``head``'s config and weights (to train on, or compare)."""
        module = cls(head.config)
        module.load_state_dict({name: torch.from_numpy(array.copy())
                                for name, array in head.weights.items()})
        module.eval()
        return module


def soft_cross_entropy(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Return -sum_k w_k log softmax(logits)_k, averaged over agents."""
    return -(targets * torch.log_softmax(logits, dim=1)).sum(dim=1).mean()
