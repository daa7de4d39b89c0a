"""The simulated FR3: a torque-controlled MuJoCo arm driven at 1 kHz by `CartesianImpedance`, behind types.Arm.

Each control tick mirrors the real robot's loop (docs/controller.md):

    mj_step1 (kinematics, Jacobians, bias forces of the current state)
    → DynamicsSample (mj_jacSite, mj_fullM, qfrc_bias minus gravity: what libfranka's model gives a controller)
    → CartesianImpedance.torque(target sampled from the trajectory at 1 kHz)
    → + gravity compensation (the FR3's firmware adds it on top of the user torque) → ctrl
    → mj_step2 (integrate) → on_step hooks (audio, tasks) → the gripper's 200 Hz update every 5 ticks.

Simulated time is the robot clock: `wait_until` steps the physics until it reaches t, as fast as the CPU allows
(`realtime=True` paces it to the wall clock for watching). Compute timings of every tick are kept for the
benchmark.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import mujoco
import numpy as np
import numpy.typing as npt

from polyumi.host.deploy.controller import CartesianImpedance, DynamicsSample, ImpedanceGains
from polyumi.host.deploy.interpolate import MAX_ANGULAR_SPEED, MAX_LINEAR_SPEED, TrajectorySampler, limit_speed
from polyumi.host.deploy.types import ArmState, StateMonitor, StopReason, Trajectory
from polyumi.host.errors import SafetyStop, SimError
from polyumi.host.sim.scene import route_mujoco_warnings

if TYPE_CHECKING:
    from polyumi.host.sim.scene import Scene

logger = logging.getLogger(__name__)
route_mujoco_warnings()  # MuJoCo's default handler would append to ./MUJOCO_LOG.TXT

__all__ = ["GRIPPER_MAX_SPEED", "GRIPPER_PERIOD_TICKS", "SimArm", "SimGripper"]

FloatArray = npt.NDArray[np.float64]

GRIPPER_PERIOD_TICKS = 5  # the gripper's position loop runs at 200 Hz (every 5 ms physics ticks)
GRIPPER_MAX_SPEED = 0.1  # m/s of the opening: the PolyUMI gripper's servo closes fully in ~1 s


class SimGripper:
    """The PolyUMI fingers in MuJoCo (types.Gripper): continuous position control at 200 Hz, rate-limited.

    `command` sets the target opening; every 5 ms `update` moves the actuator's setpoint towards it by at most
    `max_speed`·5 ms. A trajectory with widths streams its width targets through `follow`: SimArm.set_trajectory
    does it, and each 200 Hz update then samples the trajectory's (linearly interpolated) width, so the loop
    must not also call `command` (`follows_trajectory` tells it so; the newest of `command` and `follow` wins).
    """

    follows_trajectory = True  # the arm streams a trajectory's widths at 200 Hz: do not `command` them too

    def __init__(self, scene: Scene, max_speed: float = GRIPPER_MAX_SPEED,
                 period_s: float = GRIPPER_PERIOD_TICKS * 0.001) -> None:
        if not (max_speed > 0 and period_s > 0):
            raise SimError(f"SimGripper: max_speed and period must be > 0, got {max_speed}, {period_s}")
        self._scene = scene
        self.max_speed = max_speed
        self.period_s = period_s
        lo, hi = scene.model.actuator_ctrlrange[scene.gripper_actuator_id]
        self._ctrl_lo, self._ctrl_hi = float(lo), float(hi)
        self.max_width = _max_width(scene)
        self._target = scene.finger_width()
        self._setpoint = self._target
        self._follow: TrajectorySampler | None = None
        self._write_ctrl()

    def command(self, width: float) -> None:
        """Ask for an opening (m), clipped to [0, max_width]; non-blocking."""
        if not math.isfinite(width):
            raise SimError(f"SimGripper.command: width must be finite, got {width}")
        self._target = min(max(float(width), 0.0), self.max_width)
        self._follow = None

    def follow(self, sampler: TrajectorySampler | None) -> None:
        """Track the width targets of a trajectory (sampled at each 200 Hz update); None stops following."""
        self._follow = sampler

    def width(self) -> float:
        """The measured finger opening (m)."""
        return self._scene.finger_width()

    @property
    def target(self) -> float:
        return self._target

    def reset(self) -> None:
        """Hold the current opening (after a scene reset)."""
        self._target = self._setpoint = self._scene.finger_width()
        self._follow = None
        self._write_ctrl()

    def update(self, t: float, pose_buf: FloatArray) -> None:
        """One 200 Hz step of the position loop at robot time t (`pose_buf` is scratch space)."""
        if self._follow is not None:
            w = self._follow.sample_into(t, pose_buf)
            if w is not None:
                self._target = min(max(w, 0.0), self.max_width)
        step = self.max_speed * self.period_s
        self._setpoint += min(max(self._target - self._setpoint, -step), step)
        self._write_ctrl()

    def _write_ctrl(self) -> None:
        ctrl = self._setpoint * self._ctrl_per_width
        self._scene.data.ctrl[self._scene.gripper_actuator_id] = min(max(ctrl, self._ctrl_lo), self._ctrl_hi)

    @property
    def _ctrl_per_width(self) -> float:
        return self._ctrl_hi / self.max_width if self.max_width > 0 else 1.0


def _max_width(scene: Scene) -> float:
    """The largest opening: the finger joints' ranges summed (0.09 m for the PolyUMI fingers)."""
    m = scene.model
    total = 0.0
    for adr in scene.finger_qpos_adr:
        j = int(np.flatnonzero(m.jnt_qposadr == adr)[0])
        total += float(m.jnt_range[j, 1])
    return total


