"""The training runner: one compact loop for epoch- and iteration-based schedules.

See :mod:`nsmae.runner` for the model / dataset / metric contract and the
config keys it reads.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import math
import os
import random
import re
import sys
import time
import traceback
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from nsmae import register_all_modules
from nsmae.apis.builders import build_metrics, build_model, check_classes, config_context
from nsmae.apis.metadata import compare_inputs, input_metadata
from nsmae.config import Config
from nsmae.datasets import MultiModalDataset
from nsmae.datasets.mcap import Ros2McapWriter, export_infos_to_mcap
from nsmae.errors import CheckpointError, ConfigError, DivergenceError, NonFiniteLossError, NsmaeError
from nsmae.fileio import atomic_write_json, json_safe
from nsmae.registry import HOOKS
from nsmae.runner import dist
from nsmae.runner.checkpoint import (
    atomic_link_or_copy,
    atomic_torch_save,
    get_rng_state,
    list_resume_candidates,
    load_checkpoint_file,
    load_weights,
    set_rng_state,
)
from nsmae.runner.data import ResumableDistributedSampler, batches_per_epoch, build_dataloader
from nsmae.runner.hooks import Hook
from nsmae.runner.lock import WorkDirLock
from nsmae.runner.logger import RunLogger
from nsmae.runner.optim import build_optimizer, build_scheduler
from nsmae.structures import CLASSES
from nsmae.visualization.detections import detection_record, save_detections

_LESS_IS_BETTER = re.compile(r"(loss|err|rmse|absrel|mae|mse|ate|ase|aoe|ave|aae)", re.IGNORECASE)


class _Dispatch(nn.Module):
    """Routes ``forward(batch, mode)`` to ``loss`` / ``predict`` so DDP's forward hooks run."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.module = model

    def forward(self, batch: dict, mode: str = "loss"):
        return self.module.loss(batch) if mode == "loss" else self.module.predict(batch)


def _cpu_has_bf16() -> bool:
    """Whether this CPU has bfloat16 arithmetic (AVX512-BF16 or AMX); False where torch cannot tell."""
    cpu = getattr(torch, "cpu", None)
    try:
        return bool(cpu._is_avx512_bf16_supported() or cpu._is_amx_tile_supported())
    except AttributeError:
        return False


