"""Figures of a run: the paper's Figs. 6-11 and a posture filmstrip (matplotlib, Agg backend)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from .biped import LINK_NAMES, BipedModel  # noqa: E402

COLORS = {"pd": "tab:red", "pd_rnn": "tab:blue", "ref": "k"}


def _pick(specs, controller):
    """Index of the first rollout of a controller (the figures show one of each)."""
    return next((i for i, s in enumerate(specs) if s.controller == controller), None)


def _onset_lines(ax, specs, i):
    for f in specs[i].faults:
        if f.get("onset", 0) > 0:
            ax.axvline(f["onset"], color="0.6", ls=":", lw=0.8)


def _per_joint(res, specs, out: Path, name: str, title: str, ylabel: str, draw) -> Path:
    """A 3 x 2 grid, one panel per joint; ``draw(ax, t, j)`` fills panel j."""
    t = res.times.numpy()
    fig, axes = plt.subplots(3, 2, figsize=(10, 7.5), sharex=True)
    for j, ax in enumerate(axes.flat):
        draw(ax, t, j)
        _onset_lines(ax, specs, 0)
        ax.set_title(f"link {j + 1} ({LINK_NAMES[j]})", fontsize=9)
        ax.set_ylabel(ylabel)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, out / name)


def _one_of_each(specs):
    """(controller, rollout index) for the first PD and the first PD+RNN rollout present."""
    return [(c, i) for c in ("pd", "pd_rnn") if (i := _pick(specs, c)) is not None]


def fig_tracking(res, specs, out: Path) -> Path:
    """Figs. 6 and 8: actual and desired joint angles."""
    def draw(ax, t, j):
        ax.plot(t, res.signals["theta_d"][:, 0, j].numpy(), color=COLORS["ref"], lw=1.2, ls="--", label="desired")
        for c, i in _one_of_each(specs):
            ax.plot(t, res.signals["theta"][:, i, j].numpy(), color=COLORS[c], lw=1, label=specs[i].label)

    return _per_joint(res, specs, out, "fig6_8_tracking.png", "Actual and desired joint angles (cf. paper Figs. 6, 8)",
                      "angle (rad)", draw)


def fig_squared_error(res, specs, out: Path) -> Path:
    """Figs. 7 and 9: squared tracking error, PD against PD+RNN."""
    def draw(ax, t, j):
        for c, i in _one_of_each(specs):
            ax.semilogy(t, np.maximum(res.signals["e"][:, i, j].numpy() ** 2, 1e-16), color=COLORS[c], lw=0.9,
                        label=specs[i].label)

    return _per_joint(res, specs, out, "fig7_9_squared_error.png", "Squared tracking error (cf. paper Figs. 7, 9)",
                      "e^2 (rad^2)", draw)


def fig_compensation(res, specs, out: Path, link: int = 4) -> Path | None:
    """Fig. 10: the RNN's output against the true fault term for one link, and r(k)."""
    i = _pick(specs, "pd_rnn")
    if i is None or not {"y_hat", "d", "r"} <= set(res.signals):
        return None
    t, j = res.times.numpy(), link - 1
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    a1.plot(t, res.signals["d"][:, i, j].numpy(), color="k", lw=1.2, label="true d(k) (fault + disturbance)")
    a1.plot(t, res.signals["y_hat"][:, i, j].numpy(), color=COLORS["pd_rnn"], lw=0.9, ls="--", label="RNN output yhat(k)")
    a1.set_ylabel("rad per step")
    a1.legend(fontsize=8)
    a2.plot(t, res.signals["r"][:, i, j].numpy(), color="tab:green", lw=0.9)
    a2.set_ylabel("r(k) (rad per step)")
    a2.set_xlabel("time (s)")
    for ax in (a1, a2):
        _onset_lines(ax, specs, i)
    fig.suptitle(f"Compensation and estimation error of the RNN, link {link} (cf. paper Fig. 10)")
    fig.tight_layout()
    return _save(fig, out / "fig10_compensation.png")


