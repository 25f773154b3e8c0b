"""The amortized posterior head: noisy readings at network speed.

    python -m efiln.training.amortized --base models/efiln/2 --out models
    python -m efiln.training.amortized --base models/efiln/2 --head-from /tmp/run/efiln/1 --out models
    (the second trains nothing: it writes that bundle's head onto the base's network)

With noise stated, the answer worth giving is the per-axis posterior median
under a uniform prior on the domain (the estimator with the least per-axis
MAE, the Bayes bound's). The solver samples it, 192 importance samples a
reading; this trains a network to give it directly:

- a fresh noise draw of a random batch of fixed random points at every Adam
  step, each row at its own relative level drawn log-uniformly from
  `noise_levels`: the network sees each point under ever new noise, so what
  it learns is a function of the reading, not of the point;
- inputs: the base bundle's features (its input transform and scaling) and
  one more column, log10 of the level, min-max scaled to [-1, 1]
  (efiln.network.noise_input);
- L1 loss per axis on the scaled positions: the function minimizing the
  expected absolute error given the reading is, axis by axis, the
  conditional (posterior) median; under MSE it would be the mean. The
  points are uniform on the domain, so the prior is the bound's;
- warm-started from the base bundle's network (the noise column's weights
  start at zero): at low noise the posterior median is near the noise-free
  inverse the base network already is.

The new bundle is the base's network, layout, domain and training record
unchanged, plus the head (manifest section `amortized`, tensors prefixed
`amortized.`), as the next version of the base's name.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load as load_safetensors
from torch import nn
from tqdm import tqdm

from efiln import physics
from efiln.bundle import (
    AMORTIZED_PREFIX,
    WEIGHTS,
    AmortizedModel,
    AmortizedNormalizationModel,
    ArchitectureModel,
    Bundle,
    ScaleModel,
    load_bundle,
    save_bundle,
)
from efiln.network import AmortizedPredictor, Architecture, MinMax, field_features, noise_input
from efiln.training.model import EFILN

log = logging.getLogger("efiln.train.amortized")


@dataclass
class AmortizedConfig:
    base: str = "models/efiln/2"
    out: str = "models"
    name: str = ""  # default: the base's name
    seed: int = 0
    noise_levels: tuple[float, float] = (0.04, 0.11)  # relative; 5 % and 10 % well inside
    points: int = 2_000_000  # fixed random points of the domain, each read afresh at every draw
    batch_size: int = 8192
    steps: int = 14_000  # the recipe of models/efiln/3
    lr: float = 1e-3
    lr_min: float = 1e-5  # the cosine schedule's floor
    eval_points: int = 20_000
    history_every: int = 50
    threads: int = 0  # torch threads; 0: torch's default

    def __post_init__(self) -> None:
        lo, hi = self.noise_levels
        if not 0 < lo <= hi:
            raise ValueError(f"noise_levels must be 0 < lo <= hi, got {self.noise_levels}")
        if self.points <= 0 or self.batch_size <= 0 or self.steps <= 0:
            raise ValueError("points, batch_size and steps must be > 0")


def noise_scale(levels: tuple[float, float]) -> MinMax:
    """The noise column's scaling: log10 of the level to [-1, 1] over the trained range."""
    lo, hi = np.log10(levels[0]), np.log10(levels[1])
    return MinMax((float(lo),), (float(hi if hi > lo else lo + 1.0),), symmetric=True)


def network_tensors(path: str | Path) -> dict[str, np.ndarray]:
    """A loaded (verified) bundle's first-guess network tensors, as stored: without any head."""
    stored = load_safetensors((Path(path) / WEIGHTS).read_bytes())
    return {k: v for k, v in stored.items() if not k.startswith(AMORTIZED_PREFIX)}


def head_module(base: Bundle, base_tensors: dict[str, np.ndarray]) -> EFILN:
    """The base's network with one more input column (weights zero): the head's starting point."""
    arch = base.predictor.arch
    net = EFILN(arch)
    first = net.layers[0]
    wider = nn.Linear(first.in_features + 1, first.out_features)
    net.layers[0] = wider
    state = {k: torch.from_numpy(np.array(v, dtype=np.float32)) for k, v in base_tensors.items()}
    state["layers.0.weight"] = torch.cat([state["layers.0.weight"], torch.zeros(first.out_features, 1)], dim=1)
    net.load_state_dict(state)
    return net