def to_device(obj: Any, device: torch.device) -> Any:
    """Move every tensor inside nested dicts / lists / tuples to ``device``."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device, non_blocking=True)
    if isinstance(obj, Mapping):
        return {k: to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, list):
        return [to_device(v, device) for v in obj]
    if isinstance(obj, tuple):
        return tuple(to_device(v, device) for v in obj)
    return obj


def seed_everything(seed: int, deterministic: bool = False) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True)
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False


def _no_bar() -> bool:
    """Progress bars on the main rank in a terminal only: redirected output gets the plain log lines."""
    return not dist.is_main_process() or not (hasattr(sys.stderr, "isatty") and sys.stderr.isatty())


def _sample_ids(batch: Mapping) -> list:
    for key in ("sample_idx", "sample_token", "token", "sample_id", "idx"):
        if key in batch:
            v = batch[key]
            return v.tolist() if isinstance(v, torch.Tensor) else list(v)
    return ["<batch has no sample_idx / sample_token key>"]


class Runner:
    """Builds everything a run needs from a :class:`~nsmae.config.Config` and trains or tests.

    Args:
        cfg: the merged config (``work_dir`` must be set).
        launcher: ``'none'`` or ``'pytorch'`` (torchrun + DDP).
    """

    def __init__(self, cfg: Config, launcher: str = "none"):
        register_all_modules()
        self.cfg = cfg
        self.launcher = launcher
        self.device = dist.init_dist(launcher, backend=(cfg.get("env_cfg") or {}).get("dist_backend"))
        self.rank, self.world_size = dist.get_rank(), dist.get_world_size()
        randomness = dict(cfg.get("randomness") or {})
        self.seed = int(randomness.get("seed", 0) if randomness.get("seed") is not None else 0)
        self.deterministic = bool(randomness.get("deterministic", False))
        self.work_dir = Path(cfg.get("work_dir") or "work_dirs/default")
        self.epoch = 0  # completed epochs
        self.iter = 0  # completed training iterations (batches), over the whole run
        self.inner_iter = 0  # completed iterations of the current epoch
        self.best: dict[str, Any] = {}
        self.early_stop_state = {"bad_evals": 0}
        self.should_stop = False
        self.logger: RunLogger | None = None
        self.hooks: list[Hook] = []
        self.lock: WorkDirLock | None = None

    # ------------------------------------------------------------------ setup
    def _prepare_work_dir(self) -> str | None:
        """Create and lock the work dir (rank 0); every rank raises if rank 0 could not. Returns a stale-lock note."""
        error, note = None, None
        if dist.is_main_process():
            try:
                self.work_dir.mkdir(parents=True, exist_ok=True)
                probe = self.work_dir / f".write_probe_{os.getpid()}"
                probe.write_text("ok")
                probe.unlink()
                self.lock = WorkDirLock(self.work_dir)
                note = self.lock.acquire()
            except OSError as e:
                error = ConfigError(
                    f"work dir {self.work_dir} is not writable ({e.strerror or e}); choose another with --work-dir")
            except ConfigError as e:
                error = e
        if dist.is_distributed():  # the other ranks must not wait at a barrier rank 0 never reaches
            failed = dist.broadcast_object(None if error is None else str(error))
            if failed is not None and error is None:
                error = ConfigError(f"rank 0 could not prepare the work dir: {failed}")
        if error is not None:
            raise error
        dist.barrier()
        return note

    def _build_model(self) -> nn.Module:
        if "model" not in self.cfg:
            raise ConfigError(f"{self.cfg.filename}: the config has no 'model' dict")
        model = build_model(self.cfg)
        for method in ("loss", "predict"):
            if not callable(getattr(model, method, None)):
                raise ConfigError(
                    f"model {type(model).__name__} has no {method}(batch) method; every model the runner trains "
                    f"implements loss(batch) -> dict[str, Tensor] and predict(batch) -> list (see nsmae.runner)"
                )
        return model.to(self.device)

    def _build_hooks(self) -> list[Hook]:
        hooks = []
        for i, h in enumerate(self.cfg.get("custom_hooks") or []):
            hook = HOOKS.build(h, path=f"custom_hooks[{i}]")
            if not isinstance(hook, Hook):
                raise ConfigError(f"custom_hooks[{i}]: {type(hook).__name__} is not a nsmae.runner.Hook")
            hooks.append(hook)
        return sorted(hooks, key=lambda h: h.priority)

    def call_hook(self, name: str, *args) -> None:
        for h in self.hooks:
            getattr(h, name)(self, *args)

    def _build_evaluators(self, key: str) -> list:
        return build_metrics(self.cfg, key)

    def _check_classes(self, loader, other_loader, evaluators: list) -> None:
        """Refuse a dataset, model and metrics whose class lists differ (labels index the list)."""
        parts = {"model": self.model, "the dataset": loader.dataset}
        if other_loader is not None:
            parts["the validation dataset"] = other_loader.dataset
        parts.update({type(m).__name__: m for m in evaluators})
        check_classes(**parts)

    def _setup_amp(self) -> None:
        amp = dict(self.cfg.get("amp") or {})
        self.amp_enabled = bool(amp.get("enabled", False))
        dtype_name = amp.get("dtype", "bfloat16")
        if dtype_name not in ("bfloat16", "float16"):
            raise ConfigError(f"amp.dtype must be 'bfloat16' or 'float16', got {dtype_name!r}")
        if self.amp_enabled and self.device.type == "cpu" and dtype_name == "float16":
            raise ConfigError("amp.dtype='float16' needs CUDA; use 'bfloat16' on the CPU")
        self.amp_dtype = getattr(torch, dtype_name)
        if self.amp_enabled and self.device.type == "cpu" and not _cpu_has_bf16():
            self.logger.warning(
                f"amp: bfloat16 autocast on a CPU without bfloat16 instructions "
                f"({torch.backends.cpu.get_cpu_capability()}, no AVX512-BF16 / AMX): the bf16 ops are emulated and a "
                f"step is slower than in float32 (benchmarks/bench_training.py --sizes knobs measures it); set "
                f"amp.enabled=False on this machine")

    def _check_load_inputs(self, path) -> None:
        """Refuse ``load_from`` weights trained on inputs this config does not give (see nsmae.apis.metadata)."""
        meta = load_checkpoint_file(path).get("meta") or {}
        trained = meta.get("inputs")
        if not isinstance(trained, Mapping):
            self.logger.info(f"load_from {path}: it records no input metadata (an older or third-party file); "
                             f"its inputs cannot be checked against this config's")
            return
        diffs = compare_inputs(trained, input_metadata(self.cfg, self.train_loader.dataset))
        if diffs:
            raise CheckpointError(
                f"load_from {path}: its weights were trained on other inputs than this config gives ("
                f"export vs config): {'; '.join(diffs)}. Fix the config (or the export), or set "
                f"load_cfg = dict(check_inputs=False) to load it anyway"
            )

    def _train_setup(self) -> None:
        cfg = self.cfg
        train_cfg = dict(cfg.get("train_cfg") or {})
        # by_epoch=True: max_epochs epochs; intervals count epochs. A max_iters beside it caps the run at that
        # many iterations (`--cfg-options train_cfg.max_iters=N`: a short run with the config's own schedule,
        # compressed into N iterations, validated at its end). by_epoch=False: max_iters iterations; intervals
        # count iterations. Without by_epoch, max_iters alone means an iteration-based run.
        max_epochs, max_iters = train_cfg.pop("max_epochs", None), train_cfg.pop("max_iters", None)
        by_epoch = train_cfg.pop("by_epoch", None)
        self.by_epoch = bool(max_iters is None if by_epoch is None else by_epoch)
        if max_iters is not None and int(max_iters) < 1:
            raise ConfigError(f"train_cfg.max_iters must be >= 1, got {max_iters!r}")
        if self.by_epoch:
            if max_epochs is None:
                raise ConfigError("train_cfg with by_epoch=True needs max_epochs (add max_iters to cap the run at "
                                  "that many iterations)")
            self.max_epochs = int(max_epochs)
        else:
            if max_iters is None:
                raise ConfigError("train_cfg with by_epoch=False needs max_iters")
            if max_epochs is not None:
                raise ConfigError(f"train_cfg: by_epoch=False counts iterations (max_iters={max_iters}), so "
                                  f"max_epochs={max_epochs} would be ignored; remove it, or set by_epoch=True to "
                                  f"keep epochs and cap them with max_iters")
            self.max_epochs = None
        self.max_iters = None if max_iters is None else int(max_iters)
        self.val_interval = int(train_cfg.pop("val_interval", 1))
        self.val_begin = int(train_cfg.pop("val_begin", 1))
        if train_cfg:
            raise ConfigError(f"train_cfg: unknown keys {sorted(train_cfg)}; accepted: by_epoch, max_epochs, "
                              f"max_iters, val_interval, val_begin")

        ck = dict(cfg.get("checkpoint") or {})
        self.ckpt_interval = int(ck.pop("interval", 1))
        self.ckpt_by_epoch = bool(ck.pop("by_epoch", self.by_epoch))
        self.max_keep_ckpts = int(ck.pop("max_keep_ckpts", -1))
        self.save_best = ck.pop("save_best", None)
        self.best_rule = ck.pop("rule", None)
        self.save_last = bool(ck.pop("save_last", True))
        if ck:
            raise ConfigError(f"checkpoint: unknown keys {sorted(ck)}; accepted: interval, by_epoch, "
                              f"max_keep_ckpts, save_best, rule, save_last")
        es = cfg.get("early_stopping")
        self.early_stopping = dict(es) if es else None
        if self.early_stopping is not None:
            unknown = set(self.early_stopping) - {"monitor", "rule", "patience", "min_delta"}
            if unknown or "monitor" not in self.early_stopping:
                raise ConfigError("early_stopping = dict(monitor=<metric>, rule='greater'|'less', patience=5, "
                                  f"min_delta=0.0); got {dict(self.early_stopping)}")
        self.log_interval = int((cfg.get("log_config") or {}).get("interval", 10))
        self.guard = _divergence_guard(cfg.get("divergence_guard"))
        self._loss_history = collections.deque(maxlen=self.guard["window"])
        self._steps_since_check = 0

        ow = dict(cfg.get("optim_wrapper") or {})
        if not ow:
            raise ConfigError("the config has no optim_wrapper = dict(optimizer=dict(type='AdamW', lr=...))")
        self.accum = int(ow.get("accumulative_counts", 1))
        if self.accum < 1:
            raise ConfigError(f"optim_wrapper.accumulative_counts must be >= 1, got {self.accum}")
        self._grads_checked = False  # the first optimiser step names the parameters no loss reached
        clip = ow.get("clip_grad")
        self.clip_grad = dict(clip) if clip else None
        self._setup_amp()

        # Model, data, optimisation.
        self.model = self._build_model()
        load_from = cfg.get("load_from")
        if load_from:
            lc = dict(cfg.get("load_cfg") or {})
            unknown = set(lc) - {"prefix_map", "strict", "check_inputs", "min_loaded"}
            if unknown:
                raise ConfigError(f"load_cfg: unknown keys {sorted(unknown)}; accepted: prefix_map, strict, "
                                  f"check_inputs, min_loaded")
            min_loaded = lc.get("min_loaded")
            if min_loaded is not None and (isinstance(min_loaded, bool) or not isinstance(min_loaded, int | float)
                                           or not 0 < min_loaded <= 1):
                raise ConfigError(f"load_cfg.min_loaded must be None (every tensor but the task heads) or a share in "
                                  f"(0, 1], got {min_loaded!r}")
            self._check_inputs_of = load_from if lc.get("check_inputs", True) else None  # once the data is built
            load_weights(self.model, load_from, prefix_map=lc.get("prefix_map"), strict=bool(lc.get("strict", False)),
                         logger=self.logger, min_loaded=min_loaded)
        if self.world_size > 1:
            wrapper_cfg = dict(cfg.get("model_wrapper_cfg") or {})
            ddp_kwargs = {"find_unused_parameters": bool(wrapper_cfg.get("find_unused_parameters", False))}
            if self.device.type == "cuda":
                ddp_kwargs["device_ids"] = [self.device.index]
            self.wrapped = nn.parallel.DistributedDataParallel(_Dispatch(self.model), **ddp_kwargs)
        else:
            self.wrapped = _Dispatch(self.model)

        if "train_dataloader" not in cfg:
            raise ConfigError("the config has no train_dataloader")
        ctx = config_context(cfg)
        self.train_loader = build_dataloader(cfg.train_dataloader, train=True, seed=self.seed, path="train_dataloader",
                                             context=ctx)
        # The loader draws its base seed from its own generator, never from the
        # global RNG, so a resumed run's dropout / masking draws match.
        self.loader_gen = torch.Generator()
        self.train_loader.generator = self.loader_gen
        self.val_loader = None
        self.evaluators = self._build_evaluators("val_evaluator")
        if cfg.get("val_dataloader") is not None and self.evaluators:
            self.val_loader = build_dataloader(cfg.val_dataloader, train=False, seed=self.seed, path="val_dataloader",
                                               context=ctx)
        self._check_classes(self.train_loader, self.val_loader, self.evaluators)
        if getattr(self, "_check_inputs_of", None):
            self._check_load_inputs(self._check_inputs_of)
        self.bpe = batches_per_epoch(self.train_loader)
        self.total_iters = self.max_iters if not self.by_epoch else self.max_epochs * self.bpe
        if self.by_epoch and self.max_iters is not None and self.max_iters < self.total_iters:
            self.logger.info(f"train_cfg.max_iters={self.max_iters} caps the {self.max_epochs} epochs of "
                             f"{self.bpe} iterations: the schedule runs over {self.max_iters} iterations")
        if self.max_iters is not None:
            self.total_iters = min(self.total_iters, self.max_iters)

        self.optimizer = build_optimizer(self.model, ow)
        self.scheduler = build_scheduler(self.optimizer, cfg.get("param_scheduler"), self._count_optimizer_steps())
        use_scaler = self.amp_enabled and self.amp_dtype == torch.float16
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=use_scaler)
        self.hooks = self._build_hooks()

        # 'auto' picks the first metric the evaluators return, at the first evaluation.
        self.save_best_auto = self.save_best == "auto"

    def _count_optimizer_steps(self) -> int:
        """Optimizer steps in the whole run (an epoch's remainder of an accumulation window steps too)."""
        steps, done = 0, 0
        while done < self.total_iters:
            n = min(self.bpe, self.total_iters - done)
            steps += math.ceil(n / self.accum)
            done += n
        return steps

    # ----------------------------------------------------------- checkpoints
    def _checkpoint(self) -> dict:
        bad = _non_finite_tensors(self.model.state_dict())
        if bad:
            raise DivergenceError(
                f"refusing to write a checkpoint after epoch {self.epoch}, iteration {self.iter}: the model holds "
                f"non-finite tensors ({', '.join(bad[:8])}{', ...' if len(bad) > 8 else ''}); "
                f"{self._last_good()}")
        ckpt = {
            "meta": {
                "epoch": self.epoch,
                "iter": self.iter,
                "inner_iter": self.inner_iter,
                "seed": self.seed,
                "world_size": self.world_size,
                "best": dict(self.best),
                "early_stop": dict(self.early_stop_state),
                "config": self.cfg.pretty_text,
                # what the weights read (exports carry it; load_from checks it)
                "inputs": input_metadata(self.cfg, getattr(getattr(self, "train_loader", None), "dataset", None)),
                "time": time.strftime("%Y-%m-%d %H:%M:%S"),
            },
            "state_dict": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict() if self.scheduler is not None else None,
            "scaler": self.scaler.state_dict(),
            "rng": get_rng_state(),
        }
        self.call_hook("before_save_checkpoint", ckpt)
        return ckpt

    def save_checkpoint(self, name: str, keep: bool = True) -> Path | None:
        """Write ``<work_dir>/<name>`` atomically (rank 0) and point ``latest.pth`` at it."""
        path = self.work_dir / name
        if dist.is_main_process():
            atomic_torch_save(self._checkpoint(), path)
            atomic_link_or_copy(path, self.work_dir / "latest.pth")
            if keep and self.max_keep_ckpts > 0:
                self._prune(name.split("_")[0])
        dist.barrier()
        return path

    def _prune(self, kind: str) -> None:
        found = sorted(
            (int(m.group(1)), p) for p in self.work_dir.glob(f"{kind}_*.pth")
            if (m := re.match(rf"^{kind}_(\d+)\.pth$", p.name))
        )
        for _, p in found[: max(0, len(found) - self.max_keep_ckpts)]:
            p.unlink(missing_ok=True)

    def resume(self, path: str | os.PathLike | None) -> None:
        """Restore model, optimizer, scheduler, scaler, counters, RNG and sampler position."""
        if path in (None, "auto"):
            candidates = list_resume_candidates(self.work_dir)
            if not candidates:
                self.logger.info(f"resume: no checkpoint in {self.work_dir}; starting from scratch")
                return
            path, ckpt, skipped = None, None, []
            for cand in candidates:  # the newest intact one: a truncated or corrupted file is passed over
                try:
                    ckpt = self._read_resume_checkpoint(cand)
                    path = cand
                    break
                except CheckpointError as e:
                    skipped.append(f"{cand.name}: {e}")
            if path is None:
                raise CheckpointError(f"resume: no intact checkpoint in {self.work_dir}: " + " | ".join(skipped))
            if skipped:
                self.logger.warning(f"resume: passed over {len(skipped)} damaged checkpoint(s) and took {path.name} "
                                    f"(the newest intact one): " + " | ".join(skipped))
        else:
            ckpt = self._read_resume_checkpoint(path)
        try:
            self.model.load_state_dict(ckpt["state_dict"])
        except RuntimeError as e:
            raise CheckpointError(f"cannot resume from {path}: its weights do not fit the model: {e}") from e
        self.optimizer.load_state_dict(ckpt["optimizer"])
        if self.scheduler is not None and ckpt.get("scheduler") is not None:
            self.scheduler.load_state_dict(ckpt["scheduler"])
        if ckpt.get("scaler"):
            self.scaler.load_state_dict(ckpt["scaler"])
        meta = ckpt["meta"]
        self.epoch, self.iter, self.inner_iter = int(meta["epoch"]), int(meta["iter"]), int(meta["inner_iter"])
        self.best = dict(meta.get("best") or {})
        self.early_stop_state = dict(meta.get("early_stop") or {"bad_evals": 0})
        if int(meta.get("world_size", self.world_size)) != self.world_size:
            self.logger.warning(f"resume: checkpoint was written with world size {meta.get('world_size')}, now "
                                f"{self.world_size}; the rest of the epoch's sample order will differ")
        set_rng_state(ckpt["rng"])
        self.call_hook("after_load_checkpoint", ckpt)
        self.logger.info(f"resumed from {path} at epoch {self.epoch}, iteration {self.iter}")

    @staticmethod
    def _read_resume_checkpoint(path) -> dict:
        ckpt = load_checkpoint_file(path, map_location="cpu")
        missing = [k for k in ("meta", "state_dict", "optimizer", "rng") if k not in ckpt]
        if missing:
            raise CheckpointError(f"cannot resume from {path}: it lacks {missing} (is it a weights-only export? "
                                  f"use --load-from for those)")
        bad = _non_finite_tensors(ckpt["state_dict"])
        if bad:
            raise CheckpointError(f"cannot resume from {path}: its weights hold non-finite values "
                                  f"({', '.join(bad[:5])})")
        return ckpt

    # ------------------------------------------------------------------ train
    def train(self, resume: str | None = None) -> dict[str, float]:
        """Train to the end of the schedule (or an early stop); returns the last validation metrics."""
        stale = self._prepare_work_dir()  # refuses a work dir another live run holds
        self.logger = RunLogger(self.work_dir)
        if stale:
            self.logger.warning(stale)
        last_metrics: dict[str, float] = {}
        started = False
        try:
            seed_everything(self.seed + self.rank, self.deterministic)
            cfg_name = Path(self.cfg.filename).stem if self.cfg.filename else "config"
            if dist.is_main_process():
                dump = self.work_dir / f"{cfg_name}.py"
                if self.cfg.filename and dump.resolve() == Path(self.cfg.filename).resolve():
                    # The config lives in its own work dir: never replace the user's file (and whatever bases it)
                    # with the flattened copy.
                    dump = self.work_dir / f"{cfg_name}.merged.py"
                self.cfg.dump(dump)
            self._train_setup()
            self.logger.info(
                f"training {type(self.model).__name__} on {self.device} x{self.world_size} "
                f"({torch.get_num_threads()} CPU thread{'s' * (torch.get_num_threads() > 1)} per process): "
                f"{sum(p.numel() for p in self.model.parameters()):,} parameters, {self.bpe} batches per epoch, "
                f"work dir {self.work_dir}"
            )
            if resume is not None:
                self.resume(resume)
            self.call_hook("before_run")
            started = True
            while not self._done() and not self.should_stop:
                metrics = self._train_epoch()
                last_metrics = metrics or last_metrics
        except BaseException as e:
            # The reason a run stopped belongs in its log, not only on the terminal that started it.
            if isinstance(e, KeyboardInterrupt):
                self.logger.error("interrupted (KeyboardInterrupt)")
            elif isinstance(e, Exception):
                detail = str(e) if isinstance(e, NsmaeError) else "".join(traceback.format_exception(e)).rstrip()
                self.logger.error(f"{type(e).__name__}: {detail}")
            self.logger.error(f"stopped in epoch {self.epoch + 1} after {self.iter} iterations by {type(e).__name__}; "
                              f"{self._last_good()}")
            raise
        else:
            self.logger.info(f"finished at epoch {self.epoch}, iteration {self.iter}; outputs in {self.work_dir}")
        finally:
            if started:
                self.call_hook("after_run")
            self.logger.close()
            if self.lock is not None:
                self.lock.release()
                self.lock = None
        return last_metrics

    def _done(self) -> bool:
        return self.iter >= self.total_iters

    def _train_epoch(self) -> dict[str, float]:
        model, loader = self.model, self.train_loader
        model.train()
        sampler = loader.sampler
        assert isinstance(sampler, ResumableDistributedSampler)
        sampler.set_epoch(self.epoch)
        sampler.set_start(self.inner_iter * loader.batch_size)
        if loader.worker_init_fn is not None:
            loader.worker_init_fn.set_epoch(self.epoch)
        self.loader_gen.manual_seed(self.seed * 1_000_003 + self.epoch)
        n_this_epoch = self.bpe if not self.max_iters else min(self.bpe, self.max_iters - self.iter + self.inner_iter)
        self.call_hook("before_train_epoch")
        bar = tqdm(total=n_this_epoch, initial=self.inner_iter, disable=_no_bar(),
                   desc=f"epoch {self.epoch + 1}" + (f"/{self.max_epochs}" if self.max_epochs else ""),
                   dynamic_ncols=True, leave=False)
        t0 = time.perf_counter()
        window: dict[str, list[float]] = {}
        metrics: dict[str, float] = {}
        for batch in loader:
            if self.inner_iter >= n_this_epoch:
                break
            batch = to_device(batch, self.device)
            self.call_hook("before_train_iter", self.inner_iter, batch)
            outputs = self._train_step(batch, n_this_epoch)
            self.inner_iter += 1
            self.iter += 1
            for k, v in outputs.items():
                window.setdefault(k, []).append(v)
            bar.update(1)
            bar.set_postfix(loss=f"{outputs['loss']:.4g}")
            self.call_hook("after_train_iter", self.inner_iter - 1, batch, outputs)
            if self.iter % self.log_interval == 0 or self.inner_iter == n_this_epoch:
                self._log_train(window, t0)
                window, t0 = {}, time.perf_counter()
            at_step_boundary = self.inner_iter % self.accum == 0 or self.inner_iter == n_this_epoch
            if not self.by_epoch and self.val_loader is not None and self.iter % self.val_interval == 0:
                metrics = self._validate_and_track()
            if not self.ckpt_by_epoch and self.iter % self.ckpt_interval == 0 and at_step_boundary:
                self.save_checkpoint(f"iter_{self.iter}.pth")
            if self._done() or self.should_stop:
                break
        bar.close()
        epoch_finished = self.inner_iter >= self.bpe
        if epoch_finished:
            self.epoch += 1
            self.inner_iter = 0
            self.call_hook("after_train_epoch")
            if (self.by_epoch and self.val_loader is not None and self.epoch >= self.val_begin
                    and self.epoch % self.val_interval == 0):
                metrics = self._validate_and_track()
            if self.ckpt_by_epoch and (self.epoch % self.ckpt_interval == 0 or self._done() or self.should_stop):
                self.save_checkpoint(f"epoch_{self.epoch}.pth")
        if (self.by_epoch and self._done() and not epoch_finished and self.val_loader is not None
                and self.epoch + 1 >= self.val_begin):
            metrics = self._validate_and_track()  # a run capped by max_iters mid-epoch is validated at its end
        if (self._done() or self.should_stop) and self.save_last and not (epoch_finished and self.ckpt_by_epoch):
            name = f"iter_{self.iter}.pth"
            if not (self.work_dir / name).exists():
                self.save_checkpoint(name)
        return metrics

    def _train_step(self, batch: dict, n_this_epoch: int) -> dict[str, float]:
        # Accumulation windows restart every epoch; the epoch's last window may be
        # shorter, and each step averages the gradients of its own window.
        window_start = self.inner_iter - self.inner_iter % self.accum
        window_len = min(self.accum, n_this_epoch - window_start)
        step_now = self.inner_iter + 1 == window_start + window_len
        sync = contextlib.nullcontext()
        if isinstance(self.wrapped, nn.parallel.DistributedDataParallel) and not step_now:
            sync = self.wrapped.no_sync()
        autocast = torch.autocast(self.device.type, dtype=self.amp_dtype, enabled=self.amp_enabled)
        with sync:
            with autocast:
                losses = self.wrapped(batch, mode="loss")
            total, log_vars = self._parse_losses(losses, batch)
            self.scaler.scale(total / window_len).backward()
        if step_now:
            if not self._grads_checked:
                self._grads_checked = True
                self._warn_untrained(self.model)
            norm = None
            if self.clip_grad:
                self.scaler.unscale_(self.optimizer)
                norm = nn.utils.clip_grad_norm_(self.model.parameters(), **self.clip_grad)
                log_vars["grad_norm"] = float(norm)
            if not self.scaler.is_enabled():  # float16's scaler skips steps with inf gradients by design
                self._check_gradients(norm, batch)
            self._step_lr = self.optimizer.param_groups[0]["lr"]  # the lr this step uses (logged as lr)
            self.scaler.step(self.optimizer)
            self.scaler.update()
            self.optimizer.zero_grad(set_to_none=True)
            if self.scheduler is not None:
                self.scheduler.step()
            self._steps_since_check += 1
            if self._steps_since_check >= self.guard["check_interval"]:
                self._steps_since_check = 0
                self._check_state(batch)
        return log_vars

    def _where(self, batch: Mapping) -> str:
        return f"epoch {self.epoch + 1}, iteration {self.iter + 1} (samples {_sample_ids(batch)})"

    def _check_gradients(self, norm: torch.Tensor | None, batch: Mapping) -> None:
        """Stop before an optimiser step with a non-finite gradient (it would make every weight NaN)."""
        if norm is None:
            grads = [p.grad for p in self.model.parameters() if p.grad is not None]
            if not grads:
                return
            norm = nn.utils.get_total_norm(grads, foreach=True)
        if bool(torch.isfinite(norm)):
            return
        bad = [n for n, p in self.model.named_parameters() if p.grad is not None and not bool(p.grad.isfinite().all())]
        what = (f"non-finite gradients in {len(bad)} parameter tensors ({', '.join(bad[:8])}"
                f"{', ...' if len(bad) > 8 else ''})" if bad else f"a gradient norm beyond float range ({float(norm)})")
        raise DivergenceError(
            f"training diverged at {self._where(batch)}: {what}; the step was not taken. Lower the learning rate "
            f"or enable optim_wrapper.clip_grad; {self._last_good()}")

    def _check_state(self, batch: Mapping) -> None:
        """Stop when a parameter or buffer (e.g. a BatchNorm running_var) became non-finite."""
        tensors = [t for t in itertools.chain(self.model.parameters(), self.model.buffers())
                   if t.is_floating_point()]
        if not tensors or bool(torch.isfinite(nn.utils.get_total_norm(tensors, foreach=True))):
            return
        state = self.model.state_dict()
        bad = _non_finite_tensors(state)
        if bad:
            what = f"non-finite values in {', '.join(bad[:8])}{', ...' if len(bad) > 8 else ''}"
        else:  # finite, but so large that their norm overflows float32: diverged just the same
            big = sorted(((float(v.detach().abs().max()), k) for k, v in state.items()
                          if isinstance(v, torch.Tensor) and v.is_floating_point() and v.numel()), reverse=True)[:3]
            what = "values so large their norm overflows float32: " + ", ".join(f"{k} (max |x| {m:.3g})"
                                                                               for m, k in big)
        raise DivergenceError(
            f"training diverged at {self._where(batch)}: the model holds {what}. Lower the learning rate or enable "
            f"optim_wrapper.clip_grad; {self._last_good()}")

    def _last_good(self) -> str:
        latest = self.work_dir / "latest.pth"
        return (f"latest.pth is the last good checkpoint ({_ckpt_position(latest)})" if latest.is_file()
                else "no checkpoint was written yet")

    def _warn_untrained(self, model: nn.Module) -> None:
        """Once per run, after the first backward: name the trainable parameters no loss reached.

        They keep their initial weights for the whole run (e.g. colour-only NS-MAE pre-training renders from the
        camera frustum, so the lidar branch and the fuser of a fused embedding never move); grouped by module
        (two name levels)."""
        none = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
        if not none:
            return
        groups = collections.Counter(".".join(n.split(".")[:2]) for n in none)  # insertion (module) order
        total = sum(1 for p in model.parameters() if p.requires_grad)
        self.logger.warning(
            f"{len(none)} of {total} trainable parameter tensors got no gradient in the first step: "
            + ", ".join(f"{k} ({v})" for k, v in groups.items())
            + ". No configured loss reaches them, so they keep their initial weights; freeze them, or add a loss "
              "that reads them, if that is not intended.")

    def _parse_losses(self, losses: Mapping, batch: Mapping) -> tuple[torch.Tensor, dict[str, float]]:
        if not isinstance(losses, Mapping):
            raise ConfigError(f"{type(self.model).__name__}.loss(batch) must return a dict of tensors, "
                              f"got {type(losses).__name__}")
        log_vars: dict[str, torch.Tensor] = {}
        for k, v in losses.items():
            if isinstance(v, torch.Tensor):
                log_vars[k] = v.mean()
            elif isinstance(v, list | tuple) and all(isinstance(x, torch.Tensor) for x in v):
                log_vars[k] = sum(x.mean() for x in v)
            elif isinstance(v, int | float):
                log_vars[k] = torch.tensor(float(v), device=self.device)
            else:
                raise ConfigError(f"{type(self.model).__name__}.loss returned {k!r} of type {type(v).__name__}; "
                                  f"expected a tensor or a list of tensors")
        loss_keys = [k for k in log_vars if k.startswith("loss")]
        if not loss_keys:
            raise ConfigError(f"{type(self.model).__name__}.loss returned no entry whose key starts with 'loss' "
                              f"(got {sorted(log_vars)}); the runner optimises the sum of those")
        total = sum(log_vars[k] for k in loss_keys)
        finite = bool(torch.stack([torch.isfinite(log_vars[k].detach().float()).all() for k in log_vars]).all())
        total_f = float(total.detach().float())
        factor, hist = self.guard["loss_factor"], self._loss_history
        median = float(np.median(hist)) if len(hist) >= self.guard["min_history"] else None
        exploded = finite and factor is not None and median is not None and median > 0 and total_f > factor * median
        ok = finite and not exploded
        if dist.is_distributed():  # every rank stops together
            flag = torch.tensor(int(ok), dtype=torch.int32, device=self.device)
            torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MIN)
            peer_failed, ok = ok and not bool(flag), bool(flag)
        else:
            peer_failed = False
        if not ok:
            terms = {k: float(v.detach().float()) for k, v in log_vars.items()}
            if peer_failed:
                what = "another rank's loss was non-finite or exploded"
            elif not finite:
                what = "non-finite loss"
            else:
                what = (f"the loss exploded: {total_f:.4g} is more than divergence_guard.loss_factor={factor:g} "
                        f"times its running median {median:.4g} (last {len(hist)} iterations)")
            raise NonFiniteLossError(
                f"{what} at epoch {self.epoch + 1}, iteration {self.iter + 1} (rank {self.rank}): "
                f"terms {terms}; samples {_sample_ids(batch)}. Lower the learning rate, enable clip_grad, or check "
                f"these samples; {self._last_good()}."
            )
        hist.append(total_f)
        values = {k: float(v.detach().float()) for k, v in log_vars.items()}
        values["loss"] = total_f
        return total, values

    def _log_train(self, window: Mapping[str, list[float]], t0: float) -> None:
        n = max(1, len(next(iter(window.values()))) if window else 1)
        means = {k: float(np.mean(v)) for k, v in window.items()}
        means = dist.all_reduce_mean(means, self.device)
        # The lr the window's last optimiser step used (the scheduler has already moved on to the next one's).
        lr = getattr(self, "_step_lr", None)
        lr = self.optimizer.param_groups[0]["lr"] if lr is None else lr
        dt = (time.perf_counter() - t0) / n
        eta = dt * (self.total_iters - self.iter)
        if self.lock is not None:
            self.lock.heartbeat()
        self.logger.scalars("train", self.iter, {"lr": lr, "time": dt, **means}, epoch=self.epoch + 1,
                            inner_iter=self.inner_iter)
        terms = "  ".join(f"{k}: {v:.4g}" for k, v in means.items())
        where = f"Epoch [{self.epoch + 1}][{self.inner_iter}/{self.bpe}]" if self.by_epoch else \
            f"Iter [{self.iter}/{self.total_iters}]"
        self.logger.info(f"{where}  lr: {lr:.3e}  eta: {_fmt_time(eta)}  time: {dt:.3f}s  {terms}")

    # ------------------------------------------------------------- evaluate
    @torch.no_grad()
    def evaluate(self, loader, evaluators: list, collect: bool = False, on_batch=None,
                 formats_out: str | os.PathLike | None = None) -> tuple[dict[str, float], list]:
        """Run ``predict`` over ``loader``; gather metric results over ranks; returns (metrics, predictions).

        ``on_batch(batch, predictions)``, when given, is called after every batch (e.g. to draw it). With
        ``formats_out``, each metric writes its benchmark's own files beside it from the gathered results
        (``format_results``: the nuScenes submission, KITTI label files), on the main rank.
        """
        self.model.eval()
        for m in evaluators:
            m.reset()
        predictions: list = []
        autocast = torch.autocast(self.device.type, dtype=self.amp_dtype, enabled=self.amp_enabled)
        for batch in tqdm(loader, desc="eval", disable=_no_bar(), dynamic_ncols=True, leave=False):
            batch = to_device(batch, self.device)
            with autocast:
                preds = self.model.predict(batch)
            if not isinstance(preds, list):
                raise ConfigError(f"{type(self.model).__name__}.predict must return a list (one entry per sample), "
                                  f"got {type(preds).__name__}")
            for m in evaluators:
                m.process(batch, preds)
            if on_batch is not None:
                on_batch(batch, preds)
            if collect:
                predictions.extend(json_safe([_light_prediction(p, batch, i) for i, p in enumerate(preds)]))
        metrics: dict[str, float] = {}
        for m in evaluators:
            gathered = [r for part in dist.all_gather_object(m.results) for r in part]
            result = m.evaluate(gathered) if dist.is_main_process() else None
            metrics.update(dist.broadcast_object(result))
            if formats_out is not None and dist.is_main_process():
                note = m.format_results(gathered, formats_out)
                if note:
                    print(note)
        if collect:
            predictions = [p for part in dist.all_gather_object(predictions) for p in part]
        self.model.train()
        return metrics, predictions

    def _validate_and_track(self) -> dict[str, float]:
        self.call_hook("before_val")
        metrics, _ = self.evaluate(self.val_loader, self.evaluators)
        self.logger.scalars("val", self.iter, metrics, epoch=self._epoch_label())
        self.logger.info(self._val_summary(metrics))
        self.call_hook("after_val", metrics)
        if metrics:
            self._track_best(metrics)
            self._track_early_stop(metrics)
        return metrics

    #: the headline metrics of the one-line validation summary (the rest are in the JSON log)
    HEADLINE = ("mAP", "NDS", "mIoU", "per/RMSE", "per/AbsRel", "bev/RMSE", "per/PSNR", "Car_3D_moderate",
                "loss", "r2")

    def _epoch_label(self) -> int:
        """The 1-based epoch the bar and the train lines show: the one just finished at an epoch boundary, else
        the one in progress (so a validation inside an epoch is not labelled with the previous one)."""
        return self.epoch if (self.inner_iter == 0 and self.epoch > 0) else self.epoch + 1

    def _val_summary(self, metrics: Mapping[str, Any]) -> str:
        """``val epoch E: mAP 0.3120  NDS 0.3290 ... (+K more in <json>)``: headline metrics only."""
        picks = list(dict.fromkeys(k for k in (self.save_best, (self.early_stopping or {}).get("monitor"),
                                               *self.HEADLINE) if k in metrics))
        if not picks:
            picks = list(metrics)[:6]
        rest = len(metrics) - len(picks)
        where = f"epoch {self._epoch_label()}" if self.by_epoch else f"iter {self.iter}"
        body = "  ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in
                         ((k, metrics[k]) for k in picks))
        more = f"  (+{rest} more in {self.logger.json_file.name})" if rest and hasattr(self.logger, "json_file") \
            else ""
        return f"val {where}: {body}{more}"

    @staticmethod
    def _rule_for(name: str, rule: str | None) -> str:
        if rule is not None:
            if rule not in ("greater", "less"):
                raise ConfigError(f"rule must be 'greater' or 'less', got {rule!r}")
            return rule
        return "less" if _LESS_IS_BETTER.search(name) else "greater"

    def _metric(self, metrics: Mapping, name: str, where: str) -> float:
        if name not in metrics:
            raise ConfigError(f"{where}: metric {name!r} is not among the evaluation results {sorted(metrics)}")
        return float(metrics[name])

    def _track_best(self, metrics: Mapping[str, float]) -> None:
        if self.save_best_auto:
            self.save_best, self.save_best_auto = next(iter(metrics)), False
        name = self.save_best
        if not name:
            return
        value = self._metric(metrics, name, "checkpoint.save_best")
        rule = self._rule_for(name, self.best_rule)
        prev = self.best.get("value")
        if prev is None or (value > prev if rule == "greater" else value < prev):
            self.best = {"metric": name, "value": value, "epoch": self.epoch, "iter": self.iter}
            fname = f"best_{re.sub(r'[^A-Za-z0-9_.-]+', '_', name)}.pth"
            if dist.is_main_process():
                atomic_torch_save(self._checkpoint(), self.work_dir / fname)
            dist.barrier()
            self.logger.info(f"new best {name} = {value:.4f}: saved {fname}")

    def _track_early_stop(self, metrics: Mapping[str, float]) -> None:
        es = self.early_stopping
        if not es:
            return
        name = es["monitor"]
        value = self._metric(metrics, name, "early_stopping.monitor")
        rule = self._rule_for(name, es.get("rule"))
        min_delta = float(es.get("min_delta", 0.0))
        best = self.early_stop_state.get("best")
        improved = best is None or (value > best + min_delta if rule == "greater" else value < best - min_delta)
        if improved:
            self.early_stop_state = {"best": value, "bad_evals": 0}
        else:
            self.early_stop_state["bad_evals"] = int(self.early_stop_state.get("bad_evals", 0)) + 1
            if self.early_stop_state["bad_evals"] >= int(es.get("patience", 5)):
                self.should_stop = True
                self.logger.info(f"early stopping: {name} has not improved on {best:.4f} for "
                                 f"{self.early_stop_state['bad_evals']} evaluations")

    # ------------------------------------------------------------------ test
    def test(self, checkpoint: str | os.PathLike, out: str | os.PathLike | None = None,
             show_dir: str | os.PathLike | None = None, show_score_thr: float = 0.3,
             out_mcap: str | os.PathLike | None = None) -> dict[str, float]:
        """Evaluate ``checkpoint`` on ``test_dataloader`` (or ``val_dataloader``); optionally write results.

        ``out`` (JSON) gets the metrics and the per-sample predictions (dense maps left out); beside it, the
        evaluators write the official formats of the predictions (``format_results``): ``<stem>_nusc.json``
        (the nuScenes submission) with a NuScenesMetric, ``<stem>_kitti/<sample>.txt`` (KITTI labels) with a
        KittiMetric.
        ``show_dir`` gets one PNG per sample with the predicted (score >= ``show_score_thr``) and GT boxes
        on the cameras and in BEV.
        ``out_mcap`` gets the predictions (score >= ``show_score_thr``) as boxes (``/pred/boxes/scene``,
        ``foxglove.SceneUpdate``; ``/pred/boxes/markers``, ROS 2 MarkerArray): for an info dataset beside its
        sensor topics and ground truth (``export_infos_to_mcap``); for an MCAP log in the log's lidar frame at
        its lidar stamps, a file to open in Foxglove together with the log.
        """
        self.logger = RunLogger(None)
        seed_everything(self.seed, self.deterministic)
        self._setup_amp()
        self.model = self._build_model()
        load_weights(self.model, checkpoint, strict=True, logger=self.logger)
        bad = _non_finite_tensors(self.model.state_dict())
        if bad:
            raise CheckpointError(f"checkpoint {checkpoint} holds non-finite weights or buffers ({', '.join(bad[:8])}"
                                  f"{', ...' if len(bad) > 8 else ''}): the run that wrote it diverged; evaluate an "
                                  f"earlier checkpoint")
        key = "test_dataloader" if self.cfg.get("test_dataloader") is not None else "val_dataloader"
        if self.cfg.get(key) is None:
            raise ConfigError("the config has neither test_dataloader nor val_dataloader")
        ev_key = "test_evaluator" if self.cfg.get("test_evaluator") is not None else "val_evaluator"
        evaluators = self._build_evaluators(ev_key)
        loader = build_dataloader(self.cfg[key], train=False, seed=self.seed, path=key,
                                  context=config_context(self.cfg))
        self._check_classes(loader, None, evaluators)
        on_batch = None
        stamps: dict[str, tuple[int, str]] = {}  # sample token -> (lidar stamp ns, lidar frame), for out_mcap
        if out_mcap is not None:
            def on_batch(batch, preds):
                for i in range(len(preds)):
                    if "timestamp" in batch and "sample_token" in batch:
                        frame = batch["lidar_frame"][i] if "lidar_frame" in batch else "LIDAR_TOP"
                        t_ns = int(batch["timestamp_ns"][i]) if "timestamp_ns" in batch else \
                            int(round(float(batch["timestamp"][i]) * 1e9))
                        stamps[str(batch["sample_token"][i])] = (t_ns, str(frame))
        if show_dir is not None:
            classes = getattr(self.model, "classes", None) or CLASSES
            shown = [0]

            record_stamps = on_batch

            def on_batch(batch, preds):
                if record_stamps is not None:
                    record_stamps(batch, preds)
                for i in range(len(preds)):
                    if not isinstance(preds[i], dict) or "boxes_3d" not in preds[i]:
                        continue
                    rec = detection_record(batch, preds, i, classes, show_score_thr)
                    save_detections(rec, Path(show_dir) / f"{_safe_name(rec['name'])}.png")
                    shown[0] += 1
        metrics, predictions = self.evaluate(loader, evaluators, collect=out is not None or out_mcap is not None,
                                             on_batch=on_batch, formats_out=out)
        if out_mcap is not None and dist.is_main_process():
            _write_mcap_predictions(self, loader.dataset, predictions, stamps, out_mcap, show_score_thr)
        if show_dir is not None and dist.is_main_process():
            print(f"{shown[0]} detection images written to {show_dir}")
        if dist.is_main_process():
            if metrics:
                width = max(len(k) for k in metrics)
                print("\n".join(f"{k:<{width}}  {v:.4f}" if isinstance(v, float) else f"{k:<{width}}  {v}"
                                for k, v in metrics.items()))
            if out is not None:
                atomic_write_json(out, {"checkpoint": str(checkpoint), "metrics": metrics, "predictions": predictions})
                print(f"results written to {out}")
        self.logger.close()
        return metrics


