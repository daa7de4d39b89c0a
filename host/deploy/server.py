"""The inference server: a policy on the GPU machine, answering the robot loop's observations over TCP.

`polyumi serve --checkpoint RUN_DIR` loads the run's policy (`load_policy`), warms it up and serves it;
`InferenceClient("tcp://HOST:PORT")` (client.py) talks to it. Messages (wire.py: msgpack, numpy arrays as raw
bytes, length-prefixed frames), each answered in order on the same connection:

    {"op": "predict", "id": n, "obs": {...}, "sent_t": t}
        → {"id": n, "chunk": (16, 10) float32, "timing": {"recv_t", "start_t", "end_t", "inference_ms"},
           "server": {"policy", "step", "served"}}
    {"op": "health"} → {"ok": true, "policy", "device", "step", "checkpoint", "image_size", "history",
                        "uptime_s", "served", "clients", "wire"}
    {"op": "reset", "seed": s | null} → {"ok": true}
    anything that fails → {"error": "...", "id": n} (the client raises InferenceError)

recv_t / start_t / end_t are the server's wall clock (time.time()): their differences are exact, comparisons
with the client's `sent_t` only as good as the two machines' clock sync. Each connection has its own thread;
predictions are serialized (one policy, one GPU stream), so several clients work but queue behind each other.
A connection may sit idle between requests for as long as it likes; one that sends part of a request and
then nothing for `frame_timeout_s` (30 s) is closed, so a stalled client does not hold its thread forever.

This module imports only the standard library and typer at load time: `polyumi` must start on machines
without numpy, msgpack or torch (the gripper's Pi); the server's dependencies are imported when it starts.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType, TracebackType
from typing import TYPE_CHECKING, Any

import typer

if TYPE_CHECKING:
    from polyumi.host.deploy.types import Policy

logger = logging.getLogger(__name__)

__all__ = ["DEFAULT_PORT", "InferenceServer", "policy_info", "serve", "serve_cmd", "warm_up"]

DEFAULT_PORT = 8765
FRAME_TIMEOUT_S = 30.0  # once a request's header arrived, the rest must arrive within this
DEPLOY_HINT = "the deployment extras are not installed: pip install 'polyumi[deploy]'"
TRAIN_HINT = "the learning stack is not installed: pip install 'polyumi[train]' (install torch first)"


def policy_info(policy: Policy) -> dict[str, Any]:
    """What health reports about a policy: its name (the training config's policy, else the class), device,
    training step, checkpoint, image size and history where the policy has them (a LoadedPolicy does)."""
    config = getattr(policy, "config", None)
    step = getattr(policy, "step", None)
    checkpoint = getattr(policy, "checkpoint", None)
    data = getattr(config, "data", None)
    make = getattr(data, "dataset_config", None)
    dataset = make() if callable(make) else data
    image_size = getattr(dataset, "image_size", None)
    history = getattr(dataset, "history", None)
    return {"policy": str(getattr(config, "policy", None) or type(policy).__name__),
            "device": str(getattr(policy, "device", "cpu")),
            "step": int(step) if isinstance(step, int) else None,
            "checkpoint": str(checkpoint) if checkpoint is not None else None,
            "image_size": int(image_size) if isinstance(image_size, int) else None,
            "history": int(history) if isinstance(history, int) else None}


class InferenceServer:
    """A TCP server for one policy (see the module docstring). port 0 picks a free port (`address`, `url`).

    delay_s: sleep this long before each prediction (latency injection, to rehearse a slow network or GPU).
    """

    def __init__(self, policy: Policy, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 info: dict[str, Any] | None = None, delay_s: float = 0.0, max_frame: int | None = None,
                 frame_timeout_s: float = FRAME_TIMEOUT_S) -> None:
        from polyumi.host.deploy import wire
        from polyumi.host.errors import DeployError

        if delay_s < 0:
            raise DeployError(f"InferenceServer: delay_s must be >= 0, got {delay_s}")
        if not frame_timeout_s > 0:
            raise DeployError(f"InferenceServer: frame_timeout_s must be > 0, got {frame_timeout_s}")
        self.frame_timeout_s = frame_timeout_s
        self.policy = policy
        self.host = host
        self.port = port
        self.delay_s = delay_s
        self.max_frame = wire.MAX_FRAME if max_frame is None else max_frame
        self.info = {**policy_info(policy), **(info or {})}
        self.served = 0
        self._policy_lock = threading.Lock()
        self._stop = threading.Event()
        self._listener: socket.socket | None = None
        self._accept_thread: threading.Thread | None = None
        self._conns: dict[socket.socket, threading.Thread] = {}
        self._conns_lock = threading.Lock()
        self._started = time.monotonic()

    # -- lifecycle -----------------------------------------------------------------------------------------
    def start(self) -> InferenceServer:
        """Bind and start accepting connections in a background thread; returns self."""
        from polyumi.host.errors import DeployError

        if self._listener is not None:
            return self
        try:
            listener = socket.create_server((self.host, self.port), backlog=8, reuse_port=False)
        except OSError as exc:
            raise DeployError(f"inference server: cannot listen on {self.host}:{self.port} ({exc})") from exc
        listener.settimeout(0.1)  # the accept loop checks the stop flag this often
        self._listener = listener
        self.port = int(listener.getsockname()[1])
        self._started = time.monotonic()
        self._stop.clear()
        self._accept_thread = threading.Thread(target=self._accept_loop, name="inference-accept", daemon=True)
        self._accept_thread.start()
        logger.info("serving %s (step %s) on %s at %s", self.info["policy"], self.info["step"], self.info["device"],
                    self.url)
        return self

    @property
    def address(self) -> tuple[str, int]:
        return self.host, self.port

    @property
    def url(self) -> str:
        """The URL clients use: tcp://HOST:PORT."""
        return f"tcp://{self.host}:{self.port}"

    def serve_forever(self, stop: threading.Event | None = None) -> None:
        """Block until stop() (or `stop` is set, or KeyboardInterrupt); starts the server if needed."""
        self.start()
        while not self._stop.is_set() and not (stop is not None and stop.is_set()):
            self._stop.wait(0.2)

    def stop(self) -> None:
        """Stop accepting, close every connection and wait for the threads; idempotent."""
        self._stop.set()
        if self._accept_thread is not None:
            self._accept_thread.join()
            self._accept_thread = None
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        with self._conns_lock:
            conns = list(self._conns.items())
        for conn, _ in conns:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)  # wakes the handler's blocking recv
        for _, thread in conns:
            thread.join(timeout=5.0)
        logger.info("inference server on port %d stopped after %d prediction(s)", self.port, self.served)

    def __enter__(self) -> InferenceServer:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    # -- connections ---------------------------------------------------------------------------------------
    def _accept_loop(self) -> None:
        listener = self._listener
        while listener is not None and not self._stop.is_set():
            try:
                conn, peer = listener.accept()
            except TimeoutError:
                continue
            except OSError as exc:
                if not self._stop.is_set():
                    logger.error("inference server: accept failed: %s", exc)
                break
            conn.settimeout(None)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            thread = threading.Thread(target=self._serve_connection, args=(conn, peer), daemon=True,
                                      name=f"inference-{peer[0]}:{peer[1]}")
            with self._conns_lock:
                self._conns[conn] = thread
            thread.start()

    def _serve_connection(self, conn: socket.socket, peer: tuple[Any, ...]) -> None:
        from polyumi.host.deploy import wire
        from polyumi.host.errors import InferenceError

        logger.info("client %s:%s connected", peer[0], peer[1])
        try:
            while not self._stop.is_set():
                conn.settimeout(None)  # between requests a client may be idle for as long as it likes
                try:
                    message = wire.recv_message(conn, self.max_frame, frame_timeout_s=self.frame_timeout_s)
                except TimeoutError:  # a request begun and never finished: it would hold this thread forever
                    logger.warning("client %s:%s sent part of a request and nothing for %.0f s; closing",
                                   peer[0], peer[1], self.frame_timeout_s)
                    break
                except InferenceError as exc:  # oversized or undecodable: the stream cannot be trusted any more
                    logger.warning("client %s:%s sent a bad frame (%s); closing", peer[0], peer[1], exc)
                    self._send(conn, {"error": str(exc)})
                    break
                except OSError:
                    break
                if message is None:
                    break
                reply = self.handle(message, time.time())
                if not self._send(conn, reply):
                    break
        finally:
            with self._conns_lock:
                self._conns.pop(conn, None)
            conn.close()
            logger.info("client %s:%s disconnected", peer[0], peer[1])

    def _send(self, conn: socket.socket, reply: dict[str, Any]) -> bool:
        from polyumi.host.deploy import wire
        from polyumi.host.errors import InferenceError

        try:
            wire.send_message(conn, reply, self.max_frame)
        except InferenceError as exc:  # the reply itself cannot travel: say so instead
            try:
                wire.send_message(conn, {"error": f"reply could not be encoded: {exc}", "id": reply.get("id")})
            except OSError:
                return False
        except OSError:
            return False
        return True

    # -- messages (sans-I/O: a message in, a reply out) ----------------------------------------------------
    def handle(self, message: Any, recv_t: float) -> dict[str, Any]:
        """The reply to one decoded message received at `recv_t` (server wall clock)."""
        from polyumi.host.errors import InferenceError

        if not isinstance(message, dict):
            return {"error": f"expected a map with an 'op', got {type(message).__name__}"}
        op, rid = message.get("op"), message.get("id")
        try:
            if op == "predict":
                return self._predict(message, recv_t)
            if op == "health":
                return self.health()
            if op == "reset":
                seed = message.get("seed")
                if seed is not None and not isinstance(seed, int):
                    raise InferenceError(f"reset: seed must be an integer or null, got {seed!r}")
                with self._policy_lock:
                    self.policy.reset(seed)
                logger.info("policy reset (seed %s)", seed)
                return {"ok": True, "id": rid}
            return {"error": f"unknown op {op!r} (expected predict, health or reset)", "id": rid}
        except InferenceError as exc:
            return {"error": str(exc), "id": rid}
        except Exception as exc:  # a policy failure answers this request; the server keeps serving
            logger.exception("op %s failed", op)
            return {"error": f"{op} failed: {type(exc).__name__}: {exc}", "id": rid}

    def _predict(self, message: dict[str, Any], recv_t: float) -> dict[str, Any]:
        from polyumi.host.deploy import wire
        from polyumi.host.deploy.client import check_chunk

        obs = wire.obs_from_dict(message.get("obs"))
        with self._policy_lock:
            start_t = time.time()
            if self.delay_s:
                time.sleep(self.delay_s)
            t0 = time.perf_counter()
            out = self.policy.predict(obs)
            inference_ms = (time.perf_counter() - t0) * 1e3
            self.served += 1
            served = self.served
        chunk = check_chunk(out)
        return {"id": message.get("id"), "chunk": chunk,
                "timing": {"recv_t": recv_t, "start_t": start_t, "end_t": time.time(), "inference_ms": inference_ms},
                "server": {"policy": self.info["policy"], "step": self.info["step"], "served": served}}

    def health(self) -> dict[str, Any]:
        from polyumi.host.deploy import wire

        with self._conns_lock:
            clients = len(self._conns)
        return {"ok": True, **self.info, "uptime_s": time.monotonic() - self._started, "served": self.served,
                "clients": clients, "wire": wire.WIRE_VERSION}


