"""Disturbances and faults as data (paper Eq. 35-36 and common fault-tolerant-control tests).

Shape legend: B batch (rollouts), n joints, L links. Faults name joints and links of the robot
they are built for (``FaultSet(..., robot=model)``; default the paper's biped) by 1-based
number, as the paper numbers the biped's (joint i drives the absolute angle theta_i of link i),
by negative number from the end (-1: the last), or by name (``model.joint_names``,
``model.link_names``).

Every fault has an ``onset`` (s) and an optional ``end`` (s; None = to the end of the run) and
acts while ``onset <= t < end``. Numeric parameters (and the onset) may be Python floats,
shared by the batch, or (B,) tensors, one value per rollout (a sweep). A :class:`FaultSet`
composes any number of them:

* torques add up:                 ``tau_ext = D + F + bias``                         (N m)
* mass scales multiply:           the true robot's m_i, I_i times the product
* actuator effectiveness multiplies: applied torque = gain * commanded torque
* measurement faults chain:       the controller sees theta + bias + noise

Measurement noise is counter-based (a hash of rollout seed, step and joint), so a rollout's
noise does not depend on what else shares its batch.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, fields
from typing import ClassVar, NamedTuple

import torch
from torch import Tensor

from ..robots.base import resolve_indices
from ..robots.biped import BipedModel

Num = float | Tensor


class RobotSpec(NamedTuple):
    """What a fault needs to know of its robot: joint and link names (and so n and L)."""

    name: str
    joint_names: tuple[str, ...]
    link_names: tuple[str, ...]

    @property
    def n(self) -> int:
        return len(self.joint_names)

    @classmethod
    def of(cls, robot) -> "RobotSpec":
        """From a RobotModel (or None: the paper's biped)."""
        robot = BipedModel if robot is None else robot
        return cls(robot.name, tuple(robot.joint_names), tuple(robot.link_names))


@dataclass
class Fault:
    """Base class: a fault active for ``onset <= t < end`` (s)."""

    onset: Num = 0.0
    end: float | None = None
    kind: ClassVar[str] = "fault"
    # Whether torque() reads the true M (a plant that has no M at hand computes it only then).
    needs_inertia: ClassVar[bool] = True

    def bind(self, batch: int, fk: dict, robot: RobotSpec | None = None) -> None:
        """Turn parameters into tensors for a batch of B rollouts of a robot (None: the biped).

        FaultSet calls it on its own copy of each fault, so a Fault object can be shared by
        several FaultSets of different batch sizes and robots.
        """
        self._B, self._fk = batch, fk
        self._robot = robot if robot is not None else RobotSpec.of(None)
        self._salt = id_salt(self)
        self._onset = self._per_rollout("onset", self.onset)
        if not bool(torch.isfinite(self._onset).all()) or bool((self._onset < 0).any()):
            raise ValueError(f"{self.kind}: onset must be finite and >= 0 s, got {self.onset}")
        if self.end is not None and not (self.end > float(self._onset.max())):
            raise ValueError(f"{self.kind}: end ({self.end} s) must come after the onset")
        self._on_min, self._on_max = float(self._onset.min()), float(self._onset.max())
        # The onsets as phase() sees them (Python floats are doubles); MPS has no float64.
        self._onset_f64 = self._onset if self._onset.device.type == "mps" else self._onset.double()

    def _per_rollout(self, name: str, v: Num | None = None, lo: float | None = None,
                     hi: float | None = None) -> Tensor:
        """The parameter ``name`` (or the value v), a scalar or (B,), as a (B,) tensor, checked
        to be finite and within [lo, hi] where given."""
        v = getattr(self, name) if v is None else v
        t = torch.as_tensor(v, **self._fk)
        if t.ndim == 0:
            t = t.expand(self._B)
        if t.shape != (self._B,):
            raise ValueError(f"{self.kind}.{name} must be a float or have shape (batch,) = ({self._B},), got {tuple(t.shape)}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{self.kind}.{name} must be finite")
        if (lo is not None and bool((t < lo).any())) or (hi is not None and bool((t > hi).any())):
            rng = (f"lie in [{lo:g}, {hi:g}]" if lo is not None and hi is not None
                   else f"be >= {lo:g}" if lo is not None else f"be <= {hi:g}")
            raise ValueError(f"{self.kind}.{name} must {rng}, got {v if t.numel() <= 8 else 'values outside'}")
        return t

    def _per_joint(self, name: str, lo: float | None = None) -> Tensor:
        """The parameter ``name`` as (B, 1) (a float or a (B,) tensor, as _per_rollout), (1, n)
        (a list of n values, one per joint) or (B, n) (a tensor)."""
        v = getattr(self, name)
        n = self._robot.n
        if isinstance(v, (list, tuple)) or (isinstance(v, Tensor) and v.ndim == 2):
            t = torch.as_tensor(v, **self._fk)
            t = t.unsqueeze(0) if t.ndim == 1 else t
            if t.ndim != 2 or t.shape[-1] != n or t.shape[0] not in (1, self._B):
                raise ValueError(f"{self.kind}.{name}: per joint, give {n} values (one per joint of "
                                 f"{self._robot.name}), got shape {tuple(t.shape)}")
            if not bool(torch.isfinite(t).all()) or (lo is not None and bool((t < lo).any())):
                raise ValueError(f"{self.kind}.{name} must be finite" + (f" and >= {lo:g}" if lo is not None else ""))
            return t
        return self._per_rollout(name, lo=lo)[:, None]

    def _joint_mask(self, name: str, kind: str = "joint") -> Tensor:
        """The (n,) or (L,) 0/1 mask of the joints or links (kind) listed in parameter ``name``."""
        setattr(self, name, tuple(getattr(self, name)))
        names = self._robot.joint_names if kind == "joint" else self._robot.link_names
        try:
            idx = resolve_indices(kind, getattr(self, name), names, self._robot.name)
        except ValueError as err:
            raise ValueError(f"{self.kind}.{name}: {err}") from None
        m = torch.zeros(len(names), **self._fk)
        m[idx] = 1.0
        return m

    def active(self, t: float) -> Tensor:
        """(B,) bool: is the fault acting at time t (s)?"""
        # t = k Ts carries rounding (340 * 0.005 = 1.7000000000000002); 1e-9 s absorbs it.
        # Compared in float64 whatever the model's dtype, as phase() compares: a float32
        # onset of 1.7 s is 1.70000005 s, after the step at t = 1.7 s, for both.
        on = self._onset_f64 <= t + 1e-9
        return on if self.end is None else on & (t + 1e-9 < self.end)

    def phase(self, t: float | Tensor) -> str:
        """"off" (for every rollout), "on" (for every rollout) or "mixed" at time t.

        Lets the hooks skip the per-rollout masks in the common cases. A tensor t (the
        compiled loop, whose step must not branch on time) is always "mixed": the hooks then
        gate by ``active(t)``, which gives the same values (a gate of 1 or 0 is exact).
        """
        if isinstance(t, Tensor):
            return "mixed"
        if (self.end is not None and t + 1e-9 >= self.end) or t + 1e-9 < self._on_min:
            return "off"
        return "on" if t + 1e-9 >= self._on_max else "mixed"

    def _gate(self, t: float, value: Tensor, idle: float) -> Tensor | None:
        """value (B,) where the fault acts, idle elsewhere; None if it acts nowhere."""
        ph = self.phase(t)
        if ph == "off":
            return None
        return value if ph == "on" else torch.where(self.active(t), value, torch.full_like(value, idle))

    def _raw_for(self, index: Tensor) -> "Fault":
        """An unbound copy of this bound fault whose per-rollout parameters ((B,) or (B, n)
        tensors, the documented forms) are those of the rollouts ``index``; FaultSet.select binds it."""
        new = copy.copy(self)
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Tensor) and v.ndim >= 1 and v.shape[0] == self._B:
                setattr(new, f.name, v[index.to(v.device)])
        return new

    def _keep_batch_decisions(self, parent: "Fault") -> None:
        """After FaultSet.select: take over the Python decisions that bind made from the whole
        batch's values and that the step's code depends on (none here), so that a selection
        runs the same code as its batch (one compiled graph for all chunks of a run)."""

    def change_times(self) -> list[float]:
        """The times (s) at which this fault switches on or off for some rollout."""
        times = sorted(set(self._onset.tolist()))
        return times + ([float(self.end)] if self.end is not None else [])

    # Hooks; a fault overrides those it uses.
    def torque(self, t: float, theta: Tensor, thd: Tensor, M: Tensor) -> Tensor | None:
        return None

    def mass_scale(self, t: float) -> Tensor | None:
        return None

    def actuator_gain(self, t: float) -> Tensor | None:
        return None

    def measure(self, t: float, step: int, theta: Tensor, seeds: Tensor) -> Tensor:
        return theta


