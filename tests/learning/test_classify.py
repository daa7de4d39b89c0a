"""Object-property classification: the scene split, the modality pipeline on a store whose labels only tactile
and audio carry, determinism, the command's outputs and its errors."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch
import typer
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from polyumi.learning.classify import (
    ClassifierConfig,
    ClassifierReport,
    ObjectClassifier,
    SampleSet,
    _labelled_episodes,
    build_samples,
    fit_audio_normalizer,
    resolve_device,
    sample_times,
    split_scenes,
    train_classifier,
    train_seed,
)
from polyumi.learning.classify_cli import train_classifier_cmd
from polyumi.learning.classify_render import confusion_image_size, confusion_png, render_confusion
from polyumi.learning.data.normalize import Normalizer
from polyumi.learning.errors import ConfigError, DatasetError, StoreError
from polyumi.learning.store.reader import EpisodeStore
from polyumi.learning.synth import synth_store

CLASSES, SCENES = 3, 6


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    """Tiny convs gain nothing from a second thread, and on a busy 2-core machine two spinning threads per
    process make a 5 s run take a minute."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def objects(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """3 classes x 6 scenes, one episode each; the label is in the tactile imprint and the impact sound only."""
    path = tmp_path_factory.mktemp("cls") / "objects"
    yield synth_store(path, kind="objects", episodes=CLASSES * SCENES, seconds=3.0, seed=0, image_hw=(48, 48),
                      classes=CLASSES, scenes_per_class=SCENES)


def tiny(store: Path, **kw: Any) -> ClassifierConfig:
    base: dict[str, Any] = {"preset": "tiny", "seeds": (0, 1), "save_checkpoints": False, "device": "cpu"}
    base.update(kw)
    return ClassifierConfig(dataset=store, **base)


def scenes_of(report: ClassifierReport, part: str) -> set[str]:
    return {s for scenes in report.split["scenes"][part].values() for s in scenes}


def app() -> typer.Typer:
    a = typer.Typer()
    a.command()(train_classifier_cmd)
    return a


# ------------------------------------------------------------------------------------------------------ the split


def test_split_paper_layout_one_class_per_scene() -> None:
    """The tactile-shape split: 27 scenes per class, 7 held out per class, 20 train, none shared."""
    eps = [(f"{c}-{s}-{k}", c, f"{c}-scene{s}") for c in "ABCDE" for s in range(27) for k in range(2)]
    split = split_scenes(eps, test_scenes=7, val_scenes=0, seed=3)
    for c in "ABCDE":
        assert len(split.scenes["test"][c]) == 7
        assert len(split.scenes["train"][c]) == 20
        assert split.scenes["val"][c] == []
    assert len(split.test) == 5 * 7 * 2 and len(split.train) == 5 * 20 * 2 and split.val == []
    assert not set(split.train) & set(split.test)
    # the default fraction gives the same 7 of 27
    default = split_scenes(eps, val_scenes=0, seed=3)
    assert all(len(v) == 7 for v in default.scenes["test"].values())


def test_split_shared_scenes_go_whole() -> None:
    """Scenes holding every class: whole scenes go to one split, so no background is seen in train and test."""
    eps = [(f"e{c}{s}", c, f"scene{s}") for c in "xyz" for s in range(10)]
    split = split_scenes(eps, test_fraction=0.2, val_fraction=0.25, seed=1)
    test_scenes = {s for v in split.scenes["test"].values() for s in v}
    val_scenes = {s for v in split.scenes["val"].values() for s in v}
    train_scenes = {s for v in split.scenes["train"].values() for s in v}
    assert len(test_scenes) == 2 and len(val_scenes) == 2 and len(train_scenes) == 6
    assert not (test_scenes & train_scenes) and not (test_scenes & val_scenes) and not (val_scenes & train_scenes)
    assert len(split.test) == 2 * 3  # every class of each test scene


def test_split_is_seeded() -> None:
    eps = [(f"e{c}{s}", c, f"{c}{s}") for c in "ab" for s in range(12)]
    a, b = split_scenes(eps, seed=0), split_scenes(eps, seed=0)
    assert a.test == b.test and a.val == b.val
    assert any(split_scenes(eps, seed=k).test != a.test for k in range(1, 5))


def test_split_too_few_scenes_names_the_class() -> None:
    eps = [("a0", "a", "s0"), ("a1", "a", "s1"), ("a2", "a", "s2"), ("b0", "b", "t0"), ("b1", "b", "t1")]
    with pytest.raises(DatasetError, match=r"class 'b' has 2 scene\(s\).*1 test \+ 1 validation"):
        split_scenes(eps, test_scenes=1, val_scenes=1)
    split_scenes(eps, test_scenes=1, val_scenes=0)  # fits without validation


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from("abc"), st.integers(0, 14)), min_size=1, max_size=60),
       st.integers(0, 2**16), st.sampled_from([None, 0.0, 0.3]))
def test_split_never_shares_a_scene(pairs: list[tuple[str, int]], seed: int, vf: float | None) -> None:
    eps = [(f"e{i}", label, f"s{scene}") for i, (label, scene) in enumerate(pairs)]
    try:
        split = split_scenes(eps, seed=seed, val_fraction=vf)
    except DatasetError:
        return  # too few scenes for some class: refused, which is the other outcome allowed
    scene_of = {eid: scene for eid, _, scene in eps}
    parts = [{scene_of[e] for e in part} for part in (split.train, split.val, split.test)]
    assert not (parts[0] & parts[1]) and not (parts[0] & parts[2]) and not (parts[1] & parts[2])
    assert sorted(split.train + split.val + split.test) == sorted(scene_of)
    labels = {label for _, label, _ in eps}
    label_of = {eid: label for eid, label, _ in eps}
    assert {label_of[e] for e in split.train} == labels
    assert {label_of[e] for e in split.test} == labels


# -------------------------------------------------------------------------------------------- the whole pipeline


def test_samples_are_taken_while_grasping(objects: Path) -> None:
    store = EpisodeStore(objects)
    ep = store.episode(0)
    times = sample_times(ep, 6)
    contact = ep.meta.provenance["synth"]["contact_s"]
    assert times.shape == (6,) and np.all(np.diff(times) > 0)
    assert times[0] > contact and times[-1] < ep.duration_s  # the closed-gripper span, after the contact
    everything = sample_times(ep, 6, phase="all")
    assert everything[0] < contact


@pytest.mark.slow
@pytest.mark.parametrize(("modality", "low", "high"), [("tactile", 0.9, 1.0), ("audio", 0.9, 1.0),
                                                        ("wrist", 0.0, 0.6)])
def test_modality_carries_the_label_on_held_out_scenes(objects: Path, modality: str, low: float, high: float) -> None:
    """Tactile and audio see the object's class and learn it on unseen scenes; the wrist camera does not see it
    (the same grey box for every class), so it stays near chance (1/3): the split and the pipeline are real."""
    report = train_classifier(tiny(objects, modalities=(modality,)))
    assert low <= report.accuracy_mean <= high, (modality, report.accuracies)
    assert len(report.accuracies) == 2 and report.chance == pytest.approx(1 / 3)
    assert not scenes_of(report, "train") & scenes_of(report, "test")
    assert not scenes_of(report, "val") & scenes_of(report, "test")
    assert report.selection == "best validation accuracy"
    assert report.n_test == 2 * CLASSES * 6  # 2 test scenes x 3 classes x 6 samples
    assert sum(map(sum, report.confusion)) == 2 * report.n_test


@pytest.mark.slow
def test_same_seed_same_result(objects: Path, tmp_path: Path) -> None:
    before = torch.random.get_rng_state()
    cfg = tiny(objects, modalities=("tactile", "audio"), seeds=(5,), epochs=2, out=tmp_path / "a",
               save_checkpoints=True)
    a = train_classifier(cfg)
    assert torch.equal(torch.random.get_rng_state(), before)  # the caller's RNG is left alone
    b = train_classifier(tiny(objects, modalities=("tactile", "audio"), seeds=(5,), epochs=2, out=tmp_path / "b",
                              save_checkpoints=True))
    assert a.seeds[0].history == b.seeds[0].history
    assert a.seeds[0].confusion == b.seeds[0].confusion
    sa = torch.load(tmp_path / "a" / "checkpoints" / "seed_5.pt", weights_only=True)
    sb = torch.load(tmp_path / "b" / "checkpoints" / "seed_5.pt", weights_only=True)
    assert all(torch.equal(sa["model"][k], sb["model"][k]) for k in sa["model"])
    c = train_classifier(tiny(objects, modalities=("tactile", "audio"), seeds=(6,), epochs=2))
    assert c.seeds[0].history != a.seeds[0].history  # another seed really is another run


def test_command_outputs_episode_unit(objects: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = CliRunner().invoke(app(), ["--dataset", str(objects), "--out", str(out), "--modalities", "audio,tactile",
                                        "--unit", "episode", "--seeds", "0,1", "--epochs", "2", "--preset", "tiny",
                                        "--test-scenes", "2", "--val-scenes", "1", "--device", "cpu", "-q"])
    assert result.exit_code == 0, result.output
    lines = result.stdout.strip().splitlines()
    assert lines[0].startswith("seed 0: test accuracy") and lines[1].startswith("seed 1: test accuracy")
    assert any(line.startswith("accuracy: ") and "±" in line for line in lines)
    summary = json.loads(lines[-1])
    assert summary["unit"] == "episode" and summary["modalities"] == ["audio", "tactile"]
    assert summary["n_test"] == 2 * CLASSES  # one prediction per test episode
    assert summary["seeds"] == [0, 1] and len(summary["accuracies"]) == 2
    assert summary["accuracy_mean"] == pytest.approx(np.mean(summary["accuracies"]), abs=1e-5)
    assert summary["accuracy_std"] == pytest.approx(np.std(summary["accuracies"], ddof=1), abs=1e-5)
    assert summary["classes"] == ["circle", "flat", "square"]
    report = json.loads((out / "report.json").read_text())
    assert report["accuracy_mean"] == pytest.approx(summary["accuracy_mean"], abs=1e-5)
    assert len(report["seeds"]) == 2 and report["seeds"][0]["history"]
    confusion = json.loads((out / "confusion.json").read_text())
    assert confusion["classes"] == summary["classes"]
    assert np.array(confusion["counts"]).sum() == 2 * 2 * CLASSES
    assert np.allclose(np.array(confusion["row_normalized"]).sum(axis=1), 1.0)
    config = json.loads((out / "config.json").read_text())
    assert config["unit"] == "episode" and config["epochs"] == 2 and config["image_size"] == 32
    png = cv2.imread(str(out / "confusion.png"))
    assert png is not None and png.shape == (*confusion_image_size(CLASSES), 3)
    assert (out / "checkpoints" / "seed_1.pt").exists()


# ---------------------------------------------------------------------------------------------------- the picture


def test_confusion_png_layout() -> None:
    assert confusion_image_size(3) == (334, 510)
    assert confusion_image_size(5) == (494, 590)
    img = render_confusion([[5, 0, 0], [1, 4, 0], [0, 0, 0]], ["flat", "a very long class name indeed", "N"], "t")
    assert img.shape == (334, 510, 3) and img.dtype == np.uint8
    x0, y0, cell = 26 + 150, 34 + 22 + 24, 80
    full = img[y0 + 8, x0 + cell // 2]  # row 0 col 0: 100 % of its row -> dark
    empty = img[y0 + 8, x0 + cell + cell // 2]  # row 0 col 1: 0 % -> white
    assert int(full.sum()) < 300 and int(empty.sum()) == 3 * 255
    assert tuple(img[y0 + 2, x0 + 10]) == (40, 170, 40)  # the green outline of a correct-prediction cell
    ok, buf = cv2.imencode(".png", img)
    decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    assert ok and decoded is not None and np.array_equal(decoded, img)


# ---------------------------------------------------------------------------------------------------- the errors


def test_no_labels_is_a_clear_error(tmp_path: Path) -> None:
    store = synth_store(tmp_path / "wipe", kind="wipe", episodes=2, seconds=1.5, image_hw=(16, 16))
    with pytest.raises(DatasetError, match=r"none of its 2 episode\(s\) has a label"):
        train_classifier(tiny(store))


def test_too_few_scenes_is_a_clear_error(objects: Path) -> None:
    with pytest.raises(DatasetError, match=r"class '\w+' has 6 scene\(s\)"):
        train_classifier(tiny(objects, test_scenes=5, val_scenes=1))


@pytest.mark.parametrize(("kw", "message"), [
    ({"modalities": ("tactile", "sound")}, "unknown modality 'sound'"),
    ({"modalities": ()}, "modalities: expected one or more"),
    ({"unit": "scene"}, "unit: expected frame or episode"),
    ({"test_scenes": 2, "test_fraction": 0.2}, "at most one"),
    ({"val_fraction": 1.0}, r"val_fraction: expected a fraction in \[0, 1\)"),
    ({"seeds": ()}, "seeds: expected one or more"),
    ({"width": 12}, "width: expected a positive multiple of 8"),
    ({"preset": "huge"}, "preset: expected full or tiny"),
    ({"device": "tpu"}, "device: expected auto, cpu"),
    ({"test_scenes": True}, "test_scenes: expected an integer, got True"),
    ({"val_scenes": False}, "val_scenes: expected an integer, got False"),
    ({"split_seed": True}, "split_seed: expected an integer"),
    ({"epochs": True}, "epochs: expected a positive integer"),
    ({"seeds": (0, True)}, "seeds: expected one or more integers"),
    ({"val_fraction": False}, "val_fraction: expected a number"),
    ({"dropout": True}, "dropout: expected a number"),
    ({"augment": "yes"}, "augment: expected true or false"),
])
def test_config_errors(kw: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        ClassifierConfig(dataset="x", **kw)


def test_config_resolves_the_preset() -> None:
    full = ClassifierConfig(dataset="x", modalities="tactile, audio")  # type: ignore[arg-type]
    assert full.modalities == ("tactile", "audio") and full.epochs == 120 and full.image_size == 224
    assert ClassifierConfig(dataset="x", preset="tiny", epochs=3).hyper.epochs == 3


def test_command_errors_exit_nonzero(objects: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    bad = runner.invoke(app(), ["--dataset", str(objects), "--out", str(tmp_path / "o"), "--modalities", "smell"])
    assert bad.exit_code == 1 and "unknown modality 'smell'" in bad.output
    missing = runner.invoke(app(), ["--dataset", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert missing.exit_code == 1 and "no episode store there" in missing.output
    with pytest.raises(StoreError):
        train_classifier(tiny(tmp_path / "nope"))


def test_command_module_imports_no_torch() -> None:
    """`polyumi` also runs on the gripper's Pi, which has no torch: the command module must stay light."""
    code = ("import sys, polyumi.learning.classify_cli; "
            "heavy = [m for m in ('torch', 'cv2', 'zarr', 'numpy') if m in sys.modules]; "
            "assert not heavy, heavy")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# ------------------------------------------------------------------------------------ selection and small pieces


