"""`load_policy(run_dir)`: a trained policy as deployment uses it, from raw observations to action chunks.

The observation goes through the same code as the training samples (`policy_inputs`: the features module's
resize, log-mel and state vector, then the run's normalizer), so what the robot feeds the model is what it
was trained on. The action comes back unnormalized, in the representation of `features.action_chunk`
((16, 10): translation in the current end-effector frame, 6D rotation, relative width);
`features.chunk_to_targets` turns it into absolute target poses.

Usage:
    policy = load_policy("runs/wipe")              # EMA weights of checkpoints/latest.pt, CUDA when present
    chunk = policy.predict(observation)            # (16, 10) float32
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from polyumi.learning.data.dataset import policy_inputs
from polyumi.learning.data.features import RawObservation
from polyumi.learning.data.normalize import Normalizer
from polyumi.learning.errors import CheckpointError, LearningError
from polyumi.learning.models.base import PolicyModel
from polyumi.learning.models.registry import build_policy
from polyumi.learning.train.checkpoint import LATEST, load_checkpoint
from polyumi.learning.train.config import TrainConfig, resolve_config
from polyumi.learning.train.distributed import resolve_device

logger = logging.getLogger(__name__)

OBSERVATION_KEYS = ("wrist", "tactile", "audio", "state")


@dataclass
class LoadedPolicy:
    """A policy model in eval mode with its training config and normalizer; `predict` is all deployment needs.

    Sampling noise comes from `generator` (seeded from `seed` at load and by `reset`), so the same
    observations after the same reset give the same actions.
    """

    model: PolicyModel
    config: TrainConfig
    normalizer: Normalizer
    device: torch.device
    step: int
    checkpoint: Path
    seed: int = 0
    steps: int | None = None  # flow / denoising steps (None: the model config's default)

    def __post_init__(self) -> None:
        self.model.eval()
        self.generator = torch.Generator(device=self.device)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Reseed the sampling generator (e.g. at the start of each episode, for reproducible rollouts)."""
        if seed is not None:
            self.seed = seed
        self.generator.manual_seed(self.seed)

    def inputs(self, observations: Sequence[RawObservation]) -> dict[str, torch.Tensor]:
        """The batched, normalized model inputs for raw observations (exactly as the Dataset makes them)."""
        if not observations:
            raise LearningError("predict_batch: expected at least one observation")
        dcfg = self.config.data.dataset_config()
        items = [policy_inputs(obs, dcfg, self.normalizer) for obs in observations]
        # dtypes as the Dataset gives them (images may be uint8: the models convert them themselves)
        return {k: torch.from_numpy(np.stack([it[k] for it in items])).to(self.device) for k in OBSERVATION_KEYS}

    @torch.no_grad()
    def predict_inputs(self, inputs: dict[str, torch.Tensor]) -> np.ndarray:
        """Unnormalized action chunks (B, 16, 10) float32 from batched normalized inputs (a Dataset batch)."""
        chunk = self.model.sample({k: inputs[k].to(self.device) for k in OBSERVATION_KEYS}, steps=self.steps,
                                  generator=self.generator)
        out: np.ndarray = np.asarray(self.normalizer.unnormalize("action", chunk.float().cpu().numpy()),
                                     dtype=np.float32)
        return out

    def predict_batch(self, observations: Sequence[RawObservation]) -> np.ndarray:
        """(B, 16, 10) float32 action chunks, one per observation."""
        return self.predict_inputs(self.inputs(observations))

    def predict(self, obs: RawObservation) -> np.ndarray:
        """The (16, 10) float32 action chunk for one observation."""
        out: np.ndarray = self.predict_batch([obs])[0]
        return out


def checkpoint_path(run: Path | str) -> Path:
    """A run folder's checkpoints/latest.pt, or `run` itself when it is a checkpoint file."""
    run = Path(run)
    if run.is_file():
        return run
    if not run.is_dir():
        raise CheckpointError(f"{run}: no such run folder or checkpoint")
    path = run / "checkpoints" / LATEST
    if not path.is_file():
        raise CheckpointError(f"{run}: no checkpoint yet (checkpoints/{LATEST} missing)")
    return path


def load_policy(run_dir: Path | str, *, device: str | torch.device | None = None, use_ema: bool = True,
                seed: int = 0, steps: int | None = None) -> LoadedPolicy:
    """Load a trained policy from a run folder (its latest checkpoint) or a checkpoint file.

    `device` None: CUDA when present, else the CPU. `use_ema` picks the EMA weights (what validation scored);
    False loads the raw training weights. `seed` seeds the sampling generator; `steps` overrides the number of
    integration / denoising steps. CheckpointError when the folder or checkpoint is missing or unreadable.
    """
    path = checkpoint_path(run_dir)
    dev = resolve_device("auto" if device is None else str(device))
    state = load_checkpoint(path, map_location="cpu")
    try:
        config = resolve_config(state["config"])
        normalizer = Normalizer.from_dict(state["normalizer"])
        model = build_policy(config.policy, config.model_config())
        weights = state["ema"]["module"] if use_ema else state["model"]
        model.load_state_dict(weights)
    except (KeyError, RuntimeError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: cannot rebuild the policy ({exc})") from exc
    model.to(dev)
    logger.info("loaded %s (%s weights, step %d) from %s on %s", config.policy, "EMA" if use_ema else "raw",
                int(state["step"]), path, dev)
    return LoadedPolicy(model=model, config=config, normalizer=normalizer, device=dev, step=int(state["step"]),
                        checkpoint=path, seed=seed, steps=steps)
