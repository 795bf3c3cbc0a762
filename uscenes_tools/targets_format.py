"""The ``uscenes-targets`` format: what a grid cell's code means (one definition).

Writer (``raycast``, ``store``), validator, QA and the model's metrics all read the codes
from here, so a change of encoding is made in one place.
"""

from __future__ import annotations

import numpy as np

# Grid cell states of the targets: never observed, observed free (a ray crossed it before its
# return), occupied (a return fell in it; occupied wins over free).
UNKNOWN, FREE, OCCUPIED = 0, 1, 2
CODES = {"unknown": UNKNOWN, "free": FREE, "occupied": OCCUPIED}


def encode_cells(occupied: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """(..., X, Y) uint8 codes of cells from the occupied and observed (occupied or free) masks."""
    codes = np.where(observed, FREE, UNKNOWN).astype(np.uint8)
    codes[np.asarray(occupied, dtype=bool)] = OCCUPIED
    return codes
