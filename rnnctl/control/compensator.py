"""The recurrent compensator and its conic-sector training law (paper Eq. 6-8, 20-23).

Shape legend: B batch (rollouts, each with its own weights), U = n_u external inputs,
Y = n_y outputs, H = n_hidden hidden units, X = 2U + 2Y network inputs.

Network (Eq. 6-7), an external-feedback RNN::

    x(k)    = [u(k), u(k-1), yhat(k-1), yhat(k-2)]                       (B, X)     (7)
    h(k)    = H(W x(k)),   H(z) = 1 / (1 + exp(-lambda z))               (B, H)
    yhat(k) = V h(k)                                                     (B, Y)     (6)

Sensitivity, by real-time recurrent learning (RTRL; the weights are treated as constant over
the recursion, exact when they are frozen). With ``A(k) = V diag(H'(W x)) W`` (B, Y, X),
``J_i(k) = dx(k)/dV_i`` (X, H) has non-zero rows only for the two fed-back outputs, so with
``A1, A2`` the columns of A that multiply ``yhat(k-1)`` and ``yhat(k-2)``::

    P(k)[n, i, j] = d yhat_n(k) / d V_ij = delta_ni h_j(k) + Q(k)[n, i, j]        (20)
    Q(k)          = A1(k) P(k-1) + A2(k) P(k-2)       (contracting the first index of P)

``Q[:, i, :] = A J_i``. Gradient of ``f = ||r||^2 / 2`` for ``r = d - yhat`` (Eq. 17, 21)::

    df/dV_i = -r_i h^T - r^T A J_i = -sum_n r_n P[n, i, :]                         (21)

Conic-sector rate (Eq. 23) with ``den = ||h||^2 + sum_i ||A J_i||_F^2``,
``s = sum_n A_n J_n h`` and ``S = A sum_n J_n``::

    alpha = c (1 + ||S||_F^2 / s) / den,   c = rate_scale (printed: 2)             (23)
    V    <- V - beta alpha df/dV,     beta in (0, 1]                               (22)

With J = 0 the bracket's correction ``||S||^2 / s`` (which scales linearly with J) vanishes and
the law is normalized LMS: the a-posteriori output error is ``(1 - c beta) r``. Under the
printed c = 2 that is deadbeat at beta = 0.5 and sign-alternating towards beta = 1; under
c = 1 (the constant the proof's energy balance supports, README) deadbeat at beta = 1, as
Remark 2 says. Only the product c beta enters, so ``rate_scale=c`` with beta equals
``rate_scale=2`` with ``beta c / 2``.

**Beyond the paper**: ``bracket_max`` caps the bracket ``1 + ||S||^2 / s`` (None: the paper).

**Guard** (Eq. 23 divides by s, which can vanish or turn negative): the correction is used only
where ``|s| > guard_tol * ||Q||_F * ||h||`` (a scale-free test: both sides scale alike with J);
if it is not, or the resulting rate is non-finite or not positive, the rate falls back to the
normalized rate ``2 / den`` and the rollout's ``guard_count`` goes up by one. ``Q = 0`` exactly
(the first steps, or ``truncate=True``) is Eq. 23's own limit, not a guard event.
"""
from __future__ import annotations

import copy
import math
from typing import Sequence

import torch
from torch import Tensor, nn

from .. import ops

LAWS = ("conic", "nlms", "fixed")
INITS = ("paper", "zero_output")
# The traced product of A's recurrent columns is vectorized by inductor over its columns, 8 or
# 16 to a vector; the biped's 2Y = 12 columns left a masked tail of 4, whose partial loads made
# that small product (6 x 50 by 50 x 12) one of the costliest loops of the float32 step's kernel
# (perf: docs/speed.md). So it is traced over a multiple of this many columns, taken from W's
# left (products of u's columns, computed and dropped); each column's sum is the same.
TRACED_COLUMNS = 16


