"""kcpo-gym: constrained-control environments, exact box-constrained solvers, expert datasets."""

__version__ = "0.1.0"
