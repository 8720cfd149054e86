"""One plain reference loop for the tests, written once (as MuJoCo's tests keep one py_rollout):
Eq. 10-15 stepped one rollout at a time, the faults written out by hand, nothing shared with
rnnctl.sim but the robot's terms and the network under test.

    sig = plain_rollout(model, kp, kd, ref, steps, net, PlainFaults(coulomb=0.5, viscous=2.0))
    sig["theta"][k]      # theta(k), as ClosedLoop's StepSignals.theta at step k
"""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class PlainFaults:
    """coulomb (N m), viscous (N m s/rad): floats or (n,) per joint, from t = 0; mass: (link
    0-based, factor, onset s); nonlinear: (i, j 0-based, magnitude, onset s), Eq. 36 with 0.6, 0.5;
    sensor_bias: (n,) rad added to what the controller measures, from t = 0."""

    coulomb: float | torch.Tensor = 0.0
    viscous: float | torch.Tensor = 0.0
    mass: tuple[int, float, float] | None = None
    nonlinear: tuple[int, int, float, float] | None = None
    sensor_bias: torch.Tensor | None = None


def plain_rollout(model, kp, kd, ref, steps, net=None, faults: PlainFaults = PlainFaults(), dt: float = 0.005):
    """Signals (steps, n) at each step k: theta, theta_meas, e (true), tau0, tauc, y_hat, r, d;
    alpha (steps,) with a network; and theta_final = theta(steps)."""
    f = faults
    n = model.n
    bias = torch.zeros(n, dtype=ref.dtype) if f.sensor_bias is None else f.sensor_bias
    th = th_prev = ref[1].clone()
    thm = thm_prev = th + bias
    e = e_prev = ref[1] - thm
    et = et_prev = ref[1] - th
    if net is not None:
        net.reset(u_prev=thm[None])  # the robot starts at rest: u(-1) = u(0)
    out = {k: [] for k in ("theta", "theta_meas", "e", "tau0", "tauc", "y_hat", "r", "d", "alpha")}
    for k in range(steps):
        t = k * dt
        thd, thd_m = (th - th_prev) / dt, (thm - thm_prev) / dt
        Mn, bn = model.terms(thm, thd_m)  # the controller's model at what it measured
        incr = ref[k + 2] - 2 * ref[k + 1] + ref[k] + kp * e + kd * (e - e_prev)  # Eq. 13, rad per step
        y = net(thm[None])[0] if net is not None else torch.zeros_like(th)
        tau0 = Mn @ incr / dt**2 + bn
        tauc = Mn @ y / dt**2  # Eq. 14
        scale = torch.ones(model.n_links, dtype=th.dtype)
        if f.mass is not None and t + 1e-9 >= f.mass[2]:
            scale[f.mass[0]] = f.mass[1]
        M, b = model.terms(th, thd, scale)  # the true robot
        ext = f.coulomb * torch.sign(thd) + f.viscous * thd  # Eq. 35
        if f.nonlinear is not None and t + 1e-9 >= f.nonlinear[3]:
            i, j, mag = f.nonlinear[:3]
            v = torch.zeros_like(th)
            v[i], v[j] = 0.6 * (th[i] * thd[j]) ** 2, 0.5 * thd[i] * th[j]
            ext = ext + mag * M @ v  # Eq. 36
        th_next = 2 * th - th_prev + dt**2 * torch.linalg.solve(M, tau0 + tauc - b - ext)  # Eq. 11
        thm_next = th_next + bias
        e_next, et_next = ref[k + 2] - thm_next, ref[k + 2] - th_next
        r = e_next + (kp + kd - 2) * e + (1 - kd) * e_prev  # Eq. 15
        d = y + et_next + (kp + kd - 2) * et + (1 - kd) * et_prev
        alpha = net.adapt(r[None]) if net is not None else None
        for key, v in (("theta", th), ("theta_meas", thm), ("e", et), ("tau0", tau0), ("tauc", tauc), ("y_hat", y),
                       ("r", r), ("d", d), ("alpha", alpha)):
            if v is not None:
                out[key].append(v.reshape(-1) if key == "alpha" else v)
        th_prev, th, thm_prev, thm = th, th_next, thm, thm_next
        e_prev, e, et_prev, et = e, e_next, et, et_next
    sig = {k: torch.stack(v) for k, v in out.items() if v}
    if "alpha" in sig:
        sig["alpha"] = sig["alpha"][:, 0]
    sig["theta_final"] = th
    return sig
