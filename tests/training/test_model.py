import numpy as np
import pytest
import torch

from efiln import physics
from efiln.network import CHUNK_ROWS, Architecture, MinMax, field_features
from efiln.training import model
from efiln.training.model import EFILN


def test_paper_architecture_shape_and_init():
    net = EFILN(Architecture("raw", 16, 8, "tanh"))
    linears = [m for m in net.layers if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(3, 16)] + [(16, 16)] * 8 + [(16, 3)]
    assert sum(isinstance(m, torch.nn.Tanh) for m in net.layers) == 9
    assert all(torch.all(m.bias == 0) for m in linears)
    bound = np.sqrt(6 / (16 + 16))  # Xavier-uniform bound for a 16 x 16 layer
    assert linears[1].weight.abs().max() <= bound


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
    predictor = model.predictor(net, arch, scale, positions)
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
