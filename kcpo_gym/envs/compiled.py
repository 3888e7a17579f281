"""Compiled dynamics and Jacobians of an analytic env, generated from its one definition.

Each analytic env defines its dynamics once, as ``step_fn(xp, x, u)`` against the array API
(:mod:`kcpo_gym.envs.system`). This module evaluates that same function with a namespace of
:mod:`sympy` symbols (:data:`SYMPY_MATH`: ``sin``, ``cos``, ``sqrt``, ... on symbols, ``unstack``
/ ``stack`` on tuples), which gives the next state ``f(x, u)`` as ``n`` expressions; sympy
differentiates them into ``A = ∂f/∂x [n, n]`` and ``B = ∂f/∂u [n, m]``, common subexpressions
are eliminated, and the result is printed as straight-line Python over :mod:`math` and compiled
by numba into two C callables (``cfunc``, float64):

* ``step(x [n], u [m], out [n])``: ``out = f(x, u)``;
* ``step_jac(x [n], u [m], out [n], A [n, n], B [n, m])``: ``f`` and its Jacobians at once.

They are what the compiled Box-DDP (:mod:`kcpo_gym.control.compiled_ddp`) calls: its kernels
take them as first-class function values, so one cached compiled solver serves every env. No
second copy of any dynamics is written by hand: the generated source (``.source``) is derived
from ``step_fn`` on every process start (:func:`compiled_dynamics` caches it per env id for the
process). Constants print as their exact float (``repr``), so ``f`` agrees with the numpy and
torch evaluation of ``step_fn`` to round-off (the order of the floating operations may differ:
sympy folds constants and reorders sums), and ``A``, ``B`` with torch autograd likewise
(``tests/test_control_ddp_oracle.py``).

**Dynamics that only Python can evaluate** (:func:`callback_dynamics`): a physics engine
(:func:`compile_system` of an :class:`~kcpo_gym.envs.engine.EngineSystem`: its one-row
``step_one`` and its finite-difference ``jacobians``, :func:`engine_dynamics`) or any Python
callable (:func:`kcpo_gym.control.box_ddp` given a function) gets a :class:`CompiledDynamics`
too: ``step`` and ``step_jac`` are two C callables of the same signatures, compiled once per
process, that call back into Python (``numba.objmode``, about 6 µs a call). Which Python
functions they call is the calling thread's binding (:meth:`CompiledDynamics.bound`), so the
cached solver kernels take them unchanged. Such dynamics hold the GIL (``python`` is True) and
the solver runs them on one thread; an exception raised by a callback is kept (the kernel
sees NaN) and raised again by the solver when the kernel returns.

A ``step_fn`` with data-dependent Python control flow (``if x > 0``) cannot be traced by symbols
and raises ``TypeError`` naming the env.
"""

from __future__ import annotations

import contextlib
import functools
import math
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numba
import numpy as np
import sympy
from numba import cfunc, njit, types
from sympy.printing.pycode import PythonCodePrinter

from kcpo_gym.envs.system import ControlSystem

__all__ = ["CompiledDynamics", "JAC_SIGNATURE", "STEP_SIGNATURE", "SYMPY_MATH", "callback_dynamics",
           "compile_system", "compiled_dynamics", "engine_dynamics", "symbolic_dynamics"]

#: ``step(x [n], u [m], out [n])`` (float64, contiguous).
STEP_SIGNATURE = types.void(types.float64[::1], types.float64[::1], types.float64[::1])
#: ``step_jac(x [n], u [m], out [n], A [n, n], B [n, m])`` (float64, C-contiguous).
JAC_SIGNATURE = types.void(types.float64[::1], types.float64[::1], types.float64[::1],
                           types.float64[:, ::1], types.float64[:, ::1])


def _tuple_unstack(x: Sequence[Any], axis: int = -1) -> tuple[Any, ...]:
    if axis != -1:
        raise ValueError("SYMPY_MATH.unstack supports axis=-1 only")
    return tuple(x)


