"""The EFILN network: field readings in, positions out.

The paper's network is a plain tanh MLP on min-max normalized (Ex, Ey, Ez).
The field spans a ~200x range of magnitudes over the domain, so raw min-max
puts most readings in a sliver of [0, 1]; the `logdir` transform feeds the
network what the geometry depends on instead: log10 |E|, the direction E/|E|,
the direction of the horizontal part (Ex, Ey)/|E_xy| (the azimuth, for
layouts with a vertical axis) and its doubled angle.

Features (`logdir` compiled, row by row) and scaling are float64 numpy (readings span
many decades). The MLP is float32 (its answer is a first guess that the
solver refines): one forward pass, mlp(), that torch trains and numpy serves.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cached_property

import numpy as np
import torch
from torch import nn

from efiln.physics import compiled, loop_input

INPUT_TRANSFORMS = {"raw": 3, "logdir": 8}
ACTIVATIONS = {"tanh": nn.Tanh, "silu": nn.SiLU}
# The same activations as functions of torch tensors (the modules hold no
# state) and of numpy arrays, for mlp().
TORCH_ACTIVATIONS = {name: module() for name, module in ACTIVATIONS.items()}
NUMPY_ACTIVATIONS = {"tanh": np.tanh, "silu": lambda x: x * (0.5 + 0.5 * np.tanh(0.5 * x))}  # x sigmoid(x), overflow-free


def mlp(x, layers, activation):
    """The network's forward pass, written once for torch tensors (training)
    and numpy arrays (serving): `activation` after every layer but the last.

    layers: [(weight (in, out), bias (out,)), ...].
    """
    *hidden, (weight, bias) = layers
    for w, b in hidden:
        x = activation(x @ w + b)
    return x @ weight + bias


def field_features(fields: np.ndarray, transform: str) -> np.ndarray:
    """(N, 3) float64 fields -> (N, F) un-normalized network features."""
    if transform == "raw":
        return fields
    if transform == "logdir":
        features = np.empty((len(fields), INPUT_TRANSFORMS["logdir"]))
        _logdir_features(loop_input(fields), features)
        return features
    raise ValueError(f"unknown input transform {transform!r}; expected one of {sorted(INPUT_TRANSFORMS)}")


@compiled
def _logdir_features(fields, features):
    """log10 |E|, E / |E|, the horizontal direction and its doubled angle, row by row."""
    for n in range(fields.shape[0]):
        x, y, z = fields[n, 0], fields[n, 1], fields[n, 2]
        magnitude = np.sqrt(x * x + y * y + z * z)
        # On an axis of symmetry the horizontal part vanishes; keep it finite.
        horizontal = max(np.sqrt(x * x + y * y), magnitude * 1e-12)
        hx, hy = x / horizontal, y / horizontal
        features[n, 0] = np.log10(magnitude)
        features[n, 1], features[n, 2], features[n, 3] = x / magnitude, y / magnitude, z / magnitude
        features[n, 4], features[n, 5] = hx, hy
        # The doubled angle (cos 2phi, sin 2phi) does not jump where the
        # horizontal field reverses (the paper's midplane z = 50).
        features[n, 6], features[n, 7] = hx * hx - hy * hy, 2 * hx * hy


@dataclass(frozen=True)
class MinMax:
    """Per-column min-max scaling to [0, 1] (the paper's eq. 18-19), or to
    [-1, 1] with `symmetric`: centred inputs and targets suit a tanh network
    with zero initial biases (half the error at equal training here)."""

    min: tuple[float, ...]
    max: tuple[float, ...]
    symmetric: bool = False

    @classmethod
    def fit(cls, values: np.ndarray, symmetric: bool = False) -> "MinMax":
        return cls(tuple(values.min(axis=0).tolist()), tuple(values.max(axis=0).tolist()), symmetric)

    @cached_property
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.array(self.min)  # built once: this runs on every request
        span = np.array(self.max) - lo
        return lo, np.where(span > 0, span, 1.0)

    def forward(self, values: np.ndarray) -> np.ndarray:
        lo, span = self._bounds
        unit = (values - lo) / span
        return 2 * unit - 1 if self.symmetric else unit

    def inverse(self, scaled: np.ndarray) -> np.ndarray:
        lo, span = self._bounds
        unit = (scaled + 1) / 2 if self.symmetric else scaled
        return unit * span + lo

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "MinMax":
        return cls(tuple(map(float, data["min"])), tuple(map(float, data["max"])), bool(data.get("symmetric", False)))


@dataclass(frozen=True)
class Architecture:
    input_transform: str = "raw"
    width: int = 16
    hidden_layers: int = 8  # width -> width layers after the first
    activation: str = "tanh"

    @property
    def inputs(self) -> int:
        return INPUT_TRANSFORMS[self.input_transform]


class EFILN(nn.Module):
    """inputs -> width (act) -> hidden_layers x [width (act)] -> 3.

    Xavier-uniform weights and zero biases, as in the paper.
    """

    def __init__(self, arch: Architecture):
        super().__init__()
        if arch.activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {arch.activation!r}; expected one of {sorted(ACTIVATIONS)}")
        act = ACTIVATIONS[arch.activation]
        layers: list[nn.Module] = [nn.Linear(arch.inputs, arch.width), act()]
        for _ in range(arch.hidden_layers):
            layers += [nn.Linear(arch.width, arch.width), act()]
        layers.append(nn.Linear(arch.width, 3))
        self.layers = nn.Sequential(*layers)  # its indices name the bundles' tensors: layers.0.weight, layers.2.weight, ...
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


# Rows per pass of the network: a chunk's activations stay in cache
# (10,000 rows: 3.4 ms in chunks of 2,048, 7.1 ms in one pass).
CHUNK_ROWS = 2048


class Predictor:
    """A trained network with its normalization: numpy fields -> numpy positions.

    The network runs in numpy on a copy of its weights taken here, through
    the same mlp() that torch trains. Torch's cost per call is most of the
    network's time at a batch of 8 in a busy server (batch-1 requests over
    HTTP: 73 % of /healthz's throughput against 64 % with torch), and torch
    called from many worker threads keeps a pool of threads and buffers for
    each (batch 10,000 from 40 threads: 1,249 MB resident, against 390 MB,
    flat after the first round, with numpy).
    The two agree to float32 rounding.
    """

    def __init__(self, net: EFILN, arch: Architecture, feature_scale: MinMax, position_scale: MinMax):
        self.arch = arch
        self.feature_scale = feature_scale
        self.position_scale = position_scale
        self.layers = [(w.detach().cpu().numpy().copy(), b.detach().cpu().numpy().copy()) for w, b in net.weights()]
        self.activation = NUMPY_ACTIVATIONS[arch.activation]

    def normalized_features(self, fields: np.ndarray) -> np.ndarray:
        return self.feature_scale.forward(field_features(fields, self.arch.input_transform))

    def predict(self, fields: np.ndarray) -> np.ndarray:
        x = self.normalized_features(np.ascontiguousarray(fields, dtype=np.float64)).astype(self.layers[0][0].dtype)
        chunks = range(0, max(len(x), 1), CHUNK_ROWS)  # at least one, so no rows give (0, 3)
        scaled = np.concatenate([mlp(x[i:i + CHUNK_ROWS], self.layers, self.activation) for i in chunks])
        return self.position_scale.inverse(scaled.astype(np.float64))
