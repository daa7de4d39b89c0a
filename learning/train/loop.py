"""The one training loop, for every policy in the registry, on one CPU, one GPU or many under torchrun.

`train(config, dataset, run_dir)` does, in order: join the process group (WORLD_SIZE > 1); prepare the run
folder (new, resumed, or refused when it holds a run with a different config); split the episodes by scene;
compute (or, on resume, reload) the normalization statistics; build the model, its EMA, AdamW with four
parameter groups (encoder/head x decay/no decay) and the warm-up + cosine schedule; restore the latest
checkpoint when resuming; then steps until `max_steps` or `epochs`, with gradient clipping, bf16 autocast
on CUDA, a validation loss of the EMA weights each `val_every` epochs, metrics.jsonl records, and atomic
checkpoints. Rank 0 writes every file; the other ranks compute.

Determinism: the model is initialized from `seed` on every rank, the data order is a function of (seed,
epoch), and each rank's RNG streams start from (seed, rank) and are saved in every checkpoint, so on CPU with
num_workers = 0 a run is bit-for-bit repeatable, and N steps + resume + N steps equals 2N straight.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import re
import shutil
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from polyumi.learning.data.dataset import EpisodeDataset, compute_normalizer, make_loader, split_episodes
from polyumi.learning.data.normalize import Normalizer
from polyumi.learning.errors import CheckpointError, ConfigError, DatasetError, LearningError
from polyumi.learning.models.base import PolicyModel
from polyumi.learning.models.registry import build_policy
from polyumi.learning.store.reader import EpisodeStore
from polyumi.learning.train import checkpoint as ckpt
from polyumi.learning.train.config import TrainConfig, diff_configs, incompatible_changes, resolve_config
from polyumi.learning.train.distributed import (
    DistContext,
    all_gather,
    all_reduce_sum,
    barrier,
    broadcast,
    init_distributed,
    shutdown,
)
from polyumi.learning.train.ema import EMA
from polyumi.learning.train.schedule import make_scheduler

logger = logging.getLogger(__name__)

CONFIG_JSON = "config.json"
STATS_JSON = "stats.json"
RUN_JSON = "run.json"
METRICS_JSONL = "metrics.jsonl"
TRAIN_LOG = "train.log"
DIGESTS_JSON = "digests.json"
CHECKPOINTS = "checkpoints"
#: What --force deletes from an existing run folder (nothing else there is touched).
RUN_FILES = (CONFIG_JSON, STATS_JSON, RUN_JSON, METRICS_JSONL, TRAIN_LOG, DIGESTS_JSON)


@dataclass(frozen=True)
class StepInfo:
    """What the progress display gets after every optimizer step (rank 0 only)."""

    step: int
    total_steps: int
    epoch: int
    loss: float
    samples_per_s: float
    start_step: int


@dataclass(frozen=True)
class TrainResult:
    """The outcome of `train` (the same on every rank, except that only rank 0 wrote files)."""

    run_dir: Path
    step: int  # optimizer steps done in total (including those before a resume)
    start_step: int  # the step this invocation started from (0, or the resumed checkpoint's)
    final_loss: float  # mean training loss over the last log window
    val_loss: float | None  # the last validation loss of the EMA weights (None without validation episodes)
    checkpoint: Path | None  # latest.pt
    samples_per_s: float  # training samples per second over this invocation, all ranks together
    resumed: bool


class _LossModule(nn.Module):
    """forward(batch) = policy.loss(batch): DistributedDataParallel syncs gradients of what forward computes."""

    def __init__(self, policy: PolicyModel) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.policy.loss(batch)


class CachedDataset(Dataset[dict[str, torch.Tensor]]):
    """Every item kept after its first load (`data.cache`): for small stores, where decoding dominates."""

    def __init__(self, inner: Dataset[dict[str, torch.Tensor]]) -> None:
        self.inner = inner
        self._items: dict[int, dict[str, torch.Tensor]] = {}

    def __len__(self) -> int:
        return len(self.inner)  # type: ignore[arg-type]

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        item = self._items.get(i)
        if item is None:
            item = self._items[i] = self.inner[i]
        return item


class ResumableSampler(DistributedSampler):  # type: ignore[type-arg]
    """torch's DistributedSampler (rank shard of a (seed, epoch) permutation) that can skip the batches a
    resumed run already trained on in its first epoch, without loading them."""

    def __init__(self, dataset: Any, *, num_replicas: int, rank: int, shuffle: bool, seed: int,
                 drop_last: bool) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed,
                         drop_last=drop_last)
        self._skip = 0

    def skip_next(self, samples: int) -> None:
        """The next iteration starts `samples` indices into this epoch's shard."""
        self._skip = samples

    def __iter__(self) -> Iterator[int]:
        indices = list(super().__iter__())
        skip, self._skip = self._skip, 0
        return iter(indices[skip:])


