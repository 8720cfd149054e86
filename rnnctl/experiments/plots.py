"""Figures of a run: the paper's Figs. 6-11 and a posture filmstrip (matplotlib, Agg backend).

Every figure names the rollout it shows. With several seeds per setting, Figs. 6-10 show the
*representative* PD+RNN rollout (the one whose whole-run MSE is nearest its group's median)
beside the PD rollout with the same faults; Fig. 11 (written only when the run has several
beta) shows per beta the median over seeds with a p10-p90 band.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from ..robots import BipedModel, RobotModel  # noqa: E402
from .io import atomic_path  # noqa: E402
from ..sim.metrics import fault_key, group_key  # noqa: E402

COLORS = {"pd": "tab:red", "pd_rnn": "tab:blue", "ref": "k"}
ONSET_STYLE = dict(color="0.55", ls=":", lw=0.9)


def host(x) -> np.ndarray:
    """A tensor (any device, any dtype) as a NumPy array: every host transfer goes through here."""
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _positive(v: np.ndarray) -> np.ndarray:
    """v with exact zeros (e(0) = 0, an unforced first step) as gaps, so that a log axis is
    scaled to the data instead of to a floor."""
    return np.where(v > 0, v, np.nan)


def shown_rollouts(res, specs) -> list[tuple[str, int]]:
    """(controller, index) of the rollouts Figs. 6-10 show: the representative PD+RNN rollout of
    the first PD+RNN setting, and the PD rollout facing the same faults (or the first PD one)."""
    out = []
    rnn = [i for i, s in enumerate(specs) if s.controller == "pd_rnn"]
    i_rnn = None
    if rnn:
        first = [i for i in rnn if specs[i].group_key == specs[rnn[0]].group_key]
        ok = [i for i in first if res.metrics[i]["mse"] is not None]
        if ok:
            med = float(np.median([res.metrics[i]["mse"] for i in ok]))
            i_rnn = min(ok, key=lambda i: (abs(np.log(res.metrics[i]["mse"] / med)) if med > 0 else 0, i))
        else:
            i_rnn = first[0]
    pds = [i for i, s in enumerate(specs) if s.controller == "pd"]
    if pds:
        same = [i for i in pds if i_rnn is not None and specs[i].fault_key == specs[i_rnn].fault_key]
        out.append(("pd", (same or pds)[0]))
    if i_rnn is not None:
        out.append(("pd_rnn", i_rnn))
    return out


def fault_label(faults: list[dict]) -> str:
    """A fault setting in a few words: 'friction, mass@1.7s factor=1.5, nonlinear@3.6s'."""
    from .config import MAGNITUDE_PARAM

    out = []
    for f in faults:
        word = f["type"] + (f"@{f['onset']:g}s" if f.get("onset") else "")
        key = MAGNITUDE_PARAM.get(f["type"])
        if key in f and f["type"] != "friction":
            word += f" {key}={f[key]:g}" if isinstance(f[key], (int, float)) else f" {key}={f[key]}"
        out.append(word)
    return ", ".join(out) or "no faults"


def caption(res, specs, shown) -> str:
    """Which rollouts a figure shows, and why those; and their fault setting, where the batch
    has several."""
    parts = []
    for c, i in shown:
        sp = specs[i]
        if c == "pd":
            parts.append("PD" + (f" (seed {sp.seed})" if "seed=" in sp.label else ""))
            continue
        n = sum(1 for s in specs if s.group_key == sp.group_key)
        what = f"PD+RNN beta={sp.beta:g}, {sp.law}" + (f", rate_scale={sp.rate_scale:g}" if sp.rate_scale != 2 else "")
        parts.append(what + (f", seed {sp.seed} (the seed whose MSE is nearest the median of {n})" if n > 1
                             else f", seed {sp.seed}"))
    settings = {s.fault_key for s in specs}
    tail = ""
    if len(settings) > 1 and shown:
        tail = f"; faults: {fault_label(specs[shown[-1][1]].faults)} (1 of {len(settings)} fault settings)"
    return "shown: " + "; ".join(parts) + tail


def _onset_lines(ax, specs, i, label: bool = False, t_end: float | None = None) -> None:
    """Dotted lines at rollout i's fault onsets inside the run (up to t_end, s)."""
    first = True
    for f in specs[i].faults:
        if f.get("onset", 0) > 0 and (t_end is None or f["onset"] <= t_end):
            ax.axvline(f["onset"], **ONSET_STYLE, label=("fault onset" if label and first else None))
            first = False


