import json

import pytest
import torch
from safetensors.torch import load_file

from efiln.training.config import load_config
from efiln.training.train import train


def test_loss_falls_and_bundle_lands_in_next_version(tiny_config, tmp_path):
    cfg = tiny_config(tmp_path)
    first = train(cfg, progress=False)
    second = train(cfg, progress=False)
    assert first == tmp_path / "efiln" / "1" and second == tmp_path / "efiln" / "2"
    history = json.loads((first / "loss_history.json").read_text())
    start = sum(history[a][0] for a in "xyz")
    end = sum(history[a][-1] for a in "xyz")
    assert end < start / 10
    assert "lbfgs" in history["phase"]
    assert (first / "loss.png").read_bytes()[:4] == b"\x89PNG"
    # Same seed, same weights.
    a, b = load_file(first / "weights.safetensors"), load_file(second / "weights.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_different_seed_gives_different_weights(tiny_config, tmp_path):
    a = load_file(train(tiny_config(tmp_path / "a", seed=1), progress=False) / "weights.safetensors")
    b = load_file(train(tiny_config(tmp_path / "b", seed=2), progress=False) / "weights.safetensors")
    assert not all(torch.equal(a[k], b[k]) for k in a)


def test_presets_hold_the_paper_values():
    cfg = load_config("paper")
    assert (cfg.step, cfg.width, cfg.hidden_layers, cfg.activation) == (0.5, 16, 8, "tanh")
    assert (cfg.adam_lr, cfg.lbfgs_lr, cfg.lbfgs_history, cfg.lbfgs_tolerance_grad) == (1e-4, 10.0, 50, 1e-12)
    assert cfg.adam_steps == 50000 and cfg.batch_size == 0 and cfg.input_transform == "raw"
    assert cfg.symmetric_scaling is False  # the paper's [0, 1] (eq. 18-19)
    assert load_config("cpu", {"seed": 3, "noise": None}).seed == 3


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="unknown preset"):
        load_config("gpu-cluster")
    with pytest.raises(ValueError, match="sampling"):
        load_config("paper", {"sampling": "sobol"})
    with pytest.raises(ValueError, match="activation must be one of"):
        load_config("paper", {"activation": "gelu"})  # before a dataset is built, not inside the network