class NoisyBatches:
    """Batches of (scaled inputs, scaled positions): random rows of fixed points, read under fresh noise."""

    def __init__(self, base: Bundle, cfg: AmortizedConfig, rng: np.random.Generator):
        self.rng, self.cfg = rng, cfg
        self.positions = base.domain.sample(cfg.points, rng)
        self.fields = physics.field(base.layout, self.positions)
        self.targets = base.predictor.position_scale.forward(self.positions)
        self.feature_scale = base.predictor.feature_scale
        self.transform = base.predictor.arch.input_transform
        self.noise_scale = noise_scale(cfg.noise_levels)
        self.log_levels = np.log(cfg.noise_levels)

    def levels(self, count: int) -> np.ndarray:
        return np.exp(self.rng.uniform(self.log_levels[0], self.log_levels[1], count))

    def draw(self) -> tuple[torch.Tensor, torch.Tensor]:
        idx = self.rng.integers(0, len(self.fields), self.cfg.batch_size)
        level = self.levels(len(idx))
        clean = self.fields[idx]
        noisy = clean + level[:, None] * np.abs(clean) * self.rng.standard_normal(clean.shape)  # physics.add_noise
        x = np.concatenate(
            [
                self.feature_scale.forward(field_features(noisy, self.transform)),
                noise_input(level, len(idx), self.noise_scale),
            ],
            axis=1,
        )
        return torch.from_numpy(x.astype(np.float32)), torch.from_numpy(self.targets[idx].astype(np.float32))


