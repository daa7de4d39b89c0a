"""Sync benchmark: throughput against a plain download, and the bytes a resume costs.

Usage: python bench/bench_sync.py [--mb 200] [--repeats 5] [--server daemon|simple] [--dir DIR]

One session with a ~200 MB file is served on loopback, by the real daemon app under uvicorn
(`--server daemon`: the export router, FileResponse in 256 KiB blocks, the token check) or by
the tests' stand-in (`--server simple`: http.server with sendfile). The server runs in a child
process, as a gripper is another machine: in this process it would share the GIL with the
sync's threads. The baseline is a plain streaming GET of the same file to disk with
`http.client` in 256 KiB reads, no hashing, no fsync; it runs in this process, interleaved with
the sync runs, and the median of `--repeats` runs of each is taken. CPU figures are this
(the host's) process only. The sync figure is the whole `polyumi sync` engine into an
empty folder: list, download to a partial, sha256, fsync, rename, manifest, POST /synced. A
second baseline with an fsync at the end shows what durability alone costs on this disk.
`--dir /dev/shm` puts the downloads in memory: what is left is the software (hashing, the
pipeline), without the disk.

The resume figures: the sync is stopped at 50 % of the file, by Ctrl-C (a progress callback
raising KeyboardInterrupt; the next run re-hashes the partial from disk) and by the connection
being cut (a fault proxy; resumed in the same run), and the body bytes received by the host in
all are divided by the file's size. Nothing here asserts a figure.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import http.client
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from polyumi.host.sync import ProgressEvent, SyncEngine, SyncOptions

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "host"))
from export_server import ExportServer  # the tests' stand-in gripper and fault proxy
from fault_proxy import FaultProxy

TOKEN = "bench-token-" + "x" * 20
SID = "20250101T120000Z-0bec"
NAME = "tactile.mjpeg"
BASELINE_CHUNK = 256 * 1024  # the plain GET's reads: its fastest size here (1 MiB reads made it slower)


def make_session(data_dir: Path, size: int) -> tuple[str, int]:
    """A finished session in the daemon's layout with one big file; returns (sha256, size)."""
    folder = data_dir / "sessions" / SID
    folder.mkdir(parents=True)
    h = hashlib.sha256()
    block = os.urandom(1 << 20)
    with open(folder / NAME, "wb") as f:
        written = 0
        while written < size:
            part = block[: min(len(block), size - written)]
            f.write(part)
            h.update(part)
            written += len(part)
            block = block[1:] + block[:1]  # not one repeated MiB
    digest = h.hexdigest()
    manifest = {"format": "polyumi-session", "format_version": 1, "session_id": SID, "state": "complete",
                "kind": "demonstration", "task": "bench", "notes": "", "gripper": "bench",
                "files": {NAME: {"size": size, "sha256": digest}}}
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return digest, size


