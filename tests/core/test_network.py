import numpy as np
import pytest
import torch

from efiln import physics
from efiln.network import CHUNK_ROWS, EFILN, Architecture, MinMax, Predictor, field_features


def test_paper_architecture_shape_and_init():
    net = EFILN(Architecture("raw", 16, 8, "tanh"))
    linears = [m for m in net.layers if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(3, 16)] + [(16, 16)] * 8 + [(16, 3)]
    assert sum(isinstance(m, torch.nn.Tanh) for m in net.layers) == 9
    assert all(torch.all(m.bias == 0) for m in linears)
    bound = np.sqrt(6 / (16 + 16))  # Xavier-uniform bound for a 16 x 16 layer
    assert linears[1].weight.abs().max() <= bound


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
    """The numpy features against the formula written out with torch, row by row."""
    fields = physics.field(physics.paper_layout(), np.random.default_rng(3).uniform(10, 110, (200, 3)))
    t = torch.from_numpy(fields)
    magnitude = t.norm(dim=1, keepdim=True)
    horizontal = torch.maximum(t[:, :2].norm(dim=1, keepdim=True), magnitude * 1e-12)
    hx, hy = (t[:, :2] / horizontal).unbind(-1)
    expected = torch.cat([magnitude.log10(), t / magnitude, hx[:, None], hy[:, None],
                          (hx * hx - hy * hy)[:, None], (2 * hx * hy)[:, None]], dim=1)
    np.testing.assert_allclose(field_features(fields, "logdir"), expected.numpy(), rtol=1e-13, atol=1e-15)


def test_symmetric_minmax_maps_to_minus_one_one_and_back():
    values = np.random.default_rng(1).uniform(-3, 7, (500, 3))
    scale = MinMax.fit(values, symmetric=True)
    scaled = scale.forward(values)
    np.testing.assert_allclose(scaled.min(axis=0), -1.0, rtol=1e-15)
    np.testing.assert_allclose(scaled.max(axis=0), 1.0, rtol=1e-15)
    np.testing.assert_allclose(scale.inverse(scaled), values, rtol=1e-13, atol=1e-13)
    assert MinMax.from_dict(scale.to_dict()) == scale


@pytest.mark.parametrize("activation", ["tanh", "silu"])
def test_serving_in_numpy_matches_the_torch_network(activation):
    """Predictor runs mlp() in numpy on a copy of the weights, chunk by chunk; checked
    against the layers run as the torch modules they are."""
    arch = Architecture("logdir", 32, 3, activation)
    torch.manual_seed(0)
    net = EFILN(arch)
    with torch.no_grad():  # nonzero biases, so a wrong bias or transpose shows
        for m in net.layers:
            if isinstance(m, torch.nn.Linear):
                m.bias.uniform_(-0.5, 0.5)
    fields = physics.field(physics.paper_layout(), np.random.default_rng(4).uniform(10, 110, (CHUNK_ROWS + 50, 3)))
    features = field_features(fields, "logdir")
    scale = MinMax.fit(features, symmetric=True)
    positions = MinMax((-50.0, 0.0, 10.0), (50.0, 100.0, 110.0), symmetric=True)
    predictor = Predictor(net, arch, scale, positions)
    with torch.no_grad():
        x = torch.from_numpy(scale.forward(features)).float()
        expected = net.layers(x).double().numpy()  # nn.Linear and nn.Tanh / nn.SiLU modules, not mlp()
        np.testing.assert_allclose(net(x).double().numpy(), expected, rtol=0, atol=2e-6)
    assert np.abs(expected).max() > 0.1  # not a trivially small output
    served = predictor.predict(fields)  # two chunks
    np.testing.assert_allclose(served, positions.inverse(expected), rtol=0, atol=1e-4)
    assert predictor.predict(fields[:0]).shape == (0, 3)
    np.testing.assert_array_equal(predictor.predict(fields[-50:]), served[-50:])
    # A snapshot: training the module further does not change what is served.
    with torch.no_grad():
        net.layers[0].weight.add_(1.0)
    np.testing.assert_array_equal(predictor.predict(fields), served)


def test_unknown_activation_is_refused():
    with pytest.raises(ValueError, match="unknown activation 'relu6'"):
        EFILN(Architecture("raw", 4, 1, "relu6"))
