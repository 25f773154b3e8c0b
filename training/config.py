"""Training settings: one dataclass, presets as small TOML override files.

The dataclass defaults are the paper's values; a preset file in presets/
overrides some of them, and the command line overrides anything after that.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, fields
from pathlib import Path

from efiln.activations import ACTIVATIONS
from efiln.physics import vector3

PRESETS_DIR = Path(__file__).parent / "presets"


@dataclass
class TrainConfig:
    preset: str = "paper"
    name: str = "efiln"
    out: str = "models"
    layout: str = "paper"
    seed: int = 0
    device: str = "auto"  # "auto": CUDA when present, else CPU
    dtype: str = "float32"
    # data
    sampling: str = "grid"  # "grid" at `step`, or `points` uniform random points
    step: float = 0.5
    points: int = 0
    noise: float = 0.0  # relative: each component gets sigma = noise * |E_i|
    # network
    input_transform: str = "raw"
    symmetric_scaling: bool = False  # min-max to [-1, 1] instead of the paper's [0, 1]
    width: int = 16
    hidden_layers: int = 8
    activation: str = "tanh"
    # Adam phase
    adam_steps: int = 50000
    adam_lr: float = 1e-4
    adam_lr_min: float = 0.0  # floor of the cosine schedule
    lr_schedule: str = "constant"  # or "cosine"
    batch_size: int = 0  # 0: full batch
    # L-BFGS phase
    lbfgs_iters: int = 50000
    lbfgs_lr: float = 10.0
    lbfgs_history: int = 50
    lbfgs_tolerance_grad: float = 1e-12
    lbfgs_tolerance_change: float = 1e-12
    lbfgs_points: int = 0  # 0: the whole training set, else a random subset
    # loss = alpha * Lx + beta * Ly + gamma * Lz
    loss_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)
    # evaluation recorded in the manifest
    eval_points: int = 20000
    history_every: int = 10  # record the per-axis loss every this many steps

    def __post_init__(self) -> None:
        if self.sampling not in ("grid", "random"):
            raise ValueError(f"sampling must be 'grid' or 'random', not {self.sampling!r}")
        if self.sampling != "grid" and self.points <= 0:
            raise ValueError(f"{self.sampling} sampling needs points > 0")
        if self.sampling == "grid" and self.step <= 0:
            raise ValueError("grid sampling needs step > 0")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"lr_schedule must be 'constant' or 'cosine', not {self.lr_schedule!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', not {self.dtype!r}")
        if self.noise < 0:
            raise ValueError("noise must be >= 0")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, not {self.activation!r}")
        if len(self.loss_weights) != 3:
            raise ValueError("loss_weights needs three numbers (alpha, beta, gamma)")
        self.loss_weights = vector3(self.loss_weights)


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESETS_DIR.glob("*.toml"))


def load_config(preset: str, overrides: dict | None = None) -> TrainConfig:
    """The preset's values on top of the defaults, then `overrides` on top."""
    path = PRESETS_DIR / f"{preset}.toml"
    if not path.is_file():
        raise ValueError(f"unknown preset {preset!r}; expected one of {preset_names()}")
    values = tomllib.loads(path.read_text())
    known = {f.name for f in fields(TrainConfig)}
    unknown = set(values) - known
    if unknown:
        raise ValueError(f"{path}: unknown settings {sorted(unknown)}")
    values.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return TrainConfig(preset=preset, **values)
