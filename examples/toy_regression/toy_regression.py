"""A plugin defined outside the package: a toy regression model, dataset and metric.

This file shows how a user registers their own modules and uses them from a
config through ``custom_imports`` (see ``toy_regression_cfg.py`` beside it). It
is also what ``make demo`` trains until the synthetic driving dataset lands,
and what the runner's tests train (resume, DDP, checkpoints).

The task: regress ``y = sin(1.5 x . a) + 0.5 (x . b)^2 + noise`` from 8-D inputs
generated from a seed, so any run can be reproduced without downloads.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from nsmae.evaluation import BaseMetric
from nsmae.registry import DATASETS, METRICS, MODELS


@DATASETS.register_module()
class ToyRegressionDataset(torch.utils.data.Dataset):
    """``num_samples`` items ``{'x': (dim,), 'y': (1,), 'sample_idx': int}`` generated from ``seed``."""

    def __init__(self, num_samples: int = 256, dim: int = 8, noise: float = 0.05, seed: int = 0):
        rng = np.random.default_rng(seed)
        task = np.random.default_rng(1234)  # the function is the same for every split
        a, b = task.normal(size=dim) / np.sqrt(dim), task.normal(size=dim) / np.sqrt(dim)
        self.x = rng.normal(size=(num_samples, dim)).astype(np.float32)
        y = np.sin(1.5 * self.x @ a) + 0.5 * (self.x @ b) ** 2 + noise * rng.normal(size=num_samples)
        self.y = y.astype(np.float32)[:, None]

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict:
        return {"x": self.x[i], "y": self.y[i], "sample_idx": i}


@MODELS.register_module()
class ToyMLP(nn.Module):
    """A small MLP with dropout: ``loss`` is the mean squared error, ``predict`` returns ``y_hat`` per sample."""

    def __init__(self, in_dim: int = 8, hidden: int = 64, depth: int = 2, dropout: float = 0.1):
        super().__init__()
        layers, d = [], in_dim
        for _ in range(depth):
            layers += [nn.Linear(d, hidden), nn.GELU(), nn.Dropout(dropout)]
            d = hidden
        layers.append(nn.Linear(d, 1))
        self.net = nn.Sequential(*layers)

    def loss(self, batch: dict) -> dict[str, torch.Tensor]:
        pred = self.net(batch["x"])
        err = pred - batch["y"]
        return {"loss_mse": (err**2).mean(), "mae": err.abs().mean().detach()}

    def predict(self, batch: dict) -> list[dict]:
        y_hat = self.net(batch["x"])
        return [{"y_hat": float(v)} for v in y_hat[:, 0]]


@METRICS.register_module()
class RegressionMetric(BaseMetric):
    """Mean squared error and the coefficient of determination R^2 over the whole split."""

    def process(self, batch: dict, predictions: list) -> None:
        for y, p in zip(batch["y"][:, 0].tolist(), predictions):
            self.results.append((y, p["y_hat"]))

    def compute_metrics(self, results: list) -> dict[str, float]:
        y, p = np.array(results, dtype=np.float64).T
        mse = float(np.mean((p - y) ** 2))
        return {"r2": 1.0 - mse / float(np.var(y)), "mse": mse}
