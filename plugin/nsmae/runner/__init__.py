"""The training runner and the contract every model, dataset and metric codes against.

The contract
------------
- **Dataset** (``DATASETS``): a ``torch.utils.data.Dataset`` whose items are
  ``dict``s. Give each item a ``sample_idx`` (or ``sample_token``) so that
  errors can name the sample.
- **Collate** (``FUNCTIONS``, config ``<split>_dataloader.collate_fn``): turns a
  list of items into one batch ``dict``; :func:`~nsmae.datasets.collate.default_collate`
  stacks equal-shaped tensors / arrays and keeps lists otherwise. The runner
  moves every tensor of the batch (nested in dicts, lists and tuples) to the
  device.
- **Model** (``MODELS``): an ``nn.Module`` with
  ``loss(batch) -> dict[str, Tensor]`` (the runner optimises the sum of the
  entries whose key starts with ``loss`` and logs every entry; a list of
  tensors under one key is summed) and ``predict(batch) -> list`` (one result
  per sample, in batch order, fed to the metrics). No ``train_step`` is needed.
- **Metric** (``METRICS``, config ``val_evaluator`` / ``test_evaluator``, a dict
  or a list of dicts): a :class:`~nsmae.evaluation.BaseMetric`.
- **Hook** (``HOOKS``, config ``custom_hooks``): a :class:`~nsmae.runner.hooks.Hook`.

Config keys the runner reads (mmengine's names)
-----------------------------------------------
``model``, ``work_dir``, ``train_dataloader`` / ``val_dataloader`` /
``test_dataloader`` (``dataset``, ``batch_size`` per process, ``num_workers``,
``collate_fn``, ``shuffle``, ``drop_last``), ``val_evaluator`` /
``test_evaluator``, ``train_cfg`` (``by_epoch``, ``max_epochs`` or
``max_iters``, ``val_interval``, ``val_begin``), ``optim_wrapper``
(``optimizer``, ``paramwise_cfg``, ``clip_grad``, ``accumulative_counts``),
``param_scheduler``, ``amp`` (``enabled``, ``dtype``), ``checkpoint``
(``interval``, ``by_epoch``, ``max_keep_ckpts``, ``save_best``, ``rule``,
``save_last``), ``early_stopping`` (``monitor``, ``rule``, ``patience``,
``min_delta``), ``log_config`` (``interval``), ``custom_hooks``,
``randomness`` (``seed``, ``deterministic``), ``load_from`` and ``load_cfg``
(``prefix_map``, ``strict``), ``model_wrapper_cfg``
(``find_unused_parameters``), ``env_cfg`` (``dist_backend``).

Outputs in ``work_dir``: the merged config as ``<config name>.py``,
``epoch_N.pth`` / ``iter_N.pth``, ``latest.pth``, ``best_<metric>.pth``,
``<timestamp>.log`` and ``<timestamp>.log.json``.
"""

from nsmae.runner.hooks import Hook
from nsmae.runner.runner import Runner

__all__ = ["Hook", "Runner"]
