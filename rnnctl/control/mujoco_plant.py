"""MuJoCo as the true plant: B rollouts of an MJCF robot stepped by MuJoCo's own integrator.

Shape legend: B batch (rollouts), n joints, L links.

The controller still computes its torques on rnnctl's torch model; this plant applies them to
a physics engine that is *not* that model: its own integrator (``integrator``), the file's joint
damping, armature, springs and friction loss, joint limits as constraints, and torque limits.
The torque a step applies is ``qfrc_applied = clip(tau) - tau_ext`` (N m): the commanded torque
clipped to the joint's limits, less the disturbance and fault torques of rnnctl.sim.faults
(friction, the nonlinear fault of Eq. 36, biases), which are physics, not the drive, and so are
not clipped. MuJoCo's actuators are switched off (``mjDSBL_ACTUATION``; Menagerie arms carry
position servos, whose ``ctrl = 0`` is not zero torque); their force ranges give the limits.

``exact=True`` is the setting under which MuJoCo's step *is* paper Eq. 11: the Euler integrator
with ``eulerdamp`` off (damping explicit, as in Eq. 11), constraints (limits, friction loss,
contacts) and springs off, no torque clipping. Then

    qvel(k+1) = qvel(k) + Ts M^-1 (tau - C qvel(k) - G - D qvel(k) - tau_ext)
    qpos(k+1) = qpos(k) + Ts qvel(k+1)

which, with qvel(k) = (q(k) - q(k-1)) / Ts (Eq. 10), is Eq. 11 up to rounding: the cross-check
of tests/test_mujoco_plant.py (the torch plant on the same file, damping included).

The engine is ``mujoco.rollout`` with one step per call (the loop is closed: the next torque
needs this step's angles), on ``threads`` of MuJoCo's own threads (the GIL is released). A
rollout's result depends only on its own model, state and torque, not on the thread that ran
it: each call passes every rollout's full physics state and its warm start (the constraint
solver's initial guess, taken as the last step's mean acceleration (qvel(k+1) - qvel(k)) / Ts;
it matters only while a constraint acts). Per-rollout models exist only where a mass fault
makes them differ (one model per distinct set of link factors).

A rollout that breaks (a NaN torque, MuJoCo's "Nan, Inf or huge value" warning: with
``mjDSBL_AUTORESET`` MuJoCo does not silently reset it, it goes NaN) returns NaN angles, which
the closed loop flags as diverged and freezes; frozen rollouts are no longer stepped, and
MuJoCo's warnings are counted in ``warnings`` instead of being written to MUJOCO_LOG.TXT.
"""
from __future__ import annotations

import copy
import numpy as np
import torch
from torch import Tensor

from ..robots.mjcf import _import_mujoco, compile_mjcf, load_mjcf, moving_bodies
from ..robots.rigid_body import RigidBodyModel

INTEGRATORS = ("euler", "implicitfast", "implicit", "rk4")
_MAX_TORQUE = 1e9  # N m: a torque past this (or non-finite) breaks the rollout before MuJoCo sees it


