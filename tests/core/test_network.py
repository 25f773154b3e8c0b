import numpy as np
import pytest

from efiln import physics
from efiln.activations import ACTIVATIONS, SIMD_TANH, exp_tanh, fast_tanh_types, rational_tanh, tanh
from efiln.network import (
    CHUNK_ROWS,
    SMALL_ROWS,
    AmortizedPredictor,
    Architecture,
    MinMax,
    Predictor,
    Stack,
    field_features,
    layer_names,
    mlp,
    run_chunked,
)


def test_minmax_round_trip():
    values = np.random.default_rng(0).normal(5, 3, (1000, 4))
    scale = MinMax.fit(values)
    scaled = scale.forward(values)
    assert scaled.min() == pytest.approx(0.0, abs=1e-15) and scaled.max() == pytest.approx(1.0)
    np.testing.assert_allclose(scale.inverse(scaled), values, rtol=1e-13, atol=1e-13)
    assert MinMax.from_dict(scale.to_dict()) == scale


def test_logdir_features_are_scale_free_directions():
    fields = physics.field(physics.paper_layout(), np.array([[30.0, 40.0, 70.0], [20, 20, 50.0]]))
    f = field_features(fields, "logdir")
    assert f.shape == (2, 8)
    np.testing.assert_allclose(f[:, 0], np.log10(np.linalg.norm(fields, axis=1)), rtol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(f[:, 1:4], axis=1), 1.0, rtol=1e-15)
    assert np.isfinite(f).all()  # the midplane point has no horizontal field
    with pytest.raises(ValueError, match="unknown input transform"):
        field_features(fields, "fourier")


def test_logdir_features_match_their_definition_elementwise():
    """The compiled features against the formula written out in whole-array numpy."""
    fields = physics.field(physics.paper_layout(), np.random.default_rng(3).uniform(10, 110, (200, 3)))
    magnitude = np.linalg.norm(fields, axis=1, keepdims=True)
    horizontal = np.maximum(np.linalg.norm(fields[:, :2], axis=1, keepdims=True), magnitude * 1e-12)
    hx, hy = (fields[:, :2] / horizontal).T
    expected = np.concatenate(
        [
            np.log10(magnitude),
            fields / magnitude,
            hx[:, None],
            hy[:, None],
            (hx * hx - hy * hy)[:, None],
            (2 * hx * hy)[:, None],
        ],
        axis=1,
    )
    np.testing.assert_allclose(field_features(fields, "logdir"), expected, rtol=1e-13, atol=1e-15)


def test_symmetric_minmax_maps_to_minus_one_one_and_back():
    values = np.random.default_rng(1).uniform(-3, 7, (500, 3))
    scale = MinMax.fit(values, symmetric=True)
    scaled = scale.forward(values)
    np.testing.assert_allclose(scaled.min(axis=0), -1.0, rtol=1e-15)
    np.testing.assert_allclose(scaled.max(axis=0), 1.0, rtol=1e-15)
    np.testing.assert_allclose(scale.inverse(scaled), values, rtol=1e-13, atol=1e-13)
    assert MinMax.from_dict(scale.to_dict()) == scale


def test_predictor_runs_the_stored_layers_in_order():
    """Predictor against the layers applied by hand: weights stored (out, in) as
    in a bundle, tanh between them, over more rows than one chunk."""
    arch = Architecture("raw", 5, 1, "tanh")
    rng = np.random.default_rng(7)
    sizes = [3, 5, 5, 3]
    tensors = {}
    for (w, b), fan_in, fan_out in zip(layer_names(arch), sizes, sizes[1:], strict=False):
        tensors[w] = rng.uniform(-1, 1, (fan_out, fan_in)).astype(np.float32)
        tensors[b] = rng.uniform(-0.5, 0.5, fan_out).astype(np.float32)
    fields = physics.field(physics.paper_layout(), rng.uniform(10, 110, (CHUNK_ROWS + 7, 3)))
    scale = MinMax.fit(fields, symmetric=True)
    positions = MinMax((-50.0, 0.0, 10.0), (50.0, 100.0, 110.0), symmetric=True)
    x = scale.forward(fields).astype(np.float32)
    for i, (w, b) in enumerate(layer_names(arch)):
        x = x @ tensors[w].T + tensors[b]
        x = np.tanh(x) if i < arch.hidden_layers + 1 else x
    served = Predictor(tensors, arch, scale, positions).predict(fields)
    np.testing.assert_allclose(served, positions.inverse(x.astype(np.float64)), rtol=0, atol=1e-4)


