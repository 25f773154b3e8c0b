"""Algorithm 1 of the paper: generate a Coulomb dataset, train with Adam, then
L-BFGS, and write a versioned bundle.

    efiln train --preset cpu            # the default bundle, CPU-sized
    efiln train --preset paper          # Table II exactly (GPU-scale)
"""

from __future__ import annotations

import io
import json
import logging
import math
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from efiln import layouts, physics
from efiln.bundle import save_bundle
from efiln.network import Architecture, MinMax, field_features
from efiln.training.config import TrainConfig
from efiln.training.metrics import accuracy
from efiln.training.model import EFILN
from efiln.training.model import predictor as make_predictor

log = logging.getLogger("efiln.train")

AXES = ("x", "y", "z")


def pick_device(requested: str) -> torch.device:
    if requested == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(requested)


def make_dataset(cfg: TrainConfig, layout: physics.Layout, domain: physics.Domain, rng: np.random.Generator):
    """Positions and (noisy) fields, float64 numpy."""
    if cfg.sampling == "grid":
        positions = domain.grid(cfg.step)
    else:
        positions = domain.sample(cfg.points, rng)
    fields = physics.add_noise(physics.field(layout, positions), cfg.noise, rng)
    return positions, fields


def per_axis_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(3,) mean squared error per axis, on normalized coordinates (eq. 14-16)."""
    return ((pred - target) ** 2).mean(dim=0)


def train(cfg: TrainConfig, progress: bool = True) -> Path:
    """Run the whole recipe and return the new bundle's folder."""
    started = time.perf_counter()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    device = pick_device(cfg.device)
    dtype = getattr(torch, cfg.dtype)
    layout, domain, warnings = layouts.load(cfg.layout)
    for warning in warnings:
        log.warning("layout %s: %s", cfg.layout, warning)

    positions, fields = make_dataset(cfg, layout, domain, rng)
    features = field_features(fields, cfg.input_transform)
    feature_scale = MinMax.fit(features, cfg.symmetric_scaling)
    position_scale = MinMax.fit(positions, cfg.symmetric_scaling)
    x_all = torch.from_numpy(feature_scale.forward(features)).to(device, dtype)
    y_all = torch.from_numpy(position_scale.forward(positions)).to(device, dtype)
    weights = torch.tensor(cfg.loss_weights, device=device, dtype=dtype)

    arch = Architecture(cfg.input_transform, cfg.width, cfg.hidden_layers, cfg.activation)
    net = EFILN(arch).to(device, dtype)
    history: dict[str, list] = {"phase": [], "step": [], **{a: [] for a in AXES}}

    def record(phase: str, step: int, axis_loss: torch.Tensor) -> None:
        history["phase"].append(phase)
        history["step"].append(step)
        for axis, value in zip(AXES, axis_loss.tolist(), strict=False):
            history[axis].append(value)

    n = x_all.shape[0]
    run_adam(cfg, net, x_all, y_all, weights, record, progress)
    adam_seconds = time.perf_counter() - started

    # Phase 2: L-BFGS on the whole set (or a fixed random subset of it).
    if cfg.lbfgs_points and cfg.lbfgs_points < n:
        keep = torch.from_numpy(rng.choice(n, cfg.lbfgs_points, replace=False)).to(device)
        x_fine, y_fine = x_all[keep], y_all[keep]
    else:
        x_fine, y_fine = x_all, y_all
    # float32 cannot resolve the loss changes L-BFGS works with near the end.
    net.double()
    lbfgs_steps = run_lbfgs(cfg, net, x_fine.double(), y_fine.double(), weights.double(), record, progress)
    net.to(dtype)
    train_seconds = time.perf_counter() - started

    net.cpu()
    predictor = make_predictor(net, arch, feature_scale, position_scale)
    eval_rng = np.random.default_rng(cfg.seed + 1_000_003)
    metrics = {"noise_free": accuracy(predictor.predict, layout, domain, cfg.eval_points, 0.0, eval_rng)}
    training = {
        **asdict(cfg),
        "device": str(device),
        "train_points": n,
        "adam_steps_run": cfg.adam_steps,
        "lbfgs_iters_run": lbfgs_steps,
        "adam_seconds": round(adam_seconds, 1),
        "train_seconds": round(train_seconds, 1),
        "final_loss": {a: history[a][-1] for a in AXES} if history["step"] else {},
        "torch": torch.__version__,
    }
    extra = {"loss_history.json": json.dumps(history).encode(), "loss.png": plot_history(history)}
    return save_bundle(
        Path(cfg.out),
        cfg.name,
        net.tensors(),
        arch,
        feature_scale,
        position_scale,
        layout,
        domain,
        training=training,
        metrics=metrics,
        extra_files=extra,
    )


