"""`semmap bench ablation`: the multiple-loss regulariser against lambda = 0, same data and budget.

For each seed, both settings train on the same synthetic patches with the same step budget and are
evaluated on held-out patches of new seeds (accuracy and ROC AUC at threshold 0.5).
"""

from __future__ import annotations

import os
import platform
from typing import Any

import numpy as np
import torch

from common.model.dronenet import CONV_LAYERS
from common.model.metrics import classification_metrics
from common.model.train import TrainConfig, bf16_supported, predict_patches, synthetic_training_set, train


def run(
    n_train: int = 2400,
    n_eval: int = 1000,
    epochs: int = 3,
    seeds: tuple[int, ...] = (0, 1, 2),
    lambdas: tuple[float, ...] = (0.0, 0.01),
    layers: tuple[str, ...] = CONV_LAYERS,
    centers: str = "batch",
) -> list[dict[str, Any]]:
    x_eval, y_eval = synthetic_training_set(n_eval, 10_001)
    machine = f"{platform.machine()} {os.cpu_count()} cpus, torch {torch.__version__}"
    results: list[dict[str, Any]] = []
    for seed in seeds:
        x, y = synthetic_training_set(n_train, 100 + seed)
        for lam_value in lambdas:
            cfg = TrainConfig(epochs=epochs, seed=seed, lam=lam_value, patience=epochs, layers=layers, centers=centers)
            net, res = train(x, y, cfg, None, progress=False)
            m = classification_metrics(y_eval, predict_patches(net, x_eval, 256, cfg.bf16 and bf16_supported()))
            results.append(
                {
                    "name": f"ablation_seed{seed}_lambda{lam_value:g}",
                    "seed": seed,
                    "lambda": lam_value,
                    "layers": ",".join(layers),
                    "centers": centers,
                    "train_patches": n_train,
                    "eval_patches": n_eval,
                    "epochs": epochs,
                    "steps": res.steps,
                    "seconds": res.seconds,
                    "accuracy": m["accuracy"],
                    "roc_auc": m["roc_auc"],
                    "machine": machine,
                }
            )
    for lam_value in lambdas:
        rows = [r for r in results if r["lambda"] == lam_value]
        acc = [float(r["accuracy"]) for r in rows]
        auc = [float(r["roc_auc"]) for r in rows]
        results.append(
            {
                "name": f"ablation_mean_lambda{lam_value:g}",
                "lambda": lam_value,
                "accuracy": float(np.mean(acc)),
                "accuracy_std": float(np.std(acc)),
                "roc_auc": float(np.mean(auc)),
                "roc_auc_std": float(np.std(auc)),
                "seeds": len(rows),
                "machine": machine,
            }
        )
    return results