def _tiny_sets(store: Path, modalities: tuple[str, ...]) -> tuple[ClassifierConfig, int, SampleSet, SampleSet,
                                                                    SampleSet]:
    cfg = tiny(store, modalities=modalities, epochs=4, seeds=(0,))
    h = cfg.hyper
    st = EpisodeStore(store)
    episodes, _ = _labelled_episodes(st)
    classes = sorted({label for _, label, _ in episodes})
    labels = {eid: classes.index(label) for eid, label, _ in episodes}
    split = split_scenes(episodes, seed=cfg.split_seed)
    sets = [build_samples(st, ids, labels, modalities, h.image_size, h.samples_per_episode)
            for ids in (split.train, split.val, split.test)]
    return cfg, len(classes), sets[0], sets[1], sets[2]


@pytest.mark.slow
def test_checkpoint_selection_never_looks_at_the_test_split(objects: Path) -> None:
    """Permuting the test labels (and scrambling the test inputs) leaves every epoch's validation accuracy, the
    selected epoch and the selected weights exactly as they were; only the test score moves."""
    cfg, n, train, val, test = _tiny_sets(objects, ("tactile", "audio"))
    norm = fit_audio_normalizer(train.inputs["audio"])
    device = resolve_device("cpu")
    perm = torch.from_numpy(np.random.default_rng(0).permutation(len(test)))
    scrambled = SampleSet(inputs={k: v[perm] for k, v in test.inputs.items()}, labels=(test.labels + 1) % n,
                          episode=test.episode, episode_ids=test.episode_ids, times=test.times)
    a, state_a = train_seed(0, cfg, n, train, val, test, norm, device)
    b, state_b = train_seed(0, cfg, n, train, val, scrambled, norm, device)
    assert [r["val_accuracy"] for r in a.history] == [r["val_accuracy"] for r in b.history]
    assert a.history == b.history and a.best_epoch == b.best_epoch and a.val_accuracy == b.val_accuracy
    assert all(torch.equal(state_a[k], state_b[k]) for k in state_a)
    assert a.confusion != b.confusion  # the test split did change, and was scored