def l1_per_axis(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(3,) mean absolute error per axis on scaled positions: minimized by the per-axis posterior median."""
    return (pred - target).abs().mean(dim=0)


def train_head(cfg: AmortizedConfig, progress: bool = True) -> tuple[Bundle, dict, dict, dict]:
    """Train the head on cfg.base; returns the base bundle, the head's tensors, its training record and history."""
    started = time.perf_counter()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    base = load_bundle(cfg.base)
    if base.amortized is not None:
        log.warning("%s already has an amortized head; training a new one from its network", cfg.base)
    net = head_module(base, network_tensors(cfg.base))
    batches = NoisyBatches(base, cfg, rng)
    adam = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    history: dict[str, list] = {"step": [], "x": [], "y": [], "z": []}
    bar = tqdm(range(cfg.steps), desc="amortized", disable=not progress, mininterval=2.0)
    for step in bar:
        cosine = 0.5 * (1 + math.cos(math.pi * step / cfg.steps))
        for group in adam.param_groups:
            group["lr"] = cfg.lr_min + (cfg.lr - cfg.lr_min) * cosine
        x, y = batches.draw()
        axis_loss = l1_per_axis(net(x), y)
        loss = axis_loss.sum()
        adam.zero_grad(set_to_none=True)
        loss.backward()
        adam.step()
        if step % cfg.history_every == 0 or step == cfg.steps - 1:
            history["step"].append(step)
            for axis, value in zip("xyz", axis_loss.tolist(), strict=True):
                history[axis].append(value)
            bar.set_postfix(loss=f"{loss.item():.4e}", refresh=False)
    seconds = time.perf_counter() - started
    tensors = net.tensors()
    training = {
        **asdict(cfg),
        "steps_run": cfg.steps,
        "train_seconds": round(seconds, 1),
        "final_loss": {a: history[a][-1] for a in "xyz"},
        "warm_start": f"{base.name}/{base.version}",
        "torch": torch.__version__,
    }
    return base, tensors, training, history


def head_section(base: Bundle, cfg: AmortizedConfig, training: dict) -> AmortizedModel:
    arch = base.predictor.arch
    scale = noise_scale(cfg.noise_levels)
    return AmortizedModel(
        noise_levels=cfg.noise_levels,
        architecture=ArchitectureModel(**arch.__dict__),
        normalization=AmortizedNormalizationModel(
            features=ScaleModel(**base.predictor.feature_scale.to_dict()),
            noise=ScaleModel(**scale.to_dict()),
            positions=ScaleModel(**base.predictor.position_scale.to_dict()),
        ),
        training=training,
    )


def quick_check(base: Bundle, head: AmortizedPredictor, count: int, seed: int) -> dict:
    """Per-axis MAE (m) of the network and of the head on fresh readings at the ends and middle of the range."""
    rng = np.random.default_rng(seed + 1_000_003)
    lo, hi = head.noise_levels
    result = {}
    for level in sorted({lo, float(np.sqrt(lo * hi)), hi, 0.05, 0.10}):
        if not head.covers(level):
            continue
        truth = base.domain.sample(count, rng)
        readings = physics.add_noise(physics.field(base.layout, truth), level, rng)
        result[f"{level:g}"] = {
            "points": count,
            "network_mae": np.abs(base.predictor.predict(readings) - truth).mean(0).tolist(),
            "amortized_mae": np.abs(head.predict(readings, level) - truth).mean(0).tolist(),
        }
    return result


def build(cfg: AmortizedConfig, progress: bool = True) -> Path:
    """Train the head and write the base's network plus the head as a new bundle; returns its folder."""
    base, tensors, training, history = train_head(cfg, progress)
    section = head_section(base, cfg, training)
    head = AmortizedPredictor(
        tensors,
        Architecture(**section.architecture.model_dump()),
        base.predictor.feature_scale,
        noise_scale(cfg.noise_levels),
        base.predictor.position_scale,
        cfg.noise_levels,
    )
    section.training["fresh_points"] = quick_check(base, head, cfg.eval_points, cfg.seed)
    return publish(cfg, base, section, tensors, {"amortized_loss_history.json": json.dumps(history).encode()})


def publish_from(cfg: AmortizedConfig, head_from: str | Path) -> Path:
    """Write the head of the bundle `head_from` onto cfg.base's network as a new bundle (no training).

    The head must have been trained on that very network's features and positions.
    """
    base, donor = load_bundle(cfg.base), load_bundle(head_from)
    section = donor.manifest.amortized
    if section is None:
        raise ValueError(f"{head_from} has no amortized head")
    if section.normalization.features.model_dump() != base.manifest.normalization.features.model_dump():
        raise ValueError(f"{head_from}'s head was trained on other features than {cfg.base}'s network")
    stored = load_safetensors((Path(head_from) / WEIGHTS).read_bytes())
    tensors = {k[len(AMORTIZED_PREFIX) :]: v for k, v in stored.items() if k.startswith(AMORTIZED_PREFIX)}
    history = Path(head_from) / "amortized_loss_history.json"
    extra = {history.name: history.read_bytes()} if history.is_file() else {}
    return publish(cfg, base, section, tensors, extra)


def publish(
    cfg: AmortizedConfig, base: Bundle, section: AmortizedModel, tensors: dict, extra: dict[str, bytes]
) -> Path:
    """The base's network, layout, domain and training record (its loss curve too), plus the head,
    as the next version."""
    for carried in ("loss_history.json", "loss.png"):
        if (base.path / carried).is_file():
            extra = {carried: (base.path / carried).read_bytes(), **extra}
    return save_bundle(
        Path(cfg.out),
        cfg.name or base.name,
        network_tensors(cfg.base),
        base.predictor.arch,
        base.predictor.feature_scale,
        base.predictor.position_scale,
        base.layout,
        base.domain,
        training={**base.manifest.training, "first_guess_from": f"{base.name}/{base.version}"},
        extra_files=extra,
        amortized=section,
        amortized_tensors=tensors,
    )


def main(argv: list[str] | None = None) -> None:
    defaults = AmortizedConfig()
    parser = argparse.ArgumentParser(description="Train an amortized posterior head onto a bundle's network.")
    parser.add_argument("--base", default=defaults.base, help="the bundle whose network, layout and domain to use")
    parser.add_argument("--out", default=defaults.out, help="models folder the new version lands in")
    parser.add_argument("--name", default=defaults.name, help="bundle name (default: the base's)")
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--noise-levels", type=float, nargs=2, default=defaults.noise_levels, metavar=("LO", "HI"))
    parser.add_argument("--points", type=int, default=defaults.points)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument("--lr", type=float, default=defaults.lr)
    parser.add_argument("--lr-min", type=float, default=defaults.lr_min)
    parser.add_argument("--eval-points", type=int, default=defaults.eval_points)
    parser.add_argument("--threads", type=int, default=defaults.threads)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--head-from", help="train nothing: write this bundle's head onto the base's network")
    args = parser.parse_args(argv)
    values = {k: v for k, v in vars(args).items() if k not in ("quiet", "head_from")}
    values["noise_levels"] = tuple(values["noise_levels"])
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = AmortizedConfig(**values)
    path = publish_from(cfg, args.head_from) if args.head_from else build(cfg, progress=not args.quiet)
    log.info("wrote %s", path)
    print(path)


if __name__ == "__main__":
    main()
