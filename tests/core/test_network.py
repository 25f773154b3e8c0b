import numpy as np
import pytest
import torch

from efiln import physics
from efiln.network import EFILN, Architecture, MinMax, field_features


def test_paper_architecture_shape_and_init():
    net = EFILN(Architecture("raw", 16, 8, "tanh"))
    linears = [m for m in net.layers if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(3, 16)] + [(16, 16)] * 8 + [(16, 3)]
    assert sum(isinstance(m, torch.nn.Tanh) for m in net.layers) == 9
    assert all(torch.all(m.bias == 0) for m in linears)
    bound = np.sqrt(6 / (16 + 16))  # Xavier-uniform bound for a 16 x 16 layer
    assert linears[1].weight.abs().max() <= bound


def test_minmax_round_trip():
    values = torch.from_numpy(np.random.default_rng(0).normal(5, 3, (1000, 4)))
    scale = MinMax.fit(values)
    scaled = scale.forward(values)
    assert torch.isclose(scaled.min(), torch.tensor(0.0, dtype=scaled.dtype))
    assert torch.isclose(scaled.max(), torch.tensor(1.0, dtype=scaled.dtype))
    torch.testing.assert_close(scale.inverse(scaled), values)
    assert MinMax.from_dict(scale.to_dict()) == scale


def test_logdir_features_are_scale_free_directions():
    fields = torch.from_numpy(physics.field(physics.paper_layout(), np.array([[30.0, 40.0, 70.0], [20, 20, 50.0]])))
    f = field_features(fields, "logdir")
    assert f.shape == (2, 8)
    torch.testing.assert_close(f[:, 0], fields.norm(dim=1).log10())
    torch.testing.assert_close(f[:, 1:4].norm(dim=1), torch.ones(2, dtype=f.dtype))
    assert torch.isfinite(f).all()  # the midplane point has no horizontal field
    with pytest.raises(ValueError, match="unknown input transform"):
        field_features(fields, "fourier")


def test_symmetric_minmax_maps_to_minus_one_one_and_back():
    values = torch.from_numpy(np.random.default_rng(1).uniform(-3, 7, (500, 3)))
    scale = MinMax.fit(values, symmetric=True)
    scaled = scale.forward(values)
    torch.testing.assert_close(scaled.amin(0), -torch.ones(3, dtype=scaled.dtype))
    torch.testing.assert_close(scaled.amax(0), torch.ones(3, dtype=scaled.dtype))
    torch.testing.assert_close(scale.inverse(scaled), values)
    assert MinMax.from_dict(scale.to_dict()) == scale
