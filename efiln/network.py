"""The EFILN network: field readings in, positions out.

The paper's network is a plain tanh MLP on min-max normalized (Ex, Ey, Ez).
The field spans a ~200x range of magnitudes over the domain, so raw min-max
puts most readings in a sliver of [0, 1]; the `logdir` transform feeds the
network what the geometry depends on instead: log10 |E|, the direction E/|E|,
the direction of the horizontal part (Ex, Ey)/|E_xy| (the azimuth, for
layouts with a vertical axis) and its doubled angle.

Features (`logdir` compiled, row by row) and scaling are float64 numpy (readings span
many decades). The MLP is float32 (its answer is a first guess that the
solver refines): one forward pass, mlp(), that torch trains
(efiln.training.model) and numpy serves (Predictor, here). This module
imports no torch.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cached_property

import numpy as np

from efiln.physics import compiled, loop_input

INPUT_TRANSFORMS = {"raw": 3, "logdir": 8}
# The activations as functions of numpy arrays, for mlp(); training holds the
# torch modules of the same names.
ACTIVATIONS = {"tanh": np.tanh, "silu": lambda x: x * (0.5 + 0.5 * np.tanh(0.5 * x))}  # x sigmoid(x), overflow-free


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
    def fit(cls, values: np.ndarray, symmetric: bool = False) -> MinMax:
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
    def from_dict(cls, data: dict) -> MinMax:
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


def layer_names(arch: Architecture) -> list[tuple[str, str]]:
    """The bundle's tensor names of each linear layer, (weight, bias), in order.

    They are the torch module's (layers.0, layers.2, ...: an activation sits
    between each pair of linear layers); weights are stored (out, in), as torch keeps them.
    """
    return [(f"layers.{2 * i}.weight", f"layers.{2 * i}.bias") for i in range(arch.hidden_layers + 2)]


def check_architecture(arch: Architecture) -> None:
    if arch.activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation {arch.activation!r}; expected one of {sorted(ACTIVATIONS)}")
    if arch.input_transform not in INPUT_TRANSFORMS:
        raise ValueError(
            f"unknown input transform {arch.input_transform!r}; expected one of {sorted(INPUT_TRANSFORMS)}"
        )


# Rows per pass of the network: a chunk's activations stay in cache
# (twice as fast at 10,000 rows as one pass; docs/benchmarks.md).
CHUNK_ROWS = 2048


class Predictor:
    """A trained network with its normalization: numpy fields -> numpy positions.

    The network runs in numpy, through the same mlp() that torch trains:
    torch's cost per call dominates at small batches, and torch called from
    many worker threads keeps threads and buffers for each (docs/solver.md).
    The two agree to float32 rounding.

    tensors: the bundle's, by name (layer_names), weights (out, in).
    """

    def __init__(
        self, tensors: dict[str, np.ndarray], arch: Architecture, feature_scale: MinMax, position_scale: MinMax
    ):
        check_architecture(arch)
        self.arch = arch
        self.feature_scale = feature_scale
        self.position_scale = position_scale
        # C-contiguous (in, out) copies: the layout mlp()'s matmuls run fastest on.
        self.layers = [(np.ascontiguousarray(tensors[w].T), np.array(tensors[b])) for w, b in layer_names(arch)]
        self.activation = ACTIVATIONS[arch.activation]

    def normalized_features(self, fields: np.ndarray) -> np.ndarray:
        return self.feature_scale.forward(field_features(fields, self.arch.input_transform))

    def predict(self, fields: np.ndarray) -> np.ndarray:
        x = self.normalized_features(np.ascontiguousarray(fields, dtype=np.float64)).astype(self.layers[0][0].dtype)
        chunks = range(0, max(len(x), 1), CHUNK_ROWS)  # at least one, so no rows give (0, 3)
        scaled = np.concatenate([mlp(x[i : i + CHUNK_ROWS], self.layers, self.activation) for i in chunks])
        return self.position_scale.inverse(scaled.astype(np.float64))