# Parameter groups ------------------------------------------------------------------------------------------------

_NO_DECAY_MODULES = (nn.LayerNorm, nn.GroupNorm, nn.Embedding, nn.modules.batchnorm._NormBase)
#: Parameter names of learned embeddings registered directly (VisTA's wrist_pos, time_pos; pos_embed; cls_token).
_EMBEDDING_NAME = re.compile(r"embed|(^|_)pos($|_)|token", re.IGNORECASE)


def no_decay_names(model: nn.Module) -> set[str]:
    """Parameters exempt from weight decay: biases and other vectors, norm layers, embedding tables, and any
    parameter whose name says it is an embedding (learned positional/modality/temporal embeddings)."""
    names: set[str] = set()
    for mod_name, module in model.named_modules():
        for p_name, p in module.named_parameters(recurse=False):
            full = f"{mod_name}.{p_name}" if mod_name else p_name
            if p.ndim < 2 or isinstance(module, _NO_DECAY_MODULES) or _EMBEDDING_NAME.search(p_name):
                names.add(full)
    return names


def optimizer_groups(model: PolicyModel, config: TrainConfig) -> list[dict[str, Any]]:
    """AdamW groups: encoder/head (their own LR) x decay/no decay; every trainable parameter exactly once."""
    groups = model.param_groups()
    if set(groups) != {"encoder", "head"}:
        raise ConfigError(f"{type(model).__name__}.param_groups(): expected keys encoder and head, "
                          f"got {sorted(groups)}")
    names = {id(p): n for n, p in model.named_parameters()}
    exempt = no_decay_names(model)
    seen: set[int] = set()
    out: list[dict[str, Any]] = []
    lrs = {"encoder": config.optim.lr_encoder, "head": config.optim.lr_head}
    for group, params in groups.items():
        decay: list[nn.Parameter] = []
        no_decay: list[nn.Parameter] = []
        for p in params:
            if id(p) in seen:
                raise ConfigError(f"parameter {names.get(id(p), '?')} is in two parameter groups")
            seen.add(id(p))
            if not p.requires_grad:
                continue
            (no_decay if names.get(id(p)) in exempt else decay).append(p)
        out.append({"name": f"{group}", "params": decay, "lr": lrs[group], "weight_decay": config.optim.weight_decay})
        out.append({"name": f"{group}_no_decay", "params": no_decay, "lr": lrs[group], "weight_decay": 0.0})
    missing = [n for n, p in model.named_parameters() if p.requires_grad and id(p) not in seen]
    if missing:
        raise ConfigError(f"{type(model).__name__}.param_groups(): parameters in no group: {missing[:5]}")
    return out


# Digests, seeds, small helpers ----------------------------------------------------------------------------------

