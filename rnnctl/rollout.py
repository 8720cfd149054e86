"""Batched closed-loop rollouts: plant, computed-torque PD and RNN compensator (paper Steps 1-6).

Shape legend: B batch (rollouts), T recorded samples, n = 6 joints.

One iteration k of :func:`simulate`, in the paper's order (its Steps 1-3 for k are done at the
end of iteration k, as soon as e(k+1) is measured, which is the same sequence of operations):

    Step 4  yhat(k) = RNN(u(k)); tau(k) = tau0(k) + tauc(k)               (Eq. 6, 13, 14)
    Step 5  theta(k+1) from the true plant with the faults active at t = k Ts   (Eq. 11)
            and the measured angles theta_m(k+1), e(k+1) = theta_d(k+1) - theta_m(k+1)
    Step 1  r(k) = e(k+1) + (KP + KD - 2) e(k) + (1 - KD) e(k-1)          (Eq. 15)
    Step 2-3  V <- V - beta alpha(k) df/dV                                (Eq. 21-23)
    Step 6  next k.

The RNN's input u(k) is the measured joint angle vector theta_m(k) (MODEL.md §5: the RNN
estimates D(theta(k), theta(k-1)) and F(theta(k), theta(k-1))); ``rnn_input="error"`` feeds
e(k) instead.

Each rollout is independent: PD-only rollouts share the batch with PD+RNN ones (their tauc is
zero and their network never trains); a rollout that goes non-finite or leaves the bounds is
frozen at its last sane state and flagged with its step, and the others go on.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

import torch
from torch import Tensor

from .biped import BipedModel, angle_terms, dynamics_terms
from .compensator import RNNCompensator
from .controller import ComputedTorquePD
from .faults import FaultSet
from .metrics import TrackingMetrics
from .plant import advance
from .trajectory import Trajectory

SIGNALS = ("theta", "theta_d", "e", "tau0", "tauc", "y_hat", "r", "d", "alpha", "guard_count", "theta_meas")
DEFAULT_RECORD = ("theta", "theta_d", "e", "tau0", "tauc", "y_hat", "r", "d", "alpha", "guard_count")


@dataclass
class RolloutResult:
    """What :func:`simulate` returns.

    times: (T,) s, the time of each recorded sample (k Ts for the recorded k).
    signals: name -> (T, B, 6) tensors (alpha, guard_count: (T, B)); see SIGNALS.
        theta, theta_d, e: true angle, reference and true error at step k (rad);
        theta_meas: what the controller saw (rad); tau0, tauc: the PD and RNN torques (N m);
        y_hat: RNN output (rad per step); r: its training error of Eq. 15 (rad per step);
        d: the output that would have made the true r(k) zero, yhat(k) + r_true(k) (equals
        Ts^2 M^-1 (D + F) when the nominal model is exact); alpha: the rate of Eq. 23.
    diverged: (B,) bool; diverged_step: (B,) int64, the step k whose theta(k+1) broke (-1: none).
    metrics: one dict per rollout (see rnnctl.metrics), diverged and diverged_step included.
    guard_count: (B,) Eq. 23 guard fallbacks per rollout.
    wall_time: s spent in the loop.
    """

    times: Tensor
    signals: dict[str, Tensor]
    diverged: Tensor
    diverged_step: Tensor
    metrics: list[dict]
    guard_count: Tensor
    wall_time: float = 0.0
    extras: dict = field(default_factory=dict)


class _Progress:
    """A one-line progress bar on stderr, drawn only when stderr is a terminal."""

    def __init__(self, total: int, enabled: bool | None):
        self.total = total
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.last = -1
        self.t0 = time.perf_counter()

    def __call__(self, k: int) -> None:
        if not self.enabled:
            return
        pct = (100 * (k + 1)) // self.total
        if pct != self.last:
            self.last = pct
            bar = "#" * (pct // 4)
            sys.stderr.write(f"\r  simulating [{bar:<25}] {pct:3d}% step {k + 1}/{self.total} "
                             f"{time.perf_counter() - self.t0:5.1f}s")
            if k + 1 == self.total:
                sys.stderr.write("\n")
            sys.stderr.flush()


def simulate(
    model: BipedModel,
    controller: ComputedTorquePD,
    trajectory: Trajectory | Tensor,
    steps: int,
    batch: int = 1,
    faults: FaultSet | None = None,
    compensator: RNNCompensator | None = None,
    use_rnn: Tensor | bool = True,
    theta0: Tensor | None = None,
    plant_model: BipedModel | None = None,
    seeds: Tensor | Iterable[int] | None = None,
    rnn_input: str = "theta",
    record: Iterable[str] = DEFAULT_RECORD,
    record_every: int = 1,
    angle_bound: float = 100.0,
    velocity_bound: float = 1e3,
    recovery_tol: float = 0.01,
    progress: bool | None = False,
    checkpoint_every: int = 0,
    on_checkpoint: Callable[[int, dict], None] | None = None,
    start_state: dict | None = None,
) -> RolloutResult:
    """Run B closed-loop rollouts for ``steps`` steps of ``controller.dt``.

    Args:
        model: the nominal robot (the controller's model).
        controller: computed-torque PD (its gains may be per rollout).
        trajectory: a Trajectory, or a (steps + 2, 6) table of theta_d at k = -1..steps (rad).
        batch: B.
        faults: disturbances and faults (a FaultSet built for this batch); None: none.
        compensator: an RNNCompensator with ``batch == B`` (None: PD alone everywhere).
        use_rnn: (B,) bool or a bool: which rollouts apply tauc and train their network.
        theta0: (6,) or (B, 6) initial angles (rad), at rest; default: the trajectory's start.
        plant_model: the true robot before faults (default: the nominal one).
        seeds: (B,) integer seeds of the rollouts' measurement noise.
        rnn_input: "theta" (u = measured angles) or "error" (u = e).
        record: names from SIGNALS to keep; record_every: keep every k-th step.
        angle_bound, velocity_bound: |theta| (rad) and |thd| (rad/s) past which a rollout is
            declared diverged.
        recovery_tol: rad, for the recovery time metric.
        progress: draw a progress bar (None: when stderr is a terminal).
        checkpoint_every: every this many steps (0: never) call ``on_checkpoint(k, state)``
            with the full loop state after k steps (tensors, numbers and lists only, so that
            ``torch.save`` / ``torch.load(weights_only=True)`` round-trip it). The
            compensator's state is in it.
        start_state: such a state: continue from it (same arguments otherwise) to ``steps``;
            the result equals the uninterrupted run's bit for bit.
    """
    dt = controller.dt
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    if not isinstance(record_every, int) or record_every < 1:
        raise ValueError(f"record_every must be a positive integer, got {record_every!r}")
    record = tuple(record)
    unknown = set(record) - set(SIGNALS)
    if unknown:
        raise ValueError(f"unknown signal(s) {sorted(unknown)} in record; choose from {SIGNALS}")
    if rnn_input not in ("theta", "error"):
        raise ValueError(f"rnn_input must be 'theta' or 'error', got {rnn_input!r}")
    B = batch
    fk = {"dtype": model.dtype, "device": model.device}
    faults = faults if faults is not None else FaultSet([], B, **fk)
    if faults.batch != B:
        raise ValueError(f"faults were built for batch {faults.batch}, the rollout has batch {B}")
    if compensator is not None:
        if compensator.batch != B or compensator.n_u != 6 or compensator.n_y != 6:
            raise ValueError(f"compensator must have n_u = n_y = 6 and batch = {B}; got n_u={compensator.n_u}, "
                             f"n_y={compensator.n_y}, batch={compensator.batch}")
        if compensator.V.dtype != model.dtype:
            raise ValueError(f"compensator dtype {compensator.V.dtype} differs from the model's {model.dtype}")
    rnn_on = torch.as_tensor(use_rnn, device=model.device, dtype=torch.bool).expand(B).clone()
    if compensator is None:
        rnn_on.zero_()
    seeds_t = torch.arange(B, dtype=torch.int64) if seeds is None else torch.as_tensor(list(seeds) if not isinstance(seeds, Tensor) else seeds, dtype=torch.int64)
    if seeds_t.shape != (B,):
        raise ValueError(f"seeds must have one integer per rollout ({B}), got shape {tuple(seeds_t.shape)}")
    seeds_t = seeds_t.to(model.device)

    # Reference table theta_d(k), k = -1..steps: row k + 1.
    if isinstance(trajectory, Trajectory):
        ref = trajectory.table(steps, dt, **fk)
    else:
        ref = torch.as_tensor(trajectory, **fk)
    if ref.shape != (steps + 2, 6):
        raise ValueError(f"the reference table must have shape (steps + 2, 6) = ({steps + 2}, 6), got {tuple(ref.shape)}")
    if not bool(torch.isfinite(ref).all()):
        raise ValueError("the reference trajectory contains non-finite values")

    theta = (ref[1] if theta0 is None else torch.as_tensor(theta0, **fk)).expand(B, 6).clone()
    if not bool(torch.isfinite(theta).all()):
        raise ValueError("theta0 contains non-finite values")
    theta_prev = theta.clone()  # theta(-1) = theta(0): at rest
    base = plant_model if plant_model is not None else model
    C_k, h_k = base.link_terms()
    c_true, h_true = base.c, base.h
    nominal_plant = plant_model is None  # the true robot is the nominal one until a mass fault
    model_changes = _Schedule(faults.change_times("model"))
    gain = None

    # Recording buffers.
    n_rec = (steps + record_every - 1) // record_every
    sig = {}
    for name in record:
        shape = (n_rec, B) if name in ("alpha", "guard_count") else (n_rec, B, 6)
        sig[name] = torch.zeros(shape, dtype=torch.int64 if name == "guard_count" else model.dtype,
                                device=model.device)
    want_d = "d" in sig
    metrics = TrackingMetrics(faults.onsets(steps * dt), dt, steps * dt, steps, recovery_tol)
    alive = torch.ones(B, dtype=torch.bool, device=model.device)
    all_alive = True
    div_step = torch.full((B,), -1, dtype=torch.int64, device=model.device)
    dtheta_max = velocity_bound * dt  # rad per step

    theta_m = faults.measure(0.0, 0, theta, seeds_t)
    e = ref[1] - theta_m  # measured e(0)
    e_prev = e.clone()  # e(-1) = e(0)
    theta_m_prev = theta_m.clone()
    e_true, e_true_prev = ref[1] - theta, ref[1] - theta
    zeros6 = torch.zeros(B, 6, **fk)
    use_mask = rnn_on[:, None]
    k0, wall0 = 0, 0.0
    if start_state is not None:
        st = start_state
        if st.get("batch") != B or st.get("steps_total") != steps or not 0 < st.get("k", -1) < steps:
            raise ValueError(f"start_state is for batch {st.get('batch')} and {st.get('steps_total')} steps at "
                             f"step {st.get('k')}; this run has batch {B} and {steps} steps")
        k0, wall0 = int(st["k"]), float(st["wall_time"])
        theta, theta_prev, theta_m, theta_m_prev = st["theta"], st["theta_prev"], st["theta_m"], st["theta_m_prev"]
        e, e_prev, e_true, e_true_prev = st["e"], st["e_prev"], st["e_true"], st["e_true_prev"]
        alive, div_step, all_alive = st["alive"], st["div_step"], bool(st["all_alive"])
        for name in sig:
            if name not in st["signals"] or st["signals"][name].shape != sig[name].shape:
                raise ValueError(f"start_state does not hold the recorded signal {name!r} in shape {tuple(sig[name].shape)}")
            sig[name] = st["signals"][name].clone()
        metrics.load_state_dict(st["metrics"])
        if compensator is not None:
            compensator.load_state_dict(st["compensator"])
        torch.set_rng_state(st["rng"])
    bar = _Progress(steps, progress)
    t_start = time.perf_counter()

    for k in range(k0, steps):
        t = k * dt
        # ---- faults that change the robot or its actuators switch only at known times
        if model_changes.due(t):
            scale = faults.mass_scale(t)
            if scale is None:
                c_true, h_true, nominal_plant = base.c, base.h, plant_model is None
            else:
                c_true = torch.einsum("bk,...kij->bij", scale, C_k)
                h_true = torch.einsum("bk,...ki->bi", scale, h_k)
                nominal_plant = False
            gain = faults.actuator_gain(t)
        # ---- Step 4: the RNN's output and the computed torque (Eq. 6, 13, 14)
        if compensator is not None:
            y_hat = compensator(theta_m if rnn_input == "theta" else e)
            y_used = torch.where(use_mask, y_hat, zeros6) if all_alive else \
                torch.where(use_mask & alive[:, None], y_hat, zeros6)
        else:
            y_hat = y_used = zeros6
        thd = (theta - theta_prev) / dt
        measured_is_true = theta_m is theta
        trig = angle_terms(theta)
        nominal = controller.nominal_terms(theta_m, theta_m_prev, trig if measured_is_true else None)
        tau0, tauc = controller.torques(theta_m, theta_m_prev, ref[k + 2], ref[k + 1], ref[k], e, e_prev,
                                        y_used if compensator is not None else None, terms=nominal)
        tau = tau0 + tauc if gain is None else gain * (tau0 + tauc)
        # ---- Step 5: the true plant (Eq. 11) with the faults active now
        if measured_is_true and nominal_plant:
            M, Cthd, G = nominal  # the same robot at the same state: reuse, bit for bit
        else:
            M, Cthd, G = dynamics_terms(c_true, h_true, theta, thd, trig)
        rhs = tau - Cthd - G
        ext = faults.external_torque(t, theta, thd, M)
        if ext is not None:
            rhs = rhs - ext
        theta_next = advance(theta, theta_prev, M, rhs, dt)
        # Divergence: non-finite, or past the bounds (NaN fails every comparison); such
        # rollouts freeze at theta(k). One cheap batch-wide test, the per-rollout one if it fails.
        step_max = (theta_next - theta).abs().amax()
        if not (bool(theta_next.abs().amax() <= angle_bound) and bool(step_max <= dtheta_max)):
            ok = ((theta_next.abs() <= angle_bound) & ((theta_next - theta).abs() <= dtheta_max)).all(-1)
            newly = alive & ~ok
            div_step = torch.where(newly, torch.full_like(div_step, k), div_step)
            alive = alive & ok
            all_alive = False
        if not all_alive:
            theta_next = torch.where(alive[:, None], theta_next, theta)
        theta_m_next = faults.measure(t + dt, k + 1, theta_next, seeds_t)
        e_next = ref[k + 2] - theta_m_next
        e_true_next = e_next if theta_m_next is theta_next else ref[k + 2] - theta_next
        # ---- Steps 1-3: r(k) from Eq. 15, then Eq. 22 on the rollouts that use the RNN
        r = controller.filtered_error(e_next, e, e_prev)
        if compensator is not None:
            alpha = compensator.adapt(r, active=rnn_on if all_alive else rnn_on & alive)
        if k % record_every == 0 and sig:
            i = k // record_every
            _store(sig, i, theta=theta, theta_d=ref[k + 1], e=e_true, tau0=tau0, tauc=tauc, y_hat=y_hat,
                   theta_meas=theta_m, r=r)
            if want_d:
                sig["d"][i] = y_hat + controller.filtered_error(e_true_next, e_true, e_true_prev)
            if compensator is not None:
                _store(sig, i, alpha=alpha, guard_count=compensator.guard_count)
        metrics.update(t + dt, e_true_next)  # diverged rollouts: frozen, finite, reported as None
        # ---- Step 6: shift the histories
        theta_prev, theta = theta, theta_next
        theta_m_prev, theta_m = theta_m, theta_m_next
        e_prev, e = e, e_next
        e_true_prev, e_true = e_true, e_true_next
        bar(k)
        if checkpoint_every and on_checkpoint is not None and (k + 1) % checkpoint_every == 0 and k + 1 < steps:
            on_checkpoint(k + 1, _detached_copy({
                "k": k + 1, "batch": B, "steps_total": steps, "wall_time": wall0 + time.perf_counter() - t_start,
                "theta": theta, "theta_prev": theta_prev, "theta_m": theta_m, "theta_m_prev": theta_m_prev,
                "e": e, "e_prev": e_prev, "e_true": e_true, "e_true_prev": e_true_prev,
                "alive": alive, "div_step": div_step, "all_alive": all_alive,
                "signals": sig, "metrics": metrics.state_dict(),
                "compensator": compensator.state_dict() if compensator is not None else {},
                "rng": torch.get_rng_state(),
            }))

    wall = wall0 + time.perf_counter() - t_start
    diverged = ~alive
    guard = compensator.guard_count.clone() if compensator is not None else torch.zeros(B, dtype=torch.int64)
    per = metrics.results(diverged.cpu())
    for b, m in enumerate(per):
        m["diverged"] = bool(diverged[b])
        m["diverged_step"] = int(div_step[b]) if bool(diverged[b]) else None
        m["guard_count"] = int(guard[b])
    times = torch.arange(0, steps, record_every, dtype=model.dtype) * dt
    return RolloutResult(times, sig, diverged, div_step, per, guard, wall,
                         extras={"theta_final": theta, "theta_prev_final": theta_prev})


def _detached_copy(obj):
    """A deep copy of nested dicts/lists of tensors, so a saved state cannot change later."""
    if isinstance(obj, Tensor):
        return obj.detach().clone()
    if isinstance(obj, dict):
        return {k: _detached_copy(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_detached_copy(v) for v in obj)
    return obj


class _Schedule:
    """Sorted event times; ``due(t)`` is True at the first call and once each time t passes one."""

    def __init__(self, times):
        self.times, self.i, self.first = list(times), 0, True

    def due(self, t: float) -> bool:
        fired = self.first
        self.first = False
        while self.i < len(self.times) and t + 1e-9 >= self.times[self.i]:
            self.i += 1
            fired = True
        return fired


def _store(sig: dict, i: int, **values: Tensor) -> None:
    for name, v in values.items():
        if name in sig:
            sig[name][i] = v