@dataclass
class Friction(Fault):
    """Static and dynamic friction on every joint, Eq. 35: ``D = coulomb sign(thd) + viscous thd``.

    coulomb in N m, viscous in N m s/rad: each a float (every joint alike), a (B,) tensor (per
    rollout), a list of n values (per joint) or a (B, n) tensor. The paper's case 1 and 2: 0.5
    and 2, from t = 0.
    """

    coulomb: Num = 0.5
    viscous: Num = 2.0
    kind: ClassVar[str] = "friction"
    needs_inertia: ClassVar[bool] = False

    def bind(self, batch, fk, robot=None):
        super().bind(batch, fk, robot)
        # Negative friction would feed energy in: not friction.
        self._c = self._per_joint("coulomb", lo=0.0)
        self._v = self._per_joint("viscous", lo=0.0)

    def torque(self, t, theta, thd, M):
        ph = self.phase(t)
        if ph == "off":
            return None
        d = torch.addcmul(self._v * thd, self._c, torch.sign(thd))
        return d if ph == "on" else self.active(t)[:, None].to(thd.dtype) * d


@dataclass
class MassFault(Fault):
    """Links get ``factor`` times heavier (m_i and I_i, a uniformly denser link; docs/model.md §2).

    links: numbers or names of the robot's links (``link_names``). The paper's case 2: links 2
    and 4, factor 1.5, from t = 1.7 s. The controller keeps the nominal model.
    """

    links: tuple[int | str, ...] = (2, 4)
    factor: Num = 1.5
    onset: Num = 1.7
    kind: ClassVar[str] = "mass"

    def bind(self, batch, fk, robot=None):
        super().bind(batch, fk, robot)
        self._mask = self._joint_mask("links", "link")
        self._factor = self._per_rollout("factor")
        if bool((self._factor <= 0).any()):
            raise ValueError(f"mass.factor must be > 0, got {self.factor}")

    def mass_scale(self, t):
        f = self._gate(t, self._factor, 1.0)
        return None if f is None else 1 + (f[:, None] - 1) * self._mask  # (B, L)


