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
(efiln.training.model) and numpy serves (Predictor, here), its
activations efiln.activations'; up to SMALL_ROWS rows a tanh network runs as
one compiled loop instead (Stack). This module imports no torch.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cached_property

import numpy as np

from efiln.activations import ACTIVATIONS, exp_tanh_into, tanh
from efiln.jit import inlined
from efiln.physics import compiled, loop_input

INPUT_TRANSFORMS = {"raw": 3, "logdir": 8}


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


def stored_layers(tensors: dict[str, np.ndarray], arch: Architecture) -> list:
    """The layers as mlp() takes them, from a bundle's tensors (named as layer_names says).

    C-contiguous (in, out) copies: the layout mlp()'s matmuls run fastest on.
    """
    return [(np.ascontiguousarray(tensors[w].T), np.array(tensors[b])) for w, b in layer_names(arch)]


def check_architecture(arch: Architecture) -> None:
    if arch.activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation {arch.activation!r}; expected one of {sorted(ACTIVATIONS)}")
    if arch.input_transform not in INPUT_TRANSFORMS:
        raise ValueError(
            f"unknown input transform {arch.input_transform!r}; expected one of {sorted(INPUT_TRANSFORMS)}"
        )


# Rows per pass of the network: a chunk's activations stay in cache.
CHUNK_ROWS = 2048
# Up to this many rows a tanh network runs as one compiled loop (Stack), not mlp()'s matmuls: a matmul's and a
# ufunc's call cost more than a row's arithmetic (docs/benchmarks.md, `python -m bench stack`).
SMALL_ROWS = 8


def run_chunked(x: np.ndarray, layers: list, activation, stack: Stack | None = None) -> np.ndarray:
    """mlp() over float64 inputs (N, F), in the layers' dtype, CHUNK_ROWS rows a pass; float64 (N, out) back.
    With the layers' `stack`, up to SMALL_ROWS rows run in its compiled loop instead."""
    x = x.astype(layers[0][0].dtype)
    if stack is not None and 0 < len(x) <= SMALL_ROWS:
        return stack.run(x)
    chunks = range(0, max(len(x), 1), CHUNK_ROWS)  # at least one, so no rows give (0, 3)
    return np.concatenate([mlp(x[i : i + CHUNK_ROWS], layers, activation) for i in chunks]).astype(np.float64)


@dataclass(frozen=True)
class Stack:
    """A tanh network's layers stacked for the compiled loop: the first, the hidden ones as one (H, W, W)
    array, the last. mlp()'s arithmetic, its sums in the layers' dtype taken in another order, the
    activations and the last layer's sums in float64: the two agree to the layers' rounding (a test)."""

    first: tuple[np.ndarray, np.ndarray]
    hidden: tuple[np.ndarray, np.ndarray]
    last: tuple[np.ndarray, np.ndarray]

    @classmethod
    def of(cls, layers: list, activation) -> Stack | None:
        """The stack of mlp()'s layers, or None where the loop does not apply: another activation, no hidden
        layer, hidden layers not all (W, W), shapes that do not chain, or arrays not all float32 or all
        float64 (the loop reads without bounds checks, so every shape is checked here)."""
        (w0, b0), *hidden, (wl, bl) = layers
        arrays = [w0, b0, wl, bl, *(a for layer in hidden for a in layer)]
        if activation is not tanh or not hidden or {a.dtype.char for a in arrays} not in ({"f"}, {"d"}):
            return None
        width = w0.shape[1]
        shapes_chain = (
            b0.shape == (width,)
            and all(w.shape == (width, width) and b.shape == (width,) for w, b in hidden)
            and wl.shape[0] == width
            and bl.shape == (wl.shape[1],)
        )
        if not shapes_chain:
            return None
        stacked = (np.stack([w for w, _ in hidden]), np.stack([b for _, b in hidden]))
        return cls((w0, b0), stacked, (wl, bl))

    def run(self, x: np.ndarray) -> np.ndarray:
        """(N, F) rows in the layers' dtype -> (N, out) float64."""
        if x.ndim != 2 or x.shape[1] != self.first[0].shape[0] or x.dtype != self.first[0].dtype:
            raise ValueError(
                f"expected (N, {self.first[0].shape[0]}) {self.first[0].dtype} rows, got {x.dtype} {x.shape}"
            )
        out = np.empty((len(x), self.last[0].shape[1]))
        _tanh_mlp_rows(np.ascontiguousarray(x), *self.first, *self.hidden, *self.last, out)
        return out


