"""Linear-dynamics operators and the condensed box QP of the box-LQ problem.

Problem (per batch element)::

    x₀ given,  x_{t+1} = A_t x_t + B_t u_t + f_t  (t < T),
    J = Σ_{t<T} ½ τ_tᵀ C_t τ_t + c_tᵀ τ_t + ½ x_Tᵀ C_f x_T + c_fᵀ x_T,   τ_t = (x_t, u_t).

With the free response ``x̄`` (``u ≡ 0``) and the control-to-state blocks
``G[t, s] = A_{t-1}⋯A_{s+1} B_s`` (``t > s``), ``x = x̄ + G U`` and
``J(U) = ½ Uᵀ H U + qᵀ U + const``.

:class:`Trajectory` holds the (differentiable) linear maps ``U ↦ x`` (:meth:`Trajectory.roll`) and
its adjoint ``v ↦ Gᵀ v`` (:meth:`Trajectory.adj`); :func:`cost_gradient` gives ``∇_U J`` from them,
so ``q = ∇J(0)``.  For time-invariant ``A, B`` both are Toeplitz/Hankel products with
``P_j = A^j B`` (computed by doubling, no Python loop over T); otherwise T-step recursions.

:func:`hessian` builds ``H [N, Tm, Tm]`` (no autograd) from ``W_T = C_f``,
``W_t = Q_t + A_tᵀ W_{t+1} A_t`` (``C_t = [[Q_t, S_tᵀ], [S_t, R_t]]``):

- diagonal blocks ``H[t, t] = R_t + B_tᵀ W_{t+1} B_t``;
- below the diagonal ``H[t, s] = K_t G[t, s]`` with ``K_t = S_t + B_tᵀ W_{t+1} A_t`` (``t > s``),

``O(T² n m²)`` per element instead of the ``O(T³ n² m)`` of forming ``Gᵀ Q G``.

Shapes (``NB ∈ {1, N}``, ``TB ∈ {1, T}`` broadcast): ``x0 [N, n]``; ``A [NB, TB, n, n]``;
``B [NB, TB, n, m]``; ``f [NB, TB, n]`` or None; ``C [NB, TB, n+m, n+m]`` (symmetric);
``c [NB, TB, n+m]``; ``Cf [NB, n, n]``; ``cf [NB, n]``; controls ``U [N, T, m]``.
"""

from __future__ import annotations

from functools import lru_cache

import torch
import torch.nn.functional as F
from torch import Tensor


def _at(X: Tensor, t: int) -> Tensor:
    """Time ``t`` of a ``[NB, TB, ...]`` tensor that may be shared over time (``TB == 1``)."""
    return X[:, 0] if X.shape[1] == 1 else X[:, t]


def _tslice(X: Tensor, start: int, stop: int) -> Tensor:
    return X if X.shape[1] == 1 else X[:, start:stop]