@dataclass
class NonlinearFault(Fault):
    """The paper's additive fault of Eq. 36 on two joints (i, j), scaled by ``magnitude``::

        F = magnitude * M(theta) v,  v_i = a4 theta_i^2 thd_j^2,  v_j = a5 thd_i theta_j,  v = 0 elsewhere

    with the true inertia matrix M. The paper's biped: (i, j) = (4, 5), a4 = 0.6 and a5 = 0.5
    (per rad^2 s^-2 and per s^-1: F is M times an acceleration), from t = 3.6 s. ``joints``
    names i and j on any robot (numbers or names).
    """

    magnitude: Num = 1.0
    a4: float = 0.6
    a5: float = 0.5
    onset: Num = 3.6
    joints: tuple[int | str, ...] = (4, 5)
    kind: ClassVar[str] = "nonlinear"

    def bind(self, batch, fk, robot=None):
        super().bind(batch, fk, robot)
        self._mag = self._per_rollout("magnitude")
        self.joints = tuple(self.joints)
        if len(self.joints) != 2:
            raise ValueError(f"nonlinear.joints must name two joints (i, j), got {list(self.joints)}")
        try:
            self._i, self._j = resolve_indices("joint", self.joints, self._robot.joint_names, self._robot.name)
        except ValueError as err:
            raise ValueError(f"nonlinear.joints: {err}") from None
        if self._i == self._j:
            raise ValueError(f"nonlinear.joints must name two different joints, got {list(self.joints)}")

    def torque(self, t, theta, thd, M):
        on = self._gate(t, self._mag, 0.0)
        if on is None:
            return None
        i, j = self._i, self._j
        # Only columns i and j of M meet the non-zero entries of v.
        fi = self.a4 * (theta[:, i] * thd[:, j]).square()  # a4 theta_i^2 thd_j^2
        fj = self.a5 * thd[:, i] * theta[:, j]  # a5 thd_i theta_j
        F = M[:, :, i] * fi[:, None] + M[:, :, j] * fj[:, None]
        return on[:, None] * F


