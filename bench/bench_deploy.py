"""Deployment benchmark: the 1 kHz controller's compute, the twin's real-time factor, and chunk-switch jumps.

Usage: python bench/bench_deploy.py [--seconds 5] [--chunks 400] [--noise-mm 5] [--seed 0]

- Controller compute per tick: `SimArm.controller_times()` (the dynamics sample from MuJoCo + the Cartesian
  impedance law + gravity) over `--seconds` of tracking a 5 cm circle at 0.2 Hz, median and p99 in µs; the
  whole tick (mj_step1, controller, mj_step2, hooks) beside it. The 1 ms period is the budget. The tracking
  error (RMS after the first second) is measured between the timed stretches of stepping.
- Real-time factor at 1 kHz: simulated seconds per wall second, for the bare arm (the run above), and for the
  whole deploy loop on the wipe task with its scripted expert (contact audio, the task's scoring hook, the
  wrist and tactile renders at 10 Hz, the executor and safety) — `run_deploy`, one episode, no recording.
- Chunk-switch jump: a policy that predicts a straight line at 0.1 m/s with a fresh random error per chunk
  (`--noise-mm` σ on each axis, and 1° of rotation; a systematic per-chunk offset like a learned policy's
  mode switches), executed by `ChunkExecutor` at 10 Hz with 150 ms latency on a kinematic arm that tracks the
  plan exactly. The jump is the distance between what the previous plan and the new plan command at the
  switch (the new plan's first action time). Baseline: no ensembling (ensemble=1); then ACT ensembling over 4
  chunks (the default). Ratios are ensembling / baseline, in the same process.

Nothing here asserts a figure; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from polyumi.host.deploy.executor import ChunkExecutor, ExecutorConfig
from polyumi.host.deploy.interpolate import TrajectorySampler
from polyumi.host.deploy.types import Trajectory
from polyumi.learning.data.features import action_chunk
from polyumi.learning.geometry import axis_angle_matrix, interpolate_poses, make_pose


def controller_figures(seconds: float) -> dict[str, float]:
    from polyumi.host.sim.robot import SimArm
    from polyumi.host.sim.scene import build_scene

    scene = build_scene()
    arm = SimArm(scene)
    start = arm.state().tcp_pose
    t = np.arange(1, int(seconds * 10) + 1) / 10.0
    poses = np.repeat(start[None], t.size, axis=0)
    poses[:, 0, 3] += 0.05 * (np.cos(2 * np.pi * 0.2 * t) - 1.0)
    poses[:, 1, 3] += 0.05 * np.sin(2 * np.pi * 0.2 * t)
    arm.set_trajectory(Trajectory(times=t, poses=poses))
    arm.step(100)  # warm-up
    arm.clear_timings()
    sim0, wall = arm.now(), 0.0
    errors = []
    target = TrajectorySampler(Trajectory(times=t, poses=poses))
    while arm.now() < seconds:
        w0 = time.perf_counter()
        arm.step(10)
        wall += time.perf_counter() - w0  # the error bookkeeping below is not the simulation's
        errors.append(float(np.linalg.norm(arm.state().tcp_pose[:3, 3] - target.sample(arm.now())[0][:3, 3])))
    ctrl = arm.controller_times() * 1e6
    tick = arm.tick_times() * 1e6
    return {"controller_us_median": float(np.median(ctrl)), "controller_us_p99": float(np.percentile(ctrl, 99)),
            "tick_us_median": float(np.median(tick)), "tick_us_p99": float(np.percentile(tick, 99)),
            "rtf_bare_arm": (arm.now() - sim0) / wall, "circle_rms_error_mm": float(np.sqrt(np.mean(
                np.square(errors[len(errors) // 5:]))) * 1e3)}


def loop_figures() -> dict[str, Any]:
    from polyumi.host.deploy.cli import DeployOptions, run_deploy

    summary = run_deploy(DeployOptions(task="wipe", policy="scripted", out=None))
    ep = summary["episodes_detail"][0]
    return {"rtf_deploy_loop_wipe": ep["duration_s"] / ep["wall_s"], "wipe_success": ep["success"],
            "wipe_sim_s": ep["duration_s"], "wipe_wall_s": ep["wall_s"]}


class NoisyLine:
    """The true path x(t) = x0 + v t predicted from the observed pose, plus one random error per chunk."""

    def __init__(self, rng: np.random.Generator, noise_m: float, noise_rad: float, v: float = 0.1) -> None:
        self.rng, self.noise_m, self.noise_rad, self.v = rng, noise_m, noise_rad, v

    def chunk(self, pose: np.ndarray) -> np.ndarray:
        steps = (np.arange(16) + 1.0) / 10.0
        offset = self.rng.normal(0.0, self.noise_m, 3)
        axis = self.rng.normal(size=3)
        turn = axis_angle_matrix(axis / np.linalg.norm(axis), self.rng.normal(0.0, self.noise_rad))
        future = np.repeat(pose[None], 16, axis=0)
        future[:, 0, 3] += self.v * steps
        future[:, :3, 3] += offset
        future[:, :3, :3] = turn @ future[:, :3, :3]
        return action_chunk(future, np.full(16, 0.04), pose, 0.04)


def jump_figures(ensemble: int, chunks: int, noise_m: float, seed: int, latency: float = 0.15) -> dict[str, float]:
    """Run `chunks` chunks through the executor on an arm that follows the plan exactly; the switch jumps."""
    rng = np.random.default_rng(seed)
    policy = NoisyLine(rng, noise_m, np.deg2rad(1.0))
    ex = ChunkExecutor(ExecutorConfig(ensemble=ensemble, log_every=0))
    pose = make_pose(np.diag([1.0, -1.0, -1.0]), [0.45, 0.0, 0.3])
    plan: Trajectory | None = None
    t_obs = 0.0
    jumps: list[float] = []
    for _ in range(chunks):
        obs_pose = pose if plan is None else interpolate_poses(plan.times, plan.poses, [t_obs])[0]
        now = t_obs + latency
        new = ex.add_chunk(policy.chunk(obs_pose), t_obs, obs_pose, 0.04, now)
        if plan is not None and new.executed:
            t_switch = float(new.action_times[0])
            old = interpolate_poses(plan.times, plan.poses, [t_switch])[0]
            jumps.append(float(np.linalg.norm(new.trajectory.poses[1][:3, 3] - old[:3, 3])))
        plan = new.trajectory
        t_obs = new.next_obs_time
    a = np.asarray(jumps) * 1e3
    return {"median_mm": float(np.median(a)), "p95_mm": float(np.percentile(a, 95)), "max_mm": float(a.max())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="simulated seconds of circle tracking")
    parser.add_argument("--chunks", type=int, default=400, help="chunks per jump measurement")
    parser.add_argument("--noise-mm", type=float, default=5.0, help="per-chunk error σ per axis (mm)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-loop", action="store_true", help="skip the whole-loop (rendering) run")
    args = parser.parse_args()

    figures: dict[str, Any] = {}
    figures.update(controller_figures(args.seconds))
    if not args.no_loop:
        figures.update(loop_figures())
    base = jump_figures(1, args.chunks, args.noise_mm / 1e3, args.seed)
    ens = jump_figures(4, args.chunks, args.noise_mm / 1e3, args.seed)
    for k, v in base.items():
        figures[f"jump_no_ensemble_{k}"] = v
    for k, v in ens.items():
        figures[f"jump_ensemble4_{k}"] = v
    figures["jump_ratio_median"] = ens["median_mm"] / base["median_mm"]
    figures["jump_ratio_p95"] = ens["p95_mm"] / base["p95_mm"]
    for name, value in figures.items():
        shown = f"{value:.3f}" if isinstance(value, float) else str(value)
        print(f"{name:40} {shown:>14}")
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in figures.items()}))


if __name__ == "__main__":
    main()
