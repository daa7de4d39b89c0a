"""`polyumi deploy` end to end on the MuJoCo twin: the JSON line, the recording, the options, Ctrl-C, a server."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from polyumi.cli import app
from polyumi.host.deploy import cli as deploy_cli
from polyumi.host.deploy.cli import DeployOptions, run_deploy, summarize
from polyumi.host.deploy.loop import LoopStatus
from polyumi.host.errors import DeployError
from polyumi.learning.data.features import ACTION_DIM, ACTION_HORIZON, RawObservation

pytest.importorskip("mujoco", reason="the simulation needs mujoco: pip install 'polyumi[deploy]'")


def last_json(stdout: str) -> dict[str, Any]:
    line = stdout.strip().splitlines()[-1]
    out: dict[str, Any] = json.loads(line)
    return out


def test_deploy_scripted_wipe_records_and_prints_json(tmp_path: Path) -> None:
    from polyumi.learning.store import EpisodeStore

    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["deploy", "--policy", "scripted", "--robot", "sim", "--task", "wipe",
                                      "--duration", "1.5", "--out", str(out), "--seed", "4", "--latency-ms", "150"])
    assert result.exit_code == 0, result.output
    summary = last_json(result.stdout)
    assert summary["episodes"] == 1 and summary["task"] == "wipe" and summary["policy"] == "scripted"
    assert summary["stop_reasons"] == {"done": 1}
    assert set(summary["success"]) == {"full", "partial", "failure"} and sum(summary["success"].values()) == 1
    assert summary["latency_ms"]["p50"] == pytest.approx(151.0, abs=1.5)  # injected (+ the 1 ms state sample)
    assert summary["latency_ms"]["chunks"] >= 3
    ep = summary["episodes_detail"][0]
    assert ep["seed"] == 4 and ep["episode_id"] == "ep000000" and "erased_fraction" in ep["metrics"]
    store = EpisodeStore(out / "rollouts.zarr")
    assert store.ids() == ["ep000000"] and store.verify() == []
    rec = store.episode(0)
    assert rec.meta.task == "wipe" and rec.meta.provenance["seed"] == 4 and rec.meta.success is not None
    assert rec.wrist.frames[0].shape == (240, 320, 3) and rec.tactile.frames[0].shape == (162, 288, 3)
    assert rec.commands is not None and len(rec.commands.chunk_t) == summary["latency_ms"]["chunks"]
    assert np.median(rec.commands.chunk_t - rec.commands.obs_t) == pytest.approx(0.151, abs=0.0015)  # as measured
    saved = json.loads((out / "deploy.json").read_text())
    assert saved["settings"]["task"] == "wipe" and saved["safety"]["max_external_force"] == 60.0
    assert ep["source_timing"]["count"] >= 3 and ep["source_timing"]["inference_p50_ms"] > 0  # the policy's own
    assert "episode 1/1" in result.stderr  # the live status line


@pytest.mark.parametrize(("args", "message"), [
    (["--task", "wipe"], "expected a policy"),
    (["--task", "wipe", "--policy", "scripted", "--checkpoint", "runs/x"], "drop --checkpoint"),
    (["--task", "wipe", "--policy", "learned"], "--policy: expected one of scripted"),
    (["--task", "wipe", "--policy", "scripted", "--robot", "ur5"], "--robot: expected one of sim, fr3"),
    (["--task", "wipe", "--server", "tcp://h:1", "--robot", "fr3"], "needs --robot-ip"),
    (["--task", "wipe", "--server", "tcp://h:1", "--robot", "fr3", "--robot-ip", "10.0.0.2"], "--duration"),
    (["--task", "wipe", "--server", "tcp://h:1", "--robot", "fr3", "--robot-ip", "10.0.0.2", "--duration", "5"],
     "--blind"),
])
def test_bad_options_are_refused(args: list[str], message: str) -> None:
    result = CliRunner().invoke(app, ["deploy", *args])
    assert result.exit_code == 2
    assert message in result.stderr


def test_an_unknown_task_is_an_error(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["deploy", "--policy", "scripted", "--task", "juggle", "--no-record", "-q"])
    assert result.exit_code == 1
    assert "unknown task 'juggle'" in result.stderr and "wipe" in result.stderr


def test_ctrl_c_stops_the_episode_and_still_prints_the_json(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def interrupt(self: Any, episode: int, s: LoopStatus) -> None:
        if s.steps == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(deploy_cli._StatusLine, "update", interrupt)
    result = CliRunner().invoke(app, ["deploy", "--policy", "scripted", "--task", "push", "--episodes", "3",
                                      "--out", str(tmp_path / "run")])
    assert result.exit_code == 130
    summary = last_json(result.stdout)
    assert summary["interrupted"] is True and summary["episodes"] == 1
    assert summary["stop_reasons"] == {"interrupted": 1}
    assert summary["episodes_detail"][0]["episode_id"] == "ep000000"  # the interrupted rollout is recorded too


class Still:
    """Holds the TCP where it is (zero relative motion): a stand-in for a served checkpoint."""

    def predict(self, obs: RawObservation) -> np.ndarray:
        chunk = np.zeros((ACTION_HORIZON, ACTION_DIM), np.float32)
        chunk[:, [3, 7]] = 1.0  # rot6d of the identity: the first two columns
        return chunk

    def reset(self, seed: int | None = None) -> None:
        pass


def test_deploy_through_the_inference_server() -> None:
    from polyumi.host.deploy.server import InferenceServer

    with InferenceServer(Still(), port=0) as server:
        summary = run_deploy(DeployOptions(task="push", server=server.url, duration_s=1.0))
    assert summary["policy"] == "server" and summary["stop_reasons"] == {"done": 1}
    assert summary["latency_ms"]["chunks"] >= 3 and summary["store"] is None
    assert summary["source_timing"]["count"] >= 3 and summary["source_timing"]["rtt_p50_ms"] > 0
    assert summary["episodes_detail"][0]["success"] in ("full", "partial", "failure")


def test_summarize_counts_and_percentiles() -> None:
    results = [{"success": "full", "score": 1.0, "stop_reason": "done"},
               {"success": "partial", "score": 0.5, "stop_reason": "done"},
               {"success": "failure", "score": 0.0, "stop_reason": "workspace"}]
    s = summarize(results, [0.1, 0.2, 0.3, 0.4])
    assert s["success"] == {"full": 1, "partial": 1, "failure": 1} and s["mean_score"] == 0.5
    assert s["stop_reasons"] == {"done": 2, "workspace": 1}
    assert s["latency_ms"]["p50"] == 250.0 and s["latency_ms"]["p95"] == pytest.approx(385.0)
    assert summarize([], [])["latency_ms"]["p50"] is None


def test_options_are_validated() -> None:
    with pytest.raises(DeployError, match="--episodes"):
        DeployOptions(task="wipe", policy="scripted", episodes=0)
    with pytest.raises(DeployError, match="--policy scripted needs the simulated task"):
        DeployOptions(task="wipe", policy="scripted", robot="fr3", robot_ip="1.2.3.4", blind=True, duration_s=1.0)


def test_the_root_help_lists_deploy_and_serve() -> None:
    result = CliRunner().invoke(app, ["--help"])
    assert result.exit_code == 0
    assert "deploy" in result.output and "serve" in result.output


def test_deploy_on_the_real_arm_backend_against_franky_sim(tmp_path: Path) -> None:
    """`--robot fr3 --blind` through FrankyArm + FrankaHand, talking libfranka's protocol to franky-sim on
    loopback, with the policy behind the inference server: the same loop, recorded like a simulated rollout."""
    pytest.importorskip("franky", reason="the FR3 backend needs franky-control")
    pytest.importorskip("franky_sim", reason="the franky-sim simulator is not installed")
    from polyumi.host.deploy.server import InferenceServer
    from polyumi.learning.store import EpisodeStore

    from .franky_support import franky_sim_server

    asked: list[str] = []
    with franky_sim_server() as sim, InferenceServer(Still(), port=0) as server:
        summary = run_deploy(DeployOptions(task="wipe", robot="fr3", robot_ip=sim.host, blind=True, robot_rt=False,
                                           server=server.url, duration_s=1.0, out=tmp_path / "run",
                                           scene="lab-table-a"), confirm=asked.append)
    assert len(asked) == 1 and "press Enter to start episode 1" in asked[0]  # before the homing move
    assert summary["robot"] == "fr3" and summary["stop_reasons"] == {"done": 1}
    assert summary["latency_ms"]["chunks"] >= 3 and summary["latency_ms"]["p50"] > 0  # real time passes
    ep = EpisodeStore(tmp_path / "run" / "rollouts.zarr").episode(0)
    assert ep.meta.provenance["robot"] == "fr3" and ep.meta.provenance["blind"] is True
    assert ep.meta.success is None and len(ep.pose_t) > 50
    assert ep.meta.scene == "lab-table-a"
    assert np.asarray(ep.pose[0])[:3, 3] == pytest.approx([0.307, 0.0, 0.46], abs=0.03)  # homed to HOME_Q


@pytest.mark.slow
def test_deploy_a_trained_checkpoint(tmp_path: Path) -> None:
    """`--checkpoint RUN_DIR`: load_policy on the twin's real observations (320×240 wrist, 288×162 tactile,
    16 kHz audio). A one-step policy predicts nonsense, which the safety filter must stop, not execute."""
    pytest.importorskip("torch")
    from polyumi.learning.store import EpisodeStore
    from polyumi.learning.synth import synth_store
    from polyumi.learning.train.config import load_config
    from polyumi.learning.train.loop import train

    store = synth_store(tmp_path / "wipe.zarr", kind="wipe", episodes=2, seconds=1.0, seed=0, image_hw=(64, 64))
    cfg = load_config(None, ["preset=tiny", "data.batch_size=4", "data.num_workers=0", "optim.warmup_steps=1",
                             "log_every=1", "val_every=0", "max_steps=1", "data.val_fraction=0.5"], policy="vista")
    run = train(cfg, store, tmp_path / "run").run_dir
    result = CliRunner().invoke(app, ["deploy", "--checkpoint", str(run), "--task", "wipe", "--duration", "0.6",
                                      "--device", "cpu", "--out", str(tmp_path / "out"), "-q"])
    assert result.exit_code == 0, result.output
    summary = last_json(result.stdout)
    assert summary["policy"] == "checkpoint" and summary["episodes"] == 1
    assert summary["stop_reasons"].keys() <= {"done", "jump", "workspace", "speed", "external_force", "joint_limit"}
    ep = EpisodeStore(tmp_path / "out" / "rollouts.zarr").episode(0)
    assert ep.meta.provenance["step"] == 1 and ep.meta.provenance["checkpoint"].endswith("latest.pt")


@pytest.mark.parametrize("args", [["--task", "juggle", "--policy", "scripted"],
                                  ["--task", "wipe", "--server", "http://x:1"]])
def test_bad_input_is_refused_before_anything_is_created(tmp_path: Path, args: list[str]) -> None:
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["deploy", *args, "--out", str(out), "-q"])
    assert result.exit_code == 1, result.output
    assert "error:" in result.stderr
    assert not out.exists()


def test_a_store_without_episodes_is_removed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(opts: DeployOptions, stack: Any) -> Any:
        raise DeployError("the policy failed to load")

    monkeypatch.setattr(deploy_cli, "_shared_source", broken)
    out = tmp_path / "run"
    with pytest.raises(DeployError, match="failed to load"):
        run_deploy(DeployOptions(task="push", policy="scripted", out=out))
    assert not out.exists()


def test_a_safety_file_is_validated_and_recorded(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[safety]\nmax_external_forc = 50\n")
    result = CliRunner().invoke(app, ["deploy", "--policy", "scripted", "--task", "push", "--safety", str(bad),
                                      "--out", str(tmp_path / "x"), "-q"])
    assert result.exit_code == 1 and "did you mean 'max_external_force'" in result.stderr
    assert not (tmp_path / "x").exists()
    assert deploy_cli.load_safety(None).table_z_limit == 0.005
    good = tmp_path / "good.toml"
    good.write_text("table_z_limit = 0.004\nmax_external_force = 55.0\nworkspace_max = [0.8, 0.45, 0.7]\n")
    cfg = deploy_cli.load_safety(good)
    assert cfg.table_z_limit == 0.004 and cfg.max_external_force == 55.0 and cfg.workspace_max[2] == 0.7


def test_rollouts_train_with_the_default_split(tmp_path: Path) -> None:
    """Every rollout is its own layout (scene ROBOT-TASK-seedSEED), so `polyumi train` splits the recording by
    scene as it would a demonstration store; the safety file is recorded in deploy.json."""
    pytest.importorskip("torch")
    from polyumi.learning.store import EpisodeStore

    safety = tmp_path / "safety.toml"
    safety.write_text("[safety]\nmax_external_force = 55.0\n")
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["deploy", "--policy", "scripted", "--task", "push", "--episodes", "2",
                                      "--duration", "0.5", "--out", str(out), "--seed", "7", "--safety",
                                      str(safety), "-q"])
    assert result.exit_code == 0, result.output
    store = EpisodeStore(out / "rollouts.zarr")
    assert [store.episode(i).meta.scene for i in range(2)] == ["sim-push-seed7", "sim-push-seed8"]
    saved = json.loads((out / "deploy.json").read_text())
    assert saved["safety"]["max_external_force"] == 55.0 and saved["settings"]["safety_file"] == str(safety)
    train = CliRunner().invoke(app, ["train", "--policy", "vista", "--preset", "tiny", "--dataset",
                                     str(out / "rollouts.zarr"), "--out", str(tmp_path / "train"),
                                     "--set", "max_steps=1", "--set", "data.num_workers=0", "--set",
                                     "data.batch_size=2", "--set", "val_every=0", "--set", "log_every=1",
                                     "--set", "optim.warmup_steps=1"])
    assert train.exit_code == 0, train.output
    assert (tmp_path / "train" / "checkpoints" / "latest.pt").exists()


def test_the_real_arm_options_are_validated() -> None:
    from polyumi.host.sim.scene import HOME_Q

    assert pytest.approx(HOME_Q) == deploy_cli.HOME_Q  # the fr3 default start posture is the twin's
    with pytest.raises(DeployError, match="--scene names a real arm's layout"):
        DeployOptions(task="wipe", policy="scripted", scene="lab-a")
    with pytest.raises(DeployError, match="--home-q: expected 7"):
        DeployOptions(task="wipe", policy="scripted", home_q=(0.0, 1.0))
    assert deploy_cli._parse_q("0,-0.7,0,-2.3,0,1.5,0.7")[1] == -0.7
    with pytest.raises(DeployError, match="--home-q"):
        deploy_cli._parse_q("a,b")