def test_unknown_activation_is_refused_by_the_predictor():
    with pytest.raises(ValueError, match="unknown activation 'relu6'"):
        Predictor(
            {}, Architecture("raw", 4, 1, "relu6"), MinMax((0.0,) * 3, (1.0,) * 3), MinMax((0.0,) * 3, (1.0,) * 3)
        )


def test_amortized_head_runs_its_layers_on_features_and_the_noise_column():
    """AmortizedPredictor against the layers applied by hand: the scaled features,
    then log10 of the level scaled over the trained range, one column more in."""
    arch = Architecture("logdir", 6, 1, "tanh")
    rng = np.random.default_rng(11)
    shapes = {"layers.0": (6, 9), "layers.2": (6, 6), "layers.4": (3, 6)}  # (out, in), as a bundle stores them
    tensors = {f"{k}.weight": rng.uniform(-1, 1, shape).astype(np.float32) for k, shape in shapes.items()}
    tensors |= {f"{k}.bias": rng.uniform(-0.5, 0.5, shape[0]).astype(np.float32) for k, shape in shapes.items()}
    fields = physics.field(physics.paper_layout(), rng.uniform(10, 110, (CHUNK_ROWS + 3, 3)))
    features = field_features(fields, "logdir")
    scale = MinMax.fit(features, symmetric=True)
    noise_scale = MinMax((np.log10(0.04),), (np.log10(0.11),), symmetric=True)
    positions = MinMax((10.0, 10.0, 10.0), (110.0, 110.0, 110.0), symmetric=True)
    head = AmortizedPredictor(tensors, arch, scale, noise_scale, positions, (0.04, 0.11))
    for level in (0.04, 0.07, 0.11):
        column = 2 * (np.log10(level) - np.log10(0.04)) / (np.log10(0.11) - np.log10(0.04)) - 1
        x = np.concatenate([scale.forward(features), np.full((len(fields), 1), column)], axis=1).astype(np.float32)
        x = np.tanh(x @ tensors["layers.0.weight"].T + tensors["layers.0.bias"])
        x = np.tanh(x @ tensors["layers.2.weight"].T + tensors["layers.2.bias"])
        x = x @ tensors["layers.4.weight"].T + tensors["layers.4.bias"]
        np.testing.assert_allclose(head.predict(fields, level), positions.inverse(x.astype(np.float64)), atol=1e-4)
    assert not np.allclose(head.predict(fields, 0.04), head.predict(fields, 0.11))  # the level is an input
    per_row = head.predict(fields[:2], np.array([0.04, 0.11]))
    alone = [head.predict(fields[:1], 0.04)[0], head.predict(fields[1:2], 0.11)[0]]
    np.testing.assert_allclose(per_row, alone, rtol=0, atol=1e-9)  # float64: the batch changes only the last bits