def fig_beta(res, specs, out: Path, n: int = 20) -> Path | None:
    """Fig. 11: the mean squared error over the first n steps, per beta, and its average against beta."""
    if "e" not in res.signals:
        return None
    t = res.times.numpy()[:n]
    e2 = (res.signals["e"][:n] ** 2).mean(-1).numpy()  # (n, B): mean over the 6 joints
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    cmap = plt.get_cmap("viridis")
    rnn = [i for i, s in enumerate(specs) if s.controller == "pd_rnn"]
    for k, i in enumerate(rnn):
        a1.semilogy(t, np.maximum(e2[:, i], 1e-16), color=cmap(k / max(len(rnn) - 1, 1)), label=specs[i].label)
    pd = _pick(specs, "pd")
    if pd is not None:
        a1.semilogy(t, np.maximum(e2[:, pd], 1e-16), color=COLORS["pd"], ls="--", label="pd")
    a1.set_xlabel("time (s)")
    a1.set_ylabel("mean_j e_j^2 (rad^2)")
    a1.legend(fontsize=7)
    a1.set_title(f"first {n} steps")
    betas = [specs[i].beta for i in rnn if not bool(res.diverged[i])]
    vals = [max(res.metrics[i]["mse_first20"], 1e-16) for i in rnn if not bool(res.diverged[i])]  # e(1)..e(20)
    if vals:
        a2.semilogy(betas, vals, "o-", color=COLORS["pd_rnn"])
    else:
        a2.text(0.5, 0.5, "no PD+RNN rollout that did not diverge", ha="center", transform=a2.transAxes)
    div = [specs[i].beta for i in rnn if bool(res.diverged[i])]
    for b in div:
        a2.axvline(b, color="tab:red", ls=":", lw=1)
    a2.set_xlabel("beta")
    a2.set_ylabel(f"MSE over the first {n} steps (rad^2)")
    a2.set_title("red dotted: diverged" if div else "")
    fig.suptitle("Tracking error of RNN compensation with different beta (cf. paper Fig. 11)")
    fig.tight_layout()
    return _save(fig, out / "fig11_beta.png")


def fig_posture(res, specs, model: BipedModel, out: Path, frames: int = 9) -> Path | None:
    """A filmstrip of stick figures over the run (actual in colour, reference in grey)."""
    if "theta" not in res.signals or "theta_d" not in res.signals:
        return None
    i = _pick(specs, "pd_rnn")
    i = 0 if i is None else i
    T = res.times.shape[0]
    ks = np.linspace(0, T - 1, frames).astype(int)
    m = model.to(dtype=torch.float64, device="cpu")
    pts = m.joint_positions(res.signals["theta"][ks, i].double().cpu()).numpy()  # (F, 8, 2)
    ref = m.joint_positions(res.signals["theta_d"][ks, i].double().cpu()).numpy()
    fig, ax = plt.subplots(figsize=(13, 3.4))
    chains = [[7, 0, 1, 2, 3], [2, 4, 5, 6]]  # stance toe-ankle-knee-hip-trunk; hip-knee-ankle-foot
    span = 1.1
    for f, k in enumerate(ks):
        dx = f * span
        for P, col, lw in ((ref, "0.75", 3.0), (pts, COLORS["pd_rnn"] if specs[i].controller == "pd_rnn" else COLORS["pd"], 1.6)):
            for c in chains:
                ax.plot(P[f, c, 0] + dx, P[f, c, 1], color=col, lw=lw, solid_capstyle="round")
        ax.text(dx, -0.42, f"t = {float(res.times[k]):.2f} s", ha="center", fontsize=8)
    ax.axhline(0, color="0.4", lw=0.8)
    ax.set_aspect("equal")
    ax.set_ylim(-0.5, 1.0)
    ax.axis("off")
    ax.set_title(f"Posture over time, {specs[i].label} (grey: reference)", fontsize=10)
    fig.tight_layout()
    return _save(fig, out / "posture_filmstrip.png")


def _save(fig, path: Path) -> Path:
    from .app import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format=path.suffix.lstrip("."))
    plt.close(fig)
    return path


def make_all(res, specs, model, out: Path) -> list[Path]:
    """Every figure the recorded signals allow; returns the paths written."""
    paths = []
    if {"theta", "theta_d"} <= set(res.signals):
        paths.append(fig_tracking(res, specs, out))
    if "e" in res.signals:
        paths.append(fig_squared_error(res, specs, out))
    for f in (fig_compensation(res, specs, out), fig_beta(res, specs, out), fig_posture(res, specs, model, out)):
        if f is not None:
            paths.append(f)
    return paths