@dataclass
class ActuatorLoss(Fault):
    """Joints deliver only ``effectiveness`` times the commanded torque (0 = dead motor)."""

    joints: tuple[int | str, ...] = (4,)
    effectiveness: Num = 0.5
    kind: ClassVar[str] = "actuator"

    def bind(self, batch, fk, robot=None):
        super().bind(batch, fk, robot)
        self._mask = self._joint_mask("joints")
        self._eff = self._per_rollout("effectiveness", lo=0.0, hi=1.0)

    def actuator_gain(self, t):
        e = self._gate(t, self._eff, 1.0)
        return None if e is None else 1 + (e[:, None] - 1) * self._mask


@dataclass
class TorqueBias(Fault):
    """A constant torque ``bias`` (N m) opposing the actuators on the given joints."""

    joints: tuple[int | str, ...] = (4,)
    bias: Num = 5.0
    kind: ClassVar[str] = "bias"
    needs_inertia: ClassVar[bool] = False

    def bind(self, batch, fk, robot=None):
        super().bind(batch, fk, robot)
        self._mask = self._joint_mask("joints")
        self._bias = self._per_rollout("bias")

    def torque(self, t, theta, thd, M):
        b = self._gate(t, self._bias, 0.0)
        return None if b is None else b[:, None] * self._mask.expand_as(theta)


@dataclass
class SensorFault(Fault):
    """The measured angles on the given joints read ``theta + bias + noise_std * N(0, 1)`` (rad).

    joints: None (default) for every joint, or their numbers or names.
    """

    joints: tuple[int | str, ...] | None = None
    bias: Num = 0.0
    noise_std: Num = 0.0
    kind: ClassVar[str] = "sensor"

    def bind(self, batch, fk, robot=None):
        super().bind(batch, fk, robot)
        if self.joints is None:
            self.joints = tuple(range(1, self._robot.n + 1))
        self._mask = self._joint_mask("joints")
        self._bias = self._per_rollout("bias")
        self._std = self._per_rollout("noise_std", lo=0.0)
        self._noisy = bool((self._std > 0).any())  # decided once, not per step

    def _keep_batch_decisions(self, parent):
        self._noisy = parent._noisy  # a chunk without noise still draws it (times 0), as its batch

    def measure(self, t, step, theta, seeds):
        if self.phase(t) == "off":
            return theta
        on = self.active(t).to(theta.dtype)[:, None]
        out = theta + on * self._mask * self._bias[:, None]
        if self._noisy:
            noise = counter_normal(seeds, step, self._robot.n, salt=self._salt).to(theta)
            out = out + on * self._mask * self._std[:, None] * noise
        return out


FAULT_TYPES: dict[str, type[Fault]] = {
    cls.kind: cls for cls in (Friction, MassFault, NonlinearFault, ActuatorLoss, TorqueBias, SensorFault)
}


def make_fault(type: str, **params) -> Fault:
    """Build a fault from its type name (``FAULT_TYPES``) and parameters."""
    if type not in FAULT_TYPES:
        raise ValueError(f"unknown fault type {type!r}; choose one of {sorted(FAULT_TYPES)}")
    cls = FAULT_TYPES[type]
    allowed = {f for f in cls.__dataclass_fields__ if f != "kind"}
    unknown = set(params) - allowed
    if unknown:
        raise ValueError(f"fault {type!r} has no parameter(s) {sorted(unknown)}; its parameters are {sorted(allowed)}")
    if "links" in params:
        params["links"] = tuple(params["links"])
    if params.get("joints") is not None:
        params["joints"] = tuple(params["joints"])
    for key in ("coulomb", "viscous"):  # per-joint lists stay lists (a (B,) tensor is per rollout)
        if isinstance(params.get(key), tuple):
            params[key] = list(params[key])
    return cls(**params)