def test_classifier_reads_uint8_images_as_float_over_255() -> None:
    torch.manual_seed(0)
    model = ObjectClassifier(("tactile", "audio"), 3, width=16, hidden=16).eval()
    u8 = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    audio = torch.randn(2, 3, 128, 48)
    with torch.no_grad():
        assert torch.equal(model({"tactile": u8, "audio": audio}), model({"tactile": u8.float() / 255, "audio": audio}))


def test_audio_normalizer_is_the_policies_normalizer() -> None:
    x = torch.randn(40, 3, 128, 48) * torch.tensor([20.0, 2.0, 0.5]).view(1, 3, 1, 1) + torch.tensor(
        [-40.0, 0.0, 1.0]).view(1, 3, 1, 1)
    norm = fit_audio_normalizer(x)
    assert isinstance(norm, Normalizer)
    y = norm.normalize("audio", x)
    assert torch.allclose(y.mean(dim=(0, 2, 3)), torch.zeros(3), atol=1e-3)
    assert torch.allclose(y.std(dim=(0, 2, 3), correction=0), torch.ones(3), atol=1e-3)
    assert Normalizer.from_dict(json.loads(json.dumps(norm.to_dict()))) == norm


class _Ep:
    """Just what sample_times reads."""

    def __init__(self, duration: float, gripper_width: list[float]) -> None:
        self.id = "fake"
        self.duration_s = duration
        self.wrist = self.tactile = type("S", (), {"t": np.array([0.2, 0.3])})()
        self.audio = type("A", (), {"time_of": staticmethod(lambda i: 0.0)})()
        self.gripper_t = np.linspace(0.0, duration, len(gripper_width))
        self.gripper_width = np.array(gripper_width, dtype=np.float32)