@lru_cache(maxsize=64)
def _shift_roll(T: int, m: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """0/1 ``[T·m, (T+1)·T·m]``: ``U_flat @ S`` lays out ``u_{t-1-j}`` at ``(t, j, b)``.

    Row ``t`` of the result multiplies ``[P_0; …; P_{T-1}]`` to give ``x_t − x̄_t`` (zero for
    ``t = 0`` and wherever ``j ≥ t``), so the state map is one matmul without slicing.
    """
    t = torch.arange(-1, T).view(T + 1, 1, 1, 1, 1)
    j = torch.arange(T).view(1, T, 1, 1, 1)
    b = torch.arange(m).view(1, 1, m, 1, 1)
    s = torch.arange(T).view(1, 1, 1, T, 1)
    bb = torch.arange(m).view(1, 1, 1, 1, m)
    S = ((s == t - j) & (b == bb)).to(dtype).reshape((T + 1) * T * m, T * m)
    return S.T.contiguous().to(device)


@lru_cache(maxsize=64)
def _shift_adj(T: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """0/1 ``[T·T, T]``: sums ``Π[j, k]`` over ``k = s + j`` into ``s``."""
    j = torch.arange(T).view(T, 1, 1)
    k = torch.arange(T).view(1, T, 1)
    s = torch.arange(T).view(1, 1, T)
    return (k == s + j).to(dtype).reshape(T * T, T).to(device)


@lru_cache(maxsize=64)
def _h_index_invariant(T: int, m: int, device: torch.device) -> Tensor:
    """Gather map for H from ``KP [(T-1)m, (T-1)m]`` (diagonal blocks map to 0, filled later)."""
    t = torch.arange(T).view(T, 1, 1, 1)
    a = torch.arange(m).view(1, m, 1, 1)
    s = torch.arange(T).view(1, 1, T, 1)
    b = torch.arange(m).view(1, 1, 1, m)
    w = (T - 1) * m
    low = ((t - 1) * m + a) * w + (t - 1 - s) * m + b
    up = ((s - 1) * m + b) * w + (s - 1 - t) * m + a
    idx = torch.where(t > s, low, torch.where(t < s, up, torch.zeros_like(low)))
    return idx.reshape(T * m * T * m).to(device)


class Trajectory:
    """Affine state map ``x = x̄ + G U`` and its adjoint, for one batch of linear systems.

    Attributes:
        xbar: ``[N, T+1, n]`` free response.
        P: ``[N, T, n, m]`` with ``P_j = A^j B`` (time-invariant ``A, B`` only, else None).
        rows: list of ``[N, n, (t+1) m]`` rows of ``G`` (time-varying ``A`` or ``B`` only).
    """

    def __init__(self, x0: Tensor, A: Tensor, B: Tensor, f: Tensor | None, T: int):
        self.N, self.n = x0.shape
        self.m = B.shape[-1]
        self.T = T
        self.x0, self.A, self.B, self.f = x0, A, B, f
        self.invariant = A.shape[1] == 1 and B.shape[1] == 1
        if self.invariant:
            self._init_invariant()
        else:
            self._init_general()

    # -- time-invariant A, B --------------------------------------------------------------
    def _init_invariant(self) -> None:
        N, n, m, T = self.N, self.n, self.m, self.T
        x0, f = self.x0, self.f
        A = self.A[:, 0].expand(N, n, n)
        B = self.B[:, 0].expand(N, n, m)
        f_inv = f is not None and f.shape[1] == 1
        # Powers applied to [B | x0 | f] by doubling: blocks[:, :, j] = A^j [B | x0 | f].
        cols = [B, x0.unsqueeze(-1)]
        if f_inv:
            cols.append(f[:, 0].expand(N, n).unsqueeze(-1))
        blocks = torch.cat(cols, -1)
        k = blocks.shape[-1]
        Ak = A
        count = 1
        while count < T + 1:
            blocks = torch.cat([blocks, torch.bmm(Ak, blocks[..., : (T + 1 - count) * k])], -1)
            count *= 2
            if count < T + 1:
                Ak = torch.bmm(Ak, Ak)
        pw = blocks.view(N, n, T + 1, k)
        self.P = pw[:, :, :T, :m].permute(0, 2, 1, 3)  # [N, T, n, m]
        if f is None:
            self.xbar = pw[..., m].transpose(1, 2)
        elif f_inv:
            xf = torch.cumsum(pw[:, :, :T, m + 1], 2)  # Σ_{j<t} A^j f at index t-1
            self.xbar = torch.cat([x0.unsqueeze(1), (pw[:, :, 1:, m] + xf).transpose(1, 2)], 1)
        else:
            xs = [x0]
            x = x0
            for t in range(T):
                x = torch.baddbmm(f[:, t].expand(N, n).unsqueeze(-1), A, x.unsqueeze(-1))
                x = x.squeeze(-1)
                xs.append(x)
            self.xbar = torch.stack(xs, 1)
        self.rows = None
        # Layouts for the Toeplitz (roll) and Hankel (adj) products.
        self._Pt = self.P.transpose(-1, -2).reshape(N, T * m, n)  # rows (j, b): P_jᵀ
        self._Pbj = pw[:, :, :T, :m].permute(0, 3, 2, 1).reshape(N, m * T, n)  # rows (b, j)
        self._Sr = _shift_roll(T, m, x0.dtype, x0.device)
        self._Sa = _shift_adj(T, x0.dtype, x0.device)

    # -- time-varying A or B --------------------------------------------------------------
    def _init_general(self) -> None:
        N, n, m, T = self.N, self.n, self.m, self.T
        xs = [self.x0]
        x = self.x0
        rows: list[Tensor] = []
        G = None
        for t in range(T):
            At = _at(self.A, t).expand(N, n, n)
            Bt = _at(self.B, t).expand(N, n, m)
            x = torch.bmm(At, x.unsqueeze(-1)).squeeze(-1)
            if self.f is not None:
                x = x + _at(self.f, t)
            xs.append(x)
            G = Bt if G is None else torch.cat([torch.bmm(At, G), Bt], -1)
            rows.append(G)  # rows[t]: the row of x_{t+1}, width (t+1) m
        self.xbar = torch.stack(xs, 1)
        self.rows = rows
        self.P = None

    def roll(self, U: Tensor | None) -> Tensor:
        """States ``x [N, T+1, n]`` under controls ``U [N, T, m]`` (None: zero controls)."""
        if U is None:
            return self.xbar
        return self.xbar + self.response(U)

    def response(self, U: Tensor, detach_maps: bool = False) -> Tensor:
        """``G U`` as ``[N, T+1, n]`` (row 0 zero); ``detach_maps``: no gradient to ``A, B``."""
        N, n, m, T = self.N, self.n, self.m, self.T
        if self.invariant:
            Pt = self._Pt.detach() if detach_maps else self._Pt
            Ug = (U.reshape(N, T * m) @ self._Sr).view(N, T + 1, T * m)  # u_{t-1-j} at (t, j)
            return torch.bmm(Ug, Pt)  # Σ_j P_j u_{t-1-j}
        rows = [r.detach() for r in self.rows] if detach_maps else self.rows
        dxs = [
            torch.bmm(rows[t], U[:, : t + 1].reshape(N, (t + 1) * m, 1)).squeeze(-1)
            for t in range(T)
        ]
        return torch.cat([U.new_zeros(N, 1, n), torch.stack(dxs, 1)], 1)

    def adj(self, v: Tensor) -> Tensor:
        """``y_s = Σ_{k>s} G[k, s]ᵀ v_k`` → ``[N, T, m]``; ``v [N, T, n]``, ``v[:, k-1] = v_k``."""
        N, n, m, T = self.N, self.n, self.m, self.T
        if self.invariant:
            Pi = torch.bmm(self._Pbj, v.transpose(1, 2))  # [(b, j), k] = (P_jᵀ v_k)[b]
            y = Pi.reshape(N * m, T * T) @ self._Sa  # Σ_j P_jᵀ v_{s+1+j}
            return y.view(N, m, T).transpose(1, 2)
        # Costate recursion λ_t = v_t + A_tᵀ λ_{t+1}; y_s = B_sᵀ λ_{s+1}.
        ys: list[Tensor] = [v[:, 0, :m]] * T
        lam = v[:, T - 1]
        for s in range(T - 1, -1, -1):
            ys[s] = torch.bmm(
                _at(self.B, s).expand(N, n, m).transpose(-1, -2), lam.unsqueeze(-1)
            ).squeeze(-1)
            if s > 0:
                lam = v[:, s - 1] + torch.bmm(
                    _at(self.A, s).expand(N, n, n).transpose(-1, -2), lam.unsqueeze(-1)
                ).squeeze(-1)
        return torch.stack(ys, 1)


def cost_gradient(
    traj: Trajectory,
    U: Tensor | None,
    C: Tensor,
    c: Tensor,
    Cf: Tensor,
    cf: Tensor,
    x: Tensor | None = None,
) -> Tensor:
    """``∇_U J`` at ``U [N, T, m]`` (None: zero controls) → ``[N, T, m]`` (differentiable).

    ``x``: the states of ``U`` if already rolled out.
    """
    N, n, m, T = traj.N, traj.n, traj.m, traj.T
    if x is None:
        x = traj.roll(U)
    u = U if U is not None else x.new_zeros(N, T, m)
    tau = torch.cat([x[:, :T], u], -1)  # [N, T, n+m]
    if C.shape[1] == 1:
        lt = torch.bmm(tau, C[:, 0].expand(N, n + m, n + m))  # C symmetric: τ C = (C τ)ᵀ
    else:
        lt = (C @ tau.unsqueeze(-1)).squeeze(-1)
    lt = lt + _tslice(c, 0, T)
    lf = torch.bmm(Cf.expand(N, n, n), x[:, T].unsqueeze(-1)).squeeze(-1) + cf
    v = torch.cat([lt[:, 1:, :n], lf.unsqueeze(1)], 1)
    return lt[..., n:] + traj.adj(v)


def hessian(traj: Trajectory, C: Tensor, Cf: Tensor) -> Tensor:
    """Condensed Hessian ``H [N, Tm, Tm]`` (call under ``torch.no_grad``)."""
    N, n, m, T = traj.N, traj.n, traj.m, traj.T
    A, B = traj.A, traj.B
    Q = C[..., :n, :n]
    SR = C[..., n:, :]  # [S_t | R_t]
    NB, TB = max(A.shape[0], B.shape[0]), max(A.shape[1], B.shape[1])
    AB = torch.cat([A.expand(NB, TB, n, n), B.expand(NB, TB, n, m)], -1)
    if traj.invariant:
        # Time-invariant A: recursion on Y_t = W_t [A | B], one batched matmul per step, since
        # Y_t = Q_t [A | B] + (W_{t+1} A)ᵀ [A² | AB] (W symmetric), W_{t+1} A = Y_{t+1}[:, :, :n].
        AB0 = AB[:, 0].expand(N, n, n + m).contiguous()
        A0 = AB0[..., :n]
        A2AB = torch.bmm(A0, AB0)  # [A² | AB]
        Y = torch.bmm(Cf.expand(N, n, n), AB0)  # Y_T
        if Q.shape[1] == 1:
            QAB0 = (Q[:, 0] @ AB0).expand(N, n, n + m)
            QAB = lambda t: QAB0  # noqa: E731
        else:
            QABs = Q @ AB0.unsqueeze(1)  # [N, T, n, n+m]
            QAB = lambda t: QABs[:, t]  # noqa: E731
        WB: list[Tensor] = [Y] * T
        WB[T - 1] = Y[..., n:]
        for t in range(T - 1, 0, -1):  # Y holds Y_{t+1}; compute Y_t
            Y = torch.baddbmm(QAB(t), Y[..., :n].transpose(-1, -2), A2AB)
            WB[t - 1] = Y[..., n:]
    else:
        ABt = lambda t: _at(AB, t).expand(N, n, n + m)  # noqa: E731
        Att = lambda t: _at(A, t).transpose(-1, -2).expand(N, n, n)  # noqa: E731
        # Backward recursion W_t = Q_t + A_tᵀ W_{t+1} A_t, keeping W_{t+1} B_t (2 bmm per step).
        W = Cf.expand(N, n, n)
        WB = [W] * T
        for t in range(T - 1, -1, -1):
            Y = torch.bmm(W, ABt(t))  # [W A_t | W B_t]
            WB[t] = Y[..., n:]
            if t > 0:
                W = torch.bmm(Att(t), Y[..., :n]) + _at(Q, t)
    if traj.invariant:
        # [K_t | D_t]ᵀ = [A | B]ᵀ W_{t+1} B + [S_t | R_t]ᵀ, all t in one matmul with the columns
        # (t, a) of [W_1 B | … | W_T B].
        KDt = torch.bmm(AB0.transpose(-1, -2), torch.cat(WB, -1)).view(N, n + m, T, m)
        KDt = KDt + _tslice(SR, 0, T).permute(0, 3, 1, 2)  # [N, n+m, T, m]
        if T > 1:
            K = KDt[:, :n, 1:].reshape(N, n, (T - 1) * m).transpose(-1, -2)  # rows (t-1, a)
            Pc = traj.P[:, : T - 1].permute(0, 2, 1, 3).reshape(N, n, (T - 1) * m)
            KP = torch.bmm(K, Pc)  # [(t-1, a), (j, b)] = K_t A^j B
            idx = _h_index_invariant(T, m, KP.device)
            H = torch.gather(KP.reshape(N, -1), 1, idx.expand(N, idx.numel()))
            H = H.view(N, T * m, T * m)
        else:
            H = KDt.new_zeros(N, m, m)
        D = KDt[:, n:].permute(0, 3, 1, 2)  # [N, a, b, T] = D_t[a, b]
    else:
        BW = torch.stack(WB, 1).transpose(-1, -2)  # [N, T, m, n] = B_tᵀ W_{t+1}
        KD = BW @ AB.expand(N, T, n, n + m) + _tslice(SR, 0, T)  # [K_t | D_t]
        Hrows = [KD.new_zeros(N, m, T * m)]
        for t in range(1, T):
            Hrows.append(F.pad(torch.bmm(KD[:, t, :, :n], traj.rows[t - 1]), (0, (T - t) * m)))
        Hl = torch.stack(Hrows, 1).reshape(N, T * m, T * m)
        H = Hl + Hl.transpose(-1, -2)
        D = KD[..., n:].permute(0, 2, 3, 1)
    Hd = H.view(N, T, m, T, m).diagonal(0, 1, 3)  # [N, m, m, T] view of the diagonal blocks
    Hd.copy_(0.5 * (D + D.transpose(1, 2)))
    return H