def panel_titles(model: RobotModel | None, n: int) -> list[str]:
    """One title per joint: the biped's by its links (joint i drives link i), others by joint."""
    if model is None:
        return [f"joint {j + 1}" for j in range(n)]
    if isinstance(model, BipedModel):
        return [f"link {j + 1} ({name})" for j, name in enumerate(model.link_names)]
    return [f"joint {j + 1} ({name})" for j, name in enumerate(model.joint_names)]


def _per_joint(res, specs, shown, out: Path, name: str, title: str, ylabel: str, draw, log: bool = False,
               model: RobotModel | None = None) -> Path:
    """A grid of two columns, one panel per joint; ``draw(ax, t, j)`` fills panel j."""
    t = host(res.times)
    n = res.signals["theta" if "theta" in res.signals else "e"].shape[-1]
    rows, cols = (n + 1) // 2, (2 if n > 1 else 1)
    fig, axes = plt.subplots(rows, cols, figsize=(10 if cols == 2 else 6, 2.5 * rows + 0.5), sharex=True,
                             squeeze=False)
    ref_i = shown[-1][1] if shown else 0
    titles = panel_titles(model, n)
    for j, ax in enumerate(axes.flat):
        if j >= n:
            ax.set_visible(False)
            continue
        draw(ax, t, j)
        _onset_lines(ax, specs, ref_i, label=(j == 0), t_end=float(t[-1]))
        ax.set_title(titles[j], fontsize=9)
        ax.set_ylabel(ylabel)
        if log:
            ax.set_yscale("log")
    for j, ax in enumerate(axes.flat):
        if j >= n - cols:
            ax.set_xlabel("time (s)")
            ax.xaxis.set_tick_params(labelbottom=True)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(title + "\n" + caption(res, specs, shown), fontsize=10)
    fig.tight_layout()
    return _save(fig, out / name)


def fig_tracking(res, specs, out: Path, model: RobotModel | None = None) -> Path:
    """Figs. 6 and 8: actual and desired joint angles."""
    shown = shown_rollouts(res, specs)
    th, thd = host(res.signals["theta"]), host(res.signals["theta_d"])

    def draw(ax, t, j):
        ax.plot(t, thd[:, shown[-1][1] if shown else 0, j], color=COLORS["ref"], lw=1.2, ls="--", label="desired")
        for c, i in shown:
            ax.plot(t, th[:, i, j], color=COLORS[c], lw=1, label=c)

    return _per_joint(res, specs, shown, out, "fig6_8_tracking.png",
                      "Actual and desired joint angles (cf. paper Figs. 6, 8)", "angle (rad)", draw, model=model)


def fig_squared_error(res, specs, out: Path, model: RobotModel | None = None) -> Path:
    """Figs. 7 and 9: squared tracking error, PD against PD+RNN."""
    shown = shown_rollouts(res, specs)
    e2 = host(res.signals["e"]) ** 2
    k0 = 1 if e2.shape[0] > 1 else 0  # e(0) = 0 exactly: a log axis has no place for it

    def draw(ax, t, j):
        for c, i in shown:
            ax.plot(t[k0:], _positive(e2[k0:, i, j]), color=COLORS[c], lw=0.9, label=c)

    return _per_joint(res, specs, shown, out, "fig7_9_squared_error.png",
                      "Squared tracking error (cf. paper Figs. 7, 9)", "e^2 (rad^2)", draw, log=True, model=model)