class SimArm:
    """The MuJoCo FR3 behind types.Arm, tracking trajectories with `CartesianImpedance` at the scene's 1 kHz.

    `on_step` hooks run after every physics step (contact audio, task bookkeeping). `posture_q` is the nullspace
    target (default: the scene's home posture). Incoming trajectories are started at the current command and
    retimed to `max_linear` / `max_angular` (`interpolate.limit_speed`). `controller_ticks` counts ticks; the
    per-tick compute times (dynamics + impedance law, and the whole tick) of the last `timing_window` ticks are
    returned by `controller_times()` / `tick_times()`.
    """

    def __init__(self, scene: Scene, gains: ImpedanceGains | None = None,
                 on_step: Sequence[Callable[[Scene], None]] = (), realtime: bool = False, *,
                 posture_q: npt.ArrayLike | None = None, max_linear: float = MAX_LINEAR_SPEED,
                 max_angular: float = MAX_ANGULAR_SPEED, timing_window: int = 200_000) -> None:
        self.scene = scene
        self.model = scene.model
        self.data = scene.data
        m = self.model
        self.gains = ImpedanceGains() if gains is None else gains
        self.realtime = realtime
        self.max_linear = max_linear
        self.max_angular = max_angular
        self._hooks = tuple(on_step)
        self.dt = float(m.opt.timestep)
        dof = np.asarray(scene.arm_dof_adr, dtype=np.int64)
        qadr = np.asarray(scene.arm_qpos_adr, dtype=np.int64)
        act = np.asarray(scene.arm_actuator_ids, dtype=np.int64)
        if dof.shape != (7,) or qadr.shape != (7,) or act.shape != (7,):
            raise SimError(f"SimArm: the scene must name 7 arm joints/actuators, got {dof.shape}, {act.shape}")
        # Contiguous index sets become slices: views instead of gathers on every tick.
        self._dof: slice | npt.NDArray[np.int64] = _as_slice(dof)
        self._qadr: slice | npt.NDArray[np.int64] = _as_slice(qadr)
        self._act: slice | npt.NDArray[np.int64] = _as_slice(act)
        self._dof_idx = dof
        self._site = int(scene.tcp_site_id)
        # The arm's root body: gravity of its whole subtree (links, end effector, tool) is compensated.
        self._root_body = int(m.jnt_bodyid[m.dof_jntid[dof[0]]])
        self._subtree_mass = float(m.body_subtreemass[self._root_body])
        self._gravity = np.array(m.opt.gravity, dtype=np.float64)
        mujoco.mj_kinematics(m, self.data)
        base_pos = self.data.xpos[int(m.body_parentid[self._root_body])]
        base_mat = self.data.xmat[int(m.body_parentid[self._root_body])]
        if np.abs(base_pos).max() > 1e-9 or np.abs(base_mat - np.eye(3).ravel()).max() > 1e-9:
            raise SimError("SimArm: the FR3 base must be the world frame (poses are in the base frame)")
        nv = m.nv
        self._jacp = np.zeros((3, nv))
        self._jacr = np.zeros((3, nv))
        self._jcom = np.zeros((3, nv))
        self._mfull = np.zeros((nv, nv))
        self._tau_g = np.zeros(7)
        self._ctrl = np.zeros(7)
        self._lo = -np.asarray(scene.torque_limits, dtype=np.float64)
        self._hi = np.asarray(scene.torque_limits, dtype=np.float64)
        self._sample = DynamicsSample.zeros()
        self._cmd_pose = np.eye(4)
        self._cmd_twist = np.zeros(6)
        self._scratch_pose = np.eye(4)
        posture = scene.config.home_q if posture_q is None else posture_q
        self.controller = CartesianImpedance(self.gains, posture, dt=self.dt)
        self.gripper = SimGripper(scene)
        self._sampler: TrajectorySampler | None = None
        self._stopped: StopReason | None = None
        self._closed = False
        self.controller_ticks = 0
        self._timed = 0
        # MuJoCo's warning counters (a live view): a new BADQACC / BADQPOS / BADQVEL means MuJoCo met a diverging
        # state and reset it, BADCTRL a non-finite control, CONTACTFULL / CNSTRFULL dropped contacts: the rollout
        # is lost, so the arm stops with ROBOT_ERROR (like a libfranka reflex) and raises SimError.
        self._warnings = self.data.warning.number
        self._warnings_seen = self._warnings.copy()
        self._window = int(timing_window)
        self._ctrl_ns = np.zeros(self._window, dtype=np.int64)
        self._tick_ns = np.zeros(self._window, dtype=np.int64)
        self._jlo = np.array(scene.joint_lower, dtype=np.float64)
        self._jhi = np.array(scene.joint_upper, dtype=np.float64)
        self._jlo.setflags(write=False)
        self._jhi.setflags(write=False)
        self._wall0 = time.perf_counter()
        self._sim0 = float(self.data.time)
        self._sample_t = float(self.data.time)
        self._refresh()
        self._sync_command()

    # -- types.Arm ---------------------------------------------------------------------------------------------
    def now(self) -> float:
        return float(self.data.time)

    def state(self) -> ArmState:
        """The state sampled at the start of the last control tick (pose, twist and joints consistent)."""
        s = self._sample
        return ArmState(t=self._sample_t, tcp_pose=s.tcp_pose.copy(), tcp_twist=s.tcp_twist.copy(), q=s.q.copy(),
                        dq=s.dq.copy(), external_wrench=self.scene.contact_wrench(), joint_lower=self._jlo,
                        joint_upper=self._jhi)

    def set_trajectory(self, trajectory: Trajectory) -> None:
        """Track `trajectory` from the next tick on, started at the current command and speed-limited; ignored
        (with a warning) after stop() until reset()."""
        self._check_open()
        if self._stopped is not None:
            logger.warning("SimArm: trajectory ignored, the arm is stopped (%s); reset() first", self._stopped.value)
            return
        width = self.gripper.target if np.asarray(trajectory.widths).size else None
        limited = limit_speed(trajectory, self._cmd_pose, self.now(), max_linear=self.max_linear,
                              max_angular=self.max_angular, start_width=width)
        self._sampler = TrajectorySampler(limited)
        self.gripper.follow(self._sampler if limited.widths.size else None)

    def hold(self) -> None:
        """Track the measured TCP pose."""
        self._check_open()
        self._sampler = None
        self.gripper.follow(None)
        self._sync_command()

    def wait_until(self, t: float, *, monitor: StateMonitor | None = None,
                   until: Callable[[], bool] | None = None) -> None:
        self._check_open()
        end = t - 0.5 * self.dt
        while self.data.time < end:
            self._tick()
            if monitor is not None:
                reason = monitor(self.state())
                if reason is not None:
                    self.stop(reason)
                    raise SafetyStop(reason.value, f"monitor stopped the arm at t={self.now():.3f} s")
            if until is not None and until():
                return

    def stop(self, reason: StopReason) -> None:
        """Hold the measured pose from now on (the impedance's damping brings the arm to rest); idempotent."""
        if self._stopped is not None:
            return
        self._stopped = reason
        level = logging.INFO if reason is StopReason.DONE else logging.WARNING
        logger.log(level, "SimArm: stop (%s) at t=%.3f s", reason.value, self.now())
        self._sampler = None
        self.gripper.follow(None)
        self._sync_command()

    def close(self) -> None:
        self._closed = True

    # -- simulation --------------------------------------------------------------------------------------------
    @property
    def stopped(self) -> StopReason | None:
        """The reason of the last stop(), None while tracking."""
        return self._stopped

    @property
    def command_pose(self) -> FloatArray:
        """The target the controller tracked on the last tick (4, 4)."""
        return self._cmd_pose.copy()

    def reset(self, q: npt.ArrayLike | None = None, width: float | None = None) -> None:
        """Reset the scene (`q` default home posture, `width` default open), the controller and the stop state."""
        self._check_open()
        self.scene.reset(None if q is None else np.asarray(q, dtype=np.float64), width)
        self.controller.reset()
        self._sampler = None
        self._stopped = None
        self.gripper.reset()
        self._refresh()
        self._sync_command()
        self._warnings_seen[:] = self._warnings
        self._wall0 = time.perf_counter()
        self._sim0 = float(self.data.time)

    def step(self, n: int = 1) -> None:
        """Advance n control ticks (1 ms each)."""
        self._check_open()
        for _ in range(n):
            self._tick()

    def controller_times(self) -> npt.NDArray[np.float64]:
        """Seconds per tick spent on the dynamics sample, impedance law and gravity (last ticks, oldest first)."""
        return self._ring(self._ctrl_ns)

    def tick_times(self) -> npt.NDArray[np.float64]:
        """Seconds per whole tick (physics, controller, hooks, gripper; not the realtime sleep), oldest first."""
        return self._ring(self._tick_ns)

    def clear_timings(self) -> None:
        """Forget the recorded timings (e.g. after a warm-up); controller_ticks keeps counting."""
        self._timed = 0

    # -- internals ---------------------------------------------------------------------------------------------
    def _ring(self, buf: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
        n = self._timed
        if n <= self._window:
            return buf[:n].astype(np.float64) * 1e-9
        i = n % self._window
        return np.concatenate([buf[i:], buf[:i]]).astype(np.float64) * 1e-9

    def _check_open(self) -> None:
        if self._closed:
            raise SimError("SimArm: used after close()")

    def _refresh(self) -> None:
        """Recompute the state sample from the current qpos/qvel (after a reset)."""
        mujoco.mj_forward(self.model, self.data)
        self._fill_sample()
        self._sample_t = float(self.data.time)

    def _sync_command(self) -> None:
        """Make the controller's target the last sampled TCP pose."""
        self._cmd_pose[:] = self._sample.tcp_pose
        self._cmd_twist[:] = 0.0

    def _fill_sample(self) -> None:
        m, d, s = self.model, self.data, self._sample
        dof = self._dof
        jacp, jacr = self._jacp, self._jacr
        mujoco.mj_jacSite(m, d, jacp, jacr, self._site)
        mujoco.mj_fullM(m, d, self._mfull)
        mujoco.mj_jacSubtreeCom(m, d, self._jcom, self._root_body)
        if isinstance(dof, slice):
            s.jacobian[:3] = jacp[:, dof]
            s.jacobian[3:] = jacr[:, dof]
            s.mass[:] = self._mfull[dof, dof]
            s.dq[:] = d.qvel[dof]
            # Generalized gravity Q_g = m_subtree · J_comᵀ g; qfrc_bias = C q̇ − Q_g.
            np.matmul(self._gravity, self._jcom[:, dof], out=self._tau_g)
            self._tau_g *= -self._subtree_mass  # the compensation torque −Q_g
            np.subtract(d.qfrc_bias[dof], self._tau_g, out=s.coriolis)
        else:
            idx = self._dof_idx
            s.jacobian[:3] = jacp[:, idx]
            s.jacobian[3:] = jacr[:, idx]
            s.mass[:] = self._mfull[np.ix_(idx, idx)]
            s.dq[:] = d.qvel[idx]
            self._tau_g[:] = -self._subtree_mass * (self._gravity @ self._jcom[:, idx])
            np.subtract(d.qfrc_bias[idx], self._tau_g, out=s.coriolis)
        s.q[:] = d.qpos[self._qadr]
        s.tcp_pose[:3, :3] = d.site_xmat[self._site].reshape(3, 3)
        s.tcp_pose[:3, 3] = d.site_xpos[self._site]
        np.matmul(s.jacobian, s.dq, out=s.tcp_twist)

    def _tick(self) -> None:
        m, d = self.model, self.data
        t_start = time.perf_counter_ns()
        mujoco.mj_step1(m, d)
        t0 = time.perf_counter_ns()
        self._fill_sample()
        self._sample_t = float(d.time)
        if self._sampler is not None:
            self._sampler.sample_into(float(d.time), self._cmd_pose, self._cmd_twist)
        tau = self.controller.torque(self._sample, self._cmd_pose, self._cmd_twist)
        # The firmware's gravity compensation: the user torque excludes gravity, the motors apply both.
        np.add(tau, self._tau_g, out=self._ctrl)
        np.maximum(self._ctrl, self._lo, out=self._ctrl)
        np.minimum(self._ctrl, self._hi, out=self._ctrl)
        d.ctrl[self._act] = self._ctrl
        t1 = time.perf_counter_ns()
        mujoco.mj_step2(m, d)
        for hook in self._hooks:
            hook(self.scene)
        if d.time < self._sample_t or (self._warnings != self._warnings_seen).any():
            self._check_warnings()
        n = self.controller_ticks
        if n % GRIPPER_PERIOD_TICKS == 0:
            self.gripper.update(float(d.time), self._scratch_pose)
        i = self._timed % self._window
        self._ctrl_ns[i] = t1 - t0
        self._timed += 1
        self.controller_ticks = n + 1
        self._tick_ns[i] = time.perf_counter_ns() - t_start
        if self.realtime and n % 10 == 0:
            self._pace()

    def _check_warnings(self) -> None:
        """A warning counter changed (or the clock went back) during the last step: on a new MuJoCo warning, stop
        with ROBOT_ERROR and raise SimError naming it. MuJoCo's reset of a diverging state zeroes the counters,
        then counts the cause again; a plain scene.reset() only zeroes them (no error)."""
        w, seen = self._warnings, self._warnings_seen
        new = w > seen
        if self.data.time < self._sample_t:
            new |= w > 0
        counts = np.where(w > seen, w - seen, w)[new]
        seen[:] = w
        if not new.any():
            return
        names = ", ".join(f"{mujoco.mjtWarning(int(k)).name} ({int(c)}x)"
                          for k, c in zip(np.flatnonzero(new), counts, strict=True))
        t = self._sample_t
        self.stop(StopReason.ROBOT_ERROR)
        raise SimError(f"SimArm: MuJoCo warned in the step at t={t:.3f} s: {names} (the simulation is unstable or "
                       "overloaded; MuJoCo resets a diverging state)")

    def _pace(self) -> None:
        """Sleep while simulated time is ahead of the wall clock; after a long pause, re-anchor instead of
        sprinting to catch up."""
        ahead = (float(self.data.time) - self._sim0) - (time.perf_counter() - self._wall0)
        if ahead > 0.002:
            time.sleep(ahead)
        elif ahead < -0.1:
            self._wall0 = time.perf_counter()
            self._sim0 = float(self.data.time)


def _as_slice(idx: npt.NDArray[np.int64]) -> slice | npt.NDArray[np.int64]:
    if idx.size and np.all(np.diff(idx) == 1):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx
