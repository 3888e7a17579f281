"""Tolerances for a recomputation on this machine against numbers stored on another CPU.

Bit for bit stays the rule within one process and one machine (a test that recomputes what the
same run produced compares exactly or at float round-off of the operation). Numbers published
from another machine (``references.json``, the shipped datasets, the zoo's metrics) differ in
the last bits: numpy's transcendental functions and BLAS kernels are chosen per CPU, and a
physics engine's 100-step episode carries that difference forward.

Measured (``tests/test_leaderboard.py::test_references_are_published_and_ordered``'s cheap
references recomputed from the test starts): the analytic envs reproduce the published costs to
<= 1.7e-14 relative (most bit for bit); the pymunk cart-pole's feedback controller, a 100-step
physics-engine episode, to 1.50e-12 relative on both an AMD EPYC family 23 model 49 and an AMD
EPYC family 25 model 1 (the published file came from a third CPU). 1e-9 leaves a margin of about
700 and still catches any change of a definition, which moves a mean cost by far more.
"""

#: relative tolerance of a closed-loop cost (an episode of up to 100 steps) recomputed here
#: against one published from another CPU
CROSS_CPU_RTOL = 1e-9
#: absolute tolerance of one float64 dynamics step recomputed from stored states (a few ulps
#: of states of order 1-100; measured <= 5.6e-16 on the pymunk cart-pole)
CROSS_CPU_STEP_ATOL = 1e-12