def run_adam(cfg: TrainConfig, net: EFILN, x: torch.Tensor, y: torch.Tensor, weights, record, progress) -> None:
    """Phase 1: Adam, full batch (the paper) or minibatches drawn at random, on the cosine schedule if asked."""
    adam = torch.optim.Adam(net.parameters(), lr=cfg.adam_lr)
    n = x.shape[0]
    bar = tqdm(range(cfg.adam_steps), desc="adam", disable=not progress, mininterval=1.0)
    for step in bar:
        if cfg.lr_schedule == "cosine":
            cosine = 0.5 * (1 + math.cos(math.pi * step / max(cfg.adam_steps, 1)))
            for group in adam.param_groups:
                group["lr"] = cfg.adam_lr_min + (cfg.adam_lr - cfg.adam_lr_min) * cosine
        if cfg.batch_size and cfg.batch_size < n:
            idx = torch.randint(0, n, (cfg.batch_size,), device=x.device)
            xb, yb = x[idx], y[idx]
        else:
            xb, yb = x, y
        axis_loss = per_axis_loss(net(xb), yb)
        loss = (weights * axis_loss).sum()
        adam.zero_grad(set_to_none=True)
        loss.backward()
        adam.step()
        if step % cfg.history_every == 0:
            record("adam", step, axis_loss.detach())
            bar.set_postfix(loss=f"{loss.item():.3e}", refresh=False)


def run_lbfgs(cfg, net, x, y, weights, record, progress) -> int:
    """L-BFGS with strong-Wolfe line search, in chunks so the bar can move.

    Each chunk is one `optimizer.step` with `chunk` iterations; the optimizer
    keeps its curvature history between calls, so this is the same as one long
    call. A chunk that ends early means a tolerance was met.
    """
    if cfg.lbfgs_iters <= 0:
        return 0
    chunk = min(10, cfg.lbfgs_iters)
    lbfgs = torch.optim.LBFGS(
        net.parameters(),
        lr=cfg.lbfgs_lr,
        max_iter=chunk,
        max_eval=chunk * 5 // 4 + 1,
        history_size=cfg.lbfgs_history,
        tolerance_grad=cfg.lbfgs_tolerance_grad,
        tolerance_change=cfg.lbfgs_tolerance_change,
        line_search_fn="strong_wolfe",
    )
    last_axis_loss = torch.zeros(3)

    def closure():
        nonlocal last_axis_loss
        lbfgs.zero_grad(set_to_none=True)
        axis_loss = per_axis_loss(net(x), y)
        loss = (weights * axis_loss).sum()
        loss.backward()
        last_axis_loss = axis_loss.detach()
        return loss

    first_param = next(net.parameters())
    done = 0
    bar = tqdm(total=cfg.lbfgs_iters, desc="lbfgs", disable=not progress, mininterval=1.0)
    while done < cfg.lbfgs_iters:
        loss = float(lbfgs.step(closure).detach())
        ran = lbfgs.state[first_param].get("n_iter", 0) - done
        done += ran
        bar.update(ran)
        bar.set_postfix(loss=f"{loss:.3e}", refresh=False)
        record("lbfgs", cfg.adam_steps + done, last_axis_loss)
        if ran < chunk or not math.isfinite(loss):
            break  # converged (a tolerance was met) or diverged
    bar.close()
    return done


def plot_history(history: dict) -> bytes:
    """Per-axis training loss against step, log scale (the paper's Fig. 3)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), sharey=True)
    steps = np.array(history["step"])
    adam_end = max((s for s, p in zip(history["step"], history["phase"], strict=False) if p == "adam"), default=None)
    for ax, axis in zip(axes, AXES, strict=False):
        ax.semilogy(steps, np.maximum(history[axis], 1e-16), lw=1)
        if adam_end is not None:
            ax.axvline(adam_end, color="grey", ls=":", lw=1, label="Adam -> L-BFGS")
        ax.set_title(f"{axis}-direction training loss")
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("MSE (normalized)")
    axes[0].legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()
