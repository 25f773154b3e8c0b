"""The EFILN network as a torch module, for training.

The forward pass is the core's mlp() (efiln.network), the one numpy serves;
this module adds what training needs: parameters, the paper's
initialization, and the tensors a bundle stores.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from efiln.network import Architecture, MinMax, Predictor, check_architecture, mlp

ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "silu": nn.SiLU}
# The modules hold no state: one instance of each serves as a function.
TORCH_ACTIVATIONS = {name: module() for name, module in ACTIVATIONS.items()}


class EFILN(nn.Module):
    """inputs -> width (act) -> hidden_layers x [width (act)] -> 3.

    Xavier-uniform weights and zero biases, as in the paper.
    """

    def __init__(self, arch: Architecture):
        super().__init__()
        check_architecture(arch)
        act = ACTIVATIONS[arch.activation]
        layers: list[nn.Module] = [nn.Linear(arch.inputs, arch.width), act()]
        for _ in range(arch.hidden_layers):
            layers += [nn.Linear(arch.width, arch.width), act()]
        layers.append(nn.Linear(arch.width, 3))
        self.layers = nn.Sequential(*layers)  # its indices name the bundles' tensors (network.layer_names)
        for module in self.layers:
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                nn.init.zeros_(module.bias)
        self.activation = arch.activation

    def weights(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Each linear layer's (weight (in, out), bias), as mlp() takes them."""
        return [(m.weight.T, m.bias) for m in self.layers if isinstance(m, nn.Linear)]

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return mlp(features, self.weights(), TORCH_ACTIVATIONS[self.activation])

    def tensors(self) -> dict[str, np.ndarray]:
        """The state as numpy arrays by name: what a bundle stores and Predictor takes."""
        return {k: v.detach().cpu().contiguous().numpy() for k, v in self.state_dict().items()}


def predictor(net: EFILN, arch: Architecture, feature_scale: MinMax, position_scale: MinMax) -> Predictor:
    """The numpy Predictor on a copy of the network's current weights."""
    return Predictor(net.tensors(), arch, feature_scale, position_scale)