def serve(policy: Policy, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *, info: dict[str, Any] | None = None,
          delay_s: float = 0.0, on_ready: Callable[[InferenceServer], None] | None = None,
          stop: threading.Event | None = None) -> None:
    """Serve `policy` until `stop` is set or KeyboardInterrupt (which propagates after a clean shutdown)."""
    with InferenceServer(policy, host, port, info=info, delay_s=delay_s) as server:
        if on_ready is not None:
            on_ready(server)
        server.serve_forever(stop)


def warm_up(policy: Policy, history: int | None = None) -> float:
    """One prediction on a blank observation, so the first real one does not pay for CUDA / cuDNN start-up;
    the policy is reset afterwards (its sampling seed as loaded). Returns the warm-up's seconds."""
    import numpy as np

    from polyumi.learning.data.features import AUDIO_SAMPLES, HISTORY, IMAGE_SIZE, RawObservation

    h = int(history or policy_info(policy)["history"] or HISTORY)
    image = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
    pose = np.eye(4)
    obs = RawObservation(wrist=[image] * h, tactile=[image] * h, audio=np.zeros(AUDIO_SAMPLES, np.float32),
                         poses=[pose] * h, widths=[0.05] * h, start_pose=pose)
    t0 = time.perf_counter()
    policy.predict(obs)
    policy.reset(None)
    return time.perf_counter() - t0


