"""Independent transcriptions of the four analytic systems (equations, costs, constants), written
from their documented equations with plain Python math: the tests compare the envs, the batched
dynamics and the vector envs against these, never against the functions they call."""

import math


def ref_pendulum(x, u):
    g, m, l, dt = 10.0, 1.0, 1.0, 0.05
    th = math.atan2(x[1], x[0])
    thdot = x[2] + dt * (3 * g / (2 * l) * math.sin(th) + 3 * u[0] / (m * l * l))
    th = th + dt * thdot
    return [math.cos(th), math.sin(th), thdot]


def ref_cartpole(x, u):
    g, mc, mp, l, dt = 9.8, 1.0, 0.1, 0.5, 0.05
    M = mc + mp
    pos, vel, th, thdot = x[0], x[1], math.atan2(x[3], x[2]), x[4]
    a = (u[0] + mp * l * thdot**2 * math.sin(th)) / M
    thacc = (g * math.sin(th) - math.cos(th) * a) / (l * (4 / 3 - mp * math.cos(th) ** 2 / M))
    xacc = a - mp * l * thacc * math.cos(th) / M
    pos, vel, th, thdot = pos + dt * vel, vel + dt * xacc, th + dt * thdot, thdot + dt * thacc
    return [pos, vel, math.cos(th), math.sin(th), thdot]


def ref_reacher(x, u):
    dt = 0.05
    w1, w2 = x[2] + dt * u[0], x[3] + dt * u[1]
    return [x[0] + dt * w1, x[1] + dt * w2, w1, w2]


def ref_diffdrive(x, u):
    R, L, dt = 0.5, 1.0, 0.25
    v = R / 2 * (u[0] + u[1])
    return [x[0] + dt * v * math.cos(x[2]), x[1] + dt * v * math.sin(x[2]),
            x[2] + dt * R / L * (u[1] - u[0])]


#: env id -> (step, goal, weights, ctrl penalty, in-dist box, OOD box, n, m, dt)
REFERENCE = {
    "KCPO/Pendulum-v0": (ref_pendulum, [1, 0, 0], [1, 1, 0.1], 1e-3, (-2, 2), (-1, 1), 3, 1,
                         0.05),
    "KCPO/CartpoleSwingUp-v0": (ref_cartpole, [0, 0, 1, 0, 0], [0.1, 0.1, 1, 1, 0.1], 1e-3,
                                (-10, 10), (-5, 5), 5, 1, 0.05),
    "KCPO/Reacher-v0": (ref_reacher, [0, 0, 0, 0], [1, 1, 0.1, 0.1], 1e-3, (-1, 1), (-0.5, 0.5),
                        4, 2, 0.05),
    "KCPO/DifferentialDrive-v0": (ref_diffdrive, [5, 5, 0], [1, 1, 0.1], 1e-4, (-100, 100),
                                  (-80, 80), 3, 2, 0.25),
}
ANALYTIC_IDS = tuple(REFERENCE)


def ref_cost(x, u, goal, w, rho):
    return 0.5 * sum(wi * (xi - gi) ** 2 for xi, gi, wi in zip(x, goal, w)) + \
        0.5 * rho * sum(ui * ui for ui in u)


def ref_step(env_id, x, u, goal=None):
    """(next state, stage cost) of one system by the transcription."""
    step, g, w, rho, *_ = REFERENCE[env_id]
    goal = g if goal is None else goal
    return step(list(x), list(u)), ref_cost(list(x), list(u), list(goal), w, rho)