def fig_compensation(res, specs, out: Path, link: int = 4, model: RobotModel | None = None) -> Path | None:
    """Fig. 10: the RNN's output against the true fault term for one joint (the paper's link 4;
    the last joint of a robot with fewer), and r(k)."""
    shown = [i for c, i in shown_rollouts(res, specs) if c == "pd_rnn"]
    if not shown or not {"y_hat", "d", "r"} <= set(res.signals):
        return None
    link = min(link, res.signals["y_hat"].shape[-1])
    i, t, j = shown[0], host(res.times), link - 1
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    a1.plot(t, host(res.signals["d"][:, i, j]), color="k", lw=1.2, label="true d(k) (fault + disturbance)")
    a1.plot(t, host(res.signals["y_hat"][:, i, j]), color=COLORS["pd_rnn"], lw=0.9, ls="--",
            label="RNN output yhat(k)")
    a1.set_ylabel("rad per step")
    a2.plot(t, host(res.signals["r"][:, i, j]), color="tab:green", lw=0.9)
    a2.set_ylabel("r(k) (rad per step)")
    a2.set_xlabel("time (s)")
    for ax in (a1, a2):
        _onset_lines(ax, specs, i, label=ax is a1, t_end=float(t[-1]))
    a1.legend(fontsize=8)
    what = panel_titles(model, res.signals["y_hat"].shape[-1])[j]
    fig.suptitle(f"Compensation and estimation error of the RNN, {what} (cf. paper Fig. 10)\n"
                 + caption(res, specs, [("pd_rnn", i)]), fontsize=10)
    fig.tight_layout()
    return _save(fig, out / "fig10_compensation.png")


def fig_torques(res, specs, out: Path, model: RobotModel | None = None) -> Path | None:
    """The torques per joint: PD's tau0 beside the PD+RNN rollout's tau0 and its network's
    tauc = Mn Ts^-2 yhat (Eq. 13-14)."""
    if not {"tau0", "tauc"} <= set(res.signals):
        return None
    shown = shown_rollouts(res, specs)
    tau0, tauc = host(res.signals["tau0"]), host(res.signals["tauc"])

    def draw(ax, t, j):
        for c, i in shown:
            ax.plot(t, tau0[:, i, j], color=COLORS[c], lw=0.9, label=f"{c}: tau0 (PD, Eq. 13)")
            if c == "pd_rnn":
                ax.plot(t, tauc[:, i, j], color="tab:green", lw=0.6, alpha=0.8, label="pd_rnn: tauc (RNN, Eq. 14)")

    note = ""
    rnn = [specs[i] for c, i in shown if c == "pd_rnn"]
    if rnn and rnn[0].beta is not None and (rnn[0].rate_scale or 2.0) * rnn[0].beta > 1 and rnn[0].law != "fixed":
        cb = (rnn[0].rate_scale or 2.0) * rnn[0].beta
        note = (f"\nc beta = {cb:g} > 1: the training law overshoots (its one-step error factor 1 - c beta < 0),"
                "\nso yhat and tauc with it alternate in sign every step: the green band is that chatter")
    return _per_joint(res, specs, shown, out, "fig_torques.png", "Joint torques (N m)" + note, "torque (N m)", draw,
                      model=model)


def first_steps(res, n: int) -> list[int]:
    """Indices of the recorded samples of steps k = 1..n (those the first-n-step MSE averages),
    whatever the recording stride."""
    return [i for i, t in enumerate(host(res.times)) if 0 < t <= n * res.dt + 1e-12]


def beta_curves(groups: list[dict]) -> dict[float, dict]:
    """Per beta of the PD+RNN groups (first fault setting): first-20-step MSE median and
    p10/p90 over seeds, and the failures."""
    by = beta_curves_by_faults(groups)
    return next(iter(by.values())) if by else {}


def beta_curves_by_faults(groups: list[dict]) -> dict[str, dict[float, dict]]:
    """beta_curves for each fault setting of the PD+RNN groups (fault_key -> beta -> group), in
    order of first appearance."""
    out: dict[str, dict[float, dict]] = {}
    for g in groups:
        if g["controller"] == "pd_rnn":
            out.setdefault(fault_key(g["faults"]), {})[g["beta"]] = g
    return {k: dict(sorted(v.items())) for k, v in out.items()}


