"""JSON-ready values (the CLI's `--json` objects, experiment tables)."""
from __future__ import annotations

import numpy as np


def jsonable(x):
    """Lists, floats, ints, bools and strings only; NaN and inf become None (JSON has
    neither)."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [jsonable(v) for v in (x.tolist() if isinstance(x, np.ndarray) else x)]
    if isinstance(x, str) or x is None:
        return x
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    x = float(x)
    return x if np.isfinite(x) else None
