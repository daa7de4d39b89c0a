"""The real FR3 behind `types.Arm`: franky-control's C++ Cartesian impedance tracker, fed from a Python thread.

libfranka runs franky's impedance law (pose error clipped, stiffness and damping, nullspace posture task,
Coriolis compensation, torque-rate limit; gravity is added by the FR3's firmware) in its own 1 kHz real-time
thread, so a Python hiccup never misses a torque packet: it only delays a reference update. A background
thread here wakes every `period_s` (the tracker's `tick()` paces it), samples the current trajectory at the
monotonic clock (`interpolate.TrajectorySampler`: linear + slerp, held at its ends; each trajectory started at
the current command and speed-limited by `interpolate.limit_speed`, as in `SimArm`) and hands the tracker that
pose plus the segment's twist as feed-forward (so the damping acts on the tracking error, not on the motion).

Safety monitor: the `StateMonitor` given to `wait_until` becomes the arm's current monitor, and the feeder thread
runs it on every state sample (1 kHz), also while the 10 Hz loop is busy outside `wait_until` (reading sensors,
planning, recording). On a stop reason the feeder holds the measured pose in that same tick and records the
reason; the next `wait_until`, `set_trajectory` or `hold` stops the arm and raises `SafetyStop` (sticky until
`reset()`). `home(q)` moves the joints to a start posture with a blocking franky `JointMotion` between episodes.

Errors: a libfranka reflex (a collision, a joint limit, a torque discontinuity) or a lost connection ends the
tracker's motion; the feeder thread notices (`tick()` returns None), collects libfranka's exception and marks
the arm failed. The next `wait_until`, `set_trajectory` or `hold` then stops the arm with
`StopReason.ROBOT_ERROR` and raises `RobotError` with libfranka's message. Connecting errors (FCI off, no
route, no real-time kernel) also become `RobotError`, with what to check. Lab setup and how to run: docs/fr3.md.

Frames: poses are franky's `O_T_EE` (the end-effector frame configured in Desk, or `ne_t_ee` here) in the
robot's base frame. The external wrench is libfranka's estimate `O_F_ext_hat_K` with its sign flipped, so it is
the wrench the environment applies to the end effector, like `Scene.contact_wrench()` in simulation.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt

from polyumi.host.deploy.controller import ImpedanceGains
from polyumi.host.deploy.interpolate import MAX_ANGULAR_SPEED, MAX_LINEAR_SPEED, TrajectorySampler, limit_speed
from polyumi.host.deploy.types import ArmState, StateMonitor, StopReason, Trajectory
from polyumi.host.errors import RobotError, SafetyStop

logger = logging.getLogger(__name__)

__all__ = ["COLLISION_FORCE_N", "COLLISION_TORQUE_NM", "FR3_JOINT_LOWER", "FR3_JOINT_UPPER", "HOME_SETTLE_S",
           "HOME_TOLERANCE_RAD", "FrankyArm", "TrackerGains", "tracker_gains"]

# FR3 joint limits (Franka's FR3 datasheet, rad); franky's soft joint-limit repulsion uses them too.
FR3_JOINT_LOWER = np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159])
FR3_JOINT_UPPER = np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159])
# libfranka's collision reflex thresholds (all joints / all axes). franky's defaults (20 Nm, 30 N) trip on the
# pressing a wiping task needs; these sit above the safety monitor's external-force stop (SafetyConfig, 60 N), so
# our clean stop acts first and the reflex remains the backstop.
COLLISION_TORQUE_NM = 50.0
COLLISION_FORCE_N = 80.0
FCI_CYCLE_S = 0.001  # libfranka's control period: franky's max_delta_tau is per cycle
_POLL_S = 0.002  # wait_until polls state, `until` and failures at this period (< the protocol's 10 ms)
_JOIN_S = 3.0  # how long stop() waits for the torque-stop motion (its own cap is 2 s) and the thread
HOME_TOLERANCE_RAD = 0.005  # home(): every joint within this of the target once the motion has settled
HOME_SETTLE_S = 1.0  # home(): how long the joints may take to settle after franky's motion finished


@dataclass(frozen=True)
class TrackerGains:
    """`ImpedanceGains` translated into franky's units: what `CartesianImpedanceTracker` is built with."""

    stiffness: np.ndarray  # (6,) [N/m ×3, Nm/rad ×3], base frame
    damping: np.ndarray | None  # (6,) [Ns/m ×3, Nms/rad ×3]; None: franky's critical damping 2·sqrt(k)
    translational_error_clip: np.ndarray  # (3,) m
    rotational_error_clip: np.ndarray  # (3,) rad
    max_delta_tau: float  # Nm per 1 ms cycle
    posture_stiffness: np.ndarray  # (7,) Nm/rad
    posture_damping: np.ndarray | None  # (7,) Nms/rad; None: critical 2·sqrt(k)

    def __post_init__(self) -> None:
        shapes = {"stiffness": (self.stiffness, 6), "translational_error_clip": (self.translational_error_clip, 3),
                  "rotational_error_clip": (self.rotational_error_clip, 3),
                  "posture_stiffness": (self.posture_stiffness, 7)}
        for name, (value, n) in shapes.items():
            if value.shape != (n,) or not np.all(np.isfinite(value)) or np.any(value < 0):
                raise RobotError(f"tracker gains: {name} must be {n} finite values >= 0, got {value}")
        if not self.max_delta_tau > 0:
            raise RobotError(f"tracker gains: max_delta_tau must be > 0 Nm per cycle, got {self.max_delta_tau}")