class MujocoPlant:
    """B rollouts of an MJCF robot in MuJoCo, driven by joint torques.

    >>> plant = MujocoPlant("panda", batch=16, dt=0.005)            # a file, a shipped name, an MjModel
    >>> plant.reset(theta0)                                          # (B, n) rad, at rest
    >>> theta_next = plant.step(tau)                                 # (B, n) N m -> (B, n) rad
    >>> plant.commit(alive)                                          # keep the step where alive

    Args:
        source: an MJCF or URDF path, a shipped robot's name, an XML string or an MjModel (copied:
            the caller's model is not changed).
        batch: B.
        dt: Ts (s), MuJoCo's timestep.
        integrator: euler, implicitfast, implicit or rk4 (MuJoCo's).
        exact: the setting that reproduces Eq. 11 (module docstring); overrides integrator,
            joint_limits and torque_limits.
        joint_limits: the file's joint limits act (as MuJoCo constraints).
        torque_limits: clip each joint's commanded torque to the limits in the file (the joint's
            ``actuatorfrcrange``, or the force range of the actuators driving it).
        threads: MuJoCo threads stepping the batch (1: the calling thread).
        dtype, device: of the tensors the plant returns (it computes in float64).

    Attributes: ``model``, the torch RigidBodyModel of the same file with its damping (the true
    robot as rnnctl models it: the M of the nonlinear fault comes from it); ``n``,
    ``joint_names``, ``link_names``; ``torque_range`` (n, 2) N m; ``warnings``, MuJoCo's
    warnings so far by kind.
    """

    def __init__(self, source, batch: int, dt: float, *, integrator: str = "implicitfast", exact: bool = False,
                 joint_limits: bool = True, torque_limits: bool = True, threads: int = 1,
                 dtype: torch.dtype = torch.float64, device: torch.device | str | None = None,
                 name: str | None = None):
        problem = mujoco_problem()
        if problem is not None:
            raise ImportError(problem)
        mujoco = _import_mujoco()
        if not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch must be a positive integer, got {batch!r}")
        if not (isinstance(dt, (int, float)) and 0 < dt < float("inf")):
            raise ValueError(f"dt (the sampling period Ts) must be a positive number of seconds, got {dt!r}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"plant.integrator must be one of {list(INTEGRATORS)}, got {integrator!r}")
        if not isinstance(threads, int) or threads < 1:
            raise ValueError(f"plant.threads must be an integer >= 1, got {threads!r}")
        self._mj = mujoco
        m = copy.copy(compile_mjcf(source))
        self.model: RigidBodyModel = load_mjcf(m, dtype=dtype, device=device, damping=True, name=name)
        if m.nq != m.nv or m.nv != self.model.n:
            raise ValueError(f"the MuJoCo plant needs one position per joint (hinge and slide joints); the file has "
                             f"nq={m.nq}, nv={m.nv}")
        self.n, self.batch, self.dt = self.model.n, batch, float(dt)
        self.joint_names, self.link_names, self.name = self.model.joint_names, self.model.link_names, self.model.name
        self.fk = {"dtype": dtype, "device": self.model.device}
        self.exact, self.threads = bool(exact), threads
        self.integrator = "euler" if exact else integrator
        self.torque_range = torque_range(m)
        self._clip = torque_limits and not exact and bool(np.isfinite(self.torque_range).any())

        D = mujoco.mjtDisableBit
        m.opt.timestep = self.dt
        m.opt.integrator = {"euler": mujoco.mjtIntegrator.mjINT_EULER,
                            "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
                            "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
                            "rk4": mujoco.mjtIntegrator.mjINT_RK4}[self.integrator]
        off = int(D.mjDSBL_ACTUATION) | int(D.mjDSBL_AUTORESET)
        if exact:
            off |= int(D.mjDSBL_EULERDAMP) | int(D.mjDSBL_CONSTRAINT) | int(D.mjDSBL_SPRING)
        elif not joint_limits:
            off |= int(D.mjDSBL_LIMIT)
        m.opt.disableflags |= off
        self._m0 = m
        self._bodies = moving_bodies(m)  # link l of the torch model is MuJoCo body _bodies[l]
        self._models = [m] * batch
        self._by_scale: dict[bytes, object] = {}
        self._scale_obj: object = None

        self._spec = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
        self._ctrl_spec = int(mujoco.mjtState.mjSTATE_QFRC_APPLIED)
        self._nstate = mujoco.mj_stateSize(m, self._spec)
        # The full physics state is [time, qpos, qvel, act, ...] (mjtState's bit order).
        self._qpos = slice(1, 1 + m.nq)
        self._qvel = slice(1 + m.nq, 1 + m.nq + m.nv)
        from mujoco import rollout as _rollout

        self._pool = _rollout.Rollout(nthread=threads if threads > 1 else 0)
        self._datas = [mujoco.MjData(m) for _ in range(threads)]
        self.state = np.zeros((batch, self._nstate))
        self.warmstart = np.zeros((batch, m.nv))
        self._pending: tuple | None = None
        self.warnings: dict[str, int] = {}
        self.reset(self.model.home() if self.model.home() is not None else torch.zeros(self.n))

    # ----------------------------------------------------------------- state
    def reset(self, theta0: Tensor) -> None:
        """All rollouts at rest at theta0 ((n,) or (B, n) rad), t = 0."""
        mujoco = self._mj
        th = np.asarray(torch.as_tensor(theta0).detach().cpu().double().numpy(), dtype=np.float64)
        if th.shape[-1:] != (self.n,) or th.ndim > 2:
            raise ValueError(f"theta0 must have shape ({self.n},) or ({self.batch}, {self.n}), got {th.shape}")
        d = mujoco.MjData(self._m0)
        template = np.zeros(self._nstate)
        mujoco.mj_getState(self._m0, d, template, self._spec)
        self.state[:] = template
        self.state[:, self._qpos] = th
        self.state[:, self._qvel] = 0.0
        self.warmstart[:] = 0.0
        self._pending = None

    def velocity(self) -> Tensor:
        """thd (B, n) rad/s: MuJoCo's qvel (with exact=True, (theta(k) - theta(k-1)) / Ts up to rounding)."""
        return torch.as_tensor(self.state[:, self._qvel].copy(), **self.fk)

    def state_dict(self) -> dict:
        """The rollouts' MuJoCo states and warm starts (tensors; ``torch.save`` safe)."""
        return {"state": torch.from_numpy(self.state.copy()), "warmstart": torch.from_numpy(self.warmstart.copy())}

    def load_state_dict(self, state: dict) -> None:
        for key, cur in (("state", self.state), ("warmstart", self.warmstart)):
            got = state.get(key)
            if not isinstance(got, Tensor) or tuple(got.shape) != cur.shape:
                raise ValueError(f"the plant state {key!r} must have shape {cur.shape} (this plant's batch and "
                                 f"model), got {None if got is None else tuple(got.shape)}")
            cur[:] = got.double().cpu().numpy()
        self._pending = None

    # ----------------------------------------------------------------- faults
    def set_link_scale(self, scale: Tensor | None) -> None:
        """The mass fault as a model edit: rollout b's link l gets scale[b, l] times its mass and
        rotational inertia (the torch model's link_scale). None: the file's masses."""
        if scale is self._scale_obj:
            return
        self._scale_obj = scale
        if scale is None:
            self._models = [self._m0] * self.batch
            return
        s = scale.detach().cpu().double().numpy()
        if s.shape != (self.batch, len(self._bodies)):
            raise ValueError(f"link scale must be (B, L) = ({self.batch}, {len(self._bodies)}), got {s.shape}")
        models = []
        for row in s:
            key = row.tobytes()
            m = self._by_scale.get(key)
            if m is None:
                m = self._m0 if bool((row == 1.0).all()) else self._edited(row)
                self._by_scale[key] = m
            models.append(m)
        self._models = models

    def _edited(self, row: np.ndarray):
        mujoco = self._mj
        m = copy.copy(self._m0)
        for link, b in enumerate(self._bodies):
            m.body_mass[b] = self._m0.body_mass[b] * row[link]
            m.body_inertia[b] = self._m0.body_inertia[b] * row[link]
        mujoco.mj_setConst(m, mujoco.MjData(m))  # derived constants (subtree masses, constraint weights)
        return m

    # ------------------------------------------------------------------- step
    def step(self, tau: Tensor, tau_ext: Tensor | None = None, link_scale: Tensor | None = None,
             alive: Tensor | None = None) -> Tensor:
        """theta(k+1) (B, n) rad after one MuJoCo step of every live rollout.

        tau: (B, n) commanded joint torque (N m, clipped to the limits); tau_ext: (B, n) the
        disturbance and fault torques D + F (N m, subtracted as in Eq. 11); link_scale: (B, L)
        the mass fault's factors (None: 1); alive: (B,) bool, the rollouts to step (the others
        keep their state and return it). The new states are held until :meth:`commit`.
        """
        self.set_link_scale(link_scale)
        u = tau.detach().to(torch.float64).cpu().numpy().copy()
        if self._clip:
            np.clip(u, self.torque_range[:, 0], self.torque_range[:, 1], out=u)
        if tau_ext is not None:
            u -= tau_ext.detach().to(torch.float64).cpu().numpy()
        live = np.ones(self.batch, bool) if alive is None else alive.detach().cpu().numpy().astype(bool)
        sane = np.isfinite(u).all(-1) & (np.abs(u) <= _MAX_TORQUE).all(-1)
        run = np.flatnonzero(live & sane)
        new = self.state.copy()
        new[live & ~sane, self._qpos] = np.nan  # a broken torque breaks its rollout without MuJoCo
        if run.size:
            out = self._run(run, u[run])
            new[run] = out
        theta = new[:, self._qpos]
        self._pending = (run, new)
        return torch.as_tensor(theta.copy(), **self.fk)

    def _run(self, idx: np.ndarray, u: np.ndarray) -> np.ndarray:
        mujoco = self._mj
        k = idx.size
        models = self._models if k == self.batch else [self._models[i] for i in idx]
        state0 = self.state if k == self.batch else self.state[idx]
        warm = self.warmstart if k == self.batch else self.warmstart[idx]
        out = np.empty((k, 1, self._nstate))
        sens = np.empty((k, 1, self._m0.nsensordata))
        caught: list[str] = []
        prev = mujoco.get_mju_user_warning()
        mujoco.set_mju_user_warning(caught.append)  # not MUJOCO_LOG.TXT in the user's directory
        try:
            self._pool.rollout(models, self._datas, np.ascontiguousarray(state0), u[:, None, :].copy(),
                               control_spec=self._ctrl_spec, skip_checks=True, nstep=1,
                               initial_warmstart=np.ascontiguousarray(warm), state=out, sensordata=sens)
        finally:
            mujoco.set_mju_user_warning(prev)
        for msg in caught:
            kind = msg.split(" at ")[0].split(".")[0]
            self.warnings[kind] = self.warnings.get(kind, 0) + 1
        return out[:, 0]

    def commit(self, alive: Tensor | None = None) -> None:
        """Keep the last step's new state for the rollouts still alive (the loop's verdict on
        theta(k+1)); the others stay where they were (frozen)."""
        if self._pending is None:
            return
        run, new = self._pending
        self._pending = None
        keep = run if alive is None else run[alive.detach().cpu().numpy().astype(bool)[run]]
        if keep.size:
            q0 = self.state[keep, self._qvel]
            self.state[keep] = new[keep]
            self.warmstart[keep] = (new[keep, self._qvel] - q0) / self.dt

    def close(self) -> None:
        """Stop MuJoCo's thread pool (also at garbage collection)."""
        if getattr(self, "_pool", None) is not None:
            self._pool.close()
            self._pool = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def __repr__(self) -> str:
        return (f"MujocoPlant({self.name!r}, batch={self.batch}, dt={self.dt:g}, integrator={self.integrator!r}, "
                f"exact={self.exact}, threads={self.threads})")


def mujoco_problem() -> str | None:
    """Why the MuJoCo plant cannot run here (one line naming the fix), or None."""
    try:
        import mujoco
        from mujoco import rollout
    except ImportError:
        return "the MuJoCo plant needs the mujoco package: pip install -e \".[mujoco]\""
    if not hasattr(rollout, "Rollout"):
        return (f"the MuJoCo plant needs mujoco >= 3.3 (mujoco.rollout.Rollout); this is {mujoco.__version__}: "
                "pip install -e \".[mujoco]\"")
    return None


def torque_range(m) -> np.ndarray:
    """(n, 2) N m: each joint's torque limits in a compiled model (-inf, inf where none).

    The joint's own ``actuatorfrcrange`` where limited; else the sum over the actuators that
    drive the joint of gear times their force range (``forcerange``, or for a motor gain times
    ``ctrlrange``); a joint driven by an unlimited actuator, or by none, is unlimited.
    """
    mujoco = _import_mujoco()
    n = m.njnt
    lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
    act_lo, act_hi = np.zeros(n), np.zeros(n)
    driven, bounded = np.zeros(n, bool), np.ones(n, bool)
    for a in range(m.nu):
        if int(m.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT):
            continue
        j, g = int(m.actuator_trnid[a, 0]), float(m.actuator_gear[a, 0])
        driven[j] = True
        if m.actuator_forcelimited[a]:
            f = m.actuator_forcerange[a]
        elif (m.actuator_ctrllimited[a] and int(m.actuator_gaintype[a]) == int(mujoco.mjtGain.mjGAIN_FIXED)
              and int(m.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_NONE)):
            f = m.actuator_gainprm[a, 0] * m.actuator_ctrlrange[a]
        else:
            bounded[j] = False
            continue
        t = sorted((g * float(f[0]), g * float(f[1])))
        act_lo[j] += t[0]
        act_hi[j] += t[1]
    use = driven & bounded
    lo[use], hi[use] = act_lo[use], act_hi[use]
    if hasattr(m, "jnt_actfrclimited"):
        lim = np.asarray(m.jnt_actfrclimited, bool)
        lo[lim] = np.maximum(lo[lim], m.jnt_actfrcrange[lim, 0])
        hi[lim] = np.minimum(hi[lim], m.jnt_actfrcrange[lim, 1])
    dof = [int(m.jnt_dofadr[j]) for j in range(n)]
    out = np.stack([lo, hi], -1)
    return out[np.argsort(dof)]