def _fail(message: str) -> typer.Exit:
    typer.secho(f"error: {message}", err=True, fg=typer.colors.RED)
    return typer.Exit(code=1)


def _sigterm(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt  # unwind: the server closes its connections


def serve_cmd(
    checkpoint: Path = typer.Option(..., "--checkpoint", help="A run folder (its checkpoints/latest.pt) or a "
                                    "checkpoint file."),
    host: str = typer.Option("127.0.0.1", "--host", help="The address to listen on (0.0.0.0: every interface)."),
    port: int = typer.Option(DEFAULT_PORT, "--port", min=0, max=65535, help="The TCP port (0: pick a free one)."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when present), cpu, cuda or cuda:N."),
    steps: int | None = typer.Option(None, "--steps", min=1, help="Flow / denoising steps per prediction "
                                     "(default: the model config's)."),
    seed: int = typer.Option(0, "--seed", help="The sampling seed (the client's reset may change it)."),
    delay_ms: float = typer.Option(0.0, "--delay-ms", min=0.0, help="Add this much latency to every prediction "
                                   "(rehearse a slow network or GPU)."),
    warmup: bool = typer.Option(True, "--warmup/--no-warmup", help="Run one blank prediction before serving."),
) -> None:
    """Serve a trained policy to the robot loop (`polyumi deploy --server tcp://HOST:PORT`).

    The first line on stdout says what is served and where ("serving ... at tcp://HOST:PORT"). Ctrl-C or
    SIGTERM stops it cleanly (exit 0). Wire format and messages: docs/inference-server.md.

    Usage: polyumi serve --checkpoint runs/wipe
           polyumi serve --checkpoint runs/wipe --host 0.0.0.0 --port 8765 --device cuda:0 --steps 10
    """
    try:
        import msgpack  # noqa: F401
        import numpy  # noqa: F401
    except ImportError as exc:
        raise _fail(f"{DEPLOY_HINT} ({exc.name} is missing)") from exc
    try:
        import torch  # noqa: F401

        from polyumi.learning.policy import load_policy
    except ImportError as exc:
        raise _fail(f"{TRAIN_HINT} ({exc.name} is missing)") from exc
    from polyumi.host.errors import DeployError
    from polyumi.learning.errors import LearningError

    try:
        policy = load_policy(checkpoint, device=device, seed=seed, steps=steps)
        if warmup:
            try:
                logger.info("warm-up prediction took %.0f ms", warm_up(policy) * 1e3)
            except Exception as exc:  # a broken model or device: say so before anyone connects
                raise _fail(f"warm-up prediction failed: {type(exc).__name__}: {exc}") from exc

        def ready(server: InferenceServer) -> None:
            info = server.info
            typer.echo(f"serving {info['policy']} (step {info['step']}) on {info['device']} at {server.url}")
            sys.stdout.flush()

        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, _sigterm)
        serve(policy, host, port, delay_s=delay_ms / 1e3, on_ready=ready)
    except (LearningError, DeployError) as exc:
        raise _fail(str(exc)) from exc
    except KeyboardInterrupt:
        typer.echo("stopped", err=True)
