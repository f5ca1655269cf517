"""Small shared type aliases."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

Actor = Callable[[int, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""actor(t, X_t: [N, dX], O_t: [N, dO], noise_t: [N, dU] standard normal) -> U_t: [N, dU]."""
