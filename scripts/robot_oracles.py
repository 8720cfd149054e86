"""Print how far each shipped robot's dynamics are from their independent oracles.

    python scripts/robot_oracles.py [--states 100]

For every shipped MJCF robot: the largest difference of rnnctl's M and bias (C qd + G) from
MuJoCo's ``mj_fullM`` and ``qfrc_bias`` over random states (absolute, and relative to the
largest entry); for the biped, the MJCF tree through the generic algorithm against the closed
form through theta = T q. float64. tests/test_robots.py asserts 1e-10 (relative) and 1e-12.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from rnnctl import BipedModel, load_mjcf
from rnnctl.robots.mjcf import mujoco_terms


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--states", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    g = torch.Generator().manual_seed(a.seed)
    print(f"{'robot':<10} {'n':>2}  {'M abs':>9} {'M rel':>9}  {'bias abs':>9} {'bias rel':>9}   ({a.states} random "
          "states, q in [-2, 2] rad, qd in [-3, 3] rad/s; against MuJoCo)")
    for name in ("two_link", "panda", "iiwa14", "biped"):
        model = load_mjcf(name)
        q = 4 * torch.rand(a.states, model.n, generator=g, dtype=torch.float64) - 2
        qd = 6 * torch.rand(a.states, model.n, generator=g, dtype=torch.float64) - 3
        M, b = (x.numpy() for x in model.terms(q, qd))
        M_ref, b_ref = mujoco_terms(name, q.numpy(), qd.numpy())
        eM, eb = np.abs(M - M_ref).max(), np.abs(b - b_ref).max()
        print(f"{name:<10} {model.n:>2}  {eM:9.1e} {eM / np.abs(M_ref).max():9.1e}  {eb:9.1e} "
              f"{eb / np.abs(b_ref).max():9.1e}")
    T = torch.tensor([[1, 0, 0, 0, 0, 0], [1, 1, 0, 0, 0, 0], [1, 1, 1, 0, 0, 0], [1, 1, 0, 1, 0, 0],
                      [1, 1, 0, 1, 1, 0], [1, 1, 0, 1, 1, 1]], dtype=torch.float64)
    tree, closed = load_mjcf("biped"), BipedModel.paper()
    q = 4 * torch.rand(a.states, 6, generator=g, dtype=torch.float64) - 2
    qd = 6 * torch.rand(a.states, 6, generator=g, dtype=torch.float64) - 3
    Mq, bq = tree.terms(q, qd)
    Ti = torch.linalg.inv(T)
    Mt, bt = closed.terms(q @ T.T, qd @ T.T)
    print(f"biped MJCF tree (generic) against the closed form through theta = T q: M {float((Ti.T @ Mq @ Ti - Mt).abs().max()):.1e}, "
          f"bias {float(((Ti.T @ bq.unsqueeze(-1)).squeeze(-1) - bt).abs().max()):.1e} (absolute)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
