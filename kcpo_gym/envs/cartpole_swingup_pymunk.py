"""Cart-pole swing-up on the pymunk (Chipmunk2D) physics engine, ``KCPO/CartpoleSwingUpPymunk-v0``.

The model-mismatch twin of ``KCPO/CartpoleSwingUp-v0``: the same state, control, parameters,
cost, sampler and boxes, but the true dynamics are pymunk's (constraint solver, substeps) instead
of the analytic model's explicit Euler step. Needs the ``pymunk`` extra
(``pip install "kcpo-gym[pymunk]"``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from kcpo_gym.envs.cartpole_swingup import (
    DT,
    LENGTH,
    M_CART,
    M_POLE,
    CartpoleSwingUpEnv,
    G,
)
from kcpo_gym.envs.cartpole_swingup import SYSTEM as ANALYTIC
from kcpo_gym.envs.engine import EngineSystem
from kcpo_gym.envs.vector import BoxConstrainedVectorEnv

SUBSTEPS = 10  #: pymunk steps of dt / 10 = 5 ms per env step
SOLVER_ITERATIONS = 10  #: Chipmunk constraint-solver iterations per pymunk step
#: The pole is a uniform rod of length 2l: moment m_p (2l)² / 12 about its centre, i.e.
#: (4/3) m_p l² about the pivot, the analytic model's 4/3 term.
POLE_MOMENT = M_POLE * (2 * LENGTH) ** 2 / 12.0
#: Half-length of the groove (m). Each step starts with the cart at the groove's centre (the
#: track is translation-invariant), so the cart never reaches an end.
GROOVE_HALF_LENGTH = 100.0
#: Largest number of cart-poles in one scratch space (bigger batches go in chunks).
MAX_CHUNK = 2048
#: Central-difference step of the Jacobians, relative: h = FD_STEP (1 + |v|).
FD_STEP = 1e-5


class _CartpoleRig:
    """A pymunk Space holding ``size`` independent cart-poles (no shapes, so no collisions).

    Each cart-pole has its own static body (the groove's anchor), so a diverging one cannot
    touch the others. :meth:`step` sets the state of every cart-pole exactly, resets the
    constraints' accumulated (warm-start) impulses, and runs :data:`SUBSTEPS` pymunk steps:
    the result depends on ``(e, force)`` only, never on earlier calls.
    """

    def __init__(self, pymunk: Any, size: int):
        from pymunk import batch

        self.batch = batch
        self.size = size
        self.space = space = pymunk.Space()
        space.gravity = (0.0, -G)
        space.iterations = SOLVER_ITERATIONS
        self.statics, self.carts, poles, self.constraints = [], [], [], []
        for _ in range(size):
            static = pymunk.Body(body_type=pymunk.Body.STATIC)
            cart = pymunk.Body(M_CART, math.inf)  # the cart slides, never rotates
            pole = pymunk.Body(M_POLE, POLE_MOMENT)
            space.add(cart, pole)
            groove = pymunk.GrooveJoint(static, cart, (-GROOVE_HALF_LENGTH, 0.0),
                                        (GROOVE_HALF_LENGTH, 0.0), (0.0, 0.0))
            pivot = pymunk.PivotJoint(cart, pole, (0.0, 0.0), (0.0, -LENGTH))
            space.add(groove, pivot)
            self.statics.append(static)
            self.carts.append(cart)
            poles.append(pole)
            self.constraints += [groove, pivot]
        fields = batch.BodyFields
        ids = batch.Buffer()
        batch.get_space_bodies(space, fields.BODY_ID, ids)
        order = {int(i): row for row, i in
                 enumerate(np.frombuffer(ids.int_buf(), dtype=np.uintp).tolist())}
        self.cart_rows = np.array([order[c.id] for c in self.carts])
        self.pole_rows = np.array([order[p.id] for p in poles])
        self.fields = (fields.POSITION | fields.ANGLE | fields.VELOCITY
                       | fields.ANGULAR_VELOCITY)
        layout = batch.get_body_layout(self.fields)
        #: float columns of position (x, y), angle, velocity (x, y), angular velocity
        self.cols = tuple(layout[getattr(fields, name)][0]
                          for name in ("POSITION", "ANGLE", "VELOCITY", "ANGULAR_VELOCITY"))
        self.force_field = fields.FORCE
        self.records = np.zeros((2 * size, layout.float_stride))
        self.state_in = batch.Buffer()
        self.state_in.set_float_buf(self.records.reshape(-1))
        force_layout = batch.get_body_layout(fields.FORCE)
        self.force_col = force_layout[fields.FORCE][0]
        self.forces = np.zeros((2 * size, force_layout.float_stride))
        self.force_in = batch.Buffer()
        self.force_in.set_float_buf(self.forces.reshape(-1))
        self.state_out = batch.Buffer()
        self.h = DT / SUBSTEPS
        self._set(np.zeros((0, 4)), np.zeros(0))  # a finite rest state everywhere

    def _set(self, e: np.ndarray, force: np.ndarray) -> None:
        """Write engine states ``e [K, 4]`` (x, ẋ, θ, θ̇) and forces ``[K]`` into rows 0..K-1
        (the cart at the groove's centre); the other cart-poles rest upright."""
        K = e.shape[0]
        rec = self.records
        if K < self.size:
            rec[:] = 0.0
            self.forces[:] = 0.0
        th = e[:, 2]
        self._write(self.cart_rows[:K], self.pole_rows[:K], e[:, 1], th, e[:, 3], np.sin(th),
                    np.cos(th), force)

    def _write(self, cr, pr, vel, th, thdot, s, c, force) -> None:
        """Write cart rows ``cr`` and pole rows ``pr`` (arrays, or one int each) from ẋ, θ, θ̇,
        sin θ, cos θ and the force (arrays of the rows' length, or floats)."""
        rec = self.records
        p, a, v, w = self.cols
        rec[cr, v] = vel
        # pymunk angles are counter-clockwise, θ clockwise from upright: angle = −θ; the pole's
        # centre sits l along the pole from the pivot at the cart.
        rec[pr, a] = -th
        rec[pr, p] = LENGTH * s
        rec[pr, p + 1] = LENGTH * c
        rec[pr, v] = vel + LENGTH * c * thdot
        rec[pr, v + 1] = -LENGTH * s * thdot
        rec[pr, w] = -thdot
        self.forces[cr, self.force_col] = force

    def _run(self) -> np.ndarray | None:
        """Step the space from the written states and forces; the body records ``[2 size, ·]``
        after one env step, or None if a value became non-finite (the rig is then unusable)."""
        batch, space = self.batch, self.space
        # Zero the accumulated impulses of the joints: with max_force 0 one solver pass clamps
        # them to exactly 0 (the bodies it moves are overwritten below).
        for con in self.constraints:
            con.max_force = 0.0
        space.step(self.h)
        for con in self.constraints:
            con.max_force = math.inf
        batch.set_space_bodies(space, self.fields, self.state_in)
        if self.size == 1:  # the same force, set directly (half the cost of a batch call)
            cart, force = self.carts[0], (float(self.forces[self.cart_rows[0], self.force_col]),
                                          0.0)
            for _ in range(SUBSTEPS):
                cart.force = force
                space.step(self.h)
        else:
            force_field, force_in = self.force_field, self.force_in
            for _ in range(SUBSTEPS):
                batch.set_space_bodies(space, force_field, force_in)
                space.step(self.h)
        self.state_out.clear()
        batch.get_space_bodies(space, self.fields, self.state_out)
        out = np.frombuffer(self.state_out.float_buf(), dtype=np.float64).reshape(
            self.records.shape)
        return out if np.isfinite(out).all() else None

    def step(self, e: np.ndarray, force: np.ndarray) -> np.ndarray | None:
        """One env step of K <= size cart-poles: e [K, 4] (x, ẋ, θ, θ̇), force [K] -> e' [K, 4];
        None if the engine produced a non-finite value."""
        self._set(e, force)
        out = self._run()
        if out is None:
            return None
        K = e.shape[0]
        cart, pole = out[self.cart_rows[:K]], out[self.pole_rows[:K]]
        p, a, v, w = self.cols
        return np.stack([e[:, 0] + cart[:, p], cart[:, v], -pole[:, a], -pole[:, w]], axis=1)

    def step_row(self, vel: float, th: float, thdot: float, force: float
                 ) -> tuple[float, float, float, float] | None:
        """:meth:`step` of one cart-pole on Python floats (row 0; the same arithmetic as
        :meth:`_set`, without numpy's per-call cost): -> (Δx, ẋ', θ', θ̇') or None."""
        cr, pr = int(self.cart_rows[0]), int(self.pole_rows[0])
        p, a, v, w = self.cols
        self._write(cr, pr, vel, th, thdot, float(np.sin(th)), float(np.cos(th)), force)
        out = self._run()
        if out is None:
            return None
        return (float(out[cr, p]), float(out[cr, v]), -float(out[pr, a]), -float(out[pr, w]))


def _rig_size(k: int) -> int:
    """Scratch-space size for a chunk of k rows: the next power of two (at most 2× waste)."""
    return min(MAX_CHUNK, 1 << max(0, k - 1).bit_length())


@dataclass(frozen=True, eq=False)
class PymunkCartpoleSystem(EngineSystem):
    """The cart-pole of ``KCPO/CartpoleSwingUp-v0`` stepped by pymunk.

    State x = (x, ẋ, cos θ, sin θ, θ̇) as the analytic twin; the engine works on
    e = (x, ẋ, θ, θ̇) with θ = atan2(sin θ, cos θ) (so a (cos θ, sin θ) pair off the unit circle
    counts by its direction only), and x' = (x', ẋ', cos θ', sin θ', θ̇').
    """

    # -- engine coordinates ---------------------------------------------------------------------
    def _engine_step(self, e: np.ndarray, force: np.ndarray) -> np.ndarray:
        """e [K, 4], force [K] -> e' [K, 4], NaN rows where the engine diverged."""
        pymunk = self.require_engine()
        out = np.empty_like(e)
        for start in range(0, e.shape[0], MAX_CHUNK):
            sl = slice(start, start + MAX_CHUNK)
            size = _rig_size(e[sl].shape[0])
            key = f"rig{size}"
            rig = self._scratch(key, lambda size=size: _CartpoleRig(pymunk, size))
            result = rig.step(e[sl], force[sl])
            if result is None:  # some row diverged: redo the rows one by one on fresh rigs
                self._drop_scratch(key)
                result = np.stack([self._engine_row(e[i], force[i])
                                   for i in range(sl.start, min(sl.stop, e.shape[0]))])
            out[sl] = result
        return out

    def _engine_row(self, e: np.ndarray, force: float) -> np.ndarray:
        rig = self._scratch("rig1", lambda: _CartpoleRig(self.require_engine(), 1))
        result = rig.step(e[None], np.array([force]))
        if result is None:
            self._drop_scratch("rig1")
            return np.full(4, np.nan)
        return result[0]

    @staticmethod
    def _to_engine(x: np.ndarray) -> np.ndarray:
        return np.stack([x[:, 0], x[:, 1], np.arctan2(x[:, 3], x[:, 2]), x[:, 4]], axis=1)

    @staticmethod
    def _from_engine(e: np.ndarray) -> np.ndarray:
        return np.stack([e[:, 0], e[:, 1], np.cos(e[:, 2]), np.sin(e[:, 2]), e[:, 3]], axis=1)

    # -- the system ------------------------------------------------------------------------------
    def _step_batch(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._from_engine(self._engine_step(self._to_engine(x), u[:, 0]))

    def step_one(self, x: tuple[float, ...], u: Any) -> tuple[float, ...]:
        """One step on Python floats, exactly :meth:`dynamics` of that row (same engine calls,
        same arithmetic, numpy's trigonometric functions)."""
        pos, vel, cos_th, sin_th, thdot = x
        th = float(np.arctan2(sin_th, cos_th))
        with self._lock:
            rig = self._scratch("rig1", lambda: _CartpoleRig(self.require_engine(), 1))
            result = rig.step_row(vel, th, thdot, float(u[0]))
            if result is None:
                self._drop_scratch("rig1")
                return (math.nan,) * 5
        dx, vel_next, th_next, thdot_next = result
        return (pos + dx, vel_next, float(np.cos(th_next)), float(np.sin(th_next)), thdot_next)

    def _jacobians_batch(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Central differences through pymunk in engine coordinates (x, ẋ, θ, θ̇, u), mapped to
        the 5-dim state by the chain rule of how :meth:`dynamics` reads and writes a state:
        ∂θ/∂(cos θ, sin θ) = (−sin θ, cos θ)/r² (θ = atan2), ∂(cos θ', sin θ')/∂θ' =
        (−sin θ', cos θ')."""
        K = x.shape[0]
        e = self._to_engine(x)
        z = np.concatenate([e, u], axis=1)  # [K, 5]
        h = FD_STEP * (1.0 + np.abs(z))  # [K, 5]
        rows = [z]
        for j in range(5):
            for sign in (1.0, -1.0):
                zj = z.copy()
                zj[:, j] += sign * h[:, j]
                rows.append(zj)
        Z = np.concatenate(rows, axis=0)  # [(1 + 10) K, 5]
        out = self._engine_step(Z[:, :4], Z[:, 4]).reshape(11, K, 4)
        nominal = out[0]
        J = np.stack([(out[1 + 2 * j] - out[2 + 2 * j]) / (2.0 * h[:, j, None])
                      for j in range(5)], axis=2)  # [K, 4 (e'), 5 (e, u)]
        Je, Ju = J[:, :, :4], J[:, :, 4:]
        r2 = x[:, 2] ** 2 + x[:, 3] ** 2
        d_in = np.zeros((K, 4, 5))  # ∂e/∂x
        d_in[:, 0, 0] = d_in[:, 1, 1] = d_in[:, 3, 4] = 1.0
        d_in[:, 2, 2] = -x[:, 3] / r2
        d_in[:, 2, 3] = x[:, 2] / r2
        d_out = np.zeros((K, 5, 4))  # ∂x'/∂e'
        d_out[:, 0, 0] = d_out[:, 1, 1] = d_out[:, 4, 3] = 1.0
        d_out[:, 2, 2] = -np.sin(nominal[:, 2])
        d_out[:, 3, 2] = np.cos(nominal[:, 2])
        return d_out @ Je @ d_in, d_out @ Ju


#: Everything of the analytic twin's system (constants, cost, sampler, boxes, feedback law, expert
#: and evaluation settings) but its id and its dynamics.
SYSTEM = PymunkCartpoleSystem(**{
    **{f.name: getattr(ANALYTIC, f.name) for f in fields(ANALYTIC)},
    "env_id": "KCPO/CartpoleSwingUpPymunk-v0", "short_name": "cartpole-swingup-pymunk",
    "step_fn": None, "engine": "pymunk", "engine_min_version": "7.4.0", "extra": "pymunk",
    "substeps": SUBSTEPS, "twin_of": ANALYTIC.env_id,
    # No long-horizon MPC reference: at T=40 one closed-loop step through the engine's central
    # differences takes over a minute for 100 episodes.
    "mpc_horizon": None,
})


class CartpoleSwingUpPymunkEnv(CartpoleSwingUpEnv):
    """Swing a pole up on a pymunk cart and balance it, with a per-episode force box.

    ## Description
    The analytic ``KCPO/CartpoleSwingUp-v0`` rebuilt in the pymunk (Chipmunk2D) engine: a cart
    (m_c = 1, no rotation) held on a horizontal groove joint and a pole (m_p = 0.1, a uniform
    rod of length 2l = 1, moment m_p (2l)²/12 about its centre: the analytic model's 4/3 term)
    on a pivot joint at the cart, under gravity g = 9.8; θ = 0 is upright. State, control,
    parameters, cost, initial states and boxes are the analytic twin's, so a policy trained on
    the analytic model can be evaluated here (model mismatch: another simulator). Needs
    ``pip install "kcpo-gym[pymunk]"``.

    ## Dynamics
    Each env step of dt = 0.05 is 10 pymunk steps of 5 ms (Chipmunk's solver, 10 iterations
    per step) with the force u applied to the cart in each. The engine state is set exactly from
    x at the start of every step: cart at the groove's centre with velocity ẋ (x' = x + the
    cart's displacement), pole at angle θ = atan2(sin θ, cos θ) with the rigid-body velocity
    implied by (ẋ, θ̇), the joints' accumulated impulses zeroed. So x' depends on (x, u) only,
    and ``system.dynamics`` (a batch in one pymunk space) gives exactly what ``step`` gives.
    ``system.jacobians`` are central differences through pymunk. A step that turns a value
    non-finite gives a NaN state (the episode terminates, ``info["diverged"]``).

    ## Action Space
    ``Box(lo, hi, (1,), float32)``: the force on the cart; default box (−10, 10).

    ## Observation Space
    ``Dict(state=Box(5), u_lower=Box(1), u_upper=Box(1))``: state (x, ẋ, cos θ, sin θ, θ̇) and the
    episode's box.

    ## Rewards
    −c(x_t, u_t), c(x, u) = ½ Σᵢ wᵢ (xᵢ − goalᵢ)² + ½ ρ u², goal (0, 0, 1, 0, 0),
    w = (0.1, 0.1, 1, 1, 0.1), ρ = 1e-3.

    ## Starting State
    x, ẋ ~ U(−0.5, 0.5), θ ~ U(−π, π), θ̇ ~ U(−1, 1); ``reset(options={"state": ...})`` sets it
    exactly ((cos θ, sin θ) on the unit circle).

    ## Episode End
    Truncation after 100 steps; termination only on a non-finite state (``info["diverged"]``).
    An episode counts as a success when ½ Σ wᵢ (xᵢ − goalᵢ)² ≤ 0.05 at its end (the pole
    within about 0.3 rad of upright, the cart near the centre).

    ## Bounds
    In-distribution (−10, 10), out-of-distribution (−5, 5), as the analytic twin.

    ## Arguments
    See :class:`~kcpo_gym.envs.base.BoxConstrainedEnv`: ``u_bounds``, ``u_bounds_sampler``,
    ``constraint_mode``, ``flatten``, ``render_mode`` (pygame drawing), ``obs_dtype``.

    ## Version History
    * v0: initial version.
    """

    system = SYSTEM

    def __init__(self, *args: Any, **kwargs: Any):
        self.system.require_engine()  # the extra's error before anything else
        super().__init__(*args, **kwargs)


class CartpoleSwingUpPymunkVectorEnv(BoxConstrainedVectorEnv):
    """B pymunk cart-poles in one pymunk space per call: ``gym.make_vec(id, num_envs=B,
    vectorization_mode="vector_entry_point")``; see :mod:`kcpo_gym.envs.vector`."""

    system = SYSTEM

    def __init__(self, *args: Any, **kwargs: Any):
        self.system.require_engine()
        super().__init__(*args, **kwargs)