@contextlib.contextmanager
def serve(kind: str, data_dir: Path) -> Iterator[tuple[str, int]]:
    """The gripper's export API on 127.0.0.1 in its own process, as a gripper is its own machine: (url, port).

    In this process the server would share the GIL with the client's threads.
    """
    child = subprocess.Popen([sys.executable, __file__, "--serve", kind, "--dir", str(data_dir)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None
        line = child.stdout.readline()
        if not line.startswith("http://"):
            raise RuntimeError(f"the server did not start: {line!r}")
        url = line.strip()
        yield url, int(url.rsplit(":", 1)[1])
    finally:
        assert child.stdin is not None
        child.stdin.close()
        child.wait(timeout=30)


@contextlib.contextmanager
def serve_here(kind: str, data_dir: Path) -> Iterator[tuple[str, int]]:
    """The gripper's export API on 127.0.0.1 in this process: (url, port)."""
    if kind == "simple":
        with ExportServer(data_dir, "bench", TOKEN) as server:
            yield server.url, server.port
        return
    from polyumi.daemon.cli import simulated_devices
    from polyumi.daemon.config import DaemonConfig, with_overrides
    from polyumi.daemon.web.app import ApiServer, create_app

    config = with_overrides(DaemonConfig(), storage={"data_dir": data_dir, "min_free_mb": 1, "stop_free_mb": 0},
                            session={"gripper": "bench"})
    with simulated_devices(config) as recorder:
        api = ApiServer(create_app(recorder, token=TOKEN), "127.0.0.1", 0)
        api.start()
        try:
            yield f"http://127.0.0.1:{api.port}", api.port
        finally:
            api.stop()


def cpu_s() -> float:
    """CPU seconds of this process so far (client and, in-process, the server)."""
    t = os.times()
    return t.user + t.system


def plain_download(port: int, dest: Path, fsync: bool) -> float:
    """The baseline: GET the file, stream it to disk in BASELINE_CHUNK reads; returns seconds."""
    started = time.perf_counter()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    conn.request("GET", f"/api/export/sessions/{SID}/files/{NAME}", headers={"Authorization": f"Bearer {TOKEN}"})
    response = conn.getresponse()
    if response.status != 200:
        raise RuntimeError(f"baseline GET answered {response.status}")
    buffer = memoryview(bytearray(BASELINE_CHUNK))
    with open(dest, "wb", buffering=0) as f:
        while n := response.readinto(buffer):
            f.write(buffer[:n])
        if fsync:
            os.fsync(f.fileno())
    conn.close()
    return time.perf_counter() - started


def sync_once(url: str, data_dir: Path, progress: Callable[[ProgressEvent], None] | None = None) -> tuple[float, int]:
    """One `polyumi sync` run; returns (seconds, body bytes received)."""
    started = time.perf_counter()
    report = SyncEngine(SyncOptions(data_dir, token=TOKEN, backoff_s=0.05, retries=8), progress).run([url])
    seconds = time.perf_counter() - started
    if not (report.ok or report.interrupted):
        raise RuntimeError(f"sync failed: {report.failures()}")
    return seconds, report.bytes


def resume_after_ctrl_c(url: str, data_dir: Path, size: int) -> float:
    """Stop at 50 % (KeyboardInterrupt from the progress callback), run again; bytes / size."""
    def ctrl_c(event: ProgressEvent) -> None:
        if event.file == NAME and event.completed >= size // 2:
            raise KeyboardInterrupt

    _, first = sync_once(url, data_dir, ctrl_c)
    _, second = sync_once(url, data_dir)
    return (first + second) / size


def resume_after_cut(port: int, data_dir: Path, size: int) -> float:
    """The connection cut at 50 % (fault proxy), resumed with Range in the same run; bytes / size."""
    with FaultProxy(port) as proxy:
        proxy.cut(size // 2)
        _, received = sync_once(proxy.url, data_dir)
        if proxy.applied != [f"cut@{size // 2}"]:
            raise RuntimeError(f"the cut did not happen: {proxy.applied}")
    return received / size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mb", type=float, default=200.0, help="File size in MB.")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--server", choices=("daemon", "simple"), default="daemon")
    parser.add_argument("--dir", type=Path, default=None, help="Where the downloads go (default: a temp folder).")
    parser.add_argument("--serve", choices=("daemon", "simple"), default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve:  # the child process of serve(): serve --dir until stdin closes
        with serve_here(args.serve, args.dir) as (url, _):
            print(url, flush=True)
            sys.stdin.read()
        return
    with tempfile.TemporaryDirectory() as src, tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        root = Path(tmp)
        _, size = make_session(Path(src) / "gripper", int(args.mb * 1e6))
        with serve(args.server, Path(src) / "gripper") as (url, port):
            plain: list[float] = []
            durable: list[float] = []
            synced: list[float] = []
            cpu = {"plain": 0.0, "sync": 0.0}
            for i in range(args.repeats):
                before = cpu_s()
                plain.append(plain_download(port, root / "plain.bin", fsync=False))
                cpu["plain"] += cpu_s() - before
                (root / "plain.bin").unlink()
                host = root / f"host-{i}"
                before = cpu_s()
                seconds, received = sync_once(url, host)
                cpu["sync"] += cpu_s() - before
                if received != size:
                    raise RuntimeError(f"the sync received {received} bytes, expected {size}")
                synced.append(seconds)
                shutil.rmtree(host)
                durable.append(plain_download(port, root / "plain.bin", fsync=True))
                (root / "plain.bin").unlink()
            ctrl_c = resume_after_ctrl_c(url, root / "host-ctrl-c", size)
            cut = resume_after_cut(port, root / "host-cut", size)
    mb = size / 1e6
    rate: dict[str, float] = {k: mb / statistics.median(v) for k, v in
                              (("plain", plain), ("plain_fsync", durable), ("sync", synced))}
    # Each sync run against the baseline runs next to it (a loaded box drifts), and best against best.
    paired = statistics.median(p / s for p, s in zip(plain, synced, strict=True))
    paired_fsync = statistics.median(p / s for p, s in zip(durable, synced, strict=True))
    best = min(plain) / min(synced)
    figures: dict[str, Any] = {
        "bench": "sync", "server": args.server, "dir": str(args.dir or tempfile.gettempdir()),
        "file_mb": round(mb, 1), "repeats": args.repeats,
        "cpus": os.cpu_count(), "load_1min": round(os.getloadavg()[0], 2),
        "plain_mb_s": round(rate["plain"], 1), "plain_fsync_mb_s": round(rate["plain_fsync"], 1),
        "sync_mb_s": round(rate["sync"], 1), "ratio_sync_plain": round(paired, 3),
        "ratio_sync_plain_best": round(best, 3), "ratio_sync_plain_fsync": round(paired_fsync, 3),
        "cpu_s_per_gb_plain": round(cpu["plain"] / args.repeats / mb * 1e3, 2),
        "cpu_s_per_gb_sync": round(cpu["sync"] / args.repeats / mb * 1e3, 2),
        "resume_ctrl_c_bytes_ratio": round(ctrl_c, 4), "resume_cut_bytes_ratio": round(cut, 4),
    }
    print(f"{'figure':56} {'value':>10}  target")
    print(f"{f'plain streaming GET to disk (MB/s, median of {args.repeats})':56} {rate['plain']:10.1f}")
    print(f"{'  the same with an fsync at the end (MB/s)':56} {rate['plain_fsync']:10.1f}")
    print(f"{'polyumi sync into an empty folder (MB/s)':56} {rate['sync']:10.1f}")
    print(f"{'  ratio sync / plain GET (median of adjacent pairs)':56} {paired:10.3f}  >= 0.8")
    print(f"{'  ratio sync / plain GET (best run of each)':56} {best:10.3f}")
    print(f"{'  ratio sync / plain GET + fsync (median of pairs)':56} {paired_fsync:10.3f}")
    print(f"{'CPU s per GB, plain GET (client and server)':56} {figures['cpu_s_per_gb_plain']:10.2f}")
    print(f"{'CPU s per GB, sync (client and server)':56} {figures['cpu_s_per_gb_sync']:10.2f}")
    print(f"{'bytes to finish after Ctrl-C at 50 % / file size':56} {ctrl_c:10.4f}  <= 1.05")
    print(f"{'bytes to finish after a cut at 50 % / file size':56} {cut:10.4f}  <= 1.05")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