def test_amortized_head_covers_only_what_it_was_trained_for():
    arch = Architecture("raw", 2, 0, "tanh")
    tensors = {"layers.0.weight": np.zeros((2, 4)), "layers.0.bias": np.zeros(2)}
    tensors |= {"layers.2.weight": np.zeros((3, 2)), "layers.2.bias": np.zeros(3)}
    unit = MinMax((0.0,) * 3, (1.0,) * 3)
    head = AmortizedPredictor(tensors, arch, unit, MinMax((-2.0,), (-1.0,)), unit, (0.04, 0.11))
    assert head.covers(0.04) and head.covers(0.05) and head.covers(0.11)
    assert not head.covers(0.0) and not head.covers(0.03) and not head.covers(0.12)
    assert not head.covers(0.05, noise_floor=1e-3) and not head.covers(0.05, depth=True)
    aided = AmortizedPredictor(tensors, arch, unit, MinMax((-2.0,), (-1.0,)), unit, (0.04, 0.11), (0.0, 1.0), True)
    assert aided.covers(0.05, noise_floor=0.5, depth=True) and not aided.covers(0.05, noise_floor=2.0)


@pytest.mark.parametrize("dtype, atol", [(np.float64, 2e-15), (np.float32, 4e-7)])
def test_the_serving_tanh_is_numpys_to_rounding_and_leaves_its_input(dtype, atol):
    x = np.concatenate([np.linspace(-30, 30, 20_001), [0.0, -0.0, 1e-300, -1e-300, 710.0, -710.0, 3e38]])
    x = x.astype(dtype)
    before = x.copy()
    forms = (tanh, exp_tanh) + ((rational_tanh,) if dtype == np.float32 else ())
    for form in forms:  # the one this CPU serves with, and each form wherever it is not it
        got = form(x)
        assert got.dtype == dtype and np.isfinite(got).all()
        np.testing.assert_allclose(got, np.tanh(x), rtol=0, atol=atol)
        np.testing.assert_array_equal(x, before)


def test_the_rational_form_is_within_its_bound_of_tanh_and_keeps_nan():
    x = np.linspace(-12, 12, 1_000_001).astype(np.float32)
    assert np.abs(rational_tanh(x) - np.tanh(x.astype(np.float64))).max() < 3.2e-7
    got = rational_tanh(np.array([[np.nan, np.inf], [-np.inf, -0.0]], dtype=np.float32))
    assert np.isnan(got[0, 0]) and got.shape == (2, 2) and 0.9999997 < got[0, 1] == -got[1, 0] <= 1.0
    assert got[1, 1] == 0.0
    strided = np.linspace(-3, 3, 60, dtype=np.float32).reshape(6, 10)[:, ::3]
    np.testing.assert_allclose(rational_tanh(strided), np.tanh(strided), rtol=0, atol=4e-7)
    assert rational_tanh(np.float32(0.5)).shape == () and rational_tanh(np.arange(3.0)).dtype == np.float64


def test_the_exp_form_keeps_nan_and_shape_and_takes_any_layout():
    x = np.array([[np.nan, np.inf, -np.inf], [0.5, -0.5, 30.0]])
    got = exp_tanh(x)
    assert np.isnan(got[0, 0]) and got[0, 1] == 1.0 and got[0, 2] == -1.0
    np.testing.assert_allclose(got[1], np.tanh(x[1]), rtol=0, atol=2e-16)
    strided = np.linspace(-3, 3, 60).reshape(6, 10)[:, ::3]  # neither C- nor F-contiguous
    np.testing.assert_allclose(exp_tanh(strided), np.tanh(strided), rtol=0, atol=2e-15)
    np.testing.assert_allclose(exp_tanh(np.asfortranarray(strided)), np.tanh(strided), rtol=0, atol=2e-15)
    assert exp_tanh(np.float64(0.5)).shape == () and exp_tanh(np.arange(3)).dtype == np.tanh(np.arange(3)).dtype


@pytest.mark.parametrize("char", ["f", "d"])
def test_the_serving_tanh_is_rational_for_float32_and_numpys_or_the_exp_form_for_float64(char):
    x = np.linspace(-5, 5, 101).astype(np.dtype(char))
    expected = rational_tanh(x) if char == "f" else np.tanh(x) if "d" in SIMD_TANH else exp_tanh(x)
    np.testing.assert_array_equal(tanh(x), expected)


