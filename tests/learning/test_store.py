"""The episode store: schema, validation with expected-vs-got messages, completeness, appending, versions."""

from __future__ import annotations

import json
import logging
import pickle
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zarr

from polyumi.learning.errors import SchemaError, StoreError
from polyumi.learning.geometry import axis_angle_matrix, make_pose
from polyumi.learning.store import (
    FORMAT,
    SCHEMA_VERSION,
    AudioStream,
    CommandStream,
    EpisodeData,
    EpisodeMeta,
    EpisodeStore,
    EpisodeStoreWriter,
    GripperStream,
    ImageStream,
    PoseStream,
)


def make_episode(seed: int = 0, n_img: int = 12, hw: tuple[int, int] = (20, 24), seconds: float = 1.0) -> EpisodeData:
    rng = np.random.default_rng(seed)
    t_img = np.sort(rng.uniform(0.0, seconds, n_img))
    t_pose = np.linspace(0.0, seconds, 21)
    rot = axis_angle_matrix(np.array([[0.0, 0.0, 1.0]] * 21), np.linspace(0.0, 0.5, 21))
    return EpisodeData(
        wrist=ImageStream(rng.integers(0, 256, (n_img, *hw, 3), dtype=np.uint8), t_img),
        tactile=ImageStream(
            rng.integers(0, 256, (n_img + 1, 16, 16, 3), dtype=np.uint8), np.linspace(0.01, seconds, n_img + 1)
        ),
        audio=AudioStream(rng.integers(-3000, 3000, int(seconds * 16000), dtype=np.int16), t0=0.004),
        pose=PoseStream(t_pose, make_pose(rot, rng.standard_normal((21, 3)) * 0.1)),
        gripper=GripperStream(np.linspace(0.0, seconds, 11), np.linspace(0.08, 0.02, 11)),
        meta=EpisodeMeta(task="test", label="a", scene="s1", success=True, quality={"sync_err_ms": 1.5},
                         provenance={"session": "x", "digest": "abc"}),
    )


def test_round_trip_layout_and_attrs(tmp_path: Path) -> None:
    ep = make_episode()
    with EpisodeStoreWriter(tmp_path / "s") as w:
        eid = w.add(ep)
    assert eid == "ep000000"
    st = EpisodeStore(tmp_path / "s")
    assert st.schema_version == SCHEMA_VERSION == 1
    assert st.attrs["format"] == FORMAT and str(st.attrs["created_by"]).startswith("polyumi")
    assert st.ids() == ["ep000000"] and len(st) == 1
    got = st.episode(0)
    assert got.id == "ep000000" and st.episode("ep000000").id == "ep000000"
    np.testing.assert_array_equal(got.wrist[:], ep.wrist.frames)
    np.testing.assert_array_equal(got.tactile[:], ep.tactile.frames)
    np.testing.assert_array_equal(got.wrist.t, ep.wrist.t)
    np.testing.assert_array_equal(got.audio.pcm[:], ep.audio.pcm)
    np.testing.assert_array_equal(got.pose, ep.pose.matrix)
    np.testing.assert_array_equal(got.gripper_width, ep.gripper.width)
    assert got.audio.rate == 16000 and got.audio.t0 == 0.004
    assert got.meta == ep.meta
    assert got.duration_s == pytest.approx(0.004 + 15999 / 16000)  # the last audio sample is the latest
    # on disk: zarr v3, one frame per chunk, zstd-compressed uint8; float64 times
    root: Any = zarr.open_group(str(tmp_path / "s"), mode="r", zarr_format=3)
    frames = root["episodes/ep000000/wrist/frames"]
    assert frames.chunks == (1, 20, 24, 3) and frames.dtype == np.uint8
    assert any("Zstd" in type(c).__name__ for c in frames.compressors)
    assert root["episodes/ep000000/pose/matrix"].dtype == np.float64
    assert root["episodes/ep000000/gripper/width"].dtype == np.float32
    assert root["episodes/ep000000/audio/pcm"].dtype == np.int16
    attrs = dict(root["episodes/ep000000"].attrs)
    assert attrs["complete"] is True and len(attrs["uid"]) == 32
    assert json.loads((tmp_path / "s" / "zarr.json").read_text())["zarr_format"] == 3


