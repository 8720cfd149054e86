"""One step of the closed loop as an object: plant, computed-torque PD and RNN compensator.

Shape legend: B batch (rollouts), n joints, L links.

:class:`ClosedLoop` holds what does not change during a run (the nominal and true robots, any
:class:`~rnnctl.robots.base.RobotModel`, the
controller, the faults, the compensator, the reference table); :class:`LoopState` holds what
does (plant and controller histories, errors, which rollouts are alive). ``ClosedLoop.step``
maps the state at step k to the state at k + 1, in the paper's order (its Steps 1-3 for k run
at the end of step k, as soon as e(k+1) is measured, which is the same sequence)::

    Step 4  yhat(k) = RNN(u(k)); tau(k) = tau0(k) + tauc(k)               (Eq. 6, 13, 14)
    Step 5  theta(k+1) from the true plant with the faults active at t = k Ts   (Eq. 11)
            and the measured angles theta_m(k+1), e(k+1) = theta_d(k+1) - theta_m(k+1)
    Step 1  r(k) = e(k+1) + (KP + KD - 2) e(k) + (1 - KD) e(k-1)          (Eq. 15)
    Step 2-3  V <- V - beta alpha(k) df/dV                                (Eq. 21-23)

The step is plain tensor operations: no ``.item()`` or ``bool()`` on a tensor, no Python branch
on data. What changes with time alone (which faults act, the true robot after a mass fault)
is looked up from k, the only Python number the step reads; ``ClosedLoop.advance`` also takes
k as a 0-d tensor, with every fault in its gated form, which is what rnnctl.sim.compiled traces. Divergence is a tensor too: a
rollout whose theta(k+1) is non-finite or past the bounds is frozen at theta(k) and its step
kept in ``div_step``; the driver (:func:`rnnctl.sim.rollout.simulate`) reads it when it likes.
The compensator, an ``nn.Module``, carries its own state (histories, sensitivities, weights)
and advances inside the step.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from ..control.compensator import RNNCompensator
from ..control.controller import ComputedTorquePD
from ..control.mujoco_plant import MujocoPlant
from ..control.plant import backward_velocity, plant_step
from ..robots.base import RobotModel
from .faults import FaultSet


@dataclass
class LoopState:
    """The closed loop's state after k steps (all (B, n) in rad unless said).

    theta, theta_prev: true angles theta(k), theta(k-1).
    theta_m, theta_m_prev: what the controller measured (theta plus sensor faults).
    e, e_prev: measured errors theta_d - theta_m at k and k-1 (what the controller acts on).
    e_true, e_true_prev: true errors theta_d - theta at k and k-1 (what the metrics report).
    alive: (B,) bool, False once a rollout diverged; div_step: (B,) int64, the step whose
        theta(k+1) broke (-1: none).
    k: the step; it also fixes the fault phase (which faults act), see ClosedLoop.phase.
    """

    theta: Tensor
    theta_prev: Tensor
    theta_m: Tensor
    theta_m_prev: Tensor
    e: Tensor
    e_prev: Tensor
    e_true: Tensor
    e_true_prev: Tensor
    alive: Tensor
    div_step: Tensor
    k: int = 0

    def state_dict(self) -> dict:
        """Copies of the tensors and k (``torch.save`` / ``torch.load(weights_only=True)`` safe)."""
        return {f.name: (getattr(self, f.name).detach().clone() if f.name != "k" else int(self.k)) for f in fields(self)}

    def load_state_dict(self, state: dict) -> None:
        """Take over a state_dict of a run with the same batch; ValueError if it does not fit."""
        names = [f.name for f in fields(self)]
        missing = [n for n in names if n not in state]
        if missing:
            raise ValueError(f"loop state lacks {missing}")
        for n in names:
            if n == "k":
                continue
            new, cur = state[n], getattr(self, n)
            if not isinstance(new, Tensor) or new.shape != cur.shape or new.dtype != cur.dtype:
                raise ValueError(f"loop state {n!r} is {getattr(new, 'shape', type(new).__name__)}; this loop has "
                                 f"{tuple(cur.shape)} {cur.dtype}")
        for n in names:
            setattr(self, n, int(state[n]) if n == "k" else state[n].to(getattr(self, n).device).clone())


@dataclass
class StepSignals:
    """What one step produced (B, n) unless said; all at step k except e_next.

    theta, theta_d, e: true angle, reference and true error at k (rad); theta_meas: measured
    angle (rad); tau0, tauc: PD and RNN torques (N m); y_hat: RNN output (rad per step, zeros
    without a compensator); r: its training error of Eq. 15 (rad per step); d: the output that
    would have made the true r(k) zero, yhat(k) + r_true(k) (None unless asked for); alpha:
    (B,) the rate of the training law (None without a compensator); e_next: the true error
    e(k+1) (rad), the sample the metrics take.
    """

    theta: Tensor
    theta_d: Tensor
    e: Tensor
    theta_meas: Tensor
    tau0: Tensor
    tauc: Tensor
    y_hat: Tensor
    r: Tensor
    d: Tensor | None
    alpha: Tensor | None
    e_next: Tensor


@dataclass
class _Phase:
    """The terms that switch only when a mass or actuator fault does (constant in between)."""

    link_scale: Tensor | None  # (B, L) the true robot's link mass and inertia factors; None: all 1
    gain: Tensor | None  # (B, n) actuator effectiveness; None: all 1
    nominal_plant: bool  # the true robot is the nominal one (its M can be reused)


class ClosedLoop:
    """B rollouts of a robot under computed-torque PD, with an optional RNN compensator.

    The options after ``compensator`` are keyword-only; :func:`rnnctl.simulate` takes the same
    ones (``simulate(model, ctl, traj, steps, B, faults, net, seeds=..., ...)``) and forwards
    them here, so this is the one place they are listed.

    Args:
        model: the nominal robot (the controller's model), any RobotModel with n joints.
        controller: computed-torque PD on that model; its gains may be per rollout or per joint.
        reference: (steps + 2, n) theta_d at k = -1..steps (rad), from ``Trajectory.table``.
        batch: B.
        faults: a FaultSet built for this batch and robot (None: no faults).
        compensator: an RNNCompensator with n_u = n_y = n and batch B (None: PD alone).
        use_rnn: (B,) bool or a bool: which rollouts apply tauc and train their network.
        plant_model: the true robot before faults (None: the nominal one), stepped by Eq. 11.
        plant: a :class:`~rnnctl.control.mujoco_plant.MujocoPlant` of batch B to step instead
            of Eq. 11 (MuJoCo as the true robot; then plant_model must be None). The faults act
            on it as on the torch plant: friction and the nonlinear fault as applied torques at
            MuJoCo's joint velocities, the mass fault as a per-rollout model edit.
        seeds: (B,) integer seeds of the rollouts' measurement noise (default 0..B-1).
        rnn_input: "theta" (u = measured angles, docs/model.md §5) or "error" (u = e).
        angle_bound, velocity_bound: |theta| (rad) and |thd| (rad/s) past which a rollout
            is declared diverged.
        need_d: compute StepSignals.d (four more elementwise operations a step).
    """

    # What a compiled scan's body never reads (it is handed each step's reference rows): the
    # table and its length, so that a package of the scan (rnnctl.sim.package) serves runs of
    # any length (tests/test_package.py runs the body without them).
    __untraced__ = ("ref", "steps")

    def __init__(
        self,
        model: RobotModel,
        controller: ComputedTorquePD,
        reference: Tensor,
        batch: int = 1,
        faults: FaultSet | None = None,
        compensator: RNNCompensator | None = None,
        *,
        use_rnn: Tensor | bool = True,
        plant_model: RobotModel | None = None,
        plant: MujocoPlant | None = None,
        seeds: Tensor | None = None,
        rnn_input: str = "theta",
        angle_bound: float = 100.0,
        velocity_bound: float = 1e3,
        need_d: bool = False,
    ):
        B = batch
        if not isinstance(model, RobotModel):
            raise ValueError(f"model must be a RobotModel (rnnctl.BipedModel, rnnctl.load_mjcf(...), or a subclass "
                             f"of rnnctl.RobotModel), got {type(model).__name__}")
        n = model.n
        fk = {"dtype": model.dtype, "device": model.device}
        if not isinstance(B, int) or B < 1:
            raise ValueError(f"batch must be a positive integer, got {B!r}")
        if rnn_input not in ("theta", "error"):
            raise ValueError(f"rnn_input must be 'theta' or 'error', got {rnn_input!r}")
        if controller.model.n != n:
            raise ValueError(f"the controller's model has {controller.model.n} joints, the loop's {n}")
        if plant is not None:
            if not isinstance(plant, MujocoPlant):
                raise ValueError(f"plant must be an rnnctl.MujocoPlant (or None: Eq. 11), got {type(plant).__name__}")
            if plant_model is not None:
                raise ValueError("give plant_model (the torch plant's true robot) or plant (MuJoCo), not both: the "
                                 "MuJoCo plant's true robot is its own file")
            if plant.batch != B or plant.n != n or plant.model.n_links != model.n_links:
                raise ValueError(f"the MuJoCo plant has batch {plant.batch}, {plant.n} joints and "
                                 f"{plant.model.n_links} links; the loop has batch {B} and {model.name}'s {n} joints "
                                 f"and {model.n_links} links")
            if plant.fk["dtype"] != model.dtype:
                raise ValueError(f"the MuJoCo plant returns {plant.fk['dtype']}, the model is {model.dtype}; build both alike")
        base = plant.model if plant is not None else plant_model if plant_model is not None else model
        if base.n != n or base.n_links != model.n_links:
            raise ValueError(f"plant_model has {base.n} joints and {base.n_links} links, the nominal model {n} and "
                             f"{model.n_links}: they must describe the same robot")
        faults = faults if faults is not None else FaultSet([], B, **fk, robot=model)
        if faults.batch != B:
            raise ValueError(f"faults were built for batch {faults.batch}, the rollout has batch {B}")
        if faults.n != n or faults.n_links != model.n_links:
            raise ValueError(f"faults were built for a robot of {faults.n} joints and {faults.n_links} links, the loop's "
                             f"{model.name} has {n} and {model.n_links}: build the FaultSet with robot=model")
        if compensator is not None:
            if compensator.batch != B or compensator.n_u != n or compensator.n_y != n:
                raise ValueError(f"compensator must have n_u = n_y = {n} (the joints of {model.name}) and batch = {B}; "
                                 f"got n_u={compensator.n_u}, n_y={compensator.n_y}, batch={compensator.batch}")
            if compensator.V.dtype != model.dtype or compensator.V.device != model.device:
                raise ValueError(f"compensator is {compensator.V.dtype} on {compensator.V.device}, the model "
                                 f"{model.dtype} on {model.device}; build both alike")
        controller.check_batch(B)
        ref = torch.as_tensor(reference, **fk)
        if ref.ndim != 2 or ref.shape[1] != n or ref.shape[0] < 3:
            raise ValueError(f"the reference table must have shape (steps + 2, {n}) for {model.name}, "
                             f"got {tuple(ref.shape)}")
        if not bool(torch.isfinite(ref).all()):
            raise ValueError("the reference trajectory contains non-finite values")
        seeds_t = torch.arange(B, dtype=torch.int64) if seeds is None else torch.as_tensor(seeds, dtype=torch.int64)
        if seeds_t.shape != (B,):
            raise ValueError(f"seeds must have one integer per rollout ({B}), got shape {tuple(seeds_t.shape)}")
        rnn_on = torch.as_tensor(use_rnn, device=model.device, dtype=torch.bool).expand(B).clone()
        if compensator is None:
            rnn_on.zero_()

        self.model, self.controller, self.faults, self.compensator = model, controller, faults, compensator
        self.ref, self.batch, self.n, self.dt, self.fk = ref, B, n, controller.dt, fk
        self.steps = ref.shape[0] - 2
        self.seeds = seeds_t.to(model.device)
        self.rnn_on = rnn_on
        self.rnn_input, self.need_d = rnn_input, bool(need_d)
        self.angle_bound, self.velocity_bound = float(angle_bound), float(velocity_bound)  # rad, rad/s
        self.dtheta_max = self.velocity_bound * self.dt  # rad per step
        self.base = base  # the true robot in torch (with a MuJoCo plant: its file's model, for the faults' M)
        self.plant = plant
        self.plant_is_nominal = plant_model is None and plant is None
        self.sensed = faults.has_sensor_faults  # else theta_m is theta and the nominal terms are the true ones
        self._change_times = faults.change_times("model")
        self._phases: dict[int, _Phase] = {}
        self._zeros = torch.zeros(B, n, **fk)

    def select(self, index: Tensor | list[int]) -> "ClosedLoop":
        """The loop of the rollouts ``index`` (integer indices, repeats allowed) of this batch:
        the same robots, reference and options, with each rollout's gains, faults, seed, RNN
        switch and network (a copy, :meth:`RNNCompensator.select`). A rollout runs in it as
        in its own batch (nothing couples the rollouts of a batch), which is what the scan's
        chunks rely on (rnnctl.sim.scan). Not with the MuJoCo plant, whose state is its own."""
        if self.plant is not None:
            raise ValueError("a loop on the MuJoCo plant cannot be split: select the rollouts before building the plant")
        idx = torch.as_tensor(index, dtype=torch.int64).flatten()
        if idx.numel() == 0 or bool(((idx < 0) | (idx >= self.batch)).any()):
            raise ValueError(f"index must name rollouts 0..{self.batch - 1} (at least one), got {idx.tolist()}")
        dev = self.model.device
        comp = self.compensator.select(idx.to(dev)) if self.compensator is not None else None
        return ClosedLoop(self.model, self.controller.select(idx), self.ref, int(idx.numel()), self.faults.select(idx),
                          comp, use_rnn=self.rnn_on[idx.to(dev)], plant_model=None if self.plant_is_nominal else self.base,
                          seeds=self.seeds[idx.to(dev)].cpu(), rnn_input=self.rnn_input, angle_bound=self.angle_bound,
                          velocity_bound=self.velocity_bound, need_d=self.need_d)

    # ------------------------------------------------------------------ state
    def init_state(self, theta0: Tensor | None = None) -> LoopState:
        """The robot at rest at theta0 ((n,) or (B, n) rad; default theta_d(0)):
        theta(-1) = theta(0), e(-1) = e(0)."""
        theta0 = self.ref[1] if theta0 is None else torch.as_tensor(theta0, **self.fk)
        if theta0.shape[-1:] != (self.n,) or theta0.ndim > 2:
            raise ValueError(f"theta0 must have shape ({self.n},) or ({self.batch}, {self.n}), got {tuple(theta0.shape)}")
        theta = theta0.expand(self.batch, self.n).clone()
        if not bool(torch.isfinite(theta).all()):
            raise ValueError("theta0 contains non-finite values")
        if self.plant is not None:
            self.plant.reset(theta)
        theta_m = self._measure(0, theta)
        e = self.ref[1] - theta_m
        e_true = self.ref[1] - theta
        return LoopState(theta, theta.clone(), theta_m, theta_m.clone(), e, e.clone(), e_true, e_true.clone(),
                         torch.ones(self.batch, dtype=torch.bool, device=self.model.device),
                         torch.full((self.batch,), -1, dtype=torch.int64, device=self.model.device), 0)

    def rnn_input_of(self, state: LoopState) -> Tensor:
        """u(k) of the compensator at this state (B, n)."""
        return state.theta_m if self.rnn_input == "theta" else state.e

    def _measure(self, k: int | Tensor, theta: Tensor) -> Tensor:
        return self.faults.measure(self.time_of(k), k, theta, self.seeds) if self.sensed else theta

    def phase(self, k: int) -> _Phase:
        """The true robot and actuator gains at step k: constant between the change times of
        the mass and actuator faults, so computed once per interval and cached."""
        t = k * self.dt
        i = bisect.bisect_right(self._change_times, t + 1e-9)  # change times passed by t
        ph = self._phases.get(i)
        if ph is None:
            ph = self._phases[i] = self.phase_at(t)
        return ph

    def phase_at(self, t: float | Tensor) -> _Phase:
        """The true robot and actuator gains at time t (s). A 0-d tensor t gives the gated
        form of every term (no branch on time; the compiled loop's, see rnnctl.sim.compiled)."""
        scale = self.faults.mass_scale(t)
        return _Phase(scale, self.faults.actuator_gain(t), self.plant_is_nominal and scale is None)

    def reference_rows(self, k: int) -> tuple[Tensor, Tensor, Tensor]:
        """theta_d(k-1), theta_d(k), theta_d(k+1) (n,) each: rows k..k+2 of the table (which
        starts at k = -1)."""
        return self.ref[k], self.ref[k + 1], self.ref[k + 2]

    def time_of(self, k: int | Tensor) -> float | Tensor:
        """t = k Ts (s): a float for an int k, a float64 0-d tensor for a tensor k (the same
        double either way)."""
        return k * self.dt if isinstance(k, int) else k.to(torch.float64) * self.dt

    # ------------------------------------------------------------------- step
    def step(self, s: LoopState, k: int) -> tuple[LoopState, StepSignals]:
        """Advance the B rollouts from step k to k + 1 (the module docstring's Steps 4, 5, 1-3)."""
        return self.advance(s, k, self.phase(k))

    def advance(self, s: LoopState, k: int | Tensor, ph: _Phase,
                rows: Tensor | None = None, comp=None) -> tuple[LoopState, StepSignals]:
        """The step's body, given the phase of step k. k is an int (eager) or a 0-d int64
        tensor (compiled: then nothing here depends on its value but tensors, and ``rows``,
        the (3, n) reference rows theta_d(k-1..k+1), must be given; None: from the table).
        comp: a stand-in for the compensator with the same methods (the scan's, whose body may
        not change objects made outside it; rnnctl.sim.scan); None: the loop's own."""
        dt, ctl = self.dt, self.controller
        comp = self.compensator if comp is None else comp
        t = self.time_of(k)
        # theta_d(k-1), theta_d(k), theta_d(k+1)
        ref_prev, ref_now, ref_next = self.reference_rows(k) if rows is None else rows.unbind(0)
        # ---- Step 4: the RNN's output and the computed torque (Eq. 6, 13, 14)
        if comp is not None:
            y_hat = comp(self.rnn_input_of(s))
            y_used = torch.where((self.rnn_on & s.alive)[:, None], y_hat, self._zeros)
        else:
            y_hat = y_used = self._zeros
        thd = backward_velocity(s.theta, s.theta_prev, dt)
        nominal = ctl.nominal_terms(s.theta_m, s.theta_m_prev)
        tau0, tauc = ctl.torques(s.theta_m, s.theta_m_prev, ref_next, ref_now, ref_prev, s.e, s.e_prev,
                                 y_used if comp is not None else None, terms=nominal)
        tau = tau0 + tauc if ph.gain is None else ph.gain * (tau0 + tauc)
        # ---- Step 5: the true plant (Eq. 11, or MuJoCo) with the faults active now
        if self.plant is not None:
            theta_next = self._engine_step(s, t, tau, ph)
        else:
            if ph.nominal_plant and not self.sensed:
                true = nominal  # the same robot at the same state: reuse, bit for bit
            else:
                true = self.base.loop_terms(s.theta, thd, ph.link_scale)
            ext = self.faults.external_torque(t, s.theta, thd, true[0])  # the nonlinear fault needs the true M
            theta_next = plant_step(self.base, s.theta, s.theta_prev, tau, dt, ext, terms=true)
        # Divergence: non-finite (NaN fails every comparison) or past the bounds; such rollouts
        # freeze at theta(k).
        ok = ((theta_next.abs() <= self.angle_bound) & ((theta_next - s.theta).abs() <= self.dtheta_max)).all(-1)
        div_step = torch.where(s.alive & ~ok, k, s.div_step)
        alive = s.alive & ok
        theta_next = torch.where(alive[:, None], theta_next, s.theta)
        if self.plant is not None:
            self.plant.commit(alive)  # MuJoCo keeps the step of the rollouts still alive
        theta_m_next = self._measure(k + 1, theta_next)
        e_next = ref_next - theta_m_next
        e_true_next = ref_next - theta_next if self.sensed else e_next
        # ---- Steps 1-3: r(k) from Eq. 15, then Eq. 22 on the rollouts that use the RNN
        r = ctl.filtered_error(e_next, s.e, s.e_prev)
        alpha = comp.adapt(r, active=self.rnn_on & alive) if comp is not None else None
        d = y_hat + ctl.filtered_error(e_true_next, s.e_true, s.e_true_prev) if self.need_d else None
        new = LoopState(theta_next, s.theta, theta_m_next, s.theta_m, e_next, s.e, e_true_next, s.e_true,
                        alive, div_step, k + 1)
        return new, StepSignals(s.theta, ref_now, s.e_true, s.theta_m, tau0, tauc, y_hat, r, d, alpha, e_true_next)

    def _engine_step(self, s: LoopState, t: float, tau: Tensor, ph: _Phase) -> Tensor:
        """theta(k+1) from the MuJoCo plant: the fault torques at MuJoCo's joint velocities (and
        the true M, from the torch model of the plant's file, only while a fault needs it)."""
        thd = self.plant.velocity()
        M = self.base.terms(s.theta, thd, ph.link_scale)[0] if self.faults.torque_needs_inertia(t) else None
        ext = self.faults.external_torque(t, s.theta, thd, M)
        return self.plant.step(tau, ext, ph.link_scale, s.alive)
