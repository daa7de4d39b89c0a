"""Learning benchmark: VisTA's size and chunk latency, training throughput, and the dataloader's store overhead.

Usage: python bench/bench_learning.py [--repeats 5] [--episodes 8] [--threads N]

- Full-size VisTA (the paper's numbers): parameters, and the CPU latency of one action chunk at batch 1
  with 10 flow steps (the fused tokens once, the DiT ten times), median and best of `--repeats` after a
  warm-up. The baseline in the same process is the fusion encoder alone (one forward over the 294 tokens),
  so the ratio says what the 10-step head adds; the 100 ms of one 10 Hz control period is the budget.
- Training samples per second of the tiny VisTA config (forward, backward, AdamW step) on batches from
  the real DataLoader over a synthetic store, with the loader's time included.
- DataLoader samples per second reading from the zarr store (2 workers, the default) as a ratio to the
  same samples held in RAM (a list of the Dataset's own outputs, through a DataLoader with the same
  batch size): what the store costs.

Nothing here asserts a figure; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset

from polyumi.learning.data.dataset import DatasetConfig, EpisodeDataset, make_loader
from polyumi.learning.models.base import count_parameters
from polyumi.learning.models.registry import build_policy, config_for
from polyumi.learning.models.vista import Vista
from polyumi.learning.synth import synth_store


def full_obs(cfg: Any, batch: int = 1) -> dict[str, torch.Tensor]:
    """A random observation batch of the model's input shapes."""
    g = torch.Generator().manual_seed(0)
    s, h = cfg.image_size, cfg.history
    return {"wrist": torch.rand(batch, h, 3, s, s, generator=g), "tactile": torch.rand(batch, h, 3, s, s, generator=g),
            "audio": torch.randn(batch, 3, 128, 48, generator=g), "state": torch.randn(batch, h, 16, generator=g)}


def timed(fn: Any, repeats: int) -> list[float]:
    fn()  # warm-up
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def vista_latency(repeats: int) -> dict[str, Any]:
    cfg = config_for("vista", "full")
    model = build_policy("vista", cfg).eval()
    if not isinstance(model, Vista):
        raise TypeError(f"expected Vista, got {type(model).__name__}")
    obs = full_obs(cfg)
    with torch.inference_mode():
        chunk = timed(lambda: model.sample(obs, steps=10, generator=torch.Generator().manual_seed(0)), repeats)
        fusion = timed(lambda: model.tokens(obs), repeats)
    return {"vista_params": count_parameters(model), "vista_tokens": int(model.tokens(obs).shape[1]),
            "chunk_ms_median": 1e3 * statistics.median(chunk), "chunk_ms_best": 1e3 * min(chunk),
            "fusion_ms_median": 1e3 * statistics.median(fusion),
            "ratio_chunk_fusion": statistics.median(chunk) / statistics.median(fusion),
            "ratio_chunk_control_period": statistics.median(chunk) / 0.1}


def train_throughput(store: Path, steps: int) -> dict[str, Any]:
    cfg = config_for("vista", "tiny")
    data = EpisodeDataset(store, DatasetConfig(image_size=cfg.image_size))
    loader = make_loader(data, 16, shuffle=True, num_workers=2, seed=0)
    torch.manual_seed(0)
    model = build_policy("vista", cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4)
    batches = iter(loader)
    next(batches)  # workers started
    seen, started = 0, time.perf_counter()
    for _ in range(steps):
        try:
            batch = next(batches)
        except StopIteration:
            batches = iter(loader)
            batch = next(batches)
        loss = model.loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
        seen += int(batch["action"].shape[0])
    return {"train_samples_s_tiny": seen / (time.perf_counter() - started), "train_batch": 16}


class _InRam(Dataset[dict[str, torch.Tensor]]):
    def __init__(self, items: list[dict[str, torch.Tensor]]) -> None:
        self.items = items

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return self.items[i]


def loader_rate(loader: DataLoader[Any], passes: int) -> float:
    for _ in loader:  # warm-up: workers started, caches filled
        break
    n, started = 0, time.perf_counter()
    for _ in range(passes):
        for batch in loader:
            n += int(batch["action"].shape[0])
    return n / (time.perf_counter() - started)


def loader_throughput(store: Path, passes: int) -> dict[str, Any]:
    config = DatasetConfig(image_size=224)
    data = EpisodeDataset(store, config)
    from_store = make_loader(data, 16, shuffle=True, num_workers=2, seed=0)
    ram = _InRam([data[i] for i in range(len(data))])
    from_ram = DataLoader(ram, batch_size=16, shuffle=True, num_workers=0)
    store_rate = loader_rate(from_store, passes)
    ram_rate = loader_rate(from_ram, passes)
    return {"loader_samples": len(data), "loader_store_samples_s": store_rate, "loader_ram_samples_s": ram_rate,
            "ratio_store_ram": store_rate / ram_rate}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--train-steps", type=int, default=30)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    figures: dict[str, Any] = {"bench": "learning", "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                               "load_1min": round(os.getloadavg()[0], 2)}
    figures.update(vista_latency(args.repeats))
    with tempfile.TemporaryDirectory() as tmp:
        store = synth_store(Path(tmp) / "store", kind="wipe", episodes=args.episodes, seconds=4.0, seed=0)
        figures.update(train_throughput(store, args.train_steps))
        figures.update(loader_throughput(store, passes=2))
    rows = [
        ("full-size VisTA parameters", f"{figures['vista_params']:,}"),
        ("fused tokens N", str(figures["vista_tokens"])),
        ("one action chunk, 10 flow steps, batch 1 (ms, median)", f"{figures['chunk_ms_median']:.1f}"),
        ("  best (ms)", f"{figures['chunk_ms_best']:.1f}"),
        ("  baseline: the fusion encoder alone (ms, median)", f"{figures['fusion_ms_median']:.1f}"),
        ("  ratio chunk / fusion encoder", f"{figures['ratio_chunk_fusion']:.2f}"),
        ("  ratio chunk / 100 ms control period", f"{figures['ratio_chunk_control_period']:.2f}"),
        ("training samples/s, tiny VisTA, batch 16 (loader included)", f"{figures['train_samples_s_tiny']:.1f}"),
        ("dataloader samples/s from the store (2 workers)", f"{figures['loader_store_samples_s']:.1f}"),
        ("dataloader samples/s from RAM", f"{figures['loader_ram_samples_s']:.1f}"),
        ("  ratio store / RAM", f"{figures['ratio_store_ram']:.3f}"),
    ]
    for name, value in rows:
        print(f"{name:60} {value:>14}")
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in figures.items()}))


if __name__ == "__main__":
    main()