@dataclass
class FaultSet:
    """Compose faults for a batch of B rollouts of a robot (see the module docstring).

    robot: the RobotModel whose joints and links the faults name (None: the paper's biped);
    dtype and device default to the robot's (float64 on the CPU without one).
    """

    faults: list[Fault] = field(default_factory=list)
    batch: int = 1
    dtype: torch.dtype | None = None
    device: torch.device | str | None = None
    robot: object = None

    def __post_init__(self) -> None:
        if self.dtype is None:
            self.dtype = self.robot.dtype if self.robot is not None else torch.float64
        if self.device is None and self.robot is not None:
            self.device = self.robot.device
        fk = {"dtype": self.dtype, "device": self.device}
        self.spec = RobotSpec.of(self.robot)
        for f in self.faults:
            if not isinstance(f, Fault):
                raise ValueError(f"FaultSet takes Fault objects, got {type(f).__name__}")
        # Bind copies: the caller's Fault objects stay as they were (and reusable).
        self.faults = [copy.copy(f) for f in self.faults]
        seen: dict[str, int] = {}
        for f in self.faults:
            f.bind(self.batch, fk, self.spec)
            # Each noise source its own stream: the type's salt plus its ordinal among the
            # set's faults of that type (two sensor faults on one joint draw different noise).
            n = seen[f.kind] = seen.get(f.kind, -1) + 1
            f._salt = (f._salt + 0x2F1 * n) & 0xFFFF
        def uses(hook):
            return [f for f in self.faults if getattr(type(f), hook) is not getattr(Fault, hook)]

        self._torque_faults, self._mass_faults = uses("torque"), uses("mass_scale")
        self._gain_faults, self._sensor_faults = uses("actuator_gain"), uses("measure")

    @property
    def n(self) -> int:
        """Joints of the robot the faults were built for."""
        return self.spec.n

    @property
    def n_links(self) -> int:
        return len(self.spec.link_names)

    @property
    def has_sensor_faults(self) -> bool:
        """Whether the controller may see anything but the true angles."""
        return bool(self._sensor_faults)

    def acting_by(self, t_last: float) -> Tensor:
        """(B, F) bool: does fault f act in rollout b at some step up to time ``t_last`` (s),
        the time of a run's last step ((steps - 1) Ts)? A fault with a later onset never acts."""
        if not self.faults:
            return torch.zeros(self.batch, 0, dtype=torch.bool)
        return torch.stack([f._onset.cpu() <= t_last + 1e-9 for f in self.faults], dim=-1)

    def select(self, index: Tensor | list[int]) -> "FaultSet":
        """The faults of the rollouts ``index`` (integer indices, repeats allowed) as a FaultSet
        of batch len(index): per-rollout parameters indexed, the rest shared, the noise streams
        the same (they hang on the rollouts' seeds, which the loop selects alike)."""
        idx = torch.as_tensor(index, dtype=torch.int64).flatten()
        if idx.numel() == 0 or bool(((idx < 0) | (idx >= self.batch)).any()):
            raise ValueError(f"index must name rollouts 0..{self.batch - 1} (at least one), got {idx.tolist()}")
        new = FaultSet([f._raw_for(idx) for f in self.faults], int(idx.numel()), self.dtype, self.device, self.robot)
        for f, parent in zip(new.faults, self.faults):
            f._keep_batch_decisions(parent)
        return new

    @classmethod
    def paper_case(cls, case: int, batch: int = 1, **kw) -> "FaultSet":
        """Case 1: friction only (Eq. 35). Case 2: friction, mass fault at 1.7 s, F at 3.6 s (Eq. 36)."""
        if case == 1:
            return cls([Friction()], batch, **kw)
        if case == 2:
            return cls([Friction(), MassFault(), NonlinearFault()], batch, **kw)
        raise ValueError(f"the paper has cases 1 and 2, got {case!r}")

    def external_torque(self, t: float, theta: Tensor, thd: Tensor, M: Tensor) -> Tensor | None:
        """D + F + biases at time t (B, n), N m; None if no fault adds torque now."""
        return _combine((f.torque(t, theta, thd, M) for f in self._torque_faults), torch.add)

    def torque_needs_inertia(self, t: float) -> bool:
        """Whether a fault acting at time t (s) needs the true M in external_torque."""
        return any(f.needs_inertia and f.phase(t) != "off" for f in self._torque_faults)

    def mass_scale(self, t: float) -> Tensor | None:
        """The true robot's per-link mass and inertia factors (B, L); None if no mass fault acts."""
        return _combine((f.mass_scale(t) for f in self._mass_faults), torch.mul)

    def actuator_gain(self, t: float) -> Tensor | None:
        """Per-joint actuator effectiveness (B, n); None if no actuator fault acts."""
        return _combine((f.actuator_gain(t) for f in self._gain_faults), torch.mul)

    def measure(self, t: float, step: int, theta: Tensor, seeds: Tensor) -> Tensor:
        """The angles the controller sees (B, n), rad (theta itself when no sensor fault acts)."""
        for f in self._sensor_faults:
            theta = f.measure(t, step, theta, seeds)
        return theta

    def change_times(self, kinds: str = "all") -> list[float]:
        """Sorted times (s) at which a mass or actuator fault ("model") or any fault ("all")
        switches for some rollout: between two of them those terms are constant."""
        faults = self._mass_faults + self._gain_faults if kinds == "model" else self.faults
        return sorted({t for f in faults for t in f.change_times()})

    def onsets(self, horizon: float) -> Tensor:
        """(B, F) onset times (s) of the faults that start inside (0, horizon), sorted per rollout.

        These split a run into segments for the metrics; a fault acting from t = 0 (friction)
        is part of the baseline, not an onset.
        """
        cols = [f._onset for f in self.faults if bool(((f._onset > 0) & (f._onset < horizon)).any())]
        if not cols:
            return torch.zeros(self.batch, 0, dtype=self.dtype, device=self.device)
        o = torch.stack(cols, dim=-1)
        o = torch.where((o > 0) & (o < horizon), o, torch.full_like(o, math.inf))
        return torch.sort(o, dim=-1).values


