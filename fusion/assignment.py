"""`linear_sum_assignment`: scipy's, imported on first use.

Importing `scipy.optimize` costs about 0.5 s of CPU (it loads linprog, the FFT and sparse linear algebra with it);
at module level it sat on the live appliance's way to its first fused frame set, which needs no assignment.
NOT here: what the costs mean (the callers: `fusion.subsystem`, `fusion.nview.gating`, `fusion.nview.births`).
"""

from __future__ import annotations

import sys

import numpy as np
from numpy.typing import ArrayLike, NDArray


def linear_sum_assignment(cost: ArrayLike) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """`scipy.optimize.linear_sum_assignment(cost)`: the assigned rows (ascending) and their columns."""
    from scipy.optimize import linear_sum_assignment as solve

    rows, cols = solve(cost)
    return rows, cols


def load() -> None:
    """Import the solver now (the live appliance's start, while its cameras open), not at the first assignment."""
    import scipy.optimize  # noqa: F401


def loaded() -> bool:
    """The solver is imported (`load` done, or a first assignment made)."""
    return "scipy.optimize" in sys.modules