def _write_mcap_predictions(runner: Runner, dataset, predictions: list, stamps: Mapping, out, score_thr: float):
    classes = list(getattr(runner.model, "classes", None) or CLASSES)
    if isinstance(dataset, MultiModalDataset):
        r = export_infos_to_mcap(dataset.ann_file, out, data_root=dataset.data_root, predictions=predictions,
                                 score_thr=score_thr, class_names=classes)
        print(f"{len(predictions)} predictions written beside the sensor topics of {r['samples']} samples to {out}")
        return
    n = 0
    with Ros2McapWriter(out) as w:
        for p in predictions:
            token = str(p.get("sample_token")) if isinstance(p, dict) else None
            if token not in stamps or "boxes_3d" not in p:
                continue
            t_ns, frame = stamps[token]
            scores = np.asarray(p.get("scores_3d", []), np.float64).reshape(-1)
            keep = scores >= score_thr
            w.boxes("/pred/boxes", t_ns, frame, np.asarray(p["boxes_3d"], np.float64)[keep],
                    np.asarray(p["labels_3d"], np.int64)[keep], classes, scores=scores[keep])
            n += 1
    print(f"{n} samples of predictions written to {out} (in the log's lidar frame and stamps: open it with the log)")


_GUARD_DEFAULTS = {"loss_factor": 100.0, "window": 50, "min_history": 20, "check_interval": 1}


