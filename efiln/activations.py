"""The serving network's activations in numpy: tanh by the fastest form for its dtype on this CPU.

The activations are the serving network's largest cost, and numpy's own tanh
is not the fastest everywhere: float32 runs a ratio of polynomials in SIMD
lanes (rational_tanh), float64 numpy's loop where it is a fast one
(AVX-512) and the exp form elsewhere (exp_tanh). Each agrees with np.tanh to
its dtype's rounding. Training holds the torch modules of the same names.
"""

from __future__ import annotations

import numpy as np

from efiln.jit import njit
from efiln.physics import compiled

# The SIMD targets at which numpy's own float64 tanh beats 1 - 2 / (exp(2x) + 1): AVX-512 only, whose loop
# is numpy's fast one; its AVX2 float64 loop is slower than the exp form (docs/benchmarks.md). float32 is
# served by the rational form everywhere (rational_tanh), faster than numpy's float32 loops.
# numpy 2.4 names the targets X86_V3 / X86_V4, numpy 2.0-2.3 FMA3__AVX2 / AVX512F / AVX512_SKX.
FAST_TANH_TARGETS = {"d": ("X86_V4", "AVX512")}


def fast_tanh_types(loops: dict) -> frozenset[str]:
    """The dtype codes ('f', 'd') whose np.tanh runs a fast SIMD loop, from numpy's dispatch report of tanh's
    loops ({"ff": {"current": target, ...}, ...}; FAST_TANH_TARGETS)."""
    return frozenset(
        sig[0]
        for sig, info in loops.items()
        if info.get("current", "baseline").startswith(FAST_TANH_TARGETS.get(sig[0], ()))
    )


def _tanh_loops() -> dict:
    """numpy's report of its tanh loops on this CPU; empty where numpy cannot say."""
    try:
        from numpy.lib.introspect import opt_func_info

        return opt_func_info(func_name="^tanh$").get("tanh", {})
    except (ImportError, AttributeError):
        return {}


SIMD_TANH = fast_tanh_types(_tanh_loops())


def tanh(x: np.ndarray) -> np.ndarray:
    """The serving network's activation, its largest cost. float32: the rational form (rational_tanh);
    float64: np.tanh where numpy runs it as a fast SIMD loop on this CPU (SIMD_TANH), elsewhere
    1 - 2 / (exp(2x) + 1) in a compiled loop (exp_tanh). Each agrees with np.tanh to its dtype's rounding (a
    test); |x| past 20 is +-1 in float64 either way, so clipping there keeps exp finite."""
    if x.dtype == np.float32:
        return rational_tanh(x)
    if x.dtype.char in SIMD_TANH:
        return np.tanh(x)
    return exp_tanh(x)


def rational_tanh(x: np.ndarray) -> np.ndarray:
    """float32 tanh as the ratio of an odd degree-13 and an even degree-6 polynomial on [-7.9, 7.9] (the form
    Eigen and ONNX Runtime's MLAS serve float32 tanh with), within a few float32 ulps of tanh (a test bounds it):
    one compiled loop that runs in SIMD lanes, faster than numpy's float32 tanh (docs/benchmarks.md). Other
    dtypes and 0-d: np.tanh."""
    if x.ndim == 0 or x.dtype != np.float32:
        return np.tanh(x)
    return _elementwise(_rational_tanh_into, x)


def _elementwise(loop, x: np.ndarray) -> np.ndarray:
    """loop(x, out) over x's elements, flat, in C order; out shaped as x."""
    x = np.ascontiguousarray(x)
    out = np.empty_like(x)
    loop(x.reshape(-1), out.reshape(-1))
    return out


# The polynomials' coefficients, lowest degree first: p(x) = x (a1 + a3 x^2 + ... + a13 x^12), q(x) = b0 + ...
_TANH_P = tuple(
    map(np.float32, (4.89352455891786e-03, 6.37261928875436e-04, 1.48572235717979e-05, 5.12229709037114e-08,
                     -8.60467152213735e-11, 2.00018790482477e-13, -2.76076847742355e-16))
)  # fmt: skip
_TANH_Q = tuple(
    map(np.float32, (4.89352518554385e-03, 2.26843463243900e-03, 1.18534705686654e-04, 1.19825839466702e-06))
)
_TANH_CLAMP = np.float32(7.90531110763549805)  # past it the ratio stays at its value there, a hair below 1


# fastmath lets LLVM run the loop in SIMD lanes; NaN and infinities keep their meaning (no "nnan", "ninf").
@njit(fastmath={"nsz", "arcp", "contract", "afn", "reassoc"})
def _rational_tanh_into(x, out):
    a1, a3, a5, a7, a9, a11, a13 = _TANH_P
    b0, b2, b4, b6 = _TANH_Q
    for i in range(x.shape[0]):
        v = x[i]
        if v > _TANH_CLAMP:  # tests, not min/max, so that NaN stays NaN
            v = _TANH_CLAMP
        elif v < -_TANH_CLAMP:
            v = -_TANH_CLAMP
        v2 = v * v
        p = v * (a1 + v2 * (a3 + v2 * (a5 + v2 * (a7 + v2 * (a9 + v2 * (a11 + v2 * a13))))))
        out[i] = p / (b0 + v2 * (b2 + v2 * (b4 + v2 * b6)))


def exp_tanh(x: np.ndarray) -> np.ndarray:
    """tanh by one exp (see tanh), element by element in a compiled loop: numpy's own exp form costs six
    passes over the array and as many calls, which a small batch pays in calls and a large one in memory.
    float32 and float64 arrays; anything else goes to np.tanh."""
    if x.ndim == 0 or x.dtype.char not in "fd":
        return np.tanh(x)
    return _elementwise(exp_tanh_into, x)


@compiled
def exp_tanh_into(x, out):
    """out = tanh(x) by the exp form, 1-D arrays; also the stacked network's activation (efiln.network)."""
    for i in range(x.shape[0]):
        v = x[i]
        if v > 20.0:  # written as tests, not min/max, so that NaN stays NaN
            v = 20.0
        elif v < -20.0:
            v = -20.0
        out[i] = 1.0 - 2.0 / (np.exp(2.0 * v) + 1.0)


# The activations as functions of numpy arrays, for mlp(); training holds the
# torch modules of the same names.
ACTIVATIONS = {"tanh": tanh, "silu": lambda x: x * (0.5 + 0.5 * np.tanh(0.5 * x))}  # x sigmoid(x), overflow-free
