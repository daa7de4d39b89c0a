"""`polyumi train` and `polyumi dataset synth` end to end (typer's CliRunner and a real subprocess)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from polyumi.learning.cli import dataset_app, train_cmd

REPO = Path(__file__).resolve().parents[2]
TINY = ["--preset", "tiny", "--set", "data.batch_size=4", "--set", "data.num_workers=0", "--set", "max_steps=2",
        "--set", "log_every=1", "--set", "val_every=0", "--set", "data.val_fraction=0.3", "--no-progress"]


def make_app() -> typer.Typer:
    """The commands as polyumi/cli.py registers them (train at the root, synth under `dataset`)."""
    app = typer.Typer()
    app.command("train")(train_cmd)
    app.add_typer(dataset_app, name="dataset")
    return app


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "wipe.zarr"
    result = CliRunner().invoke(make_app(), ["dataset", "synth", "--out", str(out), "--kind", "wipe",
                                             "--episodes", "3", "--seconds", "1.5", "--seed", "2"])
    assert result.exit_code == 0, result.output
    assert f"wrote 3 wipe episodes of 1.5 s to {out}" in result.stdout
    return out


def run_train(*args: str) -> tuple[int, str, str]:
    result = CliRunner().invoke(make_app(), ["train", *args])
    return result.exit_code, result.stdout, result.stderr


def test_train_end_to_end(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    code, stdout, stderr = run_train("--policy", "vista", "--dataset", str(store), "--out", str(out), *TINY)
    assert code == 0, stderr
    assert "trained to step 2 (2 this run" in stdout and f"checkpoint: {out / 'checkpoints' / 'latest.pt'}" in stdout
    config = json.loads((out / "config.json").read_text())
    assert config["preset"] == "tiny" and config["max_steps"] == 2 and config["model"]["d_model"] == 64
    # The same command again resumes (nothing left to do), and a longer max_steps continues.
    code, stdout, _ = run_train("--policy", "vista", "--dataset", str(store), "--out", str(out), *TINY,
                                "--set", "max_steps=3")
    assert code == 0 and "trained to step 3 (1 this run" in stdout


def test_config_file_and_progress_bar(store: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[optim]\nlr_head = 5e-4\n")
    out = tmp_path / "run"
    code, _, stderr = run_train("--policy", "dp", "--dataset", str(store), "--out", str(out), "--config", str(cfg),
                                *TINY[:-1], "--progress")
    assert code == 0, stderr
    assert "train" in stderr and "samples/s" in stderr  # the rich bar (forced on; stderr is not a terminal here)
    assert json.loads((out / "config.json").read_text())["optim"]["lr_head"] == 5e-4


@pytest.mark.parametrize(("args", "message"), [
    (["--policy", "vista", "--dataset", "{tmp}/missing.zarr"], "--dataset {tmp}/missing.zarr: no such episode store"),
    (["--policy", "vista", "--set", "optim.lrhead=1"], "optim.lrhead: unknown key; did you mean 'lr_head'"),
    (["--policy", "vista", "--set", "nonsense"], "expected key=value"),
    (["--policy", "transformer"], "policy: expected one of ['dp', 'vista'], got 'transformer'"),
    (["--policy", "vista", "--preset", "huge"], "preset: expected one of"),
    (["--policy", "vista", "--config", "{tmp}/none.toml"], "no such file"),
])
def test_errors_exit_non_zero_naming_the_problem(store: Path, tmp_path: Path, args: list[str], message: str) -> None:
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    if "--dataset" not in args:
        args += ["--dataset", str(store)]
    code, _, stderr = run_train(*args, "--out", str(tmp_path / "run"), "--no-progress")
    assert code == 1
    assert message.replace("{tmp}", str(tmp_path)) in " ".join(stderr.split())
    assert not (tmp_path / "run").exists()


def test_existing_run_with_another_config_needs_force(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    base = ["--policy", "vista", "--dataset", str(store), "--out", str(out), *TINY]
    assert run_train(*base)[0] == 0
    code, _, stderr = run_train(*base, "--set", "seed=9")
    assert code == 1 and "different config (seed: 0 -> 9)" in stderr and "--force" in stderr
    code, stdout, stderr = run_train(*base, "--set", "seed=9", "--force")
    assert code == 0, stderr
    assert "trained to step 2 (2 this run" in stdout and json.loads((out / "config.json").read_text())["seed"] == 9


def test_synth_refuses_bad_kind_and_existing_path(tmp_path: Path) -> None:
    app = make_app()
    result = CliRunner().invoke(app, ["dataset", "synth", "--out", str(tmp_path / "x"), "--kind", "juggling"])
    assert result.exit_code == 1 and "--kind: expected one of wipe, audio-cue" in result.stderr
    result = CliRunner().invoke(app, ["dataset", "synth", "--out", str(tmp_path)])
    assert result.exit_code == 1 and "already exists" in result.stderr


def test_the_command_module_imports_no_torch() -> None:
    """`polyumi` also runs on the gripper's Pi, without torch: the command module stays light."""
    code = "import sys, polyumi.learning.cli; sys.exit(1 if {'torch', 'zarr', 'cv2'} & set(sys.modules) else 0)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


@pytest.mark.slow
def test_python_dash_m_polyumi_train(store: Path, tmp_path: Path) -> None:
    from polyumi import cli

    names = {c.name or (c.callback.__name__ if c.callback else "") for c in cli.app.registered_commands}
    if "train" not in names:
        pytest.skip("polyumi/cli.py does not register `train` yet (the lead does)")
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "polyumi", "train", "--policy", "vista", "--dataset", str(store),
                           "--out", str(out), *TINY], capture_output=True, text=True, cwd=REPO, env=env, timeout=300,
                          check=False)
    assert proc.returncode == 0, proc.stderr
    assert "trained to step 2" in proc.stdout and (out / "checkpoints" / "latest.pt").is_file()
    assert "resolved config" in proc.stderr  # log lines (stderr is not a terminal: no bar)