def widened_start(first: int, total: int, multiple: int = TRACED_COLUMNS) -> int:
    """The first of W's columns to multiply so that columns first..total-1 are a multiple of
    ``multiple`` wide, where W has enough columns to the left (else ``first`` itself)."""
    wide = -(-(total - first) // multiple) * multiple
    return total - wide if wide <= total else first


class RNNCompensator(nn.Module):
    """A batch of B independent external-feedback RNNs trained online by Eq. 21-23.

    Args:
        n_u, n_y, n_hidden: sizes U, Y, H (the paper: 6, 6, 50).
        batch: B, the number of independent networks (one per rollout).
        lam: sigmoid slope lambda (> 0).
        beta: scaling factor of Eq. 22 in (0, 1]; a float or a (B,) tensor (per rollout).
        law: "conic" (Eq. 23), "nlms" (Eq. 23 without its bracketed correction: 2 / den) or
            "fixed" (the constant rate ``lr`` of Eq. 18).
        init: "paper" (V, W ~ U(-1, 1)) or "zero_output" (W ~ U(-1, 1), V = 0: silent start).
        generator: a torch.Generator for the initial weights, or a sequence of B generators
            (one per network, so a network's weights do not depend on what shares its batch).
            None draws from torch's global RNG, so the weights then depend on what drew from
            it before (seed it, or better pass a generator, for reproducible weights).
        lr: the constant rate of law="fixed".
        truncate: drop the recurrent terms of J (Q = 0; a truncated, feed-forward gradient).
        train_w: also train W by a plain gradient with rate ``lr_w``: ``W <- W - lr_w df/dW``
            with ``df/dW = -(V^T r * H'(W x)) x^T``, treating x(k) as a constant input (no
            recurrent sensitivity for W). The theory (Theorem 2) covers V only.
        guard_tol: relative threshold of the Eq. 23 guard (see the module docstring).
        rate_scale: the constant c of Eq. 23 and of the nlms law, in (0, 2] (printed: 2).
        bracket_max: an upper bound (>= 1) on Eq. 23's bracket ``1 + ||S||^2 / s``; None
            (default) leaves it unbounded as printed. Beyond the paper.
        guard: False applies Eq. 23 literally, without the guard: the rate may then be
            negative or non-finite where s is near zero (for studying the law, not for use).
        check_autograd: debug switch; at each forward, recompute the one-step sensitivity by
            torch.autograd (through x(k)'s dependence on V via the stored P(k-1), P(k-2)) and
            raise RuntimeError if it differs from the recursion.

    Use: ``yhat = net(u)`` (Step 4), then, once the error filter gives r(k), ``net.adapt(r)``
    (Steps 2-3); every ``adapt`` needs a ``forward`` before it. With ``batch=1``, u of shape
    (U,) gives yhat of shape (Y,). ``forward`` returns a tensor the caller owns (autograd
    flows through it from u), and ``adapt`` replaces V rather than writing into it, so a graph
    built through an earlier yhat survives training. The network keeps its histories detached.

    State (all in ``state_dict()``, V and W included: they are buffers, not parameters, since
    they are trained by Eq. 22 and not by an optimizer): weights ``V`` (B, Y, H) and ``W`` (B, H, X); histories
    ``u_last`` (B, U), ``y_last`` = yhat(k) and ``y_last2`` = yhat(k-1) (B, Y); sensitivities
    ``dy_dV`` = P(k) and ``dy_dV_prev`` = P(k-1) (B, Y, Y, H); the last hidden output
    ``h_last`` (B, H) and input ``x_last`` (B, X); ``S_hist`` (B, 2Y, H), the sums over i of
    P(k)[:, i, :] and P(k-1)[:, i, :]; ``q_terms`` (B, 3), the Q-terms of Eq. 23 for the last
    forward; ``guard_count`` (B,); ``beta`` (B,). ``dy_dV`` is a slot of a ring buffer,
    valid until the next forward; :meth:`sensitivity` returns a copy.

    Implementation: ``Q(k) = A1 P(k-1) + A2 P(k-2)`` is two batched matrix products into a
    preallocated buffer (a ring of three, so nothing is allocated per step). The Eq. 23 terms
    ``||Q||^2`` and ``s`` are taken from Q *before* ``delta h`` is added on its diagonal, so they
    never suffer the cancellation of ``P - delta h`` when ``||Q|| << ||h||`` (as in the biped
    loop); ``S = sum_i Q[:, i, :]`` runs its own small recursion,
    ``S(k) = A1 sum_i P(k-1)[:, i, :] + A2 sum_i P(k-2)[:, i, :]`` (one batched product eager;
    the traced form, where Q is a fused loop's own values, sums it from Q instead, 6 additions
    an entry where the recursion took 12 products).
    """

    def __init__(
        self,
        n_u: int,
        n_y: int,
        n_hidden: int = 50,
        batch: int = 1,
        lam: float = 1.0,
        beta: float | Tensor = 0.8,
        law: str = "conic",
        init: str = "zero_output",
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        lr: float = 0.1,
        truncate: bool = False,
        train_w: bool = False,
        lr_w: float = 0.0,
        guard_tol: float = 1e-3,
        check_autograd: bool = False,
        rate_scale: float = 2.0,
        bracket_max: float | None = None,
        guard: bool = True,
    ):
        super().__init__()
        for name, v in (("n_u", n_u), ("n_y", n_y), ("n_hidden", n_hidden), ("batch", batch)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if law not in LAWS:
            raise ValueError(f"law must be one of {LAWS}, got {law!r}")
        if init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {init!r}")
        if not (lam > 0):
            raise ValueError(f"lam (the sigmoid slope) must be > 0, got {lam!r}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        if not (guard_tol >= 0):
            raise ValueError(f"guard_tol must be >= 0, got {guard_tol!r}")
        if law == "fixed" and not (lr > 0):
            raise ValueError(f"lr (the fixed rate of law='fixed') must be > 0, got {lr!r}")
        if train_w and not (lr_w > 0):
            raise ValueError("train_w=True needs a positive lr_w (the rate of the plain gradient on W)")
        if not (isinstance(rate_scale, (int, float)) and 0 < rate_scale <= 2):
            raise ValueError(f"rate_scale (the constant c of Eq. 23) must lie in (0, 2], got {rate_scale!r}")
        if bracket_max is not None and not (isinstance(bracket_max, (int, float)) and 1 <= bracket_max < math.inf):
            raise ValueError(f"bracket_max must be a finite number >= 1 (or None: unbounded), got {bracket_max!r}")
        self.n_u, self.n_y, self.n_hidden, self.batch = n_u, n_y, n_hidden, batch
        self.n_x = 2 * n_u + 2 * n_y
        self.lam, self.law, self.init_kind = float(lam), law, init
        self.lr, self.truncate, self.train_w, self.lr_w = float(lr), bool(truncate), bool(train_w), float(lr_w)
        self.guard_tol, self.check_autograd = float(guard_tol), bool(check_autograd)
        self.rate_scale, self.guard = float(rate_scale), bool(guard)
        self.bracket_max = None if bracket_max is None else float(bracket_max)
        self._pending = False  # a forward whose adapt has not run yet
        fk = {"dtype": dtype, "device": device}
        beta_t = torch.as_tensor(beta, **fk).expand(batch).clone() if torch.as_tensor(beta).ndim == 0 \
            else torch.as_tensor(beta, **fk).clone()
        if beta_t.shape != (batch,):
            raise ValueError(f"beta must be a float or a tensor of shape (batch,) = ({batch},), got {tuple(beta_t.shape)}")
        if not ((beta_t > 0) & (beta_t <= 1)).all():
            raise ValueError(f"beta must lie in (0, 1] (Theorem 2), got {beta_t.tolist() if batch <= 8 else 'values outside'}")
        self.register_buffer("beta", beta_t)

        V, W = self._initial_weights(generator, dtype, device)
        self.register_buffer("V", V)  # (B, Y, H) output layer, trained by Eq. 22
        self.register_buffer("W", W)  # (B, H, X) hidden layer, fixed unless train_w
        Y, H, X = n_y, n_hidden, self.n_x
        self.register_buffer("u_last", torch.zeros(batch, n_u, **fk))
        self.register_buffer("y_last", torch.zeros(batch, Y, **fk))
        self.register_buffer("y_last2", torch.zeros(batch, Y, **fk))
        self.register_buffer("dy_dV", torch.zeros(batch, Y, Y, H, **fk))
        self.register_buffer("dy_dV_prev", torch.zeros(batch, Y, Y, H, **fk))
        self.register_buffer("_P_spare", torch.zeros(batch, Y, Y, H, **fk), persistent=False)
        self.register_buffer("h_last", torch.zeros(batch, H, **fk))
        self.register_buffer("S_hist", torch.zeros(batch, 2 * Y, H, **fk))
        # ||Q||^2, s and ||S||^2 of the last forward (Eq. 23), computed with Q.
        self.register_buffer("q_terms", torch.zeros(batch, 3, **fk))
        self.register_buffer("x_last", torch.zeros(batch, X, **fk))
        self.register_buffer("guard_count", torch.zeros(batch, dtype=torch.int64, device=device))
        # Whether a forward awaits its adapt: a Python flag for the checks, mirrored in this
        # buffer so that a state_dict taken between the two resumes exactly.
        self.register_buffer("pending", torch.zeros((), dtype=torch.bool, device=device))
        self.register_load_state_dict_post_hook(RNNCompensator._after_load)

    def _initial_weights(self, generator, dtype, device) -> tuple[Tensor, Tensor]:
        B, Y, H, X = self.batch, self.n_y, self.n_hidden, self.n_x
        if generator is None or isinstance(generator, torch.Generator):
            gens = [generator] * B
        else:
            gens = list(generator)
            if len(gens) != B:
                raise ValueError(f"generator: pass one torch.Generator or a sequence of batch={B}, got {len(gens)}")
        Ws, Vs = [], []
        for g in gens:  # per network, in a fixed order, so that each draws the same alone or batched
            Ws.append(2 * torch.rand(H, X, generator=g, dtype=dtype) - 1)
            v = 2 * torch.rand(Y, H, generator=g, dtype=dtype) - 1
            Vs.append(v if self.init_kind == "paper" else torch.zeros_like(v))
        return torch.stack(Vs).to(device), torch.stack(Ws).to(device)

    # ------------------------------------------------------------------ running
    def reset(self, u_prev: Tensor | None = None) -> None:
        """Clear the histories and sensitivities (weights and guard counts are kept).

        u_prev: optional (B, U) value of u(-1); zeros otherwise.
        """
        # Fresh tensors rather than in-place zeroing: the old ones may be held by an autograd graph.
        for name in ("y_last", "y_last2", "dy_dV", "dy_dV_prev", "h_last", "x_last", "S_hist", "q_terms"):
            setattr(self, name, torch.zeros_like(getattr(self, name)))
        self._P_spare = torch.zeros_like(self._P_spare)
        self._set_pending(False)
        if u_prev is None:
            self.u_last = torch.zeros_like(self.u_last)
        else:
            self.u_last = self._check_input("u_prev", u_prev, self.n_u)[0].detach().clone()

    def _check_input(self, name: str, t: Tensor, n: int) -> tuple[Tensor, bool]:
        """t as (B, n), and whether it came unbatched as (n,) (allowed when batch == 1)."""
        if not isinstance(t, Tensor):
            raise ValueError(f"{name} must be a tensor of shape (batch, {n}) = ({self.batch}, {n}), got {type(t).__name__}")
        unbatched = self.batch == 1 and t.shape == (n,)
        if not unbatched and t.shape != (self.batch, n):
            also = f" or ({n},)" if self.batch == 1 else ""
            raise ValueError(f"{name} must have shape (batch, {n}) = ({self.batch}, {n}){also}, got {tuple(t.shape)}")
        if t.dtype != self.V.dtype or t.device != self.V.device:
            raise ValueError(f"{name} is {t.dtype} on {t.device}; this network is {self.V.dtype} on {self.V.device}: "
                             f"pass {name}.to(dtype={self.V.dtype}, device='{self.V.device}')")
        return (t.unsqueeze(0) if unbatched else t), unbatched

    def _set_pending(self, pending: bool) -> None:
        """Whether a forward awaits its adapt: the flag the checks read, and its buffer copy."""
        self._pending = pending
        self.pending.fill_(pending)

    @staticmethod
    def _after_load(module: "RNNCompensator", incompatible) -> None:
        module._pending = bool(module.pending)  # read once here, never in the loop

    def sensitivity(self) -> Tensor:
        """A copy of P(k) = d yhat(k) / dV (B, Y, Y, H) of the last forward (Eq. 20)."""
        return self.dy_dV.clone()

    def forward(self, u: Tensor) -> Tensor:
        """yhat(k) (B, Y) from u(k) (B, U); advances the histories and the sensitivity P(k).

        With batch == 1, u of shape (U,) gives (Y,). The result is the caller's own tensor.
        """
        u, unbatched = self._check_input("u", u, self.n_u)
        x = torch.cat((u, self.u_last, self.y_last, self.y_last2), dim=-1)  # (B, X)     Eq. 7
        h = torch.sigmoid(self.lam * self._hidden_input(x))  # (B, H)
        y = ops.matvec(self.V, h)  # (B, Y)                                               Eq. 6
        with torch.no_grad():
            hd = h.detach().clone()  # own storage: nothing done to the state touches the graph
            P = self._sensitivity(hd)
            if self.check_autograd and not self.truncate:
                self._autograd_check(u.detach(), P)
            self._P_spare, self.dy_dV_prev, self.dy_dV = self.dy_dV_prev, self.dy_dV, P
            self.h_last, self.x_last = hd, x.detach().clone()
        # Histories are detached copies: no graph grows across steps, and nothing the caller
        # does to the returned y can rewrite them.
        self.u_last, self.y_last2, self.y_last = u.detach().clone(), self.y_last, y.detach().clone()
        self._set_pending(True)
        return y.squeeze(0) if unbatched else y

    def _hidden_input(self, x: Tensor) -> Tensor:
        """W x (B, H), the hidden layer's input (Eq. 6). The scan's view of the network reads
        a copy of W laid out column by column instead (rnnctl.sim.scan: the same values and
        sums)."""
        return ops.matvec(self.W, x)

    def _sensitivity(self, h: Tensor) -> Tensor:
        """P(k) = delta h(k) + Q(k), Q(k) = A1 P(k-1) + A2 P(k-2), (B, Y, Y, H), Eq. 20.

        Fills ``q_terms`` with ||Q||^2, s = sum_n Q[n, n, :] . h and ||S||^2 on the way.
        """
        B, Y, H, U = self.batch, self.n_y, self.n_hidden, self.n_u
        if ops.tracing():
            return self._sensitivity_fused(h)
        out = self._P_spare.view(B, Y, Y * H)  # holds P(k-2), which is no longer needed after this
        terms = self.q_terms
        if self.truncate:
            out.zero_()
            terms.zero_()
        else:
            A_r = self._recurrent_columns(h)  # (B, Y, 2Y)
            A1, A2 = A_r[:, :, :Y], A_r[:, :, Y:]
            torch.bmm(A1, self.dy_dV.view(B, Y, Y * H), out=out)
            out.baddbmm_(A2, self.dy_dV_prev.view(B, Y, Y * H))  # = Q(k)
            q = out.view(B, 1, Y * Y * H)
            terms[:, 0] = torch.bmm(q, q.transpose(1, 2)).view(-1)  # ||Q||^2 = sum_i ||A J_i||_F^2
            terms[:, 1] = (torch.diagonal(out.view(B, Y, Y, H), dim1=1, dim2=2).sum(-1) * h).sum(-1)  # s
            S = torch.bmm(A_r, self.S_hist)  # sum_i Q[:, i, :] = A sum_n J_n, (B, Y, H)
            terms[:, 2] = torch.bmm(S.view(B, 1, Y * H), S.view(B, Y * H, 1)).view(-1)  # ||S||_F^2
            self.S_hist = torch.cat((S + h.unsqueeze(1), self.S_hist[:, :Y]), dim=1)  # sum_i P(k), P(k-1)
        torch.diagonal(out.view(B, Y, Y, H), dim1=1, dim2=2).add_(h.unsqueeze(-1))  # + delta_ni h_j
        return self._P_spare

    def _recurrent_columns(self, h: Tensor) -> Tensor:
        """The columns of A = V diag(H'(W x)) W that multiply yhat(k-1), yhat(k-2): (B, Y, 2Y)."""
        hp = self.lam * h * (1 - h)  # H'(Wx), (B, H)
        first = 2 * self.n_u
        start = widened_start(first, self.W.shape[-1]) if ops.tracing() else first
        return ops.matmul(self.V * hp.unsqueeze(-2), self.W[:, :, start:])[:, :, first - start:]

    def _sensitivity_fused(self, h: Tensor) -> Tensor:
        """The same recursion as ``_sensitivity``, out of place, as products that
        torch.compile fuses (rnnctl.ops); it sets ``q_terms`` and ``S_hist`` and returns P(k)."""
        B, Y, H = self.batch, self.n_y, self.n_hidden
        delta_h = torch.eye(Y, dtype=h.dtype, device=h.device)[None, :, :, None] * h[:, None, None, :]
        if self.truncate:
            self.q_terms = torch.zeros_like(self.q_terms)
            return delta_h
        A_r = self._recurrent_columns(h)
        Q = ops.matmul(A_r[:, :, :Y], self.dy_dV.view(B, Y, Y * H)) + \
            ops.matmul(A_r[:, :, Y:], self.dy_dV_prev.view(B, Y, Y * H))  # (B, Y, Y H)
        S = Q.view(B, Y, Y, H).sum(2)  # sum_i Q[:, :, i, :] (B, Y, H), from Q itself: 6 adds, not 12 products
        s = (torch.diagonal(Q.view(B, Y, Y, H), dim1=1, dim2=2).sum(-1) * h).sum(-1)
        self.q_terms = torch.stack((Q.square().sum((1, 2)), s, S.square().sum((1, 2))), dim=-1)
        self.S_hist = torch.cat((S + h.unsqueeze(1), self.S_hist[:, :Y]), dim=1)
        return Q.view(B, Y, Y, H) + delta_h

    def refresh_rate_terms(self) -> None:
        """Recompute ``q_terms`` from dy_dV and h_last, after writing them by hand; the state
        then stands for a forward, so one ``adapt`` may follow."""
        self._set_pending(True)
        Q = self.dy_dV.clone()
        torch.diagonal(Q, dim1=1, dim2=2).sub_(self.h_last.unsqueeze(-1))
        self.q_terms[:, 0] = Q.square().sum((1, 2, 3))
        self.q_terms[:, 1] = (torch.diagonal(Q, dim1=1, dim2=2).sum(-1) * self.h_last).sum(-1)
        self.q_terms[:, 2] = Q.sum(2).square().sum((1, 2))

    def _autograd_check(self, u: Tensor, P: Tensor) -> None:
        from torch.func import jacrev, vmap

        lam = self.lam
        P1, P2 = self.dy_dV, self.dy_dV_prev

        def one(Vb, Wb, ub, ulb, y1, y2, P1b, P2b, V0b):
            dV = Vb - V0b  # yhat(k-1), yhat(k-2) as functions of V, linearized by their sensitivities
            x = torch.cat((ub, ulb, y1 + (P1b * dV).sum((-1, -2)), y2 + (P2b * dV).sum((-1, -2))))
            return Vb @ torch.sigmoid(lam * (Wb @ x))

        V0 = self.V.detach()
        with torch.enable_grad():
            P_ad = vmap(jacrev(one))(V0.clone(), self.W.detach(), u, self.u_last.detach(),
                                     self.y_last.detach(), self.y_last2.detach(), P1, P2, V0)
        err = (P_ad - P).abs().max().item()
        tol = 1e-9 if P.dtype == torch.float64 else 1e-4
        if not err <= tol * max(1.0, P.abs().max().item()):
            raise RuntimeError(f"RNNCompensator: recursive sensitivity differs from autograd by {err:.3e} (tol {tol:g})")

    # ------------------------------------------------------------- training law
    def grad_V(self, r: Tensor) -> Tensor:
        """df/dV (B, Y, H) of Eq. 21 for the last forward, r = d - yhat(k) (B, Y)."""
        r, unbatched = self._check_input("r", r, self.n_y)
        g = -self._r_dot_p(r)
        return g.squeeze(0) if unbatched else g

    def _r_dot_p(self, r: Tensor) -> Tensor:
        """sum_n r_n P[n, i, j], (B, Y, H)."""
        B, Y, H = self.batch, self.n_y, self.n_hidden
        if self.truncate:  # P = delta h
            return r.unsqueeze(-1) * self.h_last.unsqueeze(-2)
        return ops.matmul(r.unsqueeze(1), self.dy_dV.view(B, Y, Y * H)).view(B, Y, H)

    def _rate_terms(self) -> tuple[Tensor, Tensor]:
        """||h||^2 and sum_i ||A J_i||_F^2 = ||Q||^2, each (B,)."""
        h = self.h_last
        hh = ops.dot(h, h)
        return hh, (torch.zeros_like(hh) if self.truncate else self.q_terms[:, 0])

    def _conic(self) -> tuple[Tensor, Tensor]:
        """Eq. 23 with its guard: (alpha (B,), fell_back (B,) bool)."""
        hh, qq = self._rate_terms()
        den = hh + qq  # ||h||^2 + sum_i ||A J_i||_F^2
        c = self.rate_scale
        if self.truncate:
            return c / den, torch.zeros_like(den, dtype=torch.bool)
        s = self.q_terms[:, 1]  # sum_n A_n J_n h
        exact_nlms = qq == 0
        corr = self._correction()
        small = torch.zeros_like(exact_nlms)
        if self.guard:  # the correction only where s is safely away from zero
            small = (s.abs() <= self.guard_tol * qq.sqrt() * hh.sqrt()) & ~exact_nlms
            corr = torch.where(small, torch.zeros_like(corr), corr)
        bracket = 1 + corr
        if self.bracket_max is not None:
            bracket = bracket.clamp(max=self.bracket_max)
        rate = c * bracket / den
        if not self.guard:  # the literal law, whatever the rate comes to
            return rate, small
        bad = small | ~torch.isfinite(rate) | (rate <= 0)
        return torch.where(bad, c / den, rate), bad

    def _correction(self) -> Tensor:
        """||S||_F^2 / s of Eq. 23 for the last forward (B,), 0 where Q = 0 (its own limit)."""
        qq, s, SS = self.q_terms.unbind(-1)  # ||Q||^2, sum_n A_n J_n h, ||A sum_n J_n||_F^2
        exact_nlms = qq == 0
        return torch.where(exact_nlms, torch.zeros_like(s), SS / torch.where(exact_nlms, torch.ones_like(s), s))

    def bracket(self) -> Tensor:
        """Eq. 23's bracket 1 + ||S||^2 / s of the last forward, unguarded and unbounded (B,)
        (1 where Q = 0); for diagnostics."""
        return 1 + self._correction()

    def conic_rate(self) -> Tensor:
        """alpha(k) of Eq. 23 (guarded) for the last forward, (B,)."""
        return self._conic()[0]

    def learning_rate(self) -> tuple[Tensor, Tensor]:
        """The configured law's alpha (B,) and where the Eq. 23 guard fell back (B,) bool."""
        if self.law == "conic":
            return self._conic()
        no = torch.zeros(self.batch, dtype=torch.bool, device=self.V.device)
        if self.law == "nlms":
            hh, qq = self._rate_terms()
            return self.rate_scale / (hh + qq), no
        return torch.full((self.batch,), self.lr, dtype=self.V.dtype, device=self.V.device), no

    @torch.no_grad()
    def adapt(self, r: Tensor, active: Tensor | None = None) -> Tensor:
        """Apply Eq. 22 for the last forward: ``V <- V - beta alpha df/dV``; returns alpha (B,).

        r: (B, Y) the estimation error d - yhat(k) (in the closed loop, from Eq. 15); (Y,)
            when batch == 1.
        active: optional (B,) bool; networks where it is False, or whose r is not finite, are
            left untouched (their alpha is still returned) and count no guard event.

        V (and W with train_w) are replaced, not written into, so an autograd graph through
        an earlier yhat stays valid. Raises RuntimeError unless a forward came before.
        """
        if not self._pending:
            raise RuntimeError("RNNCompensator.adapt needs a forward first: call net(u) for step k, then "
                               "net.adapt(r) once (a second adapt would re-apply a stale gradient)")
        r, unbatched = self._check_input("r", r, self.n_y)
        alpha, fell_back = self.learning_rate()
        ok = torch.isfinite(r).all(-1) & torch.isfinite(alpha)
        if active is not None:
            ok = ok & active.to(device=ok.device, dtype=torch.bool)
        r0 = torch.where(ok.unsqueeze(-1), r, torch.zeros_like(r))
        step = ops.stored(torch.where(ok, self.beta * alpha, torch.zeros_like(alpha)))  # (B,)
        if self.train_w:
            # df/dW = -(V^T r * H') x^T at the V of the last forward, x held constant (no
            # recurrent sensitivity for W).
            hp = self.lam * self.h_last * (1 - self.h_last)
            g = ops.matvec(self.V.transpose(1, 2), r0) * hp  # (B, H)
            self.W = self.W + self.lr_w * g.unsqueeze(-1) * self.x_last.unsqueeze(-2)
        self.V = self.V + step[:, None, None] * self._r_dot_p(r0)  # V - step * df/dV
        self.guard_count += (fell_back & ok).to(torch.int64)
        self._set_pending(False)
        return alpha.squeeze(0) if unbatched else alpha

    def select(self, index: Tensor | Sequence[int]) -> "RNNCompensator":
        """A compensator holding the networks ``index`` of this batch (weights, histories,
        sensitivities, guard counts and betas, copied), e.g. to drop diverged rollouts.

        index: integer indices or a (B,) bool mask.
        """
        idx = torch.as_tensor(index, device=self.V.device)
        if idx.dtype == torch.bool:
            if idx.shape != (self.batch,):
                raise ValueError(f"a boolean index must have shape ({self.batch},), got {tuple(idx.shape)}")
            idx = idx.nonzero().flatten()
        idx = idx.to(torch.int64).flatten()
        if idx.numel() == 0 or bool(((idx < -self.batch) | (idx >= self.batch)).any()):
            raise ValueError(f"index must name at least one of the {self.batch} networks, got {idx.tolist()}")
        new = copy.copy(self)
        new._buffers = {name: None if b is None else (b[idx].clone() if b.ndim else b.clone())
                        for name, b in self._buffers.items()}
        new._parameters, new._modules = {}, {}
        new.batch = int(idx.numel())
        return new

    def extra_repr(self) -> str:
        return (f"n_u={self.n_u}, n_y={self.n_y}, n_hidden={self.n_hidden}, batch={self.batch}, "
                f"lam={self.lam}, law={self.law!r}, rate_scale={self.rate_scale}, bracket_max={self.bracket_max}, "
                f"truncate={self.truncate}, train_w={self.train_w}")