def test_numpys_tanh_is_taken_for_float64_on_avx512_only():
    avx2 = {"ee": {"current": "baseline(X86_V2)"}, "ff": {"current": "X86_V3"}, "dd": {"current": "X86_V3"}}
    avx512 = {"ff": {"current": "X86_V4"}, "dd": {"current": "AVX512_SKX"}}
    assert fast_tanh_types(avx2) == frozenset()
    assert fast_tanh_types(avx512) == {"d"}
    assert fast_tanh_types({"ff": {"current": "baseline(X86_V2)"}, "dd": {}}) == frozenset()
    older = {"ff": {"current": "FMA3__AVX2"}, "dd": {"current": "FMA3__AVX2"}}  # numpy 2.0-2.3's names
    assert fast_tanh_types(older) == frozenset()
    assert fast_tanh_types({"ff": {"current": "AVX512F"}, "dd": {"current": "AVX512_SKX"}}) == {"d"}


def random_layers(sizes, dtype, seed=3):
    rng = np.random.default_rng(seed)
    return [
        (rng.uniform(-0.5, 0.5, (a, b)).astype(dtype), rng.uniform(-0.5, 0.5, b).astype(dtype))
        for a, b in zip(sizes, sizes[1:], strict=False)
    ]


@pytest.mark.parametrize(("dtype", "atol"), [(np.float32, 2e-6), (np.float64, 1e-13)])
def test_small_batches_run_the_stacked_loop_and_agree_with_mlp(dtype, atol):
    layers = random_layers([9, 16, 16, 16, 3], dtype)
    stack = Stack.of(layers, tanh)
    x = np.random.default_rng(5).uniform(-1, 1, (SMALL_ROWS + 1, 9))
    for n in (1, 2, SMALL_ROWS, SMALL_ROWS + 1):
        expected = mlp(x[:n].astype(dtype), layers, tanh).astype(np.float64)
        np.testing.assert_allclose(stack.run(x[:n].astype(dtype)), expected, rtol=0, atol=atol)
        np.testing.assert_allclose(run_chunked(x[:n], layers, tanh, stack), expected, rtol=0, atol=atol)
    # the loop is taken up to SMALL_ROWS rows and mlp() past them: a stack that answers zeros shows which ran
    zeros = Stack.of([(np.zeros_like(w), np.zeros_like(b)) for w, b in layers], tanh)
    assert not run_chunked(x[:SMALL_ROWS], layers, tanh, zeros).any()
    assert run_chunked(x[: SMALL_ROWS + 1], layers, tanh, zeros).all()


def test_the_stacked_loop_is_for_tanh_networks_with_equal_hidden_layers():
    assert Stack.of(random_layers([3, 8, 8, 3], np.float32), ACTIVATIONS["silu"]) is None
    assert Stack.of(random_layers([3, 8, 6, 6, 3], np.float32), tanh) is None
    assert Stack.of(random_layers([3, 8, 3], np.float32), tanh) is None  # no hidden layer
    assert Stack.of(random_layers([3, 8, 6, 3], np.float32), tanh) is None  # a hidden layer not (W, W)
    assert Stack.of(random_layers([3, 8, 8, 3], np.float16), tanh) is None  # a dtype the loop has no code for
    mixed = random_layers([3, 8, 8, 3], np.float32)
    mixed[1] = (mixed[1][0].astype(np.float64), mixed[1][1])
    assert Stack.of(mixed, tanh) is None
    with pytest.raises(ValueError, match=r"expected \(N, 3\) float32 rows"):
        Stack.of(random_layers([3, 8, 8, 3], np.float32), tanh).run(np.zeros((2, 4), np.float32))
    stack = Stack.of(random_layers([3, 8, 8, 8, 3], np.float32), tanh)
    assert stack.hidden[0].shape == (2, 8, 8) and stack.hidden[1].shape == (2, 8)