def _combine(terms, op):
    """Fold the non-None terms with op; None if there are none."""
    out = None
    for x in terms:
        if x is not None:
            out = x if out is None else op(out, x)
    return out


# ------------------------------------------------------------- counter-based noise
_M32 = 0xFFFFFFFF


def _mul32(x: Tensor, c: int) -> Tensor:
    """(x * c) mod 2^32 for 0 <= x < 2^32 without int64 overflow (split c into 16-bit halves)."""
    lo, hi = c & 0xFFFF, c >> 16
    return (x * lo + (((x * hi) & 0xFFFF) << 16)) & _M32


def _hash32(x: Tensor) -> Tensor:
    """A 32-bit integer finalizer (xor-shift-multiply), vectorized on int64 tensors."""
    x = x & _M32
    x = x ^ (x >> 16)
    x = _mul32(x, 0x7FEB352D)
    x = x ^ (x >> 15)
    x = _mul32(x, 0x846CA68B)
    return x ^ (x >> 16)


def id_salt(obj) -> int:
    """A per-fault-type salt so two noise sources in one set draw different streams."""
    return sum(ord(c) * (i + 1) for i, c in enumerate(type(obj).__name__)) & 0xFFFF


def counter_normal(seeds: Tensor, step: int | Tensor, n: int, salt: int = 0) -> Tensor:
    """Standard normal draws (B, n) that are a pure function of (seed, step, index, salt).

    Box-Muller on two hashed 32-bit uniforms; float64. step: an int or a 0-d int64 tensor
    (the compiled loop's), with the same draws.
    """
    s = seeds.to(torch.int64)[:, None] & _M32
    j = torch.arange(n, dtype=torch.int64, device=seeds.device)[None, :]
    base = _hash32(s ^ _hash32(((step * 0x9E37 + salt) & _M32) + j * 0x3C6EF))
    u1 = (_hash32(base ^ 0x68E31DA4).double() + 0.5) / 2.0**32
    u2 = (_hash32(base ^ 0x1B56C4E9).double() + 0.5) / 2.0**32
    return torch.sqrt(-2 * torch.log(u1)) * torch.cos(2 * math.pi * u2)