def draw_beta_panel(ax, curves: dict[float, dict], color, label: str) -> None:
    """Median first-20-step MSE against beta with its p10-p90 band; x marks betas where every
    rollout failed, and the failure counts n/N go beside each point."""
    bs = [b for b, g in curves.items() if g["mse_first20_median"] is not None]
    if bs:
        med = [curves[b]["mse_first20_median"] for b in bs]
        ax.fill_between(bs, [curves[b]["mse_first20_p10"] for b in bs], [curves[b]["mse_first20_p90"] for b in bs],
                        color=color, alpha=0.2, lw=0)
        ax.plot(bs, med, "o-", color=color, label=f"{label}: median, p10-p90 band")
        for b, m in zip(bs, med):
            g = curves[b]
            if g["n_failed"]:
                ax.annotate(f"{g['n_failed']}/{g['n']} failed", (b, m), textcoords="offset points", xytext=(4, 6),
                            fontsize=7, color=color)
    for b, g in curves.items():
        if g["mse_first20_median"] is None:
            y = ax.get_ylim()[1] if bs else 1.0
            ax.plot([b], [y], "x", color=color, ms=9)
            ax.annotate("all diverged", (b, y), textcoords="offset points", xytext=(-30, -14), fontsize=7, color=color)
    ax.set_yscale("log")
    ax.set_xlabel("beta")
    ax.set_ylabel("MSE over the first 20 steps (rad^2)")


def fig_beta(res, specs, out: Path, groups: list[dict] | None = None, n: int = 20) -> Path | None:
    """Fig. 11, only where the run has several beta: mean_j e_j^2 over the first n steps (the
    median over seeds per beta, for the first fault setting), and the first-n-step MSE against
    beta (median, p10-p90), one curve per fault setting."""
    by_faults = beta_curves_by_faults(groups or [])
    curves = next(iter(by_faults.values())) if by_faults else {}
    if len(curves) < 2 or "e" not in res.signals:
        return None
    keep = first_steps(res, n)
    e2 = (host(res.signals["e"])[keep] ** 2).mean(-1)  # (n', B)
    t = host(res.times)[keep]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11.5, 4.4))
    cmap = plt.get_cmap("viridis")
    for k, (b, g) in enumerate(curves.items()):
        idx = [i for i, s in enumerate(specs) if s.controller == "pd_rnn" and s.group_key == group_key(g)
               and not bool(res.diverged[i])]
        if idx:
            a1.plot(t, _positive(np.median(e2[:, idx], axis=1)), color=cmap(k / max(len(curves) - 1, 1)),
                    label=f"beta={b:g}")
    pd = [i for c, i in shown_rollouts(res, specs) if c == "pd"]
    if pd:
        a1.plot(t, _positive(e2[:, pd[0]]), color=COLORS["pd"], ls="--", label="pd")
    a1.set_yscale("log")
    a1.set_xlabel("time (s)")
    a1.set_ylabel("mean_j e_j^2 (rad^2), median over seeds")
    if a1.get_legend_handles_labels()[0]:
        a1.legend(fontsize=7)
    several = len(by_faults) > 1
    a1.set_title(f"first {n} steps" + (f"; faults: {fault_label(next(iter(curves.values()))['faults'])}"
                                       if several else ""), fontsize=8 if several else 9)
    rs = next(iter(curves.values()))["rate_scale"]
    for k, cs in enumerate(by_faults.values()):
        label = f"rate_scale c = {rs:g}" + (f"; {fault_label(next(iter(cs.values()))['faults'])}" if several else "")
        draw_beta_panel(a2, cs, COLORS["pd_rnn"] if not several else f"C{k % 10}", label)
    if a2.get_legend_handles_labels()[0]:
        a2.legend(fontsize=6 if several else 7)
    seeds = sorted({g["n"] for cs in by_faults.values() for g in cs.values()})
    a2.set_title(f"{'/'.join(map(str, seeds))} seeds per beta" +
                 (f" and fault setting ({len(by_faults)} settings, one curve each)" if several else ""), fontsize=9)
    fig.suptitle("Tracking error of RNN compensation with different beta (cf. paper Fig. 11)")
    fig.tight_layout()
    return _save(fig, out / "fig11_beta.png")