def weights_digest(module: nn.Module) -> str:
    """sha256 over every parameter and buffer (name, dtype, shape, bytes) in name order."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def derived_seed(seed: int, *parts: int) -> int:
    """A 63-bit seed for a sub-stream (e.g. rank r's training randomness), independent of `seed + k`."""
    return int(np.random.SeedSequence([seed % 2**63, *parts]).generate_state(2, np.uint32).view(np.uint64)[0]
               % 2**63)


def _to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def _autocast(device: torch.device, enabled: bool) -> contextlib.AbstractContextManager[Any]:
    if enabled and device.type == "cuda":
        return torch.autocast(device_type="cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


@contextlib.contextmanager
def _file_log(path: Path | None) -> Iterator[None]:
    """Copy the learning stack's log records (INFO and up) to `path` while training."""
    if path is None:
        yield
        return
    target = logging.getLogger("polyumi.learning")
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setLevel(logging.INFO)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    old_level = target.level
    if target.getEffectiveLevel() > logging.INFO:
        target.setLevel(logging.INFO)
    target.addHandler(handler)
    try:
        yield
    finally:
        target.removeHandler(handler)
        target.setLevel(old_level)
        handler.close()


# The run folder ---------------------------------------------------------------------------------------------------

def read_run_config(run_dir: Path) -> TrainConfig:
    """The resolved config saved in a run folder."""
    path = run_dir / CONFIG_JSON
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise CheckpointError(f"{run_dir}: not a run folder (no {CONFIG_JSON})") from exc
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: cannot read ({exc})") from exc
    return resolve_config(raw)


def _prepare_run_dir(run_dir: Path, config: TrainConfig, dataset: Path, *, force: bool) -> bool:
    """Create or check the run folder; True when a checkpoint there is to be resumed (rank 0 only)."""
    new = config.to_dict()
    if run_dir.exists() and not run_dir.is_dir():
        raise CheckpointError(f"--out {run_dir}: exists and is not a folder")
    if run_dir.is_dir() and any(run_dir.iterdir()):
        if not (run_dir / CONFIG_JSON).is_file():
            raise CheckpointError(f"--out {run_dir}: a folder that is not empty and holds no run "
                                  f"({CONFIG_JSON} missing); choose a new or empty folder")
        try:
            old = json.loads((run_dir / CONFIG_JSON).read_text(encoding="utf-8"))
            old_run = json.loads((run_dir / RUN_JSON).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            if not force:
                raise CheckpointError(f"--out {run_dir}: cannot read the run there ({exc}); "
                                      f"--force starts a new run in it") from exc
            old, old_run = {}, {}
        changes = incompatible_changes(old, new)
        if "dataset" in old_run and old_run["dataset"] != str(dataset):
            changes["dataset"] = (old_run.get("dataset"), str(dataset))
        if changes and not force:
            listed = "; ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in list(changes.items())[:8])
            more = f" (and {len(changes) - 8} more)" if len(changes) > 8 else ""
            raise ConfigError(f"--out {run_dir} holds a run with a different config ({listed}{more}); "
                              f"choose another --out, or pass --force to delete that run and start afresh")
        if changes:  # forced
            logger.warning("--force: deleting the run in %s (%d config changes) and starting afresh",
                           run_dir, len(changes))
            for name in RUN_FILES:
                (run_dir / name).unlink(missing_ok=True)
            shutil.rmtree(run_dir / CHECKPOINTS, ignore_errors=True)
        else:
            for key, (a, b) in diff_configs(old, new).items():
                logger.info("resuming with %s changed: %r -> %r", key, a, b)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt.atomic_write_text(run_dir / CONFIG_JSON, config.to_json())
    resuming = (run_dir / CHECKPOINTS / ckpt.LATEST).is_file()
    if not resuming:  # a start (or a restart after a crash before the first checkpoint): no stale records
        (run_dir / METRICS_JSONL).unlink(missing_ok=True)
        (run_dir / DIGESTS_JSON).unlink(missing_ok=True)
    return resuming


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop records past `step` (written after the checkpoint a resumed run starts from)."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            if int(json.loads(line).get("step", 0)) <= step:
                kept.append(line)
        except (json.JSONDecodeError, AttributeError, TypeError, ValueError):
            continue
    ckpt.atomic_write_text(path, "".join(f"{line}\n" for line in kept))


def _write_step_checkpoint(run_dir: Path, step: int, state: dict[str, Any], keep: int) -> Path:
    """checkpoints/step_XXXXXXX.pt, then latest.pt (a hard link to it where possible, else a copy)."""
    folder = run_dir / CHECKPOINTS
    data = ckpt.checkpoint_bytes(state)
    path = folder / ckpt.checkpoint_name(step)
    ckpt.atomic_write_bytes(path, data)
    latest = folder / ckpt.LATEST
    tmp = folder / f".{ckpt.LATEST}.link"
    try:
        tmp.unlink(missing_ok=True)
        os.link(path, tmp)
        os.replace(tmp, latest)
        ckpt.fsync_dir(folder)
    except OSError:
        ckpt.atomic_write_bytes(latest, data)
    ckpt.prune_checkpoints(folder, keep)
    logger.info("checkpoint %s", path)
    return latest


# The loop -----------------------------------------------------------------------------------------------------------

def train(config: TrainConfig, dataset: Path | str, run_dir: Path | str, *, force: bool = False,
          on_step: Callable[[StepInfo], None] | None = None) -> TrainResult:
    """Train `config.policy` on the episode store at `dataset`, writing (or resuming) `run_dir`.

    Under torchrun every rank calls this with the same arguments. `on_step` (rank 0) drives a progress bar.
    Raises ConfigError, DatasetError, StoreError, CheckpointError (all LearningError) with clear messages.
    """
    dataset = Path(dataset).resolve()
    run_dir = Path(run_dir).resolve()
    ctx = init_distributed(config.device)
    try:
        # The run folder: rank 0 decides; its error reaches every rank, so none waits forever.
        decision: tuple[str, Any] = ("ok", False)
        if ctx.is_main:
            try:
                decision = ("ok", _prepare_run_dir(run_dir, config, dataset, force=force))
            except LearningError as exc:
                decision = ("error", (type(exc).__name__, str(exc)))
        decision = broadcast(ctx, decision)
        if decision[0] == "error":
            kind, message = decision[1]
            raise {"ConfigError": ConfigError, "CheckpointError": CheckpointError}.get(kind, LearningError)(message)
        with _file_log(run_dir / TRAIN_LOG if ctx.is_main else None):
            logger.info("resolved config:\n%s", config.to_json().rstrip())
            return _Run(ctx, config, dataset, run_dir, resuming=bool(decision[1]), on_step=on_step).run()
    finally:
        shutdown(ctx)


class _Run:
    """One invocation of `train`: set-up in __init__, the steps in run()."""

    def __init__(self, ctx: DistContext, config: TrainConfig, dataset: Path, run_dir: Path, *, resuming: bool,
                 on_step: Callable[[StepInfo], None] | None) -> None:
        self.ctx, self.config, self.dataset, self.run_dir, self.on_step = ctx, config, dataset, run_dir, on_step
        device = self.device = ctx.device
        dcfg = config.data.dataset_config()

        # Episodes: a split by scene; the normalizer from the training episodes (rank 0 computes and saves it).
        store = EpisodeStore(dataset)
        train_ids, val_ids = split_episodes(store, config.data.val_fraction, config.seed, by=config.data.split_by)
        if not train_ids:
            raise DatasetError(f"{dataset}: no training episodes (the store has {len(store)})")
        stats_path = run_dir / STATS_JSON
        state: dict[str, Any] | None = None
        if resuming:
            state = ckpt.load_checkpoint(run_dir / CHECKPOINTS / ckpt.LATEST, map_location="cpu")
            normalizer = Normalizer.from_dict(state["normalizer"])
        else:
            if ctx.is_main:
                normalizer = compute_normalizer(dataset, dcfg, train_ids)
                ckpt.atomic_write_text(stats_path, json.dumps(normalizer.to_dict(), indent=1, sort_keys=True) + "\n")
                run_info = {"dataset": str(dataset), "train_episodes": list(train_ids),
                            "val_episodes": list(val_ids), "world_size": ctx.world_size, "software": _version()}
                ckpt.atomic_write_text(run_dir / RUN_JSON, json.dumps(run_info, indent=1) + "\n")
            barrier(ctx)
            if not ctx.is_main:
                normalizer = Normalizer.from_dict(json.loads(stats_path.read_text(encoding="utf-8")))
        self.normalizer = normalizer
        logger.info("%d training episodes, %d validation episodes", len(train_ids), len(val_ids))

        train_ds: Dataset[dict[str, torch.Tensor]] = EpisodeDataset(dataset, dcfg, episodes=train_ids,
                                                                    normalizer=normalizer, train=True)
        n_train = len(train_ds)  # type: ignore[arg-type]
        if config.data.cache:
            train_ds = CachedDataset(train_ds)
        self.batch_size = batch_size = config.data.batch_size
        self.sampler = ResumableSampler(train_ds, num_replicas=ctx.world_size, rank=ctx.rank, shuffle=True,
                                        seed=config.seed, drop_last=True)
        self.steps_per_epoch = len(self.sampler) // batch_size
        if self.steps_per_epoch == 0:
            raise DatasetError(f"{dataset}: {n_train} training samples ({len(self.sampler)} per process) is "
                               f"fewer than data.batch_size = {batch_size}; lower it or add episodes")
        self.loader = make_loader(train_ds, batch_size, shuffle=False, num_workers=config.data.num_workers,
                                  seed=config.seed, sampler=self.sampler, drop_last=True)
        self.val_loader: DataLoader[Any] | None = None
        if val_ids and config.val_every > 0:
            val_ds: Dataset[dict[str, torch.Tensor]] = EpisodeDataset(dataset, dcfg, episodes=val_ids,
                                                                      normalizer=normalizer, train=False)
            if config.data.cache:
                val_ds = CachedDataset(val_ds)
            if len(val_ds) > 0:  # type: ignore[arg-type]
                val_sampler: DistributedSampler[int] = DistributedSampler(
                    val_ds, num_replicas=ctx.world_size, rank=ctx.rank, shuffle=False)
                self.val_loader = make_loader(val_ds, batch_size, shuffle=False,
                                              num_workers=config.data.num_workers, seed=config.seed,
                                              sampler=val_sampler, drop_last=False)
        self.total_steps = (config.max_steps if config.max_steps is not None
                            else config.epochs * self.steps_per_epoch)

        # Model, EMA, optimizer, schedule: identical initial weights on every rank.
        ckpt.seed_everything(config.seed)
        self.model = model = build_policy(config.policy, config.model_config()).to(device)
        self.ema = EMA(model, config.ema_decay)
        self.optimizer = torch.optim.AdamW(optimizer_groups(model, config), betas=config.optim.betas,
                                           eps=config.optim.eps, foreach=True)
        self.scheduler = make_scheduler(self.optimizer, warmup_steps=config.optim.warmup_steps,
                                        total_steps=self.total_steps, min_ratio=config.optim.min_lr_ratio)
        n_params = sum(p.numel() for p in model.parameters())
        logger.info("%s (%s preset): %.2f M parameters; %d steps per epoch of %d samples x %d process(es); "
                    "%d steps in all; device %s", config.policy, config.preset, n_params / 1e6,
                    self.steps_per_epoch, batch_size, ctx.world_size, self.total_steps, device)

        self.step = 0
        # The log window's running (loss sum, steps), saved so a resumed run's metrics match a straight run's.
        self.window_sum = torch.zeros((), device=device)
        self.window_n = 0
        if state is not None:
            self._restore(state)
        else:
            ckpt.seed_everything(derived_seed(config.seed, 1, ctx.rank))
        self.start_step = self.step
        self.start_digest = weights_digest(model)
        self.ddp: nn.Module = _LossModule(model)
        if ctx.distributed:
            self.ddp = DistributedDataParallel(self.ddp, device_ids=[device.index] if device.type == "cuda" else None)
        self.metrics_path = run_dir / METRICS_JSONL

    def _restore(self, state: dict[str, Any]) -> None:
        try:
            self.model.load_state_dict(state["model"])
            self.ema.load_state_dict(state["ema"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            self.step = int(state["step"])
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            raise CheckpointError(f"{self.run_dir}: the latest checkpoint does not fit this model ({exc})") from exc
        rngs = state.get("rng", [])
        if int(state.get("world_size", 1)) == self.ctx.world_size and len(rngs) == self.ctx.world_size:
            ckpt.restore_rng(rngs[self.ctx.rank])
            window = state["window"][self.ctx.rank]
            self.window_sum, self.window_n = torch.tensor(float(window[0]), device=self.device), int(window[1])
        else:
            logger.warning("resuming on %d processes from a checkpoint made on %s: RNG streams reseeded",
                           self.ctx.world_size, state.get("world_size"))
            ckpt.seed_everything(derived_seed(self.config.seed, 1, self.ctx.rank, self.step))
        if self.ctx.is_main:
            _truncate_metrics(self.run_dir / METRICS_JSONL, self.step)
        logger.info("resumed from step %d (epoch %d)", self.step, self.step // self.steps_per_epoch)

    def record(self, rec: dict[str, Any]) -> None:
        if self.ctx.is_main:
            with self.metrics_path.open("a", encoding="utf-8") as f:
                f.write(json.dumps(rec, sort_keys=True) + "\n")

    def save(self) -> Path | None:
        """A checkpoint of this step (every rank's RNG state gathered; rank 0 writes)."""
        ranks = all_gather(self.ctx, (ckpt.capture_rng(), [float(self.window_sum), self.window_n]))
        if not self.ctx.is_main:
            return None
        payload = {
            "step": self.step, "epoch": self.step // self.steps_per_epoch, "world_size": self.ctx.world_size,
            "policy": self.config.policy, "config": self.config.to_dict(), "model_config": self.config.model,
            "normalizer": self.normalizer.to_dict(), "model": self.model.state_dict(),
            "ema": self.ema.state_dict(), "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(), "software": _version(),
            "rng": [r[0] for r in ranks], "window": [r[1] for r in ranks],
        }
        return _write_step_checkpoint(self.run_dir, self.step, payload, self.config.keep_checkpoints)

    def validate(self) -> float | None:
        """Mean loss of the EMA weights over the validation episodes (fixed noise; training RNG untouched)."""
        if self.val_loader is None:
            return None
        device = self.device
        module = self.ema.module
        module.eval()
        total = count = 0.0
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []), torch.no_grad():
            gen = torch.Generator(device=device).manual_seed(self.config.seed)
            for raw in self.val_loader:
                batch = _to_device(raw, device)
                with _autocast(device, self.config.bf16):
                    loss = module.loss(batch, generator=gen)  # type: ignore[operator]
                n = float(batch["action"].shape[0])
                total += float(loss) * n
                count += n
        total, count = all_reduce_sum(self.ctx, [total, count])
        return total / count if count else None

    def run(self) -> TrainResult:
        ctx, config, device = self.ctx, self.config, self.device
        spe, total_steps = self.steps_per_epoch, self.total_steps
        samples_per_step = self.batch_size * ctx.world_size
        latest: Path | None = None
        val_loss: float | None = None
        final_loss = math.nan
        grad_norm = torch.full((), math.nan, device=device)
        t_start = t_window = time.perf_counter()
        last_saved = self.step
        self.model.train()
        while self.step < total_steps:
            epoch, offset = divmod(self.step, spe)
            self.sampler.set_epoch(epoch)
            self.sampler.skip_next(offset * self.batch_size)
            # Making the iterator draws a base seed from the global RNG: keep that out of the training stream,
            # so a run resumed mid-epoch (one iterator more than a straight run) sees the same stream.
            with torch.random.fork_rng(devices=[]):
                batches = iter(self.loader)
            for raw in batches:
                batch = _to_device(raw, device)
                with _autocast(device, config.bf16):
                    loss = self.ddp(batch)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if config.optim.grad_clip > 0:
                    grad_norm = nn.utils.clip_grad_norm_(self.model.parameters(), config.optim.grad_clip)
                self.optimizer.step()
                lrs = {g["name"]: g["lr"] for g in self.optimizer.param_groups}  # the rates this step used
                self.scheduler.step()
                self.ema.update(self.model)
                self.step += 1
                self.window_sum += loss.detach().float()
                self.window_n += 1
                step = self.step
                epoch_end = step % spe == 0
                if step % config.log_every == 0 or step == total_steps or epoch_end:
                    final_loss = self._log(epoch, self.window_sum / self.window_n, float(grad_norm), lrs,
                                           self.window_n * samples_per_step / max(time.perf_counter() - t_window, 1e-9))
                    self.window_sum = torch.zeros((), device=device)
                    self.window_n = 0
                    t_window = time.perf_counter()
                if epoch_end and config.val_every > 0 and (epoch + 1) % config.val_every == 0:
                    val_loss = self.validate()
                    if val_loss is not None:
                        self.record({"step": step, "epoch": epoch, "val_loss": val_loss})
                        logger.info("epoch %d: validation loss %.4f (EMA weights)", epoch, val_loss)
                if step % config.checkpoint_every == 0 or step == total_steps:
                    latest = self.save()
                    last_saved = step
                if self.window_n == 0:
                    t_window = time.perf_counter()  # samples/s counts training, not validation and checkpoints
                if self.on_step is not None and ctx.is_main:
                    elapsed = time.perf_counter() - t_start
                    self.on_step(StepInfo(step, total_steps, epoch, final_loss,
                                          (step - self.start_step) * samples_per_step / max(elapsed, 1e-9),
                                          self.start_step))
                if step >= total_steps:
                    break
        step = self.step
        if last_saved != step:
            latest = self.save()
        if self.val_loader is not None and (val_loss is None or step % spe != 0):
            val_loss = self.validate()
            if val_loss is not None:
                self.record({"step": step, "epoch": max(step - 1, 0) // spe, "val_loss": val_loss})
                logger.info("validation loss %.4f (EMA weights) at step %d", val_loss, step)
        elapsed = time.perf_counter() - t_start
        rate = (step - self.start_step) * samples_per_step / elapsed if elapsed > 0 else 0.0

        # Every rank's final weights, compared: a desynchronized DDP run is a bug worth failing on.
        digests = all_gather(ctx, {"model": weights_digest(self.model), "ema": weights_digest(self.ema.module)})
        if ctx.is_main:
            ckpt.atomic_write_text(self.run_dir / DIGESTS_JSON, json.dumps(
                {"step": step, "start_step": self.start_step, "start": self.start_digest,
                 "model": [d["model"] for d in digests], "ema": [d["ema"] for d in digests]}, indent=1) + "\n")
        if len({d["model"] for d in digests}) != 1:
            raise LearningError(f"the {ctx.world_size} processes ended with different weights (see {DIGESTS_JSON})")
        logger.info("done: step %d (%d this run) at %.1f samples/s; latest checkpoint %s", step,
                    step - self.start_step, rate, latest)
        return TrainResult(run_dir=self.run_dir, step=step, start_step=self.start_step, final_loss=final_loss,
                           val_loss=val_loss, checkpoint=self.run_dir / CHECKPOINTS / ckpt.LATEST,
                           samples_per_s=rate, resumed=self.start_step > 0)

    def _log(self, epoch: int, mean_loss_t: torch.Tensor, grad_norm: float, lrs: dict[str, float],
             rate: float) -> float:
        """One metrics.jsonl record and log line (the loss averaged over the window and the ranks)."""
        mean_loss = all_reduce_sum(self.ctx, [float(mean_loss_t)])[0] / self.ctx.world_size
        if not math.isfinite(mean_loss):
            raise LearningError(f"loss is {mean_loss} at step {self.step} (epoch {epoch}); lower the learning "
                                f"rates or check the data (the last checkpoint is intact)")
        self.record({"step": self.step, "epoch": epoch, "loss": mean_loss, "grad_norm": grad_norm,
                     "lr_encoder": lrs["encoder"], "lr_head": lrs["head"], "samples_per_s": rate})
        logger.info("step %d/%d epoch %d loss %.4f grad %.3f lr %.2e/%.2e %.1f samples/s", self.step,
                    self.total_steps, epoch, mean_loss, grad_norm, lrs["encoder"], lrs["head"], rate)
        return mean_loss


def _version() -> str:
    try:
        from polyumi import __version__
    except ImportError:  # pragma: no cover - the package always has it
        return "unknown"
    return str(__version__)


__all__: Sequence[str] = ("ResumableSampler", "StepInfo", "TrainResult", "no_decay_names", "optimizer_groups",
                          "read_run_config", "train", "weights_digest")
