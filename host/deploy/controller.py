"""The 1 kHz Cartesian impedance law that makes the FR3 track TCP targets compliantly (docs/controller.md).

    τ = Jᵀ (K·clip(e) + D·(v_d − v)) + Nᵀ (K_ns (q₀ − q) − D_ns q̇) + C(q, q̇) q̇,
    then a torque-rate limit against the previous command and saturation at the joint torque limits.

* e = [p_d − p, log(R_d Rᵀ)] is the pose error in the base frame, clipped per axis (as franky / SERL do) so a
  far target or a blocked contact bounds the commanded wrench instead of winding up a spring;
* D = 2ζ√K per axis (libfranka's, franky's and SERL's convention, critical for a unit apparent mass), a
  constant vector so franky's tracker runs the same law; the FR3's translational apparent mass at home is
  5.6–14 kg, so translation uses ζ = 2 (effective 0.53–0.85 at home), rotation ζ = 1 (docs/controller.md);
* N = I − Jᵀ Λ J M⁻¹ with Λ = (J M⁻¹ Jᵀ)⁻¹ is the dynamically consistent nullspace projector, so the posture
  task (the redundant 7th degree of freedom) cannot disturb the TCP;
* the output EXCLUDES gravity: the FR3's firmware (and `polyumi.host.sim.robot.SimArm`) adds it, exactly like
  libfranka's torque interface.

Pure numpy, no MuJoCo: the same law documents what the franky backend asks of its C++ tracker.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from polyumi.host.errors import DeployError

logger = logging.getLogger(__name__)

__all__ = [
    "FR3_MAX_TORQUE_RATE",
    "FR3_TORQUE_LIMITS",
    "CartesianImpedance",
    "DynamicsSample",
    "ImpedanceGains",
    "rotation_error",
]

FloatArray = npt.NDArray[np.float64]
# A per-axis / per-joint gain: an array, a sequence, or a scalar for all axes (stored as a read-only float array).
GainVector = FloatArray | float | Sequence[float]

# The FR3's joint torque limits (Nm) and its maximum commanded torque rate (Nm/s; libfranka's kMaxTorqueRate
# is 1 Nm per 1 ms cycle).
FR3_TORQUE_LIMITS: tuple[float, ...] = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
FR3_MAX_TORQUE_RATE = 1000.0


def _vec(value: npt.ArrayLike, n: int, name: str) -> FloatArray:
    a = np.array(value, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise DeployError(f"ImpedanceGains.{name}: expected {n} finite values, got {value!r}")
    if np.any(a < 0):
        raise DeployError(f"ImpedanceGains.{name}: expected non-negative values, got {value!r}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class ImpedanceGains:
    """Stiffness, damping, clips and limits of `CartesianImpedance`; scalars broadcast to every axis/joint.

    The defaults are SERL's compliant contact-rich stiffness (2000 N/m, 150 Nm/rad, a 1 cm translational clip).
    Damping is D = 2ζ√K per axis, a constant vector (what franky's tracker takes). That is critical only for a
    unit apparent mass; the FR3's translational apparent mass at home is Λ = 14.1 / 5.6 / 7.6 kg (x / y / z), so
    the translational ratio is 2 (D = 179 Ns/m, effective ζ = 2/√Λ ≈ 0.53 / 0.85 / 0.73) and the rotational
    one 1 (D = 24.5 Nms/rad; Λ = 0.31 / 0.94 / 0.07 kg·m², effective ζ ≥ 1). docs/controller.md has the
    measured step and tracking bounds the tests enforce. The clips cap the spring at 20 N / 15 Nm whatever the
    target does: a target 5 mm into a surface presses with ~10 N, one 5 cm into it still only with 20 N.
    """

    translational_stiffness: GainVector = field(default_factory=lambda: np.full(3, 2000.0))  # (3,) N/m
    rotational_stiffness: GainVector = field(default_factory=lambda: np.full(3, 150.0))  # (3,) Nm/rad
    damping_ratio: float = 2.0  # translational ζ: D = 2·ζ·√K per axis (critical for a unit apparent mass)
    rotational_damping_ratio: float = 1.0  # rotational ζ, same law
    nullspace_stiffness: GainVector = field(default_factory=lambda: np.full(7, 10.0))  # (7,) Nm/rad
    nullspace_damping: GainVector = field(default_factory=lambda: np.full(7, 2.0))  # (7,) Nms/rad
    translational_clip: GainVector = field(default_factory=lambda: np.full(3, 0.01))  # (3,) m, per axis
    rotational_clip: GainVector = field(default_factory=lambda: np.full(3, 0.1))  # (3,) rad, per axis
    max_torque_rate: float = FR3_MAX_TORQUE_RATE  # Nm/s on the commanded (gravity-free) torque
    torque_limits: GainVector = field(default_factory=lambda: np.array(FR3_TORQUE_LIMITS))  # (7,) Nm

    def __post_init__(self) -> None:
        for name, n in (("translational_stiffness", 3), ("rotational_stiffness", 3), ("nullspace_stiffness", 7),
                        ("nullspace_damping", 7), ("translational_clip", 3), ("rotational_clip", 3),
                        ("torque_limits", 7)):
            object.__setattr__(self, name, _vec(getattr(self, name), n, name))
        for name in ("damping_ratio", "rotational_damping_ratio"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise DeployError(f"ImpedanceGains.{name}: expected a number >= 0, got {value!r}")
        if not (math.isfinite(self.max_torque_rate) and self.max_torque_rate > 0):
            raise DeployError(f"ImpedanceGains.max_torque_rate: expected > 0 Nm/s, got {self.max_torque_rate}")
        if np.any(self.error_clip <= 0):
            raise DeployError("ImpedanceGains: the error clips must be > 0")

    @property
    def stiffness(self) -> FloatArray:
        """The (6,) Cartesian stiffness [x, y, z, rx, ry, rz] (N/m, Nm/rad)."""
        return np.concatenate([self.translational_stiffness, self.rotational_stiffness])

    @property
    def damping(self) -> FloatArray:
        """The (6,) Cartesian damping 2ζ√K (Ns/m, Nms/rad; ζ = damping_ratio for x, y, z and
        rotational_damping_ratio for rx, ry, rz), the vector franky's tracker takes."""
        zeta = np.repeat([self.damping_ratio, self.rotational_damping_ratio], 3)
        return 2.0 * zeta * np.sqrt(self.stiffness)

    @property
    def error_clip(self) -> FloatArray:
        """The (6,) per-axis pose error clip [m, m, m, rad, rad, rad]."""
        return np.concatenate([self.translational_clip, self.rotational_clip])


@dataclass
class DynamicsSample:
    """The arm's state and dynamics at one control tick (base frame). Mutable on purpose: the 1 kHz loop fills
    the same arrays in place every tick instead of allocating new ones."""

    q: FloatArray  # (7,) rad
    dq: FloatArray  # (7,) rad/s
    jacobian: FloatArray  # (6, 7) [linear; angular] at the TCP
    mass: FloatArray  # (7, 7) joint-space inertia
    coriolis: FloatArray  # (7,) C(q, q̇) q̇, WITHOUT gravity
    tcp_pose: FloatArray  # (4, 4)
    tcp_twist: FloatArray  # (6,) [v, ω]

    def __post_init__(self) -> None:
        for name, shape in (("q", (7,)), ("dq", (7,)), ("jacobian", (6, 7)), ("mass", (7, 7)),
                            ("coriolis", (7,)), ("tcp_pose", (4, 4)), ("tcp_twist", (6,))):
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.shape != shape:
                got = getattr(a, "shape", type(a).__name__)
                raise DeployError(f"DynamicsSample.{name}: expected an array of shape {shape}, got {got}")

    @classmethod
    def zeros(cls) -> DynamicsSample:
        """Preallocated buffers for a loop to fill in place (the identity pose, zero dynamics)."""
        return cls(q=np.zeros(7), dq=np.zeros(7), jacobian=np.zeros((6, 7)), mass=np.eye(7), coriolis=np.zeros(7),
                   tcp_pose=np.eye(4), tcp_twist=np.zeros(6))


def _clip_into(x: FloatArray, lo: FloatArray | float, hi: FloatArray | float) -> None:
    """In-place clip through the bare ufuncs (np.clip's Python wrapper costs more than the work on 7 values)."""
    np.maximum(x, lo, out=x)
    np.minimum(x, hi, out=x)


def rotation_error(r_target: FloatArray, r: FloatArray, out: FloatArray | None = None) -> FloatArray:
    """log(R_target Rᵀ) as a rotation vector (3,) in the base frame: the axis-angle turning R onto R_target."""
    (e00, e01, e02), (e10, e11, e12), (e20, e21, e22) = (r_target @ r.T).tolist()
    res = np.empty(3) if out is None else out
    vx, vy, vz = e21 - e12, e02 - e20, e10 - e01
    cos = 0.5 * (e00 + e11 + e22 - 1.0)
    if cos > -0.99:
        theta = math.acos(min(1.0, cos))
        s = math.sin(theta)
        k = 0.5 if s < 1e-9 else 0.5 * theta / s
        res[0], res[1], res[2] = k * vx, k * vy, k * vz
        return res
    # Near a half turn the antisymmetric part vanishes: take the axis from the symmetric part instead.
    theta = math.acos(max(-1.0, cos))
    e = np.array([[e00, e01, e02], [e10, e11, e12], [e20, e21, e22]])
    d = np.diag(e)
    i = int(np.argmax(d))
    axis = (e[:, i] + e[i, :]) * 0.5
    axis[i] = d[i] - cos
    axis /= max(float(np.linalg.norm(axis)), 1e-12)
    sign = 1.0 if axis[0] * vx + axis[1] * vy + axis[2] * vz >= 0 else -1.0
    res[:] = sign * theta * axis
    return res


class CartesianImpedance:
    """The impedance law with its torque-rate state; one instance per arm, `torque()` once per control tick.

    `gains` None means the defaults; `posture_q` is the nullspace target (usually the home posture); `dt` the
    control period (1 kHz).
    """

    def __init__(self, gains: ImpedanceGains | None, posture_q: npt.ArrayLike, dt: float = 0.001) -> None:
        self.gains = ImpedanceGains() if gains is None else gains
        posture = np.array(posture_q, dtype=np.float64)
        if posture.shape != (7,) or not np.all(np.isfinite(posture)):
            raise DeployError(f"CartesianImpedance: posture_q must be 7 finite joint angles, got {posture_q!r}")
        if not (math.isfinite(dt) and dt > 0):
            raise DeployError(f"CartesianImpedance: dt must be > 0 s, got {dt}")
        self.posture_q = posture
        self.dt = dt
        g = self.gains
        self._k = g.stiffness
        self._d = g.damping
        self._clip = g.error_clip
        self._neg_clip = -self._clip
        self._k_ns = np.array(g.nullspace_stiffness, dtype=np.float64)
        self._d_ns = np.array(g.nullspace_damping, dtype=np.float64)
        self._limits = np.array(g.torque_limits, dtype=np.float64)
        self._neg_limits = -self._limits
        self._max_step = g.max_torque_rate * dt
        self._reg6 = 1e-6 * np.eye(6)  # keeps Λ finite at kinematic singularities
        self._err = np.zeros(6)
        self._zero_twist = np.zeros(6)
        self._tau_prev = np.zeros(7)

    def reset(self, tau: npt.ArrayLike | None = None) -> None:
        """Forget the previous command: the next one is rate-limited against `tau` (zeros: a fresh start)."""
        if tau is None:
            self._tau_prev[:] = 0.0
            return
        t = np.asarray(tau, dtype=np.float64)
        if t.shape != (7,):
            raise DeployError(f"CartesianImpedance.reset: expected 7 torques, got shape {t.shape}")
        self._tau_prev[:] = t

    @property
    def last_torque(self) -> FloatArray:
        """The previous command (7,), gravity excluded."""
        return self._tau_prev.copy()

    def pose_error(self, sample: DynamicsSample, target_pose: FloatArray) -> FloatArray:
        """The clipped pose error [p_d − p, log(R_d Rᵀ)] (6,) in the base frame (a view of an internal buffer)."""
        err = self._err
        np.subtract(target_pose[:3, 3], sample.tcp_pose[:3, 3], out=err[:3])
        rotation_error(target_pose[:3, :3], sample.tcp_pose[:3, :3], out=err[3:])
        _clip_into(err, self._neg_clip, self._clip)
        return err

    def torque(self, sample: DynamicsSample, target_pose: FloatArray,
               target_twist: FloatArray | None = None) -> FloatArray:
        """The joint torque command (7,) without gravity for tracking `target_pose` (4, 4), optionally with
        the target's twist (6,) [v, ω] as velocity feedforward."""
        err = self.pose_error(sample, target_pose)
        v_ref = self._zero_twist if target_twist is None else target_twist
        wrench = self._k * err + self._d * (v_ref - sample.tcp_twist)
        jac = sample.jacobian
        jt = jac.T
        # Dynamically consistent nullspace (Khatib 1987): Nᵀ τ₀ = τ₀ − Jᵀ Λ J M⁻¹ τ₀ with Λ = (J M⁻¹ Jᵀ)⁻¹, so
        # τ = Jᵀ (F − Λ J M⁻¹ τ₀) + τ₀ + C q̇ (Λ is never needed alone).
        jm = jac @ np.linalg.inv(sample.mass)
        tau_ns = self._k_ns * (self.posture_q - sample.q) - self._d_ns * sample.dq
        wrench -= np.linalg.inv(jm @ jt + self._reg6) @ (jm @ tau_ns)
        tau = jt @ wrench
        tau += tau_ns
        tau += sample.coriolis
        # The FR3 rejects commands whose torque changes faster than 1 Nm/ms; saturate like libfranka's examples.
        prev = self._tau_prev
        delta = np.subtract(tau, prev, out=tau)
        _clip_into(delta, -self._max_step, self._max_step)
        np.add(prev, delta, out=tau)
        _clip_into(tau, self._neg_limits, self._limits)
        prev[:] = tau
        return tau
