"""`polyumi deploy`: run a policy on the FR3's MuJoCo twin or a real FR3, record and score every rollout.

Registered on the root app (polyumi/cli.py) as `app.command("deploy")(deploy_cmd)`. Nothing heavy is imported
until the command runs (mujoco, franky, torch: only the pieces the options need), so `polyumi --help` stays fast
and `--policy scripted` never loads torch.

Per episode (sim): the task's layout from seed + episode index → the scene with the task's fixtures → `SimArm`
(contact audio and the task's scoring as 1 kHz hooks) → `SimSensors` → `run_episode` (loop.py) from the task's
start pose → the rollout into OUT/rollouts.zarr (record.py). The last line on stdout is one JSON object with
every episode's result and the aggregate (success counts, mean score, stop reasons, latency p50/p95); the same
object, with the resolved settings, is saved as OUT/deploy.json. Logs and the live status line go to stderr.
"""

from __future__ import annotations

import json
import logging
import math
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

import typer

from polyumi.host.errors import DeployError, HostError

if TYPE_CHECKING:
    import numpy as np

    from polyumi.host.deploy.executor import ChunkPlan
    from polyumi.host.deploy.loop import EpisodeResult, LoopStatus
    from polyumi.host.deploy.types import Arm, Gripper, Policy, SensorFrame, Sensors

logger = logging.getLogger(__name__)

__all__ = ["DeployOptions", "deploy_cmd", "run_deploy", "summarize"]

EXIT_INTERRUPTED = 130
# The FR3 "ready" posture of the twin (polyumi.host.sim.scene.HOME_Q; here so `--robot fr3` needs no mujoco): the
# start of every episode on the real arm (`--home-q`).
HOME_Q = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)
ROBOTS = ("sim", "fr3")
POLICIES = ("scripted",)
STORE_NAME = "rollouts.zarr"
SUMMARY_NAME = "deploy.json"


@dataclass(frozen=True)
class DeployOptions:
    """What `polyumi deploy` was asked to do (validated; `run_deploy` takes this directly)."""

    task: str
    robot: str = "sim"
    checkpoint: Path | None = None
    policy: str | None = None
    server: str | None = None
    robot_ip: str | None = None
    episodes: int = 1
    out: Path | None = None  # None: no recording
    seed: int = 0
    realtime: bool = False
    duration_s: float | None = None
    latency_s: float = 0.0
    device: str = "auto"
    blind: bool = False
    robot_rt: bool = True  # libfranka's real-time scheduling (False: franky-sim, a desk test)
    wrist_camera: str | None = None  # --robot fr3: the wrist view for cv2.VideoCapture (index, /dev/videoN, URL)
    gripper: str | None = None  # --robot fr3: the gripper daemon's base URL (tactile preview, live audio)
    gripper_token: str | None = None  # its API token (never recorded)
    server_timeout_s: float = 2.0
    scene: str | None = None  # --robot fr3: the layout's name in the recordings [default: fr3-TASK]
    safety_file: Path | None = None  # a TOML file of SafetyConfig fields
    home_q: tuple[float, ...] | None = HOME_Q  # --robot fr3: the joint posture each episode starts from (None: none)
    home_speed: float = 0.2  # × the FR3's joint velocity/acceleration/jerk limits for the homing move
    yes: bool = False  # --robot fr3: start each episode without the operator's Enter

    def __post_init__(self) -> None:
        if self.robot not in ROBOTS:
            raise DeployError(f"--robot: expected one of {', '.join(ROBOTS)}, got {self.robot!r}")
        if self.policy is not None and self.policy not in POLICIES:
            raise DeployError(f"--policy: expected one of {', '.join(POLICIES)}, got {self.policy!r}")
        if self.policy is not None and (self.checkpoint is not None or self.server is not None):
            raise DeployError("--policy scripted runs the task's expert in this process: drop --checkpoint/--server")
        if self.policy is None and self.checkpoint is None and self.server is None:
            raise DeployError("expected a policy: --checkpoint RUN_DIR, --server URL or --policy scripted")
        if self.robot == "fr3":
            if not self.robot_ip:
                raise DeployError("--robot fr3 needs --robot-ip IP (the FR3's control box)")
            if self.policy == "scripted":
                raise DeployError("--policy scripted needs the simulated task's state: use --robot sim")
            if self.duration_s is None:
                raise DeployError("--robot fr3: give the episode length with --duration SECONDS")
            live = {"--wrist-camera": self.wrist_camera, "--gripper": self.gripper,
                    "--gripper-token": self.gripper_token}
            if self.blind and any(live.values()):
                raise DeployError(f"--blind runs without the gripper's sensors: drop "
                                  f"{', '.join(k for k, v in live.items() if v)}")
            if not self.blind and not all(live.values()):
                raise DeployError(f"--robot fr3 needs the gripper's live sensors: give "
                                  f"{', '.join(k for k, v in live.items() if not v)} (the token also from "
                                  "$POLYUMI_GRIPPER_TOKEN), or --blind for black frames and silence (bring-up "
                                  "against franky-sim or a desk test only)")
        elif self.wrist_camera or self.gripper or self.gripper_token:
            raise DeployError("--wrist-camera/--gripper/--gripper-token are for --robot fr3 (the simulation renders "
                              "its own sensors)")
        elif self.scene is not None:
            raise DeployError("--scene names a real arm's layout: in simulation it is ROBOT-TASK-seedSEED")
        if self.home_q is not None and (len(self.home_q) != 7 or not all(math.isfinite(q) for q in self.home_q)):
            raise DeployError(f"--home-q: expected 7 joint angles (rad), got {self.home_q}")
        if not 0 < self.home_speed <= 1:
            raise DeployError(f"--home-speed: expected in (0, 1], got {self.home_speed}")
        if self.episodes < 1:
            raise DeployError(f"--episodes: expected >= 1, got {self.episodes}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise DeployError(f"--duration: expected > 0 s, got {self.duration_s}")
        if not (math.isfinite(self.latency_s) and self.latency_s >= 0):
            raise DeployError(f"--latency-ms: expected >= 0, got {self.latency_s * 1e3}")

    @property
    def policy_kind(self) -> str:
        return "scripted" if self.policy else ("server" if self.server else "checkpoint")


class _LatencyLog:
    """A ChunkExecutor that keeps every chunk's latency (for the aggregate percentiles over all episodes)."""

    def __init__(self) -> None:
        from polyumi.host.deploy.executor import ChunkExecutor, ExecutorConfig

        self.executor = ChunkExecutor(ExecutorConfig())
        self.latencies: list[float] = []

    def reset(self) -> None:
        self.executor.reset()

    def add_chunk(self, chunk: np.ndarray, obs_time: float, obs_pose: np.ndarray, obs_width: float,
                  now: float) -> ChunkPlan:
        plan = self.executor.add_chunk(chunk, obs_time, obs_pose, obs_width, now)
        self.latencies.append(plan.latency)
        return plan

    def latency_stats(self) -> Any:
        return self.executor.latency_stats()

    @property
    def skipped_total(self) -> int:
        return self.executor.skipped_total


class BlankSensors:
    """Black frames and silence at the sim's sizes, on the arm's clock (`--blind`: bring-up without the gripper's
    sensor stream; a policy sees nothing, so only use it to rehearse motion)."""

    def __init__(self, clock: Callable[[], float]) -> None:
        import numpy as np

        self.clock = clock
        self._last: float | None = None
        self._wrist = np.zeros((240, 320, 3), np.uint8)
        self._tactile = np.zeros((162, 288, 3), np.uint8)

    def read(self) -> SensorFrame:
        import numpy as np

        from polyumi.host.deploy.types import SensorFrame

        t = self.clock()
        n = 0 if self._last is None else max(round((t - self._last) * 16000), 0)
        self._last = t
        return SensorFrame(t=t, wrist=self._wrist, tactile=self._tactile, audio=np.zeros(n, np.float32))

    def close(self) -> None:
        pass


def _percentile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    import numpy as np

    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


def summarize(results: list[dict[str, Any]], latencies: list[float]) -> dict[str, Any]:
    """The aggregate over episodes: success counts, mean score, stop reasons, latency p50/p95 (ms)."""
    success = Counter(str(r.get("success")) for r in results if r.get("success") is not None)
    scores = [float(r["score"]) for r in results if isinstance(r.get("score"), (int, float))]
    p50, p95 = _percentile(latencies, 50), _percentile(latencies, 95)
    return {
        "episodes": len(results),
        "success": {k: success.get(k, 0) for k in ("full", "partial", "failure")},
        "mean_score": round(sum(scores) / len(scores), 4) if scores else None,
        "stop_reasons": dict(Counter(r["stop_reason"] for r in results)),
        "latency_ms": {"p50": None if p50 is None else round(p50 * 1e3, 2),
                       "p95": None if p95 is None else round(p95 * 1e3, 2), "chunks": len(latencies)},
    }


@dataclass
class _Episode:
    arm: Arm
    gripper: Gripper
    sensors: Sensors
    task: Any  # a polyumi.host.sim.tasks.Task in simulation, None on the real arm
    start_pose: Any
    expert: Policy | None
    ee_points: Any = None  # (N, 3) the end effector's and tool's corners from the scene (sim), added to safety


@contextmanager
def _sim_episode(opts: DeployOptions, seed: int) -> Iterator[_Episode]:
    from polyumi.host.deploy.safety import ee_points_from_scene
    from polyumi.host.sim.audio import ContactAudio
    from polyumi.host.sim.robot import SimArm
    from polyumi.host.sim.scene import build_scene
    from polyumi.host.sim.sensors import SimSensors
    from polyumi.host.sim.tasks import make_task

    task = make_task(opts.task, seed)
    scene = build_scene(fixtures=task.fixtures())
    task.bind(scene)
    points = ee_points_from_scene(scene)  # the held tool's corners too: the table limit guards them
    audio = ContactAudio(scene, seed=seed)
    arm = SimArm(scene, on_step=[audio.on_step, task.on_step], realtime=opts.realtime)
    sensors = SimSensors(scene, audio)
    try:
        yield _Episode(arm=arm, gripper=arm.gripper, sensors=sensors, task=task, start_pose=task.start_pose(scene),
                       expert=task.expert() if opts.policy == "scripted" else None, ee_points=points)
    finally:
        sensors.close()
        arm.close()


class _RealRig:
    """The FR3, its hand and the gripper's live sensors (or blank ones with --blind), connected once for all
    episodes."""

    def __init__(self, opts: DeployOptions) -> None:
        from polyumi.host.deploy.franka_hand import FrankaHand
        from polyumi.host.deploy.franky_arm import FrankyArm

        if opts.robot_ip is None:
            raise DeployError("--robot fr3 needs --robot-ip IP")
        self.opts = opts
        self.sensors: Any = None
        if not opts.blind:  # first: a wrong token or an unplugged camera fails before the arm is touched
            from polyumi.host.deploy.live import LiveSensors

            assert opts.wrist_camera and opts.gripper and opts.gripper_token  # DeployOptions checked them
            self.sensors = LiveSensors.open(opts.wrist_camera, opts.gripper, opts.gripper_token)
        try:
            self.arm = FrankyArm(opts.robot_ip, realtime=opts.robot_rt)
        except BaseException:
            if self.sensors is not None:
                self.sensors.close()
            raise
        if self.sensors is not None:
            self.sensors.clock = self.arm.now  # frames stamped on the robot's clock
        else:
            self.sensors = BlankSensors(self.arm.now)
        try:
            self.hand = FrankaHand(opts.robot_ip)
        except BaseException:
            self.arm.close()
            self.sensors.close()
            raise

    @contextmanager
    def episode(self, index: int, confirm: Callable[[str], None] | None) -> Iterator[_Episode]:
        self.arm.reset()
        if self.opts.home_q is not None:
            if confirm is not None:
                confirm(f"episode {index + 1}/{self.opts.episodes}: the arm moves to the home posture, then the "
                        f"policy runs; press Enter to start episode {index + 1}")
            logger.info("homing to q = %s at %.0f %% speed", [round(q, 3) for q in self.opts.home_q],
                        self.opts.home_speed * 100)
            self.arm.home(self.opts.home_q, self.opts.home_speed)
        elif confirm is not None:
            confirm(f"press Enter to start episode {index + 1}/{self.opts.episodes}")
        self.sensors.read()  # drop the audio gathered between episodes
        yield _Episode(arm=self.arm, gripper=self.hand, sensors=self.sensors, task=None, start_pose=None,
                       expert=None)

    def close(self) -> None:
        try:
            self.hand.close()
        finally:
            try:
                self.arm.close()
            finally:
                self.sensors.close()


def load_safety(path: Path | None) -> Any:
    """The SafetyConfig: the defaults, or the fields of a TOML file (top level or a [safety] table; unknown keys
    are refused with a suggestion)."""
    import tomllib

    from polyumi.host.deploy.safety import SafetyConfig

    if path is None:
        return SafetyConfig()
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise DeployError(f"--safety {path}: {exc}") from exc
    table = data.get("safety", data) if isinstance(data.get("safety"), dict) or "safety" not in data else data
    return SafetyConfig.from_mapping(dict(table), source=f"--safety {path}")


def validate(opts: DeployOptions) -> Any:
    """Everything that can be checked before a store is opened or a robot touched: the task (simulation), the
    server URL, the safety file. Returns the SafetyConfig."""
    safety = load_safety(opts.safety_file)
    if opts.robot == "sim":
        from polyumi.host.sim.tasks import make_task

        make_task(opts.task, opts.seed)  # DeployError listing the tasks
    if opts.server is not None:
        from polyumi.host.deploy.client import parse_url

        parse_url(opts.server)
    return safety


def _shared_source(opts: DeployOptions, stack: ExitStack) -> tuple[Any, dict[str, Any]]:
    """The chunk source shared by every episode (None for the scripted experts: one per episode), and what it
    says about itself (recorded as provenance)."""
    from polyumi.host.deploy.client import InferenceClient, InProcessSource

    if opts.server is not None:
        client = InferenceClient(opts.server, timeout_s=opts.server_timeout_s)
        stack.callback(client.close)
        health = client.health()
        logger.info("inference server %s: %s", opts.server, health)
        info: dict[str, Any] = {"server": opts.server, "server_health": health}
        if opts.checkpoint is not None:  # what the server was started with, as the operator says
            info["checkpoint"] = str(opts.checkpoint)
        return client, info
    if opts.checkpoint is not None:
        try:
            from polyumi.learning.policy import load_policy
        except ImportError as exc:
            raise DeployError(f"--checkpoint needs torch: pip install 'polyumi[train]' ({exc.name} missing)") from exc
        policy = load_policy(opts.checkpoint, device=None if opts.device == "auto" else opts.device, seed=opts.seed)
        source = InProcessSource(policy)
        stack.callback(source.close)
        return source, {"checkpoint": str(policy.checkpoint), "step": policy.step, "device": str(policy.device)}
    return None, {}


def run_deploy(opts: DeployOptions, on_status: Callable[[int, LoopStatus], None] | None = None, *,
               confirm: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run every episode; the JSON-able summary (also saved as OUT/deploy.json). Ctrl-C stops the current episode
    cleanly and skips the rest (`summary["interrupted"]`). `confirm(message)` (the command: wait for Enter) is
    called on the real arm before each episode's homing move; None starts at once.

    The options, the task, the server URL and the safety file are checked before anything is created; a store
    that got no episode (an error before the first one) is removed again."""
    from polyumi.host.deploy.record import software_version

    safety = validate(opts)
    executor = _LatencyLog()
    results: list[dict[str, Any]] = []
    interrupted = False
    wall0 = time.monotonic()
    settings: dict[str, Any] = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(opts).items()
                                if k != "gripper_token"}  # a secret: never in deploy.json
    created_out = opts.out is not None and not opts.out.exists()
    shared_timing: dict[str, Any] | None = None
    try:
        with ExitStack() as stack:
            interrupted, shared_timing = _episodes(opts, stack, safety, executor, results, settings, on_status,
                                                   confirm)
    finally:
        if opts.out is not None and not any(r.get("episode_id") for r in results):
            _remove_empty(opts.out, created_out)
    summary = {"task": opts.task, "robot": opts.robot, "policy": opts.policy_kind, **summarize(results,
               executor.latencies), "interrupted": interrupted, "wall_s": round(time.monotonic() - wall0, 2),
               "store": str(opts.out / STORE_NAME) if opts.out is not None and (opts.out / STORE_NAME).exists()
               else None,
               "source_timing": shared_timing, "episodes_detail": results}
    source_info = settings.pop("source_info", {})
    if opts.out is not None and opts.out.exists():
        saved = {**summary, "settings": settings, "safety": safety.as_dict(), "software": software_version(),
                 "source": source_info}
        (opts.out / SUMMARY_NAME).write_text(json.dumps(saved, indent=2, default=str) + "\n", encoding="utf-8")
    return summary


def _remove_empty(out: Path, created: bool) -> None:
    """Remove the store when no episode was written (and OUT when this command created it and it is empty)."""
    import shutil

    store = out / STORE_NAME
    if store.exists():
        shutil.rmtree(store)
        logger.info("no episode was recorded: removed %s", store)
    if created and out.exists() and not any(out.iterdir()):
        out.rmdir()


def _timing(source: Any) -> dict[str, Any] | None:
    """The source's own timings (policy inference, round trips), when it keeps them."""
    stats = getattr(source, "timing_stats", None)
    return dict(stats()) if callable(stats) else None


def _episodes(opts: DeployOptions, stack: ExitStack, safety: Any, executor: _LatencyLog,
              results: list[dict[str, Any]], settings: dict[str, Any],
              on_status: Callable[[int, LoopStatus], None] | None,
              confirm: Callable[[str], None] | None) -> tuple[bool, dict[str, Any] | None]:
    """The episodes (results appended as they end); (interrupted, the shared source's timings)."""
    from polyumi.host.deploy.client import InProcessSource
    from polyumi.host.deploy.loop import DeployConfig, run_episode
    from polyumi.host.deploy.record import RolloutRecorder
    from polyumi.host.deploy.types import StopReason

    interrupted = False
    writer = None
    if opts.out is not None:
        from polyumi.learning.store import EpisodeStoreWriter

        opts.out.mkdir(parents=True, exist_ok=True)
        writer = stack.enter_context(EpisodeStoreWriter(opts.out / STORE_NAME))
    shared, source_info = _shared_source(opts, stack)
    settings["source_info"] = source_info
    rig = None
    if opts.robot == "fr3":
        rig = _RealRig(opts)
        stack.callback(rig.close)
    for i in range(opts.episodes):
        seed = opts.seed + i
        cm = _sim_episode(opts, seed) if rig is None else rig.episode(i, confirm)
        try:
            with cm as ep:
                source = shared
                if source is None:
                    if ep.expert is None:
                        raise DeployError("--policy scripted: the task has no expert")
                    source = InProcessSource(ep.expert)
                duration = opts.duration_s or (ep.task.duration_s if ep.task is not None else None)
                if duration is None:
                    raise DeployError("--robot fr3: give the episode length with --duration SECONDS")
                recorder = None
                if writer is not None:
                    scene = (f"{opts.robot}-{opts.task}-seed{seed}" if rig is None  # the layout
                             else opts.scene or f"{opts.robot}-{opts.task}")
                    recorder = RolloutRecorder(writer, opts.task, scene=scene, provenance={
                        "robot": opts.robot, "robot_ip": opts.robot_ip, "policy": opts.policy_kind,
                        "seed": seed, "episode_index": i, "realtime": opts.realtime,
                        "injected_latency_s": opts.latency_s, "blind": opts.blind,
                        "wrist_camera": opts.wrist_camera, "gripper": opts.gripper, **source_info})
                cfg = DeployConfig(duration_s=duration, latency_s=opts.latency_s,
                                   blocking=opts.robot == "sim" and not opts.realtime, seed=seed)
                status = _for_episode(on_status, i)
                ep_safety = safety if ep.ee_points is None else safety.with_points(ep.ee_points)
                try:
                    result = run_episode(ep.arm, ep.gripper, ep.sensors, source, executor, ep_safety,
                                         task=ep.task, recorder=recorder, on_status=status, config=cfg,
                                         start_pose=ep.start_pose)
                finally:
                    timing = _timing(source) if shared is None else None
                    if shared is None:
                        source.close()
        except KeyboardInterrupt:  # Ctrl-C while building the scene or writing the recording
            interrupted = True
            logger.warning("interrupted (Ctrl-C) outside an episode's loop: stopping")
            break
        results.append(_episode_summary(result, seed))
        if timing is not None:
            results[-1]["source_timing"] = timing
        logger.info("episode %d/%d: %s", i + 1, opts.episodes, _one_line(results[-1]))
        if result.stop_reason is StopReason.INTERRUPTED:
            interrupted = True
            break
    return interrupted, _timing(shared) if shared is not None else None


def _for_episode(on_status: Callable[[int, LoopStatus], None] | None,
                 episode: int) -> Callable[[LoopStatus], None] | None:
    if on_status is None:
        return None
    return lambda s: on_status(episode, s)


def _jsonable_config(cfg: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in asdict(cfg).items():
        out[k] = v.tolist() if hasattr(v, "tolist") else v
    return out


def _episode_summary(result: EpisodeResult, seed: int) -> dict[str, Any]:
    m = result.metrics
    return {"seed": seed, "stop_reason": result.stop_reason.value, "success": m.get("success"),
            "score": m.get("score"), "detail": result.detail, "duration_s": round(result.duration_s, 3),
            "chunks": result.chunks, "skipped": result.skipped, "holds": result.holds,
            "latency_ms": {"median": round(result.latency["median"] * 1e3, 2),
                           "p95": round(result.latency["p95"] * 1e3, 2)},
            "episode_id": result.episode_id, "wall_s": round(result.wall_s, 2), "metrics": m}


def _one_line(r: dict[str, Any]) -> str:
    score = r.get("score")
    return (f"{r['stop_reason']}, success {r.get('success')}, score "
            f"{'-' if score is None else f'{float(score):.3f}'}, {r['chunks']} chunks, latency median "
            f"{r['latency_ms']['median']:.0f} ms, p95 {r['latency_ms']['p95']:.0f} ms")


class _StatusLine:
    """One rich progress row per episode: robot time against the episode's length, chunks, latency, score."""

    def __init__(self, episodes: int) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn

        from polyumi.bars import LiveBars

        self.bars = LiveBars(Progress(TextColumn("{task.description}"), BarColumn(),
                                      TextColumn("{task.fields[info]}", markup=False),
                                      console=Console(stderr=True), transient=False))
        self.episodes = episodes
        self._rows: dict[int, Any] = {}

    def __enter__(self) -> _StatusLine:
        self.bars.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.bars.__exit__(None, None, None)

    def update(self, episode: int, s: LoopStatus) -> None:
        progress = self.bars.progress
        row = self._rows.get(episode)
        if row is None:
            row = self._rows[episode] = progress.add_task(f"episode {episode + 1}/{self.episodes}",
                                                          total=s.duration_s, info="")
        score = "" if s.score is None else f" · score {s.score:.2f}"
        hold = " · HOLD (no new chunk)" if s.holding else ""
        progress.update(row, completed=s.t, info=f"{s.t:5.1f}/{s.duration_s:.0f} s · {s.chunks} chunks · latency "
                        f"{s.latency_s * 1e3:3.0f} ms · skipped {s.skipped}{score}{hold}")


def deploy_cmd(
    task: str = typer.Option(..., "--task", help="The task: wipe | push in simulation (a label on the real arm)."),
    checkpoint: Path | None = typer.Option(None, "--checkpoint", help="A training run folder (its latest "
                                           "checkpoint), run in this process (or name what --server serves)."),
    policy: str | None = typer.Option(None, "--policy", help="'scripted': the task's scripted expert."),
    robot: str = typer.Option("sim", "--robot", help="sim (the MuJoCo twin) or fr3 (a real arm via franky)."),
    robot_ip: str | None = typer.Option(None, "--robot-ip", help="The FR3 control box's address (--robot fr3)."),
    server: str | None = typer.Option(None, "--server", help="tcp://HOST:PORT of `polyumi serve`: predict there."),
    episodes: int = typer.Option(1, "--episodes", min=1, help="Rollouts to run (seeds SEED, SEED+1, ...)."),
    out: Path | None = typer.Option(None, "--out", help="Where the recordings (OUT/rollouts.zarr) and the summary "
                                    "(OUT/deploy.json) go [default: deployments/<UTC time>-<task>]."),
    no_record: bool = typer.Option(False, "--no-record", help="Do not record the rollouts."),
    seed: int = typer.Option(0, "--seed", help="The first episode's seed (the task's layout, the policy's noise)."),
    realtime: bool = typer.Option(False, "--realtime", help="Pace the simulation to the wall clock (to watch it); "
                                  "without it the clock stops while the policy runs: reproducible rollouts."),
    duration: float | None = typer.Option(None, "--duration", help="Seconds per episode [default: the task's]."),
    latency_ms: float = typer.Option(0.0, "--latency-ms", min=0.0, help="Inject this much latency per chunk on "
                                     "the robot clock (robustness checks)."),
    device: str = typer.Option("auto", "--device", help="With --checkpoint: auto, cpu, cuda or cuda:N."),
    blind: bool = typer.Option(False, "--blind", help="--robot fr3 without the gripper's sensors: black frames "
                               "and silence (bring-up only)."),
    wrist_camera: str | None = typer.Option(None, "--wrist-camera", metavar="DEV", help="--robot fr3: the wrist "
                                            "camera for OpenCV: an index (0), /dev/videoN or a stream URL."),
    gripper: str | None = typer.Option(None, "--gripper", metavar="URL", help="--robot fr3: the gripper daemon, "
                                       "e.g. http://gripper.local:8080 (tactile preview, live contact audio)."),
    gripper_token: str | None = typer.Option(None, "--gripper-token", metavar="TOKEN",
                                             envvar="POLYUMI_GRIPPER_TOKEN", show_envvar=True,
                                             help="The daemon's API token (`polyumi daemon token`)."),
    robot_rt: bool = typer.Option(True, "--rt/--no-rt", help="libfranka real-time scheduling (--no-rt: "
                                  "franky-sim or a desk test without a PREEMPT_RT kernel)."),
    scene: str | None = typer.Option(None, "--scene", help="--robot fr3: the layout's name in the recordings (a "
                                     "new one per table/board arrangement; training splits by it) [default: "
                                     "fr3-TASK]. In simulation it is ROBOT-TASK-seedSEED."),
    safety_file: Path | None = typer.Option(None, "--safety", metavar="FILE.toml", help="Safety limits: "
                                            "SafetyConfig fields (docs/deploy.md), top level or a [safety] table."),
    home_q: str | None = typer.Option(None, "--home-q", metavar="Q1,...,Q7", help="--robot fr3: the joint "
                                      "posture (rad) each episode starts from [default: the twin's HOME_Q]."),
    no_home: bool = typer.Option(False, "--no-home", help="--robot fr3: start where the arm is (no homing move)."),
    yes: bool = typer.Option(False, "--yes", "-y", help="--robot fr3: no 'press Enter' before each episode."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No live status line."),
) -> None:
    """Run a policy on the simulated or the real FR3, record every rollout and score the simulated tasks.

    The last line on stdout is one JSON object: per episode (stop reason, success, score, latency) and the
    aggregate (success counts full/partial/failure, mean score, stop reasons, latency p50/p95 in ms). Exit 0
    when every episode ran (whatever its score or safety stop), 1 on a setup error or when an episode ended by
    an inference or robot error, 130 on Ctrl-C (the arm is stopped first; the JSON is still printed).

    Usage: polyumi deploy --policy scripted --robot sim --task wipe --episodes 5
           polyumi deploy --checkpoint runs/wipe --robot sim --task wipe --episodes 20 --seed 100
           polyumi deploy --server tcp://gpu-box:8765 --robot sim --task wipe --realtime
           polyumi deploy --server tcp://gpu-box:8765 --robot fr3 --robot-ip 172.16.0.2 --task wipe --duration 30
               --wrist-camera /dev/video0 --gripper http://gripper.local:8080 --gripper-token TOKEN
    """
    if out is None and not no_record:
        out = Path("deployments") / f"{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}-{task}"
    try:
        opts = DeployOptions(task=task, robot=robot, checkpoint=checkpoint, policy=policy, server=server,
                             robot_ip=robot_ip, episodes=episodes, out=None if no_record else out, seed=seed,
                             realtime=realtime, duration_s=duration, latency_s=latency_ms / 1e3, device=device,
                             blind=blind, robot_rt=robot_rt, wrist_camera=wrist_camera, gripper=gripper,
                             gripper_token=gripper_token, scene=scene, safety_file=safety_file,
                             home_q=None if no_home else _parse_q(home_q), yes=yes)
    except DeployError as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        raise typer.Exit(code=2) from exc
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _sigterm) if main else None  # `kill` stops the arm as Ctrl-C does
    try:
        confirm = None if (opts.yes or opts.robot != "fr3") else _wait_for_enter
        if quiet:
            summary = run_deploy(opts, confirm=confirm)
        else:
            with _StatusLine(episodes) as line:
                summary = run_deploy(opts, on_status=line.update, confirm=confirm)
    except KeyboardInterrupt:
        typer.secho("interrupted", err=True)
        raise typer.Exit(code=EXIT_INTERRUPTED) from None
    except Exception as exc:
        if not isinstance(exc, (HostError, _learning_error())):
            raise
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        raise typer.Exit(code=1) from exc
    finally:
        if main and previous is not None:
            signal.signal(signal.SIGTERM, previous)
    typer.echo(json.dumps(summary, default=str))
    if summary["interrupted"]:
        raise typer.Exit(code=EXIT_INTERRUPTED)
    if any(r["stop_reason"] in ("inference", "robot_error") for r in summary["episodes_detail"]):
        raise typer.Exit(code=1)


def _parse_q(text: str | None) -> tuple[float, ...]:
    if text is None:
        return HOME_Q
    try:
        return tuple(float(v) for v in text.replace(" ", "").split(","))
    except ValueError as exc:
        raise DeployError(f"--home-q: expected 7 comma-separated angles (rad), got {text!r}") from exc


def _wait_for_enter(message: str) -> None:
    """The operator's go: the message on stderr, then Enter (Ctrl-C: stop)."""
    typer.echo(message, err=True)
    input()


def _sigterm(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


def _learning_error() -> type[Exception]:
    from polyumi.learning.errors import LearningError

    return LearningError