def test_sample_times_on_an_empty_span_give_one_time() -> None:
    # an episode that ends with its first frame: a single time, not k copies or a decreasing sequence
    assert sample_times(_Ep(0.2, [0.08, 0.08]), 5, "all").tolist() == [0.2]  # type: ignore[arg-type]
    # closed at one gripper sample only: one time, at that sample
    ep = _Ep(2.0, [0.08, 0.08, 0.08, 0.01, 0.08])
    assert sample_times(ep, 4).tolist() == [1.5]  # type: ignore[arg-type]
    normal = sample_times(ep, 4, "all")  # type: ignore[arg-type]
    assert normal.shape == (4,) and np.all(np.diff(normal) > 0)
    with pytest.raises(ConfigError, match="samples_per_episode"):
        sample_times(ep, 0)  # type: ignore[arg-type]


def test_outputs_are_written_atomically(objects: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    train_classifier(tiny(objects, modalities=("audio",), seeds=(0,), epochs=1, out=out, save_checkpoints=True))
    names = sorted(p.name for p in out.rglob("*"))
    assert names == ["checkpoints", "config.json", "confusion.json", "confusion.png", "report.json", "seed_0.pt"]
    ckpt = torch.load(out / "checkpoints" / "seed_0.pt", weights_only=True)
    assert len(Normalizer.from_dict(ckpt["normalizer"]).meanstd["audio"][0]) == 3
    assert (out / "confusion.png").read_bytes() == confusion_png(
        json.loads((out / "confusion.json").read_text())["counts"], ckpt["classes"],
        _title(json.loads((out / "report.json").read_text())))


def _title(report: dict[str, Any]) -> str:
    return (f"{'+'.join(report['modalities'])} / {report['unit']}: acc {report['accuracy_mean']:.3f} +- "
            f"{report['accuracy_std']:.3f} ({len(report['seeds'])} seeds)")