def test_appending_and_ids(tmp_path: Path) -> None:
    with EpisodeStoreWriter(tmp_path / "s") as w:
        w.add(make_episode(0))
        w.add(make_episode(1), episode_id="custom-1")
    with EpisodeStoreWriter(tmp_path / "s") as w:
        assert w.add(make_episode(2)) == "ep000002"
        with pytest.raises(StoreError, match="already exists"):
            w.add(make_episode(3), episode_id="custom-1")
        with pytest.raises(StoreError, match="episode id: expected"):
            w.add(make_episode(3), episode_id="../evil")
    st = EpisodeStore(tmp_path / "s")
    assert st.ids() == ["custom-1", "ep000000", "ep000002"]
    assert [e.id for e in st] == st.ids()
    with pytest.raises(StoreError, match="no complete episode"):
        st.episode("nope")
    with pytest.raises(StoreError, match="index expected"):
        st.episode(3)
    w2 = EpisodeStoreWriter(tmp_path / "s")
    w2.close()
    with pytest.raises(StoreError, match="closed"):
        w2.add(make_episode(4))


def _with(ep: EpisodeData, **changes: Any) -> dict[str, Any]:
    d = {k: getattr(ep, k) for k in ("wrist", "tactile", "audio", "pose", "gripper", "meta")}
    d.update(changes)
    return d


def test_validation_says_expected_and_got() -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, 8, 8, 3), dtype=np.uint8)
    increasing = r"wrist\.t: expected strictly increasing times, got t\[1\]=0\.5 then t\[2\]=0\.5"
    with pytest.raises(StoreError, match=increasing):
        ImageStream(frames, np.array([0.0, 0.5, 0.5]), name="wrist")
    with pytest.raises(StoreError, match=r"pose\.t: expected strictly increasing"):
        PoseStream(np.array([0.0, 0.0]), np.stack([np.eye(4)] * 2))
    with pytest.raises(StoreError, match="expected dtype uint8 RGB, got float32"):
        ImageStream(frames.astype(np.float32), np.arange(3.0))
    with pytest.raises(StoreError, match=r"expected \(N>=1, H, W, 3\) RGB, got shape \(3, 8, 8\)"):
        ImageStream(frames[..., 0], np.arange(3.0))
    with pytest.raises(StoreError, match=r"expected shape \(3,\) matching the samples, got \(2,\)"):
        ImageStream(frames, np.arange(2.0))
    with pytest.raises(StoreError, match="expected finite times"):
        ImageStream(frames, np.array([0.0, np.nan, 1.0]))
    scaled = make_pose(np.eye(3) * 1.01, np.zeros(3))[None]
    with pytest.raises(StoreError, match=r"pose\.matrix\[0\]: expected a rigid transform .* got error 0\.0"):
        PoseStream(np.zeros(1), scaled)
    reflection = make_pose(np.diag([1.0, 1.0, -1.0]), np.zeros(3))[None]
    with pytest.raises(StoreError, match="det \\+1"):
        PoseStream(np.zeros(1), reflection)
    with pytest.raises(StoreError, match=r"expected \(N>=1, 4, 4\), got \(2, 3, 3\)"):
        PoseStream(np.zeros(2), np.zeros((2, 3, 3)))
    with pytest.raises(StoreError, match=r"expected 16000 Hz .* got 44100"):
        AudioStream(np.zeros(10, np.int16), rate=44100)
    with pytest.raises(StoreError, match=r"expected float samples in \[-1, 1\], got peak 2"):
        AudioStream(np.array([0.0, 2.0], np.float32))
    with pytest.raises(StoreError, match="expected int16 or float"):
        AudioStream(np.zeros(4, np.int32))
    with pytest.raises(StoreError, match=r"expected metres in \[-0\.01, 0\.5\], got \[20, 80\]"):
        GripperStream(np.arange(2.0), np.array([80.0, 20.0]))  # millimetres by mistake
    with pytest.raises(StoreError, match=r"meta\.task: expected a non-empty string"):
        EpisodeMeta(task="")
    with pytest.raises(StoreError, match=r"episode\.meta: expected EpisodeMeta, got dict"):
        EpisodeData(**_with(make_episode(), meta={"task": "x"}))
    with pytest.raises(StoreError, match="anchors"):
        AudioStream(np.zeros(10, np.int16), anchors=np.array([[0.0, 0.0], [0.0, 1.0]]))
    a = AudioStream(np.array([-1.0, 0.0, 0.5, 1.0], np.float32))  # floats are stored as int16
    assert a.pcm.dtype == np.int16 and a.pcm.tolist() == [-32768, 0, 16384, 32767]  # x·32768, clipped
    np.testing.assert_array_equal(a.pcm[1:3] / np.float32(32768.0), [0.0, 0.5])  # read back exactly (÷32768)