def _divergence_guard(cfg: Mapping | None) -> dict:
    """``divergence_guard = dict(loss_factor=100.0, window=50, min_history=20, check_interval=1)``.

    The run stops when the loss exceeds ``loss_factor`` times the median of the last ``window`` losses (once
    ``min_history`` are known; ``loss_factor=None`` turns this off), and checks parameters and buffers for
    non-finite values every ``check_interval`` optimiser steps (and always before writing a checkpoint). Losses
    and gradients are checked at every step.
    """
    g = dict(_GUARD_DEFAULTS)
    cfg = dict(cfg or {})
    unknown = set(cfg) - set(g)
    if unknown:
        raise ConfigError(f"divergence_guard: unknown keys {sorted(unknown)}; accepted: {sorted(g)}")
    g.update(cfg)
    f = g["loss_factor"]
    if f is not None and (isinstance(f, bool) or not isinstance(f, int | float) or not f > 1):
        raise ConfigError(f"divergence_guard.loss_factor must be a number > 1 or None (off), got {f!r}")
    for k in ("window", "min_history", "check_interval"):
        if isinstance(g[k], bool) or not isinstance(g[k], int) or g[k] < 1:
            raise ConfigError(f"divergence_guard.{k} must be an integer >= 1, got {g[k]!r}")
    if g["min_history"] > g["window"]:
        raise ConfigError(f"divergence_guard.min_history ({g['min_history']}) cannot exceed window ({g['window']})")
    return g


def _non_finite_tensors(state: Mapping) -> list[str]:
    """Names of the floating-point tensors of a state dict that hold NaN or inf."""
    return [k for k, v in state.items()
            if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(torch.isfinite(v).all())]


def _ckpt_position(path: Path) -> str:
    try:
        meta = load_checkpoint_file(path).get("meta") or {}
        return f"after epoch {meta.get('epoch')}, iteration {meta.get('iter')}"
    except CheckpointError as e:
        return f"unreadable: {e}"


def _fmt_time(seconds: float) -> str:
    seconds = int(max(0, seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}"


#: dense per-sample outputs left out of ``test.py --out`` (maps of thousands of values per sample)
_DENSE_KEYS = ("masks_bev", "depth_per", "color_per", "depth_bev")


def _light_prediction(pred, batch: dict, i: int):
    """A prediction without its dense maps, tagged with its sample, for ``test.py --out``."""
    if not isinstance(pred, dict):
        return pred
    light = {k: v for k, v in pred.items() if k not in _DENSE_KEYS}
    for key in ("sample_token", "sample_idx"):
        if key in batch and key not in light:
            light[key] = batch[key][i]
    return light


def _safe_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name))[:120] or "sample"