def _tuple_stack(xs: Sequence[Any], axis: int = -1) -> tuple[Any, ...]:
    if axis != -1:
        raise ValueError("SYMPY_MATH.stack supports axis=-1 only")
    return tuple(xs)


#: Array namespace over a tuple of sympy expressions (one system, no batch): the namespace that
#: traces a ``step_fn`` into symbols.
SYMPY_MATH = SimpleNamespace(
    sin=sympy.sin, cos=sympy.cos, atan2=sympy.atan2, tanh=sympy.tanh, exp=sympy.exp,
    sqrt=sympy.sqrt, unstack=_tuple_unstack, stack=_tuple_stack,
)


def symbolic_dynamics(system: ControlSystem) -> tuple[tuple[sympy.Symbol, ...],
                                                      tuple[sympy.Symbol, ...],
                                                      sympy.Matrix, sympy.Matrix, sympy.Matrix]:
    """``(x symbols [n], u symbols [m], f [n, 1], A [n, n], B [n, m])`` of ``system``'s
    ``step_fn`` (sympy). ``TypeError`` naming the env if it cannot be traced."""
    if system.step_fn is None or not system.differentiable:
        raise TypeError(f"{system.env_id}: no analytic step_fn to trace (a physics engine: "
                        "its compiled dynamics call back into the engine, engine_dynamics)")
    n, m = system.n_state, system.n_ctrl
    xs = sympy.symbols(f"x0:{n}", real=True)
    us = sympy.symbols(f"u0:{m}", real=True)
    try:
        out = system.step_fn(SYMPY_MATH, xs, us)
    except (TypeError, AttributeError) as exc:
        raise TypeError(f"{system.env_id}: step_fn cannot be traced with sympy symbols "
                        f"({exc}); pass its dynamics to kcpo_gym.control.box_ddp as a "
                        "Python callable") from exc
    if len(out) != n:
        raise TypeError(f"{system.env_id}: step_fn returned {len(out)} components, expected {n}")
    f = sympy.Matrix([sympy.sympify(e) for e in out])
    return xs, us, f, f.jacobian(xs), f.jacobian(us)


class _MathPrinter(PythonCodePrinter):
    """Straight-line :mod:`math` code: exact float constants, small integer powers as products."""

    def _print_Float(self, expr: sympy.Float) -> str:
        return repr(float(expr))

    def _print_Rational(self, expr: sympy.Rational) -> str:
        return repr(float(expr))

    def _print_Integer(self, expr: sympy.Integer) -> str:
        return repr(float(expr))

    def _print_Pow(self, expr: sympy.Pow, rational: bool = False) -> str:
        base, e = expr.base, expr.exp
        b = f"({self._print(base)})"
        if e.is_Integer and 1 <= abs(int(e)) <= 4:
            prod = "*".join([b] * abs(int(e)))
            return f"({prod})" if int(e) > 0 else f"(1.0/({prod}))"
        if e == sympy.S.Half:
            return f"math.sqrt{b}"
        if e == -sympy.S.Half:
            return f"(1.0/math.sqrt{b})"
        if e.is_Rational and e.q == 2 and abs(e.p) <= 7:  # b**(k/2) = sqrt(b)**k
            k = abs(int(e.p))
            prod = "*".join([f"math.sqrt{b}"] * k)
            return f"({prod})" if e.p > 0 else f"(1.0/({prod}))"
        return f"math.pow({self._print(base)}, {self._print(e)})"


