"""Helpers of the model and law tests: random platform parameters (seeded, deterministic)."""

from __future__ import annotations

import numpy as np

from ssmp_ctrl.params import Platform


def random_platform(rng: np.random.Generator) -> Platform:
    """A plausible but arbitrary platform (SI), far from the paper's numbers."""
    return Platform(
        m_t=float(rng.uniform(5.0, 120.0)),
        I_p=float(rng.uniform(0.5, 40.0)),
        I_xx=float(rng.uniform(0.005, 0.5)),
        a=float(rng.uniform(0.1, 1.5)),
        b=float(rng.uniform(0.1, 1.0)),
        r=float(rng.uniform(0.05, 0.4)),
        g=9.81,
    )
