import json

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from efiln import physics
from efiln.bundle import MANIFEST, WEIGHTS, load_bundle
from efiln.network import AMORTIZED_PREFIX
from efiln.training.amortized import (
    AmortizedConfig,
    build,
    head_module,
    l1_per_axis,
    network_tensors,
    publish_from,
)

# The module's fixture is started once: under pytest-xdist (--dist loadgroup) one worker runs the whole module.
pytestmark = pytest.mark.xdist_group("amortized")


def tiny(base, out, **overrides):
    values = dict(base=str(base), out=str(out), points=5000, batch_size=512, steps=250, lr=3e-3, eval_points=300)
    values.update(overrides)
    return AmortizedConfig(**values)


@pytest.fixture(scope="module")
def head_bundle(tiny_bundle, tmp_path_factory):
    return build(tiny(tiny_bundle, tmp_path_factory.mktemp("amortized")), progress=False)


def test_the_l1_loss_is_minimized_by_the_median_not_the_mean():
    """What the head learns under L1: per axis, the value that minimizes the mean absolute error is the median."""
    samples = torch.from_numpy(np.random.default_rng(0).exponential(1.0, (20000, 3)))  # median ln 2, mean 1
    estimate = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    adam = torch.optim.Adam([estimate], lr=0.02)
    for _ in range(600):
        adam.zero_grad()
        l1_per_axis(estimate.expand_as(samples), samples).sum().backward()
        adam.step()
    np.testing.assert_allclose(estimate.detach().numpy()[0], np.log(2), atol=0.03)


def test_the_warm_start_is_the_base_network_at_every_level(tiny_bundle):
    base = load_bundle(tiny_bundle)
    net = head_module(base, network_tensors(tiny_bundle))
    fields = physics.field(base.layout, base.domain.sample(300, np.random.default_rng(1)))
    features = base.predictor.normalized_features(fields)
    with torch.no_grad():
        for column in (-1.0, 0.3, 1.0):  # the noise column's weights start at zero
            x = np.concatenate([features, np.full((len(fields), 1), column)], axis=1)
            out = base.predictor.position_scale.inverse(net(torch.from_numpy(x).float()).double().numpy())
            np.testing.assert_allclose(out, base.predictor.predict(fields), atol=1e-4)


def test_a_trained_head_lands_beside_the_same_network(tiny_bundle, head_bundle):
    assert head_bundle.name == "1" and head_bundle.parent.name == "efiln"
    base, bundle = load_bundle(tiny_bundle), load_bundle(head_bundle)
    fields = physics.field(base.layout, base.domain.sample(500, np.random.default_rng(2)))
    np.testing.assert_array_equal(bundle.predictor.predict(fields), base.predictor.predict(fields))
    stored, base_stored = load_file(head_bundle / WEIGHTS), load_file(tiny_bundle / WEIGHTS)
    assert all(np.array_equal(stored[k], v) for k, v in base_stored.items())
    manifest = json.loads((head_bundle / MANIFEST).read_text())
    section = manifest["amortized"]
    assert section["noise_levels"] == [0.04, 0.11] and section["loss"] == "l1"
    assert section["training"]["warm_start"] == "efiln/1" and section["training"]["steps_run"] == 250
    assert manifest["training"]["first_guess_from"] == "efiln/1"
    assert (head_bundle / "loss.png").read_bytes() == (tiny_bundle / "loss.png").read_bytes()  # the network's
    history = json.loads((head_bundle / "amortized_loss_history.json").read_text())
    assert sum(history[a][-1] for a in "xyz") < sum(history[a][0] for a in "xyz")


def test_the_numpy_head_serves_what_torch_trained(tiny_bundle, head_bundle):
    base, bundle = load_bundle(tiny_bundle), load_bundle(head_bundle)
    stored = load_file(head_bundle / WEIGHTS)
    net = head_module(base, network_tensors(tiny_bundle))
    net.load_state_dict(
        {k[len(AMORTIZED_PREFIX) :]: torch.from_numpy(v) for k, v in stored.items() if k.startswith(AMORTIZED_PREFIX)}
    )
    fields = physics.field(base.layout, base.domain.sample(300, np.random.default_rng(3)))
    x = bundle.amortized.inputs(fields, 0.07)
    with torch.no_grad():
        expected = bundle.amortized.position_scale.inverse(net(torch.from_numpy(x).float()).double().numpy())
    np.testing.assert_allclose(bundle.amortized.predict(fields, 0.07), expected, atol=1e-4)


def test_the_head_beats_the_network_it_started_from_on_noisy_readings(head_bundle):
    """The quick check the training writes: on fresh readings at 5 % and 10 %, the head's
    per-axis MAE below the (noise-free trained) network's."""
    checks = json.loads((head_bundle / MANIFEST).read_text())["amortized"]["training"]["fresh_points"]
    for level in ("0.05", "0.1"):
        assert np.all(np.array(checks[level]["amortized_mae"]) < np.array(checks[level]["network_mae"]))


def test_same_seed_same_head_and_a_head_published_onto_its_base(tiny_bundle, head_bundle, tmp_path):
    again = build(tiny(tiny_bundle, tmp_path / "again"), progress=False)
    a, b = load_file(head_bundle / WEIGHTS), load_file(again / WEIGHTS)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    published = publish_from(tiny(tiny_bundle, tmp_path / "again"), head_bundle)
    assert published.name == "2"
    c = load_file(published / WEIGHTS)
    assert c.keys() == a.keys() and all(np.array_equal(a[k], c[k]) for k in a)
    with pytest.raises(ValueError, match="has no amortized head"):
        publish_from(tiny(tiny_bundle, tmp_path), tiny_bundle)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="noise_levels"):
        AmortizedConfig(noise_levels=(0.0, 0.1))
    with pytest.raises(ValueError, match="noise_levels"):
        AmortizedConfig(noise_levels=(0.1, 0.05))


def test_evaluate_reports_both_posterior_paths_side_by_side(head_bundle, tmp_path):
    import shutil

    from efiln.training.evaluate import evaluate

    path = tmp_path / "efiln" / "1"
    shutil.copytree(head_bundle, path)
    evaluate(path, points=300, tail_points=500, bayes_points=20)
    paths = json.loads((path / MANIFEST).read_text())["metrics"]["evaluation"]["posterior_paths"]
    assert set(paths) == {"0.05", "0.1"}
    for level in paths.values():
        assert level["sampled"]["paths"].keys() <= {"sampled", "root"}
        assert level["amortized"]["paths"].get("amortized", 0) > 0.5
        for row in ("amortized", "sampled"):
            assert len(level[row]["vs_bound"]) == 3 and level[row]["readings_per_s"] > 0
            assert len(level[row]["calibration"]["within_1sigma_per_axis"]) == 3
    report = (path / "report.md").read_text()
    assert "Posterior paths" in report and "| 5% | amortized |" in report and "| 10% | sampled |" in report


def test_the_cli_passes_its_options_to_the_trainer(capsys):
    from efiln import cli

    with pytest.raises(SystemExit) as done:
        cli.main(["train-amortized", "--", "--help"])
    assert done.value.code == 0 and "--head-from" in capsys.readouterr().out