def _generate_source(system: ControlSystem) -> str:
    xs, us, f, A, B = symbolic_dynamics(system)
    n, m = len(xs), len(us)
    printer = _MathPrinter({"standard": "python3"})

    def body(exprs: list[sympy.Expr], targets: list[str]) -> list[str]:
        lines = [f"    {s} = x[{i}]" for i, s in enumerate(xs)]
        lines += [f"    {s} = u[{i}]" for i, s in enumerate(us)]
        subs, reduced = sympy.cse(exprs, symbols=sympy.numbered_symbols("_c"))
        lines += [f"    {s} = {printer.doprint(e)}" for s, e in subs]
        for tgt, e in zip(targets, reduced):
            lines.append(f"    {tgt} = {printer.doprint(e)}")
        return lines

    fx = list(f)
    step = ["def step(x, u, out):"] + body(fx, [f"out[{i}]" for i in range(n)])
    jac_exprs = fx + [A[i, j] for i in range(n) for j in range(n)] + \
        [B[i, j] for i in range(n) for j in range(m)]
    targets = [f"out[{i}]" for i in range(n)] + \
        [f"A[{i}, {j}]" for i in range(n) for j in range(n)] + \
        [f"B[{i}, {j}]" for i in range(n) for j in range(m)]
    jac = ["def step_jac(x, u, out, A, B):"] + body(jac_exprs, targets)
    header = f"# generated by kcpo_gym.envs.compiled from {system.env_id}'s step_fn\n"
    return header + "\n".join(step) + "\n\n\n" + "\n".join(jac) + "\n"


@njit(cache=True)
def _eval_step(step, x, u, out):  # pragma: no cover - compiled
    for i in range(x.shape[0]):
        step(x[i], u[i], out[i])


@njit(cache=True)
def _eval_jac(step_jac, x, u, out, A, B):  # pragma: no cover - compiled
    for i in range(x.shape[0]):
        step_jac(x[i], u[i], out[i], A[i], B[i])


class Callbacks:
    """The Python side of :func:`callback_dynamics`: ``step(x [n], u [m]) -> [n]`` and
    ``step_jac(x [n], u [m]) -> (f [n], A [n, n], B [n, m])`` (numpy float64). The first
    exception a callback raises is kept in ``error`` (NaN goes back to the kernel, and every
    later call returns NaN at once) for the solver to raise again."""

    def __init__(self, step: Callable[[np.ndarray, np.ndarray], Any],
                 step_jac: Callable[[np.ndarray, np.ndarray], tuple[Any, Any, Any]]):
        self.step_fn, self.step_jac_fn = step, step_jac
        self.error: BaseException | None = None

    def step(self, x: np.ndarray, u: np.ndarray, out: np.ndarray) -> None:
        if self.error is None:
            try:
                out[:] = self.step_fn(x, u)
                return
            except BaseException as exc:  # noqa: BLE001 - raised again by the solver
                self.error = exc
        out[:] = np.nan

    def step_jac(self, x: np.ndarray, u: np.ndarray, out: np.ndarray, A: np.ndarray,
                 B: np.ndarray) -> None:
        if self.error is None:
            try:
                f, A[:, :], B[:, :] = self.step_jac_fn(x, u)
                out[:] = f
                return
            except BaseException as exc:  # noqa: BLE001 - raised again by the solver
                self.error = exc
        out[:] = np.nan
        A[:, :] = np.nan
        B[:, :] = np.nan

    def take_error(self) -> BaseException | None:
        """The kept exception (and forget it)."""
        err, self.error = self.error, None
        return err


_BOUND = threading.local()  # the calling thread's Callbacks (CompiledDynamics.bound)


def _bound_step(x: np.ndarray, u: np.ndarray, out: np.ndarray) -> None:
    _BOUND.callbacks.step(x, u, out)


def _bound_step_jac(x: np.ndarray, u: np.ndarray, out: np.ndarray, A: np.ndarray,
                    B: np.ndarray) -> None:
    _BOUND.callbacks.step_jac(x, u, out, A, B)


#: The C side of every callback dynamics: cfuncs of the kernels' signatures that call the
#: thread's bound Python callbacks (a cfunc cannot hold an ``objmode`` block itself: it calls an
#: njit function that does).
_CALLBACK_SOURCE = """\
@njit(STEP_SIGNATURE)
def _step_obj(x, u, out):
    with objmode():
        _bound_step(x, u, out)


@njit(JAC_SIGNATURE)
def _step_jac_obj(x, u, out, A, B):
    with objmode():
        _bound_step_jac(x, u, out, A, B)


def step(x, u, out):
    _step_obj(x, u, out)


def step_jac(x, u, out, A, B):
    _step_jac_obj(x, u, out, A, B)
"""