def fig_posture(res, specs, model: RobotModel, out: Path, frames: int = 9) -> Path | None:
    """A filmstrip of stick figures over the run: actual (solid) over the reference (dashed);
    only for robots that can draw themselves (RobotModel.draw_points), projected on x-z."""
    if "theta" not in res.signals or "theta_d" not in res.signals or not model.can_draw():
        return None
    shown = shown_rollouts(res, specs)
    c, i = shown[-1] if shown else ("pd", 0)
    T = res.times.shape[0]
    ks = np.linspace(0, T - 1, frames).astype(int)
    m = model.to(dtype=torch.float64, device="cpu")
    pts = host(m.draw_points(res.signals["theta"][ks, i].double().cpu()))  # (F, P, 2) m
    ref = host(m.draw_points(res.signals["theta_d"][ks, i].double().cpu()))
    fig, ax = plt.subplots(figsize=(13, 3.2))
    chains = m.draw_chains()
    biped = isinstance(model, BipedModel)
    lo, hi = min(float(pts[..., 1].min()), float(ref[..., 1].min()), 0.0), max(float(pts[..., 1].max()),
                                                                             float(ref[..., 1].max()))
    width = max(float(np.ptp(np.concatenate((pts[..., 0], ref[..., 0])))), 0.5)
    span = 1.1 if biped else 1.2 * width
    for f, k in enumerate(ks):
        dx = f * span
        for c_ in chains:  # the reference wide and pale behind, the actual pose thin on top
            ax.plot(ref[f, c_, 0] + dx, ref[f, c_, 1], color="tab:orange", lw=6, alpha=0.45,
                    solid_capstyle="round", label="reference" if f == 0 and c_ is chains[0] else None)
            ax.plot(pts[f, c_, 0] + dx, pts[f, c_, 1], color=COLORS[c], lw=1.4, solid_capstyle="round",
                    label="actual" if f == 0 and c_ is chains[0] else None)
        ax.text(dx, lo - 0.08 * (hi - lo + 0.5), f"t = {float(res.times[k]):.2f} s", ha="center", fontsize=8)
    ax.axhline(0, color="0.4", lw=0.8)
    ax.plot([-0.5, 0.0], [hi - 0.1, hi - 0.1], color="k", lw=2)  # scale bar
    ax.text(-0.25, hi - 0.06, "0.5 m", ha="center", fontsize=8)
    ax.set_aspect("equal")
    ax.set_ylim(lo - 0.15 * (hi - lo + 0.5), hi + 0.05)
    ax.axis("off")
    ax.legend(loc="upper right", fontsize=8, ncols=2)
    dev = float(np.abs(pts - ref).max())
    note = ("angles absolute from the upward vertical (docs/model.md); the single-support model has no ground "
            "contact, so the swing ankle may pass below the line" if biped else
            f"{model.name}: link origins seen from the side (x-z plane)")
    ax.set_title(f"Posture over time, {caption(res, specs, [(c, i)])[7:]}\n(largest joint-position gap to the reference in these "
                 f"frames: {dev * 100:.1f} cm)\n{note}", fontsize=9)
    fig.tight_layout()
    return _save(fig, out / "posture_filmstrip.png")


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format=path.suffix.lstrip("."))
    plt.close(fig)
    return path


def make_all(res, specs, model, out: Path, groups: list[dict] | None = None) -> list[Path]:
    """Every figure the recorded signals allow; returns the paths written."""
    paths = []
    if {"theta", "theta_d"} <= set(res.signals):
        paths.append(fig_tracking(res, specs, out, model))
    if "e" in res.signals:
        paths.append(fig_squared_error(res, specs, out, model))
    for f in (fig_compensation(res, specs, out, model=model), fig_torques(res, specs, out, model),
              fig_beta(res, specs, out, groups),
              fig_posture(res, specs, model, out)):
        if f is not None:
            paths.append(f)
    return paths