def _vec(value: npt.ArrayLike, n: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)).copy()


def tracker_gains(gains: ImpedanceGains) -> TrackerGains:
    """Map our controller's gains onto franky's tracker: the same law, so the sim-tuned gains carry over.

    Damping: both use D = 2ζ·sqrt(K) per axis (translational and rotational ζ); ζ = 1 for both leaves damping
    unset so franky tracks the critical value against its smoothed stiffness, otherwise the (6,) vector
    `gains.damping` is sent. The torque-rate limit in Nm/s becomes Nm per 1 ms FCI cycle. The torque limits
    are the FR3 firmware's own and are not sent.
    """
    unit = float(gains.damping_ratio) == 1.0 and float(gains.rotational_damping_ratio) == 1.0
    return TrackerGains(
        stiffness=np.array(gains.stiffness, dtype=np.float64),
        damping=None if unit else np.array(gains.damping, dtype=np.float64),
        translational_error_clip=_vec(gains.translational_clip, 3),
        rotational_error_clip=_vec(gains.rotational_clip, 3),
        max_delta_tau=float(gains.max_torque_rate) * FCI_CYCLE_S,
        posture_stiffness=_vec(gains.nullspace_stiffness, 7),
        posture_damping=_vec(gains.nullspace_damping, 7),
    )


def _text(exc: BaseException) -> str:
    """An exception as one line (libfranka appends its log of the last states on further lines)."""
    return f"{type(exc).__name__}: " + "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())


def _import_franky() -> Any:
    try:
        import franky
    except ImportError as exc:  # pragma: no cover - franky-control is a dependency
        raise RobotError("the FR3 backend needs franky-control: pip install franky-control") from exc
    return franky


@contextmanager
def keep_thread_scheduling() -> Iterator[None]:
    """Put the calling thread's scheduling policy back after the block.

    libfranka raises the thread that connects or controls to SCHED_FIFO at the highest priority, also with
    `RealtimeConfig.Ignore` wherever it is allowed to (root, rtprio). On the caller's thread that made the
    whole deploy loop real-time, and every process started from it after (a browser, a simulator): in a
    busy loop such a process starves everything else on its core. Only the feeder thread, the 1 kHz loop,
    runs real-time (`_make_thread_realtime`).
    """
    policy, priority = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    try:
        yield
    finally:
        if (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) != (policy, priority):
            os.sched_setscheduler(0, policy, os.sched_param(priority))  # lowering it is always allowed
            logger.debug("libfranka changed this thread's scheduling; restored policy %d", policy)