def test_incomplete_episodes_are_skipped_with_a_warning_and_overwritten(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with EpisodeStoreWriter(tmp_path / "s") as w:
        w.add(make_episode(0))
        w.add(make_episode(1))
    g: Any = zarr.open_group(str(tmp_path / "s"), mode="r+", zarr_format=3)
    g["episodes/ep000001"].attrs["complete"] = False  # as if the writer died before the final attr
    with caplog.at_level(logging.WARNING, logger="polyumi.learning.store.reader"):
        st = EpisodeStore(tmp_path / "s")
    assert st.ids() == ["ep000000"]
    assert "skipping incomplete episode ep000001" in caplog.text
    with EpisodeStoreWriter(tmp_path / "s") as w:
        assert w.add(make_episode(5), episode_id="ep000001") == "ep000001"
    assert EpisodeStore(tmp_path / "s").ids() == ["ep000000", "ep000001"]


def test_complete_is_written_last(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A failure in the middle of an episode leaves it incomplete (readers skip it), not half-visible."""
    import polyumi.learning.store.writer as writer_mod

    original = writer_mod.EpisodeStoreWriter._write

    def dying(self: EpisodeStoreWriter, eid: str, ep: EpisodeData) -> None:
        ep.pose.matrix = np.array(["not", "a", "pose"])  # fails after the images and audio are written
        original(self, eid, ep)

    monkeypatch.setattr(writer_mod.EpisodeStoreWriter, "_write", dying)
    with EpisodeStoreWriter(tmp_path / "s") as w, pytest.raises(StoreError, match="left incomplete"):
        w.add(make_episode(0))
    root: Any = zarr.open_group(str(tmp_path / "s"), mode="r", zarr_format=3)
    assert root["episodes/ep000000"].attrs["complete"] is False
    assert "frames" in root["episodes/ep000000/wrist"]
    assert EpisodeStore(tmp_path / "s").ids() == []


def test_schema_errors_say_what_this_code_reads(tmp_path: Path) -> None:
    with EpisodeStoreWriter(tmp_path / "s") as w:
        w.add(make_episode(0))
    g: Any = zarr.open_group(str(tmp_path / "s"), mode="r+", zarr_format=3)
    g.attrs["schema_version"] = 2
    newer = r"expected polyumi-episodes schema_version in \[1\], got 2 \(written by a newer"
    with pytest.raises(SchemaError, match=newer):
        EpisodeStore(tmp_path / "s")
    with pytest.raises(SchemaError, match="schema_version"):
        EpisodeStoreWriter(tmp_path / "s")  # no appending across versions either
    g.attrs["format"] = "something-else"
    with pytest.raises(SchemaError, match=r"expected format 'polyumi-episodes' .* got 'something-else'"):
        EpisodeStore(tmp_path / "s")
    zarr.open_group(str(tmp_path / "v2"), mode="w", zarr_format=2)
    with pytest.raises(SchemaError, match="zarr format 2 store; this code reads zarr format 3"):
        EpisodeStore(tmp_path / "v2")
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "notes.txt").write_text("hi")
    with pytest.raises(SchemaError, match="not a zarr v3 store"):
        EpisodeStore(tmp_path / "plain")
    with pytest.raises(StoreError, match="got other files"):
        EpisodeStoreWriter(tmp_path / "plain")
    with pytest.raises(StoreError, match="no episode store there"):
        EpisodeStore(tmp_path / "missing")


def test_lazy_access_timing_and_pickling(tmp_path: Path) -> None:
    ep = make_episode()
    with EpisodeStoreWriter(tmp_path / "s") as w:
        w.add(ep)
    st = EpisodeStore(tmp_path / "s")
    e = st.episode(0)
    assert not isinstance(e.wrist.frames, np.ndarray)  # stays in zarr until indexed
    assert e.wrist.shape == (12, 20, 24, 3) and len(e.wrist) == 12
    np.testing.assert_array_equal(e.wrist.get([3, 1, 3]), ep.wrist.frames[[3, 1, 3]])
    t = ep.wrist.t
    idx = e.wrist.index_at([t[0] - 1e-3, t[0], (t[4] + t[5]) / 2, t[-1] + 5])
    assert idx.tolist() == [-1, 0, 4, 11]
    st2 = pickle.loads(pickle.dumps(st))
    assert st2.ids() == st.ids() and st2.path == st.path
    # audio timing: t0 + i/rate, and the window ending at t includes the sample at t
    a = e.audio
    assert a.time_of(16) == pytest.approx(0.004 + 0.001)
    assert a.index_at(0.005) == pytest.approx(16.0)
    win = a.window(0.005, 0.01)
    assert win.shape == (160,) and win.dtype == np.float32
    np.testing.assert_array_equal(win[-17:], ep.audio.pcm[:17] / np.float32(32768.0))
    np.testing.assert_array_equal(win[:-17], 0.0)  # before the recording: zeros
    assert a.samples().shape == (16000,)


def test_anchored_audio_timing(tmp_path: Path) -> None:
    base = make_episode()
    anchors = np.array([[0.0, 0.1], [8000.0, 0.6], [16000.0, 1.1005]])  # a drifting clock
    ep = EpisodeData(**_with(base, audio=AudioStream(base.audio.pcm, anchors=anchors)))
    with EpisodeStoreWriter(tmp_path / "s") as w:
        w.add(ep)
    a = EpisodeStore(tmp_path / "s").episode(0).audio
    assert a.anchors is not None
    assert a.time_of(4000) == pytest.approx(0.35)
    assert a.time_of(12000) == pytest.approx(0.6 + 0.50050 / 2)
    assert a.time_of(-1600) == pytest.approx(0.1 - 0.1)  # extrapolated with the end segment's slope
    assert a.index_at(a.time_of(12345.0)) == pytest.approx(12345.0)
    win = a.window(0.6, 0.5)
    np.testing.assert_array_equal(win[-1], ep.audio.pcm[8000] / np.float32(32768.0))


def make_commands(chunks: int = 3, points: int = 4) -> CommandStream:
    """A rollout's commands: `chunks` trajectories of `points` targets, sent 0.3 s apart."""
    chunk_t = 0.05 + 0.3 * np.arange(chunks)
    t = np.concatenate([c + 0.1 * np.arange(points) for c in chunk_t])
    rot = axis_angle_matrix(np.array([[0.0, 0.0, 1.0]] * t.size), np.linspace(0.0, 0.3, t.size))
    return CommandStream(chunk_t=chunk_t, obs_t=chunk_t - 0.05, chunk=np.repeat(np.arange(chunks), points), t=t,
                         matrix=make_pose(rot, np.linspace(0, 0.1, t.size)[:, None] * np.ones(3)),
                         width=np.full(t.size, 0.05))


def test_a_rollouts_commands_round_trip_and_are_verified(tmp_path: Path) -> None:
    base = make_episode()
    cmd = make_commands()
    with EpisodeStoreWriter(tmp_path / "s") as w:
        w.add(EpisodeData(**_with(base, commands=cmd)))
        w.add(base)  # a demonstration: no commands
    st = EpisodeStore(tmp_path / "s")
    assert st.verify() == []
    got = st.episode(0).commands
    assert got is not None and st.episode(1).commands is None
    for name in ("chunk_t", "obs_t", "chunk", "t", "matrix", "width"):
        np.testing.assert_array_equal(getattr(got, name), getattr(cmd, name))
    assert pickle.loads(pickle.dumps(st.episode(0))).commands is not None
    root: Any = zarr.open_group(str(tmp_path / "s"), mode="r+", zarr_format=3)
    root["episodes/ep000000/commands/t"][0] = -1.0  # damage: the digest recorded when written catches it
    assert any("commands/t" in p and "digest" in p for p in EpisodeStore(tmp_path / "s").verify())


def test_commands_are_validated() -> None:
    c = make_commands()
    fields = {k: getattr(c, k) for k in ("chunk_t", "obs_t", "chunk", "t", "matrix", "width")}
    bad = [
        ({"obs_t": c.chunk_t + 0.01}, "at or before its chunk_t"),
        ({"chunk": c.chunk[::-1].copy()}, "non-decreasing"),
        ({"chunk": c.chunk + 5}, "non-decreasing indices in"),
        ({"t": np.zeros_like(c.t)}, "increasing times within each chunk"),
        ({"width": np.full(c.t.size, 40.0)}, "metres"),
        ({"matrix": c.matrix * 2}, "rigid"),
        ({"chunk_t": c.chunk_t[::-1].copy()}, "strictly increasing"),
    ]
    for change, match in bad:
        with pytest.raises(StoreError, match=match):
            CommandStream(**{**fields, **change})
    nan_ok = CommandStream(**{**fields, "width": np.full(c.t.size, np.nan)})  # no finger command: NaN
    assert np.isnan(nan_ok.width).all()
    # on the wrong clock: refused like any stream
    with pytest.raises(StoreError, match=r"commands\.chunk_t: expected the first time"):
        EpisodeData(**_with(make_episode(), commands=CommandStream(**{**fields, "chunk_t": c.chunk_t + 1.7e9,
                                                                       "obs_t": c.obs_t + 1.7e9})))


def _shifted(ep: EpisodeData, stream: str, offset: float = 0.0, scale: float = 1.0) -> dict[str, Any]:
    """The episode's fields with one stream's clock changed to ``t * scale + offset``."""
    if stream in ("wrist", "tactile"):
        s = getattr(ep, stream)
        return _with(ep, **{stream: ImageStream(s.frames, s.t * scale + offset)})
    if stream == "pose":
        return _with(ep, pose=PoseStream(ep.pose.t * scale + offset, ep.pose.matrix))
    if stream == "gripper":
        return _with(ep, gripper=GripperStream(ep.gripper.t * scale + offset, ep.gripper.width))
    return _with(ep, audio=AudioStream(ep.audio.pcm, t0=ep.audio.t0 * scale + offset))


UNIX = 1_700_000_000.0


@pytest.mark.parametrize("stream", ["wrist", "tactile", "pose", "gripper", "audio"])
def test_a_stream_on_another_clock_is_refused(stream: str) -> None:
    """A unix timestamp left unsubtracted: the first time is far from the episode start (M2)."""
    ep = make_episode()
    name = "audio" if stream == "audio" else f"{stream}.t"
    expected = rf"{re.escape(name)}: expected the first time within \[-1, 5\] s of the episode start .* got 1\.7e\+09"
    with pytest.raises(StoreError, match=expected):
        EpisodeData(**_shifted(ep, stream, offset=UNIX))


def test_times_in_the_wrong_unit_or_disjoint_spans_are_refused() -> None:
    ep = make_episode()
    # milliseconds instead of seconds: a 50 ms pose interval reads as 50 s
    with pytest.raises(StoreError, match=r"pose\.t: expected a median sample interval in \[0\.0001, 1\] s, got 50 s"):
        EpisodeData(**_shifted(ep, "pose", scale=1000.0))
    with pytest.raises(StoreError, match=r"gripper\.t: expected a median sample interval .* got 100 s"):
        EpisodeData(**_shifted(ep, "gripper", scale=1000.0))
    # microseconds-as-seconds the other way: all samples within a millisecond
    with pytest.raises(StoreError, match=r"wrist\.t: expected a median sample interval .* got [0-9.]+e-0[56] s"):
        EpisodeData(**_shifted(ep, "wrist", scale=1e-4))
    # a stream that starts near 0 but runs past the pose span (another episode's tail, or a wrong rate)
    long_grip = GripperStream(np.linspace(0.0, 3.0, 31), np.full(31, 0.05))
    span = r"gripper\.t: expected a span inside the pose span \[0, 1\] s ± 1 s, got \[0, 3\]"
    with pytest.raises(StoreError, match=span):
        EpisodeData(**_with(ep, gripper=long_grip))
    # a pose span far longer than every other stream (the Dataset samples along the pose span)
    long_pose = PoseStream(np.linspace(0.0, 4.0, 21), ep.pose.matrix)
    with pytest.raises(StoreError, match=r"pose\.t: expected the pose span to end within 1 s of the other streams"):
        EpisodeData(**_with(ep, pose=long_pose))
    # audio anchors given in milliseconds
    ms_anchors = np.array([[0.0, 4.0], [16000.0, 1004.0]])
    with pytest.raises(StoreError, match=r"audio\.anchors: expected about 16000 samples per second .* got 16"):
        EpisodeData(**_with(ep, audio=AudioStream(ep.audio.pcm, anchors=ms_anchors)))
    # within the tolerances: small offsets and a 0.5 s late start are fine
    EpisodeData(**_shifted(ep, "wrist", offset=0.5))
    EpisodeData(**_shifted(ep, "audio", offset=-0.2))


def test_every_chunk_is_written_and_shapes_are_recorded(tmp_path: Path) -> None:
    ep = make_episode()
    ep.wrist.frames[3] = 0  # an all-black frame: zarr skips writing such chunks by default
    with EpisodeStoreWriter(tmp_path / "s") as w:
        w.add(ep)
    assert (tmp_path / "s/episodes/ep000000/wrist/frames/c/3/0/0/0").is_file()
    st = EpisodeStore(tmp_path / "s")
    attrs = st.episode_attrs("ep000000")
    assert attrs["arrays"]["wrist/frames"]["shape"] == [12, 20, 24, 3]
    assert attrs["arrays"]["pose/matrix"]["shape"] == [21, 4, 4] and len(attrs["arrays"]["pose/t"]["sha256"]) == 64
    assert attrs["n_frames"] == {"wrist": 12, "tactile": 13} and attrs["n_samples"] == 16000
    assert st.verify() == [] and st.verify(deep=True) == []


def test_verify_finds_a_missing_chunk_and_reads_name_a_corrupt_one(tmp_path: Path) -> None:
    with EpisodeStoreWriter(tmp_path / "s") as w:
        w.add(make_episode(0))
        w.add(make_episode(1))
    ep_dir = tmp_path / "s/episodes/ep000001"
    (ep_dir / "wrist/frames/c/4/0/0/0").unlink()  # a lost frame would read silently as black
    st = EpisodeStore(tmp_path / "s")
    missing = "episode 'ep000001': wrist/frames: 1 of 12 chunks missing on disk (they would read as zeros)"
    assert st.verify() == [missing]
    (ep_dir / "tactile/frames/c/2/0/0/0").write_bytes(b"garbage, not zstd")
    with pytest.raises(StoreError, match=r"episode 'ep000001': tactile frame \[2\]: cannot read"):
        st.episode("ep000001").tactile.get([2, 2])
    with pytest.raises(StoreError, match=r"episode 'ep000001': tactile frame 2: cannot read"):
        st.episode("ep000001").tactile[2]
    (ep_dir / "audio/pcm/c/0").write_bytes(b"garbage")
    with pytest.raises(StoreError, match=r"episode 'ep000001': audio samples 0\.\.7937: cannot read"):
        st.episode("ep000001").audio.window(0.5, 0.5)
    deep = st.verify(deep=True)
    assert "episode 'ep000001': tactile/frames: index 2..2: cannot decode" in "\n".join(deep)
    assert any(p.startswith("episode 'ep000001': audio/pcm: index 0..15999: cannot decode") for p in deep)
    assert not any("ep000000" in p for p in deep)
    # a small array edited behind the store's back no longer matches its recorded digest
    g: Any = zarr.open_group(str(tmp_path / "s"), mode="r+", zarr_format=3)
    g["episodes/ep000000/gripper/width"][0] = 0.07
    assert "episode 'ep000000': gripper/width: contents differ from the digest recorded when written" in st.verify()


def test_a_corrupt_episode_is_skipped_not_fatal(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with EpisodeStoreWriter(tmp_path / "s") as w:
        for i in range(3):
            w.add(make_episode(i))
    (tmp_path / "s/episodes/ep000001/zarr.json").write_text("{not json")
    with caplog.at_level(logging.WARNING, logger="polyumi.learning.store.reader"):
        st = EpisodeStore(tmp_path / "s")
    assert st.ids() == ["ep000000", "ep000002"]
    assert "skipping episode ep000001: unreadable metadata" in caplog.text
    assert list(st.skipped) == ["ep000001"]
    problems = st.verify()
    assert len(problems) == 1 and problems[0].startswith("episode 'ep000001': unreadable metadata")


def test_one_writer_at_a_time(tmp_path: Path) -> None:
    w1 = EpisodeStoreWriter(tmp_path / "s")
    with pytest.raises(StoreError, match="another EpisodeStoreWriter is writing to this store"):
        EpisodeStoreWriter(tmp_path / "s")
    EpisodeStore(tmp_path / "s")  # readers do not lock
    w1.add(make_episode(0))
    w1.close()
    with EpisodeStoreWriter(tmp_path / "s") as w2:  # released on close
        assert w2.add(make_episode(1)) == "ep000001"
    with pytest.raises(SchemaError):  # a failed open releases the lock too
        g: Any = zarr.open_group(str(tmp_path / "s"), mode="r+", zarr_format=3)
        g.attrs["schema_version"] = 9
        EpisodeStoreWriter(tmp_path / "s")
    g.attrs["schema_version"] = 1
    EpisodeStoreWriter(tmp_path / "s").close()
    # the lock is on the folder itself: nothing foreign appears in the zarr hierarchy
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == ["episodes", "zarr.json"]
    assert [k for k, _ in zarr.open_group(str(tmp_path / "s"), mode="r").members(max_depth=None)][:1] == ["episodes"]


def test_writer_image_size_stores_frames_at_the_training_size(tmp_path: Path) -> None:
    from polyumi.learning.data.features import resize_image

    ep = make_episode()  # wrist 20x24, tactile 16x16
    with EpisodeStoreWriter(tmp_path / "s", image_size=12) as w:
        w.add(ep)
    st = EpisodeStore(tmp_path / "s")
    assert st.attrs["image_size"] == 12 and st.episode_attrs("ep000000")["image_size"] == 12
    e = st.episode(0)
    assert e.wrist.shape == (12, 12, 12, 3) and e.tactile.shape == (13, 12, 12, 3)
    np.testing.assert_array_equal(e.wrist[5], resize_image(ep.wrist.frames[5], 12))  # THE resize, at write time
    np.testing.assert_array_equal(resize_image(e.wrist[5], 12), e.wrist[5])  # so reading resizes nothing
    with EpisodeStoreWriter(tmp_path / "s") as w:  # appending adopts the store's size
        assert w.image_size == 12
        w.add(make_episode(1))
    assert EpisodeStore(tmp_path / "s").episode(1).wrist.shape[1:] == (12, 12, 3)
    with pytest.raises(StoreError, match=r"expected image_size 12 \(this store holds 12² frames\), got 16"):
        EpisodeStoreWriter(tmp_path / "s", image_size=16)
    with pytest.raises(StoreError, match="image_size: expected a positive integer or None, got 0"):
        EpisodeStoreWriter(tmp_path / "t", image_size=0)
    with EpisodeStoreWriter(tmp_path / "raw") as w:  # default: frames as given
        w.add(ep)
    raw = EpisodeStore(tmp_path / "raw")
    assert raw.attrs["image_size"] is None and raw.episode(0).wrist.shape[1:] == (20, 24, 3)


def test_episodes_pickle_without_handles_and_reopen(tmp_path: Path) -> None:
    ep = make_episode()
    with EpisodeStoreWriter(tmp_path / "s") as w:
        w.add(ep)
    e = EpisodeStore(tmp_path / "s").episode(0)
    e.wrist[0]
    clone = pickle.loads(pickle.dumps(e))
    assert clone.wrist._frames._handle is None and clone.audio._pcm._handle is None
    np.testing.assert_array_equal(clone.wrist.t, ep.wrist.t)  # small arrays travel in the pickle
    np.testing.assert_array_equal(clone.pose, ep.pose.matrix)
    np.testing.assert_array_equal(clone.wrist.get([2, 0]), ep.wrist.frames[[2, 0]])  # big ones reopen by path
    np.testing.assert_array_equal(clone.audio.samples(), ep.audio.pcm / np.float32(32768.0))