@functools.cache
def _callback_cfuncs() -> tuple[Any, Any]:
    """``(step, step_jac)``: the callback cfuncs, compiled once per process."""
    namespace: dict[str, Any] = {"njit": njit, "objmode": numba.objmode,
                                 "STEP_SIGNATURE": STEP_SIGNATURE, "JAC_SIGNATURE": JAC_SIGNATURE,
                                 "_bound_step": _bound_step, "_bound_step_jac": _bound_step_jac}
    exec(compile(_CALLBACK_SOURCE, "<kcpo_gym.envs.compiled callbacks>", "exec"), namespace)
    return (cfunc(STEP_SIGNATURE)(namespace["step"]),
            cfunc(JAC_SIGNATURE)(namespace["step_jac"]))


@dataclass(frozen=True, eq=False)
class CompiledDynamics:
    """The compiled dynamics of one system (:func:`compiled_dynamics`, :func:`callback_dynamics`).

    Attributes:
        env_id, n_state, n_ctrl: the system (for a Python callable: its name) and its dimensions.
        source: the generated Python source of ``step`` and ``step_jac``.
        step, step_jac: numba C callables (signatures :data:`STEP_SIGNATURE`,
            :data:`JAC_SIGNATURE`), the first-class function values the compiled kernels call.
        callbacks: None for generated dynamics; else the :class:`Callbacks` that ``step`` and
            ``step_jac`` call back into, while :meth:`bound`.
    """

    env_id: str
    n_state: int
    n_ctrl: int
    source: str = field(repr=False)
    step: Any = field(repr=False)
    step_jac: Any = field(repr=False)
    callbacks: Callbacks | None = field(default=None, repr=False)

    @property
    def python(self) -> bool:
        """Whether ``step``/``step_jac`` call back into Python (they hold the GIL: one thread)."""
        return self.callbacks is not None

    @contextlib.contextmanager
    def bound(self) -> Iterator[None]:
        """Bind this system's callbacks to the calling thread while the kernels run, and raise
        again the first exception a callback raised (no-op for generated dynamics)."""
        if self.callbacks is None:
            yield
            return
        before = getattr(_BOUND, "callbacks", None)
        self.callbacks.error = None
        _BOUND.callbacks = self.callbacks
        try:
            yield
        finally:
            _BOUND.callbacks = before
        err = self.callbacks.take_error()
        if err is not None:
            raise err

    def _xu(self, x: Any, u: Any) -> tuple[np.ndarray, np.ndarray]:
        xa = np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, self.n_state))
        ua = np.ascontiguousarray(np.asarray(u, dtype=np.float64).reshape(-1, self.n_ctrl))
        if xa.shape[0] != ua.shape[0]:
            raise ValueError(f"{self.env_id}: x [B, {self.n_state}] and u [B, {self.n_ctrl}] "
                             f"have different batch sizes {xa.shape[0]} and {ua.shape[0]}")
        return xa, ua

    def dynamics(self, x: Any, u: Any) -> np.ndarray:
        """``f(x [B, n], u [B, m]) -> [B, n]`` (numpy float64), through the compiled ``step``."""
        xa, ua = self._xu(x, u)
        out = np.empty_like(xa)
        with self.bound():
            _eval_step(self.step, xa, ua, out)
        return out

    def jacobians(self, x: Any, u: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(A [B, n, n], B [B, n, m])`` at ``x [B, n]``, ``u [B, m]`` through ``step_jac``."""
        xa, ua = self._xu(x, u)
        out = np.empty_like(xa)
        A = np.empty((xa.shape[0], self.n_state, self.n_state))
        B = np.empty((xa.shape[0], self.n_state, self.n_ctrl))
        with self.bound():
            _eval_jac(self.step_jac, xa, ua, out, A, B)
        return A, B


def callback_dynamics(step: Callable[[np.ndarray, np.ndarray], Any],
                      step_jac: Callable[[np.ndarray, np.ndarray], tuple[Any, Any, Any]],
                      n_state: int, n_ctrl: int, name: str) -> CompiledDynamics:
    """A :class:`CompiledDynamics` whose ``step``/``step_jac`` call the Python functions
    ``step(x [n], u [m]) -> x' [n]`` and ``step_jac(x [n], u [m]) -> (x' [n], A [n, n],
    B [n, m])`` (numpy float64 in and out; module docstring). ``name`` names the system in
    messages."""
    if not (callable(step) and callable(step_jac)):
        raise TypeError("step and step_jac must be callable")
    c_step, c_step_jac = _callback_cfuncs()
    return CompiledDynamics(name, int(n_state), int(n_ctrl), _CALLBACK_SOURCE, c_step,
                            c_step_jac, Callbacks(step, step_jac))


def engine_dynamics(sys_: Any) -> CompiledDynamics:
    """The callback :class:`CompiledDynamics` of an :class:`~kcpo_gym.envs.engine.EngineSystem`:
    ``step`` its one-row :meth:`~kcpo_gym.envs.engine.EngineSystem.step_one` (what ``env.step``
    calls; a non-finite row gives NaN, as ``dynamics``), ``step_jac`` that and its engine's
    finite-difference :meth:`~kcpo_gym.envs.engine.EngineSystem.jacobians` of the row."""
    from kcpo_gym.envs.engine import EngineSystem

    if not isinstance(sys_, EngineSystem):
        raise TypeError(f"system must be an EngineSystem, got {type(sys_).__name__}")
    n = sys_.n_state

    def step(x: np.ndarray, u: np.ndarray) -> Any:
        if not (np.isfinite(x).all() and np.isfinite(u).all()):
            return np.nan
        return sys_.step_one(tuple(x.tolist()), u.tolist())

    def step_jac(x: np.ndarray, u: np.ndarray) -> tuple[Any, Any, Any]:
        f = step(x, u)
        A, B = sys_.jacobians(x.reshape(1, n), u.reshape(1, -1))
        return f, A[0], B[0]

    return callback_dynamics(step, step_jac, n, sys_.n_ctrl, sys_.env_id)


def compile_system(sys_: ControlSystem) -> CompiledDynamics:
    """The :class:`CompiledDynamics` of a :class:`ControlSystem` (uncached;
    :func:`compiled_dynamics` caches per registered env id): generated from its ``step_fn``
    and compiled, or, for a physics engine, :func:`engine_dynamics`."""
    from kcpo_gym.envs.engine import EngineSystem

    if not isinstance(sys_, ControlSystem):
        raise TypeError(f"system must be a ControlSystem, got {type(sys_).__name__}")
    if isinstance(sys_, EngineSystem):
        return engine_dynamics(sys_)
    source = _generate_source(sys_)
    namespace: dict[str, Any] = {"math": math}
    exec(compile(source, f"<kcpo_gym.envs.compiled {sys_.env_id}>", "exec"), namespace)
    step = cfunc(STEP_SIGNATURE, error_model="numpy")(namespace["step"])
    step_jac = cfunc(JAC_SIGNATURE, error_model="numpy")(namespace["step_jac"])
    return CompiledDynamics(sys_.env_id, sys_.n_state, sys_.n_ctrl, source, step, step_jac)


@functools.cache
def _compiled(env_id: str) -> CompiledDynamics:
    from kcpo_gym.envs import system as get_system

    return compile_system(get_system(env_id))


def compiled_dynamics(env_id: str) -> CompiledDynamics:
    """The :class:`CompiledDynamics` of an env id or short name (generated and compiled, or for
    a physics engine its callbacks, once per process). ``TypeError`` for an untraceable
    ``step_fn``."""
    from kcpo_gym.envs import canonical_env_id

    return _compiled(canonical_env_id(env_id))
