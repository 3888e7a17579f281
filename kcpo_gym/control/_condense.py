"""Condensing of the box-LQ problem into a box QP in the controls (differentiable torch ops).

Problem (per batch element)::

    x₀ given,  x_{t+1} = A_t x_t + B_t u_t + f_t  (t < T),
    J = Σ_{t<T} ½ τ_tᵀ C_t τ_t + c_tᵀ τ_t + ½ x_Tᵀ C_f x_T + c_fᵀ x_T,   τ_t = (x_t, u_t).

Split ``C_t = [[Q_t, S_tᵀ], [S_t, R_t]]`` (``S_t = C_t[n:, :n]``), ``c_t = (q_t, r_t)`` and write
``Q_T = C_f``, ``q_T = c_f``.  With the free response ``x̄`` (``u ≡ 0``) and the control-to-state
blocks ``G[t, s] = A_{t-1}⋯A_{s+1} B_s`` (``t > s``), ``x = x̄ + G U`` and
``J(U) = ½ Uᵀ H U + qᵀ U + const`` where, with ``W_T = Q_T``, ``W_t = Q_t + A_tᵀ W_{t+1} A_t``:

- diagonal blocks  ``H[t, t] = R_t + B_tᵀ W_{t+1} B_t``;
- below the diagonal ``H[t, s] = (S_t + B_tᵀ W_{t+1} A_t) G[t, s]``  (``t > s``);
- ``q_s = r_s + S_s x̄_s + Σ_{k>s} G[k, s]ᵀ (Q_k x̄_k + q_k)``.

This is ``O(T² n m²)`` per element instead of the ``O(T³ n² m)`` of forming ``Gᵀ Q G`` densely.
Two paths build it:

- *time-invariant* ``A`` and ``B`` (the KCPO case): matrix powers ``A^j`` by doubling, ``G[t, s] =
  A^{t-1-s} B`` and Toeplitz/Hankel gathers — no Python loop over T except the ``W`` recursion when
  ``Q`` varies in time;
- *time-varying*: recursions over T for ``x̄``, the diagonals of ``G`` and ``W``.

Shapes (``NB ∈ {1, N}``, ``TB ∈ {1, T}`` broadcast): ``x0 [N, n]``; ``A [NB, TB, n, n]``;
``B [NB, TB, n, m]``; ``f [NB, TB, n]`` or None; ``C [NB, TB, n+m, n+m]`` (symmetric);
``c [NB, TB, n+m]``; ``Cf [NB, n, n]``; ``cf [NB, n]``.  Returns ``H [N, Tm, Tm]``, ``q [N, Tm]``
and a rollout closure mapping ``U [N, T, m]`` to ``x [N, T+1, n]``.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache

import torch
import torch.nn.functional as F
from torch import Tensor


@lru_cache(maxsize=64)
def _toeplitz_index(T: int, device: torch.device) -> Tensor:
    """idx[t, j] = t - j for j <= t, else T (a zero row)."""
    t = torch.arange(T, device=device).unsqueeze(1)
    j = torch.arange(T, device=device).unsqueeze(0)
    return torch.where(j <= t, t - j, torch.full_like(t - j, T))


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


def _at(X: Tensor, t: int) -> Tensor:
    """Time ``t`` of a ``[NB, TB, ...]`` tensor that may be shared over time (``TB == 1``)."""
    return X[:, 0] if X.shape[1] == 1 else X[:, t]


def _tslice(X: Tensor, start: int, stop: int) -> Tensor:
    return X if X.shape[1] == 1 else X[:, start:stop]


def condense(
    x0: Tensor,
    A: Tensor,
    B: Tensor,
    f: Tensor | None,
    C: Tensor,
    c: Tensor,
    Cf: Tensor,
    cf: Tensor,
    T: int,
) -> tuple[Tensor, Tensor, Callable[[Tensor], Tensor]]:
    """Build ``H [N, Tm, Tm]``, ``q [N, Tm]`` and ``rollout(U [N,T,m]) -> x [N,T+1,n]``."""
    if A.shape[1] == 1 and B.shape[1] == 1:
        return _condense_invariant(x0, A[:, 0], B[:, 0], f, C, c, Cf, cf, T)
    return _condense_general(x0, A, B, f, C, c, Cf, cf, T)


def _augment(A: Tensor, B: Tensor, f: Tensor | None) -> tuple[Tensor, Tensor]:
    """``Â = [[A, f], [0, 1]]`` (``[..., n+1, n+1]``) and ``[Â | B̂]`` with ``B̂ = [B; 0]``."""
    n, m = B.shape[-2], B.shape[-1]
    lead = torch.broadcast_shapes(A.shape[:-2], B.shape[:-2], f.shape[:-1] if f is not None else ())
    fcol = f.unsqueeze(-1).expand(*lead, n, 1) if f is not None else A.new_zeros(*lead, n, 1)
    top = torch.cat([A.expand(*lead, n, n), fcol, B.expand(*lead, n, m)], -1)
    bot = A.new_zeros(*lead, 1, n + 1 + m)
    bot[..., 0, n] = 1.0
    AhBh = torch.cat([top, bot], -2)  # [Â | B̂]
    return AhBh[..., : n + 1], AhBh


def _augment_cost(C: Tensor, c: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """``Q̂ = [[Q, q], [qᵀ, 0]]`` and ``[Ŝ | R] = [S, r, R]`` from ``C``, ``c``."""
    lead = torch.broadcast_shapes(C.shape[:-2], c.shape[:-1])
    k = C.shape[-1]
    C = C.expand(*lead, k, k)
    c = c.expand(*lead, k)
    Q, S, R, qv, r = C[..., :n, :n], C[..., n:, :n], C[..., n:, n:], c[..., :n], c[..., n:]
    Qh = torch.cat(
        [
            torch.cat([Q, qv.unsqueeze(-1)], -1),
            torch.cat([qv.unsqueeze(-2), qv.new_zeros(*lead, 1, 1)], -1),
        ],
        -2,
    )
    SR = torch.cat([S, r.unsqueeze(-1), R], -1)  # [m, n+1+m]
    return Qh, SR


def _recursion(
    AhBh_t: Callable[[int], Tensor],
    Aht_t: Callable[[int], Tensor],
    Qh_t: Callable[[int], Tensor],
    Wf: Tensor,
    T: int,
    n1: int,
) -> Tensor:
    """``Ŵ_{t+1} B̂`` for t = 0..T-1 → ``[N, T, n+1, m]`` via ``Ŵ_t = Q̂_t + Â_tᵀ Ŵ_{t+1} Â_t``.

    Two batched matmuls per step: ``Y = Ŵ_{t+1} [Â_t | B̂]`` and ``Ŵ_t = Q̂_t + Â_tᵀ Y[:, :, :n+1]``.
    """
    W = Wf
    out: list[Tensor] = [Wf] * T
    for t in range(T - 1, -1, -1):  # W holds Ŵ_{t+1}
        Y = torch.bmm(W, AhBh_t(t))
        out[t] = Y[..., n1:]
        if t > 0:
            W = torch.bmm(Aht_t(t), Y[..., :n1]) + Qh_t(t)
    return torch.stack(out, 1)


def _terminal(Cf: Tensor, cf: Tensor, N: int, n: int) -> Tensor:
    """``Ĉ_f = [[C_f, c_f], [c_fᵀ, 0]]`` → ``[N, n+1, n+1]``."""
    Cf = Cf.expand(N, n, n)
    cf = cf.expand(N, n)
    return torch.cat(
        [
            torch.cat([Cf, cf.unsqueeze(-1)], -1),
            torch.cat([cf.unsqueeze(-2), cf.new_zeros(N, 1, 1)], -1),
        ],
        -2,
    )


def _free_response(x0: Tensor, A_t: Callable[[int], Tensor], f: Tensor | None, T: int) -> Tensor:
    xs = [x0]
    x = x0
    for t in range(T):
        x = torch.bmm(A_t(t), x.unsqueeze(-1)).squeeze(-1)
        if f is not None:
            x = x + _at(f, t)
        xs.append(x)
    return torch.stack(xs, 1)


def _condense_invariant(x0, A, B, f, C, c, Cf, cf, T):
    N, n = x0.shape
    m = B.shape[-1]
    n1 = n + 1
    A = A.expand(N, n, n)
    B = B.expand(N, n, m)
    # Powers applied to [B | x0 | f] by doubling: pw[:, j] = A^j [B | x0 | f], j = 0..T.
    cols = [B, x0.unsqueeze(-1)]
    f_inv = f is not None and f.shape[1] == 1
    if f_inv:
        cols.append(f[:, 0].expand(N, n).unsqueeze(-1))
    blocks = torch.cat(cols, -1)
    k = blocks.shape[-1]
    Ak = A
    count = 1
    while count < T + 1:
        blocks = torch.cat([blocks, torch.bmm(Ak, blocks)], -1)
        count *= 2
        if count < T + 1:
            Ak = torch.bmm(Ak, Ak)
    pw = blocks[..., : (T + 1) * k].reshape(N, n, T + 1, k)
    Pc = pw[:, :, : T - 1, :m].reshape(N, n, (T - 1) * m)  # columns (j, b): (A^j B)[:, b]
    if f is None:
        xbar = pw[..., m].transpose(1, 2)  # A^t x0
    elif f_inv:
        xf = torch.cumsum(pw[:, :, :T, m + 1], 2)  # Σ_{j<t} A^j f at index t-1
        xbar = torch.cat([x0.unsqueeze(1), (pw[:, :, 1:, m] + xf).transpose(1, 2)], 1)
    else:
        xbar = _free_response(x0, lambda t: A, f, T)
    # Augmented backward recursion (state [x; 1] absorbs f, q, r, c_f): Ŵ_{t+1} B̂.
    fa = f if f is None else (f[:, 0] if f_inv else f)
    Ah, AhBh = _augment(
        A if fa is None or fa.ndim == 2 else A.unsqueeze(1),
        B if fa is None or fa.ndim == 2 else B.unsqueeze(1),
        fa,
    )
    Qh, SR = _augment_cost(C, c, n)  # [NB, TB, n+1, n+1], [NB, TB, m, n+1+m]
    if AhBh.ndim == 3:
        Aht = Ah.transpose(-1, -2).contiguous()
        AhBh_t = lambda t: AhBh  # noqa: E731
        Aht_t = lambda t: Aht  # noqa: E731
    else:
        AhBh_t = lambda t: AhBh[:, t]  # noqa: E731
        Aht_t = lambda t: Ah[:, t].transpose(-1, -2)  # noqa: E731
    WB = _recursion(AhBh_t, Aht_t, lambda t: _at(Qh, t), _terminal(Cf, cf, N, n), T, n1)
    # [K̂_t | D_t] = (Ŵ_{t+1} B̂)ᵀ [Â_t | B̂] + [Ŝ_t | R_t]   → [N, T, m, n+1+m].
    BW = WB.transpose(-1, -2)
    if AhBh.ndim == 3:
        KD = torch.bmm(BW.reshape(N, T * m, n1), AhBh).view(N, T, m, n1 + m)
    else:
        KD = BW @ AhBh
    KD = KD + _tslice(SR, 0, T)
    D = KD[..., n1:]
    # q_t = K̂_t [x̄_t; 1].
    q = (KD[..., :n] @ xbar[:, :T].unsqueeze(-1)).squeeze(-1) + KD[..., n]
    if T > 1:
        K = KD[:, 1:, :, :n].reshape(N, (T - 1) * m, n)
        KP = torch.bmm(K, Pc)  # [(t-1, a), (j, b)] = K_t A^j B
        idx = _h_index_invariant(T, m, x0.device)
        H = torch.gather(KP.reshape(N, -1), 1, idx.expand(N, idx.numel())).view(N, T * m, T * m)
    else:
        H = x0.new_zeros(N, m, m)
    Hd = H.view(N, T, m, T, m).diagonal(0, 1, 3)  # [N, m, m, T] view of the diagonal blocks
    Dp = D.permute(0, 2, 3, 1)
    Hd.copy_(0.5 * (Dp + Dp.transpose(1, 2)))
    Pt = pw[:, :, :T, :m].permute(0, 2, 3, 1).reshape(N, T * m, n)  # rows (j, b)
    tidx = _toeplitz_index(T, x0.device).reshape(1, T * T, 1).expand(N, T * T, m)

    def rollout(U: Tensor) -> Tensor:
        Up = torch.cat([U, U.new_zeros(N, 1, m)], 1)
        dx = torch.bmm(torch.gather(Up, 1, tidx).reshape(N, T, T * m), Pt)
        return torch.cat([xbar[:, :1], xbar[:, 1:] + dx], 1)

    return H, q.reshape(N, T * m), rollout


def _condense_general(x0, A, B, f, C, c, Cf, cf, T):
    N, n = x0.shape
    m = B.shape[-1]
    n1 = n + 1

    def A_t(t: int) -> Tensor:
        return _at(A, t).expand(N, n, n)

    def B_t(t: int) -> Tensor:
        return _at(B, t).expand(N, n, m)

    # Rows G_t = [G[t,0] … G[t,t-1]] of the control-to-state map (x_t, width t·m).
    rows: list[Tensor] = []
    G = None
    for t in range(T):
        G = B_t(t) if G is None else torch.cat([torch.bmm(A_t(t), G), B_t(t)], -1)
        rows.append(G)  # rows[t] is the row of x_{t+1}
    xbar = _free_response(x0, A_t, f, T)
    Ah, AhBh = _augment(A, B, f)  # [NB, TB, n+1, n+1+m]
    Qh, SR = _augment_cost(C, c, n)
    WB = _recursion(
        lambda t: _at(AhBh, t).expand(N, n1, n1 + m),
        lambda t: _at(Ah, t).transpose(-1, -2).expand(N, n1, n1),
        lambda t: _at(Qh, t),
        _terminal(Cf, cf, N, n),
        T,
        n1,
    )
    BW = WB.transpose(-1, -2)  # [N, T, m, n+1]
    KD = BW @ AhBh.expand(-1, T, n1, n1 + m) + _tslice(SR, 0, T)  # [N, T, m, n+1+m]
    q = (KD[..., :n] @ xbar[:, :T].unsqueeze(-1)).squeeze(-1) + KD[..., n]
    Hrows = [x0.new_zeros(N, m, T * m)]
    for t in range(1, T):
        Hrows.append(F.pad(torch.bmm(KD[:, t, :, :n], rows[t - 1]), (0, (T - t) * m)))
    Hl = torch.stack(Hrows, 1).reshape(N, T * m, T * m)
    H = Hl + Hl.transpose(-1, -2)
    Hd = H.view(N, T, m, T, m).diagonal(0, 1, 3)
    D = KD[..., n1:].permute(0, 2, 3, 1)
    Hd.copy_(0.5 * (D + D.transpose(1, 2)))

    def rollout(U: Tensor) -> Tensor:
        xs = [x0]
        x = x0
        for t in range(T):
            x = torch.bmm(A_t(t), x.unsqueeze(-1)).squeeze(-1) + torch.bmm(
                B_t(t), U[:, t].unsqueeze(-1)
            ).squeeze(-1)
            if f is not None:
                x = x + _at(f, t)
            xs.append(x)
        return torch.stack(xs, 1)

    return H, q.reshape(N, T * m), rollout