@compiled
def _tanh_mlp_rows(x, w0, b0, wh, bh, wl, bl, out):
    """mlp() with tanh, row by row. Each layer sums input by input over whole rows of its weights (contiguous,
    so that the inner loop runs in SIMD lanes); tanh as 1 - 2 / (exp(2x) + 1), in float64."""
    width = w0.shape[1]
    a = np.empty(width, w0.dtype)
    h = np.empty(width, w0.dtype)
    for n in range(x.shape[0]):
        _affine(x[n], w0, b0, h)
        exp_tanh_into(h, a)
        for layer in range(wh.shape[0]):
            _affine(a, wh[layer], bh[layer], h)
            exp_tanh_into(h, a)
        _affine(a, wl, bl, out[n])


@inlined
def _affine(v, w, b, out):
    """out = v @ w + b, input by input."""
    for j in range(out.shape[0]):
        out[j] = b[j]
    for i in range(v.shape[0]):
        vi = v[i]
        for j in range(out.shape[0]):
            out[j] += vi * w[i, j]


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
        self.layers = stored_layers(tensors, arch)
        self.activation = ACTIVATIONS[arch.activation]
        self.stack = Stack.of(self.layers, self.activation)

    def normalized_features(self, fields: np.ndarray) -> np.ndarray:
        return self.feature_scale.forward(field_features(fields, self.arch.input_transform))

    def predict(self, fields: np.ndarray) -> np.ndarray:
        x = self.normalized_features(np.ascontiguousarray(fields, dtype=np.float64))
        return self.position_scale.inverse(run_chunked(x, self.layers, self.activation, self.stack))


# --- The amortized posterior head ------------------------------------------------
# A second network of the same kind, trained on noisy readings: features of
# the reading and the log of the stated relative noise level in, the per-axis
# posterior median out (trained with an L1 loss: the minimizer of the expected
# absolute error, axis by axis, is the posterior median). A bundle keeps its
# tensors in the same weights file, under this prefix (efiln.bundle).
AMORTIZED_PREFIX = "amortized."


def noise_input(noise: float | np.ndarray, count: int, noise_scale: MinMax) -> np.ndarray:
    """The head's conditioning column (count, 1): log10 of the relative noise level, min-max scaled."""
    level = np.broadcast_to(np.asarray(noise, dtype=np.float64), (count,))
    return noise_scale.forward(np.log10(level)[:, None])


class AmortizedPredictor:
    """The amortized head: (fields, noise level) -> per-axis posterior median, in numpy.

    Inputs: the reading's features (the bundle's input transform, min-max
    scaled by `feature_scale`) and one more column, noise_input(); the
    first layer therefore takes arch.inputs + 1 columns. The head answers
    only for what it was trained on: relative levels in noise_levels, noise
    floors (V/m) in noise_floor, a measured depth only if `depth`; `covers`
    says whether a request is its to answer.

    tensors: the head's own, unprefixed (layer_names), weights (out, in).
    """

    def __init__(
        self,
        tensors: dict[str, np.ndarray],
        arch: Architecture,
        feature_scale: MinMax,
        noise_scale: MinMax,
        position_scale: MinMax,
        noise_levels: tuple[float, float],
        noise_floor: tuple[float, float] = (0.0, 0.0),
        depth: bool = False,
    ):
        check_architecture(arch)
        self.arch = arch
        self.feature_scale = feature_scale
        self.noise_scale = noise_scale
        self.position_scale = position_scale
        self.noise_levels = (float(noise_levels[0]), float(noise_levels[1]))
        self.noise_floor = (float(noise_floor[0]), float(noise_floor[1]))
        self.depth = depth
        # float64, unlike the first guess: this answer is final (no root
        # refinement follows), and float32 matmuls round differently with the
        # batch's size, so a reading's answer would depend on its batch (1e-5 m).
        self.layers = [(w.astype(np.float64), b.astype(np.float64)) for w, b in stored_layers(tensors, arch)]
        self.activation = ACTIVATIONS[arch.activation]
        self.stack = Stack.of(self.layers, self.activation)

    def covers(self, noise: float, noise_floor: float = 0.0, depth: bool = False) -> bool:
        """Whether a request (relative level, floor in V/m, a depth or none) lies inside what it was trained for."""
        (lo, hi), (floor_lo, floor_hi) = self.noise_levels, self.noise_floor
        return bool(lo <= noise <= hi and floor_lo <= noise_floor <= floor_hi and (self.depth or not depth))

    def inputs(self, fields: np.ndarray, noise: float | np.ndarray) -> np.ndarray:
        """(N, F + 1) float64: the scaled features and the noise column."""
        fields = np.ascontiguousarray(fields, dtype=np.float64)
        features = self.feature_scale.forward(field_features(fields, self.arch.input_transform))
        return np.concatenate([features, noise_input(noise, len(fields), self.noise_scale)], axis=1)

    def predict(self, fields: np.ndarray, noise: float | np.ndarray) -> np.ndarray:
        """(N, 3) positions: the per-axis posterior median for readings at relative noise `noise`."""
        inputs = self.inputs(fields, noise)
        return self.position_scale.inverse(run_chunked(inputs, self.layers, self.activation, self.stack))