def _make_thread_realtime(required: bool) -> None:
    """SCHED_FIFO at the highest priority for the calling thread, the feeder: libfranka's choice for the thread
    that runs its 1 kHz loop. Tried as libfranka does, also when not `required` (`realtime=False`: franky-sim);
    a refusal is a warning only when it is."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(os.sched_get_priority_max(os.SCHED_FIFO)))
    except OSError as exc:
        log = logger.warning if required else logger.debug
        log("FR3: the 1 kHz feeder cannot run real-time (%s); allow rtprio for this user (docs/fr3.md), or "
            "expect communication reflexes under load", exc)


class FrankyArm:
    """An FR3 on franky-control: `types.Arm` with franky's C++ Cartesian impedance tracker.

    Connects in the constructor (RobotError on failure, nothing left open); the tracker starts, seeded at the
    measured pose, on the first `set_trajectory`/`hold`. Like `SimArm`, incoming trajectories start at the
    current command and are retimed to `max_linear`/`max_angular` (`interpolate.limit_speed`), and after
    `stop()` trajectories are ignored until `reset()` (which starts a new tracker on the next command, so one
    arm serves many episodes). A libfranka error is sticky: `recover()` runs the automatic error recovery.
    Use as a context manager or call `close()`.

    The state monitor runs in the feeder thread on every sample (see `wait_until` and `set_monitor`); a stop
    reason holds the arm at once and makes the next `wait_until`/`set_trajectory`/`hold` raise `SafetyStop`.
    `home(q)` is a blocking joint move between episodes (the tracker restarts on the next command).

    `realtime=False` runs libfranka without real-time scheduling: for franky-sim and a desk test only; the real
    arm needs a PREEMPT_RT kernel (docs/fr3.md). `posture_q` is the nullspace posture (default: the joints at
    connection). `ne_t_ee` (4×4, nominal end effector → TCP, sent with `set_ee`) puts the TCP between the
    PolyUMI fingertips when Desk's end-effector configuration does not. `collision_torque_nm` /
    `collision_force_n` are libfranka's reflex thresholds (above the safety monitor's force stop; docs/fr3.md).
    `recover=True` clears a robot found in an error state at connection instead of refusing it.
    """

    def __init__(
        self,
        host: str,
        gains: ImpedanceGains | None = None,
        *,
        period_s: float = 0.001,
        realtime: bool = True,
        posture_q: npt.ArrayLike | None = None,
        ne_t_ee: npt.ArrayLike | None = None,
        max_linear: float = MAX_LINEAR_SPEED,
        max_angular: float = MAX_ANGULAR_SPEED,
        collision_torque_nm: float = COLLISION_TORQUE_NM,
        collision_force_n: float = COLLISION_FORCE_N,
        feedforward: bool = True,
        recover: bool = False,
    ) -> None:
        if not 0.0 < period_s <= 0.02:
            raise RobotError(f"period_s must be in (0, 0.02] s (the reference update period), got {period_s}")
        self._franky = _import_franky()
        self.host = host
        self.gains = gains if gains is not None else ImpedanceGains()
        self.tracker_gains = tracker_gains(self.gains)
        self.period_s = float(period_s)
        self.max_linear = float(max_linear)
        self.max_angular = float(max_angular)
        self._feedforward = feedforward
        self._lock = threading.Lock()
        self._sampler: TrajectorySampler | None = None  # None: hold self._command
        self._command = np.eye(4)  # the pose the tracker was last given
        self._raw: tuple[float, Any] | None = None  # (t, franky RobotState) sampled by the feeder thread
        self._tracker: Any = None
        self._thread: threading.Thread | None = None
        self._halt = threading.Event()
        self._error: str | None = None  # set once libfranka ended the tracker; sticky until recover()
        self._stopped: StopReason | None = None
        self._monitor: StateMonitor | None = None  # run by the feeder on every sample (set_monitor/wait_until)
        self._state: ArmState | None = None  # the feeder's newest sample as an ArmState (when it had a monitor)
        self._trip: tuple[StopReason, str] | None = None  # the monitor's stop, set by the feeder; until reset()
        self.ticks = 0  # reference updates sent, over all tracker sessions
        self.realtime = realtime  # required real-time; the feeder tries SCHED_FIFO anyway, the caller's thread never
        with keep_thread_scheduling():
            self._robot: Any = self._connect(realtime, collision_torque_nm, collision_force_n, recover)
        try:
            if ne_t_ee is not None:
                t = np.asarray(ne_t_ee, dtype=np.float64)
                if t.shape != (4, 4):
                    raise RobotError(f"ne_t_ee must be a 4x4 transform, got shape {t.shape}")
                with self._vendor("setting the end effector (NE_T_EE)"):
                    self._robot.set_ee(t.flatten(order="F").tolist())
            with self._vendor("reading the robot state"):
                q0 = np.array(self._robot.state.q, dtype=np.float64)
            self.posture_q = q0 if posture_q is None else np.asarray(posture_q, dtype=np.float64)
            if self.posture_q.shape != (7,):
                raise RobotError(f"posture_q must have 7 joint angles, got shape {self.posture_q.shape}")
        except BaseException:
            self._robot = None
            raise
        logger.info("FR3 at %s connected (q=%s); impedance k=%s, reference period %.1f ms", host,
                    np.round(q0, 3).tolist(), self.tracker_gains.stiffness.tolist(), 1e3 * self.period_s)

    # --- connection and vendor errors -------------------------------------------------------------------------

    def _errors(self) -> tuple[type[BaseException], ...]:
        f = self._franky
        # libfranka's exceptions share franky.Exception; calls on a dead connection raise RuntimeError.
        return (f.Exception, f.InvalidMotionTypeException, f.MotionReuseException, f.TorqueSignalTimeoutException,
                RuntimeError)

    @contextmanager
    def _vendor(self, what: str) -> Iterator[None]:
        """Translate franky/libfranka exceptions raised while doing `what` into RobotError; the calling thread
        keeps its scheduling (`keep_thread_scheduling`)."""
        try:
            with keep_thread_scheduling():
                yield
        except self._errors() as exc:
            raise RobotError(f"FR3 at {self.host}: {what} failed: {_text(exc)}") from exc

    def _connect(self, realtime: bool, torque_nm: float, force_n: float, recover: bool) -> Any:
        f = self._franky
        config = f.RealtimeConfig.Enforce if realtime else f.RealtimeConfig.Ignore
        try:
            robot = f.Robot(self.host, realtime_config=config, default_torque_threshold=torque_nm,
                            default_force_threshold=force_n)
        except f.RealtimeException as exc:
            raise RobotError(
                f"FR3 at {self.host}: libfranka needs real-time scheduling ({exc}); boot the PREEMPT_RT kernel and "
                "allow rtprio for your user (docs/fr3.md), or pass realtime=False for franky-sim") from exc
        except f.IncompatibleVersionException as exc:
            raise RobotError(f"FR3 at {self.host}: libfranka and the robot's system version disagree ({exc}); "
                             "install the franky-control build for this system version (docs/fr3.md)") from exc
        except self._errors() as exc:
            raise RobotError(
                f"FR3 at {self.host}: cannot connect ({_text(exc)}); check the cable to the control "
                "box's LAN port, the address, that FCI is activated in Desk and the brakes are open (docs/fr3.md)"
            ) from exc
        try:
            if robot.has_errors:
                errors = robot.state.current_errors
                if not recover:
                    raise RobotError(f"FR3 at {self.host} is in an error state ({errors}); clear it in Desk or "
                                     "connect with recover=True (automatic error recovery)")
                logger.warning("FR3 at %s: recovering from %s", self.host, errors)
                robot.recover_from_errors()
        except self._errors() as exc:
            raise RobotError(f"FR3 at {self.host}: reading or clearing its error state failed: {exc}") from exc
        return robot

    def _check_open(self) -> None:
        if self._robot is None:
            raise RobotError(f"FR3 at {self.host}: used after close()")

    # --- the tracker session and its feeder thread ------------------------------------------------------------

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            message = self._error
            self.stop(StopReason.ROBOT_ERROR)
            raise RobotError(message)

    def _raise_if_tripped(self) -> None:
        trip = self._trip
        if trip is not None:
            reason, detail = trip
            self.stop(reason)
            raise SafetyStop(reason.value, detail)

    def _running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _ensure_running(self) -> None:
        self._raise_if_failed()
        if self._running():
            return
        f, g = self._franky, self.tracker_gains
        posture = f.PostureTask(self.posture_q, g.posture_stiffness, g.posture_damping)
        with self._vendor("starting the Cartesian impedance tracker"):
            tracker = f.CartesianImpedanceTracker(
                self._robot,
                gains=f.CartesianImpedanceGains.diagonal(g.stiffness, g.damping),
                translational_error_clip=g.translational_error_clip,
                rotational_error_clip=g.rotational_error_clip,
                posture_task=posture,
                max_delta_tau=g.max_delta_tau,
                lower_joint_limits=FR3_JOINT_LOWER,
                upper_joint_limits=FR3_JOINT_UPPER,
                period=self.period_s,
            )
            # The tracker seeded its target with this pose: the first reference continues it, no jump.
            pose = np.array(self._robot.current_pose.end_effector_pose.matrix, dtype=np.float64)
        with self._lock:
            self._command = pose
            self._sampler = None
            self._raw = None
            self._state = None
        self._tracker = tracker
        self._halt.clear()
        self._thread = threading.Thread(target=self._feed, args=(tracker,), name="franky-feeder", daemon=True)
        self._thread.start()
        logger.info("FR3 impedance tracker started at %s", np.round(pose[:3, 3], 4).tolist())

    def _feed(self, tracker: Any) -> None:
        """One reference update per tick until halted, or until libfranka ends the motion (reflex, network).

        Each tick: the newest state → the current monitor (a stop reason holds the measured pose in this same
        tick) → the trajectory sampled at now → the tracker's target."""
        f = self._franky
        _make_thread_realtime(required=self.realtime)
        pose, twist = np.eye(4), np.zeros(6)
        try:
            while not self._halt.is_set():
                if tracker.tick() is None:
                    break
                now = time.monotonic()
                raw = self._robot.state
                monitor = self._monitor if self._trip is None else None
                state = self._convert(now, raw) if monitor is not None else None
                with self._lock:
                    self._raw = (now, raw)
                    self._state = state
                if monitor is not None and state is not None:
                    self._check(monitor, state)
                with self._lock:
                    sampler = self._sampler
                    if sampler is None:
                        pose[:] = self._command
                        twist[:] = 0.0
                    else:
                        sampler.sample_into(now, pose, twist)
                        self._command[:] = pose
                if self._feedforward and sampler is not None and now < sampler.end:
                    tracker.set_target(f.Affine(pose), f.Twist(twist[:3], twist[3:]))
                else:
                    tracker.set_target(f.Affine(pose))
                self.ticks += 1
            if not self._halt.is_set():
                self._fail(self._join_message())  # the motion ended by itself: libfranka stopped it
        except self._errors() as exc:
            self._fail(_text(exc))
        except Exception as exc:  # a bug here must not leave the arm silently unfed
            logger.exception("FR3 feeder thread crashed")
            self._fail(f"the feeder thread crashed: {_text(exc)}")

    def _check(self, monitor: StateMonitor, state: ArmState) -> None:
        """Run the monitor on `state`; on a stop reason hold the measured pose now and record the trip."""
        try:
            reason = monitor(state)
        except Exception as exc:  # a broken monitor is no monitor: stop rather than run unchecked
            logger.exception("FR3: the state monitor raised")
            reason, why = StopReason.ROBOT_ERROR, f"the state monitor raised {_text(exc)}"
        else:
            if reason is None:
                return
            why = "monitor stopped the FR3"
        detail = f"{why} at t={state.t:.3f} s (TCP at {np.round(state.tcp_pose[:3, 3], 4).tolist()} m)"
        with self._lock:  # one critical section: set_trajectory checks the trip under this lock
            self._sampler = None
            self._command = state.tcp_pose.copy()
            self._trip = (reason, detail)
        logger.warning("FR3: safety monitor: %s; holding the measured pose", reason.value)

    def _join_message(self) -> str:
        """Why libfranka ended the motion: the exception join_motion re-raises, else the motion errors."""
        try:
            self._robot.join_motion(1.0)
        except self._errors() as exc:
            return _text(exc)
        try:
            return f"the motion ended (last motion errors: {self._robot.state.last_motion_errors})"
        except self._errors():
            return "the motion ended"

    def _fail(self, message: str) -> None:
        if self._error is None:
            self._error = f"FR3 at {self.host}: the impedance tracker stopped: {message}"
            logger.error("%s", self._error)

    # --- types.Arm ---------------------------------------------------------------------------------------------

    def now(self) -> float:
        """The monotonic clock (s): trajectories and states are timed on it."""
        return time.monotonic()

    def _convert(self, t: float, raw: Any) -> ArmState:
        dq = np.array(raw.dq, dtype=np.float64)
        est = raw.O_dP_EE_est  # franky's Kalman estimate, available while a motion runs
        if est is not None:
            twist = np.concatenate([np.asarray(est.linear, dtype=np.float64), np.asarray(est.angular)])
        else:
            jac = self._robot.model.zero_jacobian(self._franky.Frame.EndEffector, raw)
            twist = np.asarray(jac, dtype=np.float64) @ dq
        return ArmState(
            t=t,
            tcp_pose=np.array(raw.O_T_EE.matrix, dtype=np.float64),
            tcp_twist=twist,
            q=np.array(raw.q, dtype=np.float64),
            dq=dq,
            external_wrench=-np.array(raw.O_F_ext_hat_K, dtype=np.float64),
            joint_lower=FR3_JOINT_LOWER.copy(),
            joint_upper=FR3_JOINT_UPPER.copy(),
        )

    def state(self) -> ArmState:
        """The newest state: the feeder thread's last sample while tracking, else a fresh read."""
        self._check_open()
        with self._lock:
            raw = self._raw if self._running() else None
            cached = self._state
        if raw is not None and cached is not None and cached.t == raw[0]:
            return cached
        with self._vendor("reading the robot state"):
            if raw is None:
                raw = (time.monotonic(), self._robot.state)
            return self._convert(*raw)

    def set_trajectory(self, trajectory: Trajectory) -> None:
        """Track `trajectory` from the next reference update, started at the current command and speed-limited
        (starts the tracker if needed); ignored with a warning after stop() until reset(). Raises SafetyStop
        after the monitor tripped (RobotError after a libfranka error)."""
        self._check_open()
        self._raise_if_failed()
        self._raise_if_tripped()
        if self._stopped is not None:
            logger.warning("FR3: trajectory ignored, the arm is stopped (%s); reset() first", self._stopped.value)
            return
        self._ensure_running()
        with self._lock:
            start = self._command.copy()
        limited = limit_speed(trajectory, start, self.now(), max_linear=self.max_linear, max_angular=self.max_angular)
        sampler = TrajectorySampler(limited)
        with self._lock:
            if self._trip is None:  # the feeder may have tripped meanwhile: its hold wins
                self._sampler = sampler
        self._raise_if_tripped()

    def hold(self) -> None:
        """Track the measured TCP pose (starting the tracker if needed; nothing to do while stopped). Raises
        SafetyStop after the monitor tripped."""
        self._check_open()
        self._raise_if_failed()
        self._raise_if_tripped()
        if self._stopped is not None:
            return
        self._ensure_running()
        pose = self.state().tcp_pose.copy()  # the feeder writes into _command
        with self._lock:
            self._sampler = None
            self._command = pose

    def set_monitor(self, monitor: StateMonitor | None) -> None:
        """Make `monitor` the current state monitor (None: none). The feeder thread calls it with every state
        sample while the tracker runs, from its own thread (so it must be cheap, ~1 ms budget, and only read
        or append shared data); `wait_until` calls it itself while no tracker runs. `reset()` clears it."""
        self._monitor = monitor

    @property
    def monitor(self) -> StateMonitor | None:
        """The current state monitor."""
        return self._monitor

    @property
    def tripped(self) -> StopReason | None:
        """The monitor's stop reason once it tripped (until reset()), else None."""
        return None if self._trip is None else self._trip[0]

    def wait_until(self, t: float, *, monitor: StateMonitor | None = None,
                   until: Callable[[], bool] | None = None) -> None:
        """Sleep until the clock reaches `t` while the tracker runs, checking `until`, the monitor's verdict and
        libfranka errors every 2 ms.

        `monitor` becomes the current monitor (`set_monitor`) and stays so after this returns: the feeder
        thread runs it on every state sample (each sample once), also between calls, so the arm is watched
        while the loop reads sensors or plans. `monitor=None` keeps the current one. When it trips, the feeder
        holds the measured pose at once; this (or the next `set_trajectory`/`hold`) then stops the arm and
        raises SafetyStop, sticky until `reset()`.
        """
        self._check_open()
        if monitor is not None:
            self._monitor = monitor
        last_t: float | None = None
        while True:
            self._raise_if_failed()
            self._raise_if_tripped()
            current = self._monitor
            if current is not None and not self._running():  # no feeder to run it: check here
                state = self.state()
                if state.t != last_t:
                    last_t = state.t
                    self._check(current, state)
                    self._raise_if_tripped()
            if until is not None and until():
                return
            remaining = t - time.monotonic()
            if remaining <= 0:
                return
            time.sleep(min(_POLL_S, remaining))

    def stop(self, reason: StopReason) -> None:
        """Hold the measured pose, then end the tracker with franky's TorqueStopMotion (it ramps into joint
        damping and waits for rest, at most 2 s) so the firmware holds the arm; idempotent."""
        if self._stopped is not None:
            return
        self._stopped = reason
        detail = f": {self._error}" if self._error is not None and reason is StopReason.ROBOT_ERROR else ""
        logger.warning("FR3: stop (%s)%s", reason.value, detail)
        self._end_tracker()

    def _end_tracker(self) -> None:
        """Hold the measured pose, then end the tracker session (TorqueStopMotion) and its feeder thread."""
        thread, tracker = self._thread, self._tracker
        if thread is None:
            return
        if self._error is None and thread.is_alive():
            try:
                pose = np.array(self._robot.state.O_T_EE.matrix, dtype=np.float64)
                with self._lock:
                    self._sampler = None
                    self._command = pose
                time.sleep(3 * self.period_s)  # let the feeder hand the hold pose to the tracker
            except self._errors() as exc:
                logger.warning("FR3 stop: reading the pose to hold failed: %s", exc)
        self._halt.set()
        thread.join(_JOIN_S)
        if thread.is_alive():
            logger.error("FR3 stop: the feeder thread did not end within %.0f s", _JOIN_S)
        self._thread, self._tracker = None, None
        try:
            tracker.stop()
        except self._errors() as exc:
            self._fail(_text(exc))  # a fault that raced with the stop (sticky)

    def home(self, q: npt.ArrayLike, speed_factor: float = 0.1, *, tolerance_rad: float = HOME_TOLERANCE_RAD,
             settle_s: float = HOME_SETTLE_S) -> None:
        """Move the joints to `q` (7, rad) with a blocking franky `JointMotion` (time-optimal, jerk-limited, at
        `speed_factor` × the FR3's velocity/acceleration/jerk limits), e.g. to the start posture before each
        episode; the operator should confirm first: the move is not watched by the state monitor (libfranka's
        reflexes still are).

        Ends a running tracker first (hold, torque stop); it restarts on the next `set_trajectory`/`hold`, and
        this neither needs nor clears `reset()`. Returns once every joint is within `tolerance_rad` of `q`
        (waiting up to `settle_s` after franky's motion finished). RobotError on a bad `q`, on a libfranka
        failure (sticky, like a reflex while tracking: `recover()`) or when `q` is not reached. SafetyStop
        while a monitor trip is pending (`reset()` first). Ctrl-C stops the motion and re-raises.
        """
        self._check_open()
        self._raise_if_failed()
        if self._trip is not None:
            reason, detail = self._trip
            raise SafetyStop(reason.value, f"{detail}; reset() before homing")
        target = np.asarray(q, dtype=np.float64)
        if target.shape != (7,) or not np.all(np.isfinite(target)):
            raise RobotError(f"home: q must be 7 finite joint angles, got {np.asarray(q).tolist()}")
        outside = np.flatnonzero((target <= FR3_JOINT_LOWER) | (target >= FR3_JOINT_UPPER))
        if outside.size:
            raise RobotError(f"home: joints {(outside + 1).tolist()} of {np.round(target, 4).tolist()} lie outside "
                             f"the FR3 limits [{FR3_JOINT_LOWER.tolist()}, {FR3_JOINT_UPPER.tolist()}]")
        if not 0.0 < speed_factor <= 1.0:
            raise RobotError(f"home: speed_factor must be in (0, 1], got {speed_factor}")
        if not (tolerance_rad > 0 and settle_s >= 0):
            raise RobotError(f"home: expected tolerance_rad > 0 and settle_s >= 0, got {tolerance_rad}, {settle_s}")
        self._end_tracker()
        f = self._franky
        with self._vendor("reading the robot state"):
            q0 = np.array(self._robot.state.q, dtype=np.float64)
        logger.info("FR3: homing to %s (%.3f rad at most) at %.0f %% speed", np.round(target, 3).tolist(),
                    float(np.abs(target - q0).max()), 100 * speed_factor)
        motion = f.JointMotion(f.JointState(target), relative_dynamics_factor=f.RelativeDynamicsFactor(speed_factor))
        try:
            self._robot.move(motion, asynchronous=True)
            while not self._robot.join_motion(0.05):  # short joins: Ctrl-C is handled between them
                pass
        except KeyboardInterrupt:
            logger.warning("FR3: homing interrupted (Ctrl-C): stopping the motion")
            with suppress(*self._errors()):
                self._robot.stop()
                self._robot.join_motion(2.0)
            raise
        except self._errors() as exc:
            self._error = f"FR3 at {self.host}: homing failed: {_text(exc)}"
            logger.error("%s", self._error)
            raise RobotError(self._error) from exc
        deadline = time.monotonic() + settle_s
        while True:
            with self._vendor("reading the robot state"):
                err = np.abs(np.array(self._robot.state.q, dtype=np.float64) - target)
            if err.max() <= tolerance_rad:
                break
            if time.monotonic() > deadline:
                raise RobotError(f"FR3 at {self.host}: homing ended {err.max():.4f} rad from the target (joint "
                                 f"{int(err.argmax()) + 1}; tolerance {tolerance_rad} rad)")
            time.sleep(_POLL_S)
        logger.info("FR3: homed (max joint error %.4f rad)", float(err.max()))

    @property
    def stopped(self) -> StopReason | None:
        """The reason of the last stop(), None while tracking."""
        return self._stopped

    @property
    def error(self) -> str | None:
        """libfranka's message once it ended the tracker (sticky until recover()), else None."""
        return self._error

    @property
    def running(self) -> bool:
        """Whether the impedance tracker is active."""
        return self._running()

    def reset(self) -> None:
        """Clear the stop, a monitor trip and the current monitor, so the next `set_trajectory`/`hold` starts a
        new tracker; does not move the arm. A libfranka error stays until `recover()`."""
        self._check_open()
        if self._running():
            self.stop(self.tripped or StopReason.DONE)
        self._stopped = None
        self._trip = None
        self._monitor = None
        with self._lock:
            self._sampler = None

    def recover(self) -> None:
        """libfranka's automatic error recovery after a reflex; clears the sticky error and the stop."""
        self._check_open()
        if self._running():
            self.stop(StopReason.ROBOT_ERROR)
        with self._vendor("automatic error recovery"):
            self._robot.recover_from_errors()
        logger.warning("FR3 at %s: recovered (was: %s)", self.host, self._error)
        self._error = None
        self._stopped = None
        self._trip = None

    def close(self) -> None:
        """Stop (if tracking) and drop the connection; idempotent."""
        if self._robot is None:
            return
        if self._thread is not None:
            self.stop(StopReason.DONE)
        self._robot = None
        logger.info("FR3 at %s: connection closed", self.host)

    def __enter__(self) -> FrankyArm:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
