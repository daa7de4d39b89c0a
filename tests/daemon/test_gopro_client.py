"""GoProClient against the simulated camera, through the same BleTransport interface bleak sits behind."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Awaitable, Callable, Iterator
from datetime import datetime
from pathlib import Path

import pytest

from polyumi.daemon.errors import GoProCommandError, GoProNotConnected, GoProProtocolError, GoProTimeout
from polyumi.daemon.gopro import protocol as p
from polyumi.daemon.gopro.client import TRACKED_STATUSES, CameraState, FoundCamera, GoProClient
from polyumi.daemon.sim.gopro import SimGoPro, SimTransport

WAIT_S = 5.0  # generous: the tests run on loaded machines


async def eventually(check: Callable[[], bool], timeout: float = WAIT_S) -> None:
    """Let the loop run until `check()` holds; fail after `timeout`."""
    deadline = time.monotonic() + timeout
    while not check():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        await asyncio.sleep(0.01)


@pytest.fixture
def cam() -> Iterator[SimGoPro]:
    with SimGoPro(start_delay_s=0.05, stop_busy_s=0.05) as camera:
        yield camera


def run(scenario: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(scenario())  # type: ignore[arg-type]


def connect(cam: SimGoPro, timeout_s: float = 2.0, **kw: object) -> tuple[GoProClient, SimTransport]:
    transport = cam.transport(cam.address)
    return GoProClient(transport, timeout_s=timeout_s, **kw), transport  # type: ignore[arg-type]


# --- connecting -----------------------------------------------------------------------------------------------


def test_scan_and_pair(cam: SimGoPro) -> None:
    async def scenario() -> None:
        assert await cam.scan(1.0) == [FoundCamera("GoPro 1234", cam.address, cam.rssi)]
        with pytest.raises(GoProTimeout):
            await cam.pair("00:11:22:33:44:55", 1.0)
        assert not cam.bonded
        await cam.pair(cam.address.lower(), 1.0)
        assert cam.bonded
    run(scenario)


def test_connect_subscribes_registers_and_takes_control(cam: SimGoPro) -> None:
    async def scenario() -> None:
        client, transport = connect(cam)
        await client.connect()
        await client.connect()  # idempotent
        assert cam.connections == 1 and client.connected
        assert transport.subscribed == frozenset(p.RESPONSE_UUIDS)
        requests = [m for _, m in cam.requests]
        register = p.encode_query(p.QueryId.REGISTER_STATUS_VALUES, TRACKED_STATUSES)
        assert requests == [register, bytes.fromhex("f1690802")]
        assert all(x[0] & 0xE0 == 0x20 and len(x) <= 20 for _, x in cam.packets)  # 13-bit start headers
        s = client.state
        assert (s.busy, s.encoding, s.ready, s.sd_ok, s.battery_percent) == (False, False, True, True, 87)
        assert s.remaining_space_kb == 60_000_000 and s.problem() is None
        await eventually(lambda: cam.status(p.StatusId.CAMERA_CONTROL) == p.CameraControlStatus.EXTERNAL)
        await client.disconnect()
        assert not cam.connected
        assert not client.connected
    run(scenario)


def test_connect_to_an_absent_or_unpaired_camera_fails_cleanly() -> None:
    async def scenario() -> None:
        with SimGoPro(require_pairing=True) as cam:
            client = GoProClient(cam.transport("00:00:00:00:00:01"), timeout_s=1)
            with pytest.raises(GoProTimeout):
                await client.connect()
            client, _ = connect(cam)
            with pytest.raises(GoProNotConnected, match="not paired"):
                await client.connect()
            await cam.pair(cam.address, 1)
            await client.connect()
            assert client.connected
    run(scenario)


def test_reconnect_resubscribes_every_time(cam: SimGoPro) -> None:
    async def scenario() -> None:
        client, transport = connect(cam)
        await client.connect()
        cam.drop_link()
        await eventually(lambda: not client.connected)
        assert transport.subscribed == frozenset()  # the link forgot the notifications
        with pytest.raises(GoProNotConnected):
            await client.keep_alive()
        await client.connect()
        assert transport.subscribed == frozenset(p.RESPONSE_UUIDS)
        assert cam.connections == 2
        await client.keep_alive()  # answers arrive again
        cam.set_battery(55)
        await eventually(lambda: client.state.battery_percent == 55)  # and pushes are registered again
    run(scenario)


def test_client_runs_in_a_loop_on_another_thread(cam: SimGoPro) -> None:
    seen: list[bool] = []

    async def scenario() -> None:
        client, _ = connect(cam)
        await client.connect()
        await client.set_shutter(True)
        await eventually(lambda: client.state.encoding is True)
        await client.set_shutter(False)
        await eventually(lambda: client.state.encoding is False)
        seen.append(threading.current_thread() is not threading.main_thread())
        await client.disconnect()

    thread = threading.Thread(target=lambda: asyncio.run(scenario()))
    thread.start()
    thread.join(timeout=20)
    assert not thread.is_alive() and seen == [True]


# --- state and commands ---------------------------------------------------------------------------------------


def test_status_pushes_update_state_and_call_on_state(cam: SimGoPro) -> None:
    states: list[CameraState] = []

    async def scenario() -> None:
        client, _ = connect(cam, on_state=states.append)
        await client.connect()
        before = client.state.updated_ns
        cam.set_battery(42)
        await eventually(lambda: client.state.battery_percent == 42)
        assert client.state.updated_ns > before and states[-1].battery_percent == 42
        cam.set_ready(False)
        await eventually(lambda: client.state.ready is False)
        assert client.state.problem() == "camera not ready"
        cam.set_ready(True)
        state = await client.refresh_state()
        assert state.ready is True and state.problem() is None
    run(scenario)


def test_shutter_starts_and_stops_encoding_and_media(tmp_path: Path) -> None:
    calls: list[str] = []

    class Sink:
        def start(self, at_ns: int) -> None:
            calls.append("start")

        def stop(self, at_ns: int) -> list[Path]:
            assert threading.current_thread() is not threading.main_thread()
            time.sleep(0.3)  # writing the file takes a while; the camera stays busy
            calls.append("stop")
            clip = tmp_path / "GX010001.MP4"
            clip.write_bytes(b"")
            return [clip]

    async def scenario() -> None:
        with SimGoPro(media=Sink(), start_delay_s=0.05, stop_busy_s=0.05) as cam:
            client, _ = connect(cam)
            await client.connect()
            await client.set_shutter(True)
            await eventually(lambda: client.state.encoding is True)
            assert calls == ["start"] and cam.encoding
            with pytest.raises(GoProCommandError):  # settings are refused while encoding
                await client.set_setting(p.SettingId.VIDEO_LENS, p.VideoLens.WIDE)
            await client.set_shutter(False)
            await eventually(lambda: client.state.encoding is False and client.state.busy is True)
            assert client.state.problem() == "camera busy"
            await client.keep_alive()  # the loop and the camera answer while the file is written
            await eventually(lambda: client.state.busy is False)
            assert calls == ["start", "stop"] and cam.clips == [tmp_path / "GX010001.MP4"]
            assert cam.status(p.StatusId.VIDEOS) == 1
    run(scenario)


def test_sd_card_fills_while_encoding() -> None:
    async def scenario() -> None:
        with SimGoPro(start_delay_s=0.01, stop_busy_s=0.01, remaining_kb=3000, write_rate_kbps=2000) as cam:
            client, _ = connect(cam)
            await client.connect()
            await client.set_shutter(True)
            await eventually(lambda: client.state.encoding is True)
            await eventually(lambda: client.state.remaining_space_kb == 1000)
            await eventually(lambda: client.state.sd_status == p.SdStatus.FULL and client.state.encoding is False)
            assert client.state.problem() == "SD card full"
    run(scenario)


def test_preset_applied_and_read_back(cam: SimGoPro) -> None:
    async def scenario() -> None:
        client, _ = connect(cam)
        await client.connect()
        preset = p.RecordingPreset(fps=60, resolution="2.7K", lens="wide")
        readback = await client.apply_preset(preset)
        assert readback == dict(preset.settings())
        assert cam.setting(p.SettingId.VIDEO_RESOLUTION) == p.VideoResolution.RES_2_7K
        assert cam.setting(p.SettingId.HYPERSMOOTH) == p.Hypersmooth.OFF
        assert cam.setting(p.SettingId.AUTO_POWER_DOWN) == p.AutoPowerDown.NEVER
        sent = [m for uuid, m in cam.requests if uuid == p.SETTINGS_REQ_UUID]
        assert sent == [p.encode_set_setting(s, v) for s, v in preset.settings()]
        assert await client.get_settings([p.SettingId.FRAMES_PER_SECOND]) == {3: p.FramesPerSecond.FPS_60}
    run(scenario)


def test_preset_readback_mismatch_names_setting_and_values() -> None:
    class StuckLens(SimGoPro):
        def _handle_setting(self, command: p.TlvCommand) -> bytes:
            answer = super()._handle_setting(command)
            self._settings[p.SettingId.VIDEO_LENS] = p.VideoLens.SUPERVIEW  # accepted, not applied
            return answer

    async def scenario() -> None:
        with StuckLens() as cam:
            client, _ = connect(cam)
            await client.connect()
            with pytest.raises(GoProCommandError, match=r"expected VIDEO_LENS=LINEAR \(4\), camera reports "
                                                        r"VIDEO_LENS=SUPERVIEW \(3\)") as info:
                await client.apply_preset(p.RecordingPreset())
            assert info.value.status == p.READBACK_MISMATCH
    run(scenario)


def test_date_time_set_and_read(cam: SimGoPro) -> None:
    async def scenario() -> None:
        client, _ = connect(cam)
        await client.connect()
        local = datetime(2025, 3, 30, 1, 59, 58)
        await client.set_date_time(local, 60, False)
        assert cam.requests[-1][1] == p.encode_set_local_date_time(local, 60, False)
        camera_now, tz, dst = cam.local_time()
        assert (tz, dst) == (60, False) and 0 <= (camera_now - local).total_seconds() < 2
        read, tz, dst = await client.get_date_time()
        assert (tz, dst) == (60, False) and 0 <= (read - local).total_seconds() < 3
        assert read.microsecond == 0
    run(scenario)


def test_keep_alive_keeps_the_link_and_its_absence_drops_it() -> None:
    async def scenario() -> None:
        with SimGoPro(keepalive_timeout_s=0.8) as cam:
            client, _ = connect(cam)
            await client.connect()
            end = time.monotonic() + 1.6  # two timeouts long
            while time.monotonic() < end:
                await client.keep_alive()
                await asyncio.sleep(0.1)
            assert client.connected and cam.dropped_for_keepalive == 0 and cam.keepalives >= 5
            await eventually(lambda: not client.connected)  # no more keep alives
            assert cam.dropped_for_keepalive == 1 and not cam.connected
    run(scenario)


def test_calls_before_connect_fail_not_connected(cam: SimGoPro) -> None:
    async def scenario() -> None:
        client, _ = connect(cam)
        with pytest.raises(GoProNotConnected):
            await client.set_shutter(True)
    run(scenario)


# --- faults (issue 4, point 5) --------------------------------------------------------------------------------


def test_error_status_raises_command_error(cam: SimGoPro) -> None:
    async def scenario() -> None:
        client, _ = connect(cam)
        await client.connect()
        cam.inject_fault("error_status", on_id=p.CommandId.SET_SHUTTER)
        with pytest.raises(GoProCommandError, match="shutter on: ERROR") as info:
            await client.set_shutter(True)
        assert info.value.status == p.CommandStatus.ERROR and not cam.encoding
        with pytest.raises(GoProCommandError, match="INVALID_PARAMETER") as invalid:
            await client.set_setting(p.SettingId.VIDEO_LENS, 99)  # not a HERO12 lens
        assert invalid.value.status == p.CommandStatus.INVALID_PARAMETER
        cam.inject_fault("error_status", on_id=p.FeatureId.COMMAND, status=p.ResultGeneric.NOT_SUPPORTED)
        with pytest.raises(GoProCommandError, match="NOT_SUPPORTED"):
            await client.set_camera_control_external()
        cam.inject_fault("error_status", on_id=p.QueryId.GET_STATUS_VALUES)
        with pytest.raises(GoProCommandError, match="get status values"):
            await client.refresh_state()
        await client.set_shutter(True)  # the next one works
    run(scenario)


def test_truncated_answer_fails_the_call_and_is_counted(cam: SimGoPro) -> None:
    async def scenario() -> None:
        client, _ = connect(cam)
        await client.connect()
        cam.inject_fault("truncated", on_id=p.CommandId.KEEP_ALIVE)
        with pytest.raises(GoProProtocolError, match="truncated"):
            await client.keep_alive()
        assert client.protocol_errors == 1 and client.connected
        await client.keep_alive()
    run(scenario)


def test_answer_cut_inside_its_packet_times_out_and_the_link_recovers(cam: SimGoPro) -> None:
    async def scenario() -> None:
        client, _ = connect(cam, timeout_s=0.5)
        await client.connect()
        cam.inject_fault("stall", on_id=p.CommandId.SET_SHUTTER)
        with pytest.raises(GoProTimeout, match="no answer to shutter on"):
            await client.set_shutter(True)
        await client.set_shutter(False)  # this answer's start packet ends the cut message
        assert client.protocol_errors == 1 and client.connected
    run(scenario)


def test_disconnect_mid_command_fails_at_once(cam: SimGoPro) -> None:
    async def scenario() -> None:
        client, _ = connect(cam, timeout_s=10.0)
        await client.connect()
        cam.inject_fault("disconnect", on_id=p.CommandId.SET_LOCAL_DATE_TIME)
        started = time.monotonic()
        with pytest.raises(GoProNotConnected, match="during set local date time"):
            await client.set_date_time(datetime(2025, 1, 1), 0, False)
        assert time.monotonic() - started < 5.0  # not the 10 s timeout
        assert not client.connected
        await client.connect()
        await client.set_date_time(datetime(2025, 1, 1), 0, False)
    run(scenario)


@pytest.mark.parametrize("kind", ["unknown_id", "malformed"])
def test_unknown_id_or_malformed_packet_before_an_answer_is_counted(cam: SimGoPro, kind: str) -> None:
    async def scenario() -> None:
        client, _ = connect(cam)
        await client.connect()
        cam.inject_fault(kind, on_id=p.CommandId.KEEP_ALIVE)  # type: ignore[arg-type]
        await client.keep_alive()  # still answered
        assert client.protocol_errors == 1
    run(scenario)


def test_garbage_notifications_never_crash_the_client(cam: SimGoPro) -> None:
    async def scenario() -> None:
        client, _ = connect(cam)
        await client.connect()
        for packet in (b"\x85\x01", bytes(25), b"\x60", b"\x00", b"\x03\x93\x00\x46"):
            cam.send_raw(p.QUERY_RSP_UUID, packet)
        cam.send_message(p.QUERY_RSP_UUID, p.encode_query_response(0x93, 0, {200: b"\x01"}))  # status not asked for
        cam.send_message(p.COMMAND_RSP_UUID, b"\x01\x00")  # an answer nobody waits for
        await eventually(lambda: client.protocol_errors >= 7)
        assert client.connected
        state = await client.refresh_state()
        assert state.battery_percent == 87
    run(scenario)


def test_busy_camera_waits_before_commands_but_not_for_keep_alive_or_shutter_off(cam: SimGoPro) -> None:
    shutter_on = p.encode_shutter(True)

    async def scenario() -> None:
        client, _ = connect(cam, timeout_s=0.8)
        await client.connect()
        cam.set_busy(True)
        await eventually(lambda: client.state.busy is True)
        assert client.state.problem() == "camera busy"
        with pytest.raises(GoProTimeout, match=r"still busy after 0\.8 s; shutter on not sent"):
            await client.set_shutter(True)
        assert shutter_on not in [m for _, m in cam.requests]  # never sent to a busy camera
        before = len(cam.requests)
        await client.keep_alive()  # never waits (it would time out here), and asks nothing first
        await client.set_shutter(False)  # how encoding ends: never waits either
        assert [m for _, m in cam.requests[before:]] == [p.encode_keep_alive(), p.encode_shutter(False)]
        client._timeout_s = 10.0  # this wait is released by the camera, not by the timeout (tested above)
        task = asyncio.create_task(client.set_shutter(True))
        await asyncio.sleep(0.2)
        assert not task.done() and shutter_on not in [m for _, m in cam.requests]
        cam.set_busy(False)  # the push releases the waiting command
        await task
        await eventually(lambda: client.state.encoding is True)
        assert cam.refused_busy == 0
    run(scenario)


def test_a_lost_busy_push_is_caught_by_the_periodic_query(cam: SimGoPro) -> None:
    async def scenario() -> None:
        client, _ = connect(cam)
        await client.connect()
        cam.set_busy(True)
        await eventually(lambda: client.state.busy is True)
        cam.set_busy(False, push=False)  # the camera is idle again, but the client is not told
        await client.set_date_time(datetime(2025, 1, 1), 0, False)
        busy_query = p.encode_query(p.QueryId.GET_STATUS_VALUES, [p.StatusId.BUSY])
        assert busy_query in [m for _, m in cam.requests] and client.state.busy is False
        assert cam.refused_busy == 0
    run(scenario)


def test_disconnect_while_waiting_for_idle_fails_at_once(cam: SimGoPro) -> None:
    async def scenario() -> None:
        client, _ = connect(cam, timeout_s=10.0)
        await client.connect()
        cam.set_busy(True)
        await eventually(lambda: client.state.busy is True)
        task = asyncio.create_task(client.set_setting(p.SettingId.AUTO_POWER_DOWN, p.AutoPowerDown.NEVER))
        await asyncio.sleep(0.1)
        started = time.monotonic()
        cam.drop_link()
        with pytest.raises(GoProNotConnected):
            await task
        assert time.monotonic() - started < 5.0
    run(scenario)


def test_six_back_to_back_settings_each_wait_for_the_busy_period_to_end() -> None:
    six = [(p.SettingId.VIDEO_RESOLUTION, p.VideoResolution.RES_1080), (p.SettingId.ANTI_FLICKER, p.AntiFlicker.HZ_60),
           (p.SettingId.FRAMES_PER_SECOND, p.FramesPerSecond.FPS_60), (p.SettingId.CONTROL_MODE, p.ControlMode.PRO),
           (p.SettingId.VIDEO_LENS, p.VideoLens.LINEAR), (p.SettingId.AUTO_POWER_DOWN, p.AutoPowerDown.NEVER)]
    busy_seen: list[bool] = []

    async def scenario() -> None:
        with SimGoPro(settings_busy_s=(0.1, 0.3)) as cam:
            client, _ = connect(cam, on_state=lambda s: busy_seen.append(bool(s.busy)))
            await client.connect()
            for setting_id, value in six:
                await client.set_setting(setting_id, value)
            assert cam.busy_periods == 6 and cam.refused_busy == 0
            assert all(cam.setting(s) == v for s, v in six)
            assert busy_seen.count(True) >= 6  # each change was followed by a busy period the client saw
            await client.wait_idle()

            async def no_wait() -> None:
                return None

            client._wait_idle = no_wait  # type: ignore[method-assign]  # a client that ignores busy
            await client.set_setting(p.SettingId.VIDEO_LENS, p.VideoLens.WIDE)
            with pytest.raises(GoProCommandError, match="ERROR") as info:  # the simulator refuses, as the spec says
                await client.set_setting(p.SettingId.HYPERSMOOTH, p.Hypersmooth.OFF)
            assert info.value.status == p.CommandStatus.ERROR and cam.refused_busy == 1
    run(scenario)


def test_preset_loads_the_video_group_first_and_sets_pro_controls() -> None:
    async def scenario() -> None:
        with SimGoPro(preset_group=p.PresetGroup.PHOTO, settings_busy_s=(0.01, 0.02)) as cam:
            client, _ = connect(cam)
            await client.connect()
            with pytest.raises(GoProCommandError):  # a video setting in the Photo group is refused
                await client.set_setting(p.SettingId.VIDEO_RESOLUTION, p.VideoResolution.RES_1080)
            before = len(cam.requests)
            readback = await client.apply_preset(p.RecordingPreset())
            commands = [m for uuid, m in cam.requests[before:] if uuid == p.COMMAND_REQ_UUID]
            assert commands == [bytes.fromhex("3e0203e8")]  # Load Preset Group Video, before any setting
            assert cam.preset_group == p.PresetGroup.VIDEO
            assert readback[p.SettingId.CONTROL_MODE] == p.ControlMode.PRO
            assert cam.setting(p.SettingId.VIDEO_LENS) == p.VideoLens.LINEAR
            await client.set_shutter(True)
            await eventually(lambda: client.state.encoding is True)  # video, not a photo
            assert cam.status(p.StatusId.PHOTOS) == 0
    run(scenario)


def test_a_camera_left_in_photo_mode_takes_a_photo_instead_of_recording() -> None:
    async def scenario() -> None:
        with SimGoPro(preset_group=p.PresetGroup.PHOTO, start_delay_s=0.05) as cam:
            client, _ = connect(cam)
            await client.connect()
            await client.set_shutter(True)
            await eventually(lambda: cam.status(p.StatusId.PHOTOS) == 1)
            await client.wait_idle()
            assert client.state.encoding is False and not cam.encoding
    run(scenario)


def test_overheating_is_a_problem_low_battery_and_space_are_warnings(cam: SimGoPro) -> None:
    async def scenario() -> None:
        client, _ = connect(cam)
        await client.connect()
        assert client.state.overheating is False and client.state.warnings() == ()
        cam.set_overheating(True)
        await eventually(lambda: client.state.overheating is True)
        assert client.state.problem() == "camera overheating"
        with pytest.raises(GoProCommandError):
            await client.set_shutter(True)
        cam.set_overheating(False)
        cam.set_battery(14)
        cam.set_sd_state("ok", remaining_kb=1_500_000)
        await eventually(lambda: len(client.state.warnings()) == 2)
        assert client.state.warnings() == ("battery low (14 %)", "SD card nearly full (1.5 GB left)")
        assert client.state.problem() is None  # warnings never block a recording
        await client.set_shutter(True)
        await eventually(lambda: client.state.encoding is True)
    run(scenario)


@pytest.mark.parametrize(("sd_state", "problem"), [("missing", "no SD card"), ("full", "SD card full")])
def test_missing_or_full_sd_card(sd_state: str, problem: str) -> None:
    async def scenario() -> None:
        with SimGoPro(sd_state=sd_state) as cam:  # type: ignore[arg-type]
            client, _ = connect(cam)
            await client.connect()
            assert client.state.sd_ok is False and client.state.remaining_space_kb == 0
            assert client.state.problem() == problem
            with pytest.raises(GoProCommandError):
                await client.set_shutter(True)
            cam.set_sd_state("ok", remaining_kb=1_000_000)
            await eventually(lambda: client.state.problem() is None)
            await client.set_shutter(True)
            await eventually(lambda: client.state.encoding is True)
    run(scenario)
