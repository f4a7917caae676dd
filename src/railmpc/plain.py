"""Results as plain Python values, the only kind that reaches a writer (JSON, CSV, Parquet).

NumPy scalars (``np.int64``, ``np.bool_``, ``np.float64``) and arrays creep into results
through any reduction; ``json`` refuses the first two. :func:`plain` turns them, at any
depth of dicts, lists and tuples, into ``int``, ``bool``, ``float`` and ``list``.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def plain(x: Any, finite: bool = False) -> Any:
    """``x`` with every NumPy value as its Python equivalent; with ``finite``, every
    non-finite float as None (JSON has no NaN or infinity)."""
    if isinstance(x, dict):
        return {str(k) if isinstance(k, np.generic) else k: plain(v, finite) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [plain(v, finite) for v in x]
    if isinstance(x, np.ndarray):
        return [plain(v, finite) for v in x.tolist()]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and finite and not math.isfinite(x):
        return None
    return x


def json_text(x: Any, indent: int | None = 2) -> str:
    """``x`` as JSON text (plain values, non-finite numbers as null), ending in a newline."""
    return json.dumps(plain(x, finite=True), indent=indent) + "\n"
