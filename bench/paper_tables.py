"""The paper's Tables III and IV, rerun, beside the paper's own figures.

    python -m bench paper_tables --out runs/tables [--preset cpu] [--adam-steps N] [--lbfgs-iters N]

Table III: train at 0 / 5 / 10 % noise (the paper adds the noise to its
training set), then test the network on fresh points two ways: noise-free
readings ("trained noisy, tested clean") and readings at the training noise
("single noisy reading", the honest figure for a vehicle). Table IV: train
on grids of step 0.5 / 0.75 / 1.0 m, test noise-free. Every run trains a
bundle under --out (not models/) and writes tables.md there.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from efiln.bundle import load_bundle
from efiln.training.config import load_config
from efiln.training.metrics import accuracy
from efiln.training.train import train

PAPER_TABLE_III = {0.0: (0.814, 0.908, 0.863), 0.05: (1.013, 1.266, 0.730), 0.10: (1.274, 0.970, 0.803)}
PAPER_TABLE_IV = {0.5: (0.814, 0.908, 0.863), 0.75: (1.102, 1.345, 1.182), 1.0: (1.328, 1.651, 0.948)}


def fmt(mae) -> str:
    return " / ".join(f"{v:.3f}" for v in mae)


def run(cfg_overrides: dict, args) -> Path:
    overrides = {"out": args.out, "adam_steps": args.adam_steps, "lbfgs_iters": args.lbfgs_iters, **cfg_overrides}
    return train(load_config(args.preset, overrides), progress=False)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/tables")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--adam-steps", type=int)
    parser.add_argument("--lbfgs-iters", type=int)
    parser.add_argument("--points", type=int, default=20000, help="fresh test points per row")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(2024)
    lines = [
        f"# The paper's tables, rerun (preset `{args.preset}`, adam steps {args.adam_steps or 'preset'}, "
        f"L-BFGS iterations {args.lbfgs_iters or 'preset'})",
        "",
        "Per-axis MAE x / y / z in metres, network alone, on fresh random points.",
        "",
        "## Table III: training noise",
        "",
        "| noise | paper | ours, tested clean | ours, tested at the training noise |",
        "|---|---|---|---|",
    ]
    for noise, paper in PAPER_TABLE_III.items():
        bundle = load_bundle(run({"noise": noise, "name": f"noise-{noise:g}"}, args))
        predict, lay, dom = bundle.predictor.predict, bundle.layout, bundle.domain
        clean = accuracy(predict, lay, dom, args.points, 0.0, rng)["mae"]
        noisy = accuracy(predict, lay, dom, args.points, noise, rng)["mae"]
        lines.append(f"| {noise:.0%} | {fmt(paper)} | {fmt(clean)} | {fmt(noisy)} |")
        print(lines[-1], flush=True)
    lines += ["", "## Table IV: training grid step (noise-free)", "", "| step | paper | ours |", "|---|---|---|"]
    for step, paper in PAPER_TABLE_IV.items():
        bundle = load_bundle(run({"sampling": "grid", "step": step, "name": f"step-{step:g}"}, args))
        mae = accuracy(bundle.predictor.predict, bundle.layout, bundle.domain, args.points, 0.0, rng)["mae"]
        lines.append(f"| {step} m | {fmt(paper)} | {fmt(mae)} |")
        print(lines[-1], flush=True)
    out = Path(args.out) / "tables.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    print(f"written: {out}")
