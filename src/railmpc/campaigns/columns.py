"""A campaign's table as NumPy columns, for summaries computed a column at a time: numbers
as floats (NaN where missing), text as strings ('' where missing), and groups of rows as
index arrays."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import pyarrow as pa


class Columns:
    """Named columns of one length; ``take`` selects rows by an index array."""

    def __init__(self, arrays: dict[str, np.ndarray], n: int, flags: frozenset[str] = frozenset()) -> None:
        self._arrays = arrays
        self.n = n
        self._flags = flags  # boolean columns (numbers 0/1 here, true/false as keys)

    @classmethod
    def of(cls, table: pa.Table | None) -> Columns:
        if table is None:
            return cls({}, 0)
        arrays: dict[str, np.ndarray] = {}
        flags = frozenset(n for n in table.column_names if pa.types.is_boolean(table.column(n).type))
        for name in table.column_names:
            col = table.column(name)
            typ = col.type
            if pa.types.is_integer(typ) or pa.types.is_floating(typ) or pa.types.is_boolean(typ):
                arrays[name] = col.cast(pa.float64()).fill_null(np.nan).to_numpy()
            else:
                arrays[name] = np.array([("" if v is None else str(v)) for v in col.to_pylist()], dtype=object)
        return cls(arrays, table.num_rows, flags)

    @classmethod
    def of_rows(cls, rows: Sequence[dict[str, Any]]) -> Columns:
        """From row dicts (a few rows; tests and small campaigns)."""
        from railmpc.campaigns.dataset import _kind_of_values

        names = list(dict.fromkeys(k for r in rows for k in r))
        arrays = {}
        for name in names:
            vals = [r.get(name) for r in rows]
            if _kind_of_values(vals) == pa.string():
                arrays[name] = np.array(["" if v is None else str(v) for v in vals], dtype=object)
            else:
                arrays[name] = np.array([np.nan if v is None else float(v) for v in vals], dtype=float)
        return cls(arrays, len(rows))

    def __len__(self) -> int:
        return self.n

    def __contains__(self, name: str) -> bool:
        return name in self._arrays

    def is_number(self, name: str) -> bool:
        return name in self._arrays and self._arrays[name].dtype != object

    def num(self, name: str) -> np.ndarray:
        """The column as floats (all NaN if it is missing or text)."""
        a = self._arrays.get(name)
        return a if a is not None and a.dtype != object else np.full(self.n, np.nan)

    def text(self, name: str) -> np.ndarray:
        """The column as strings (all '' if missing; numbers by their text)."""
        a = self._arrays.get(name)
        if a is None:
            return np.full(self.n, "", dtype=object)
        return a if a.dtype == object else np.array([f"{v:g}" if np.isfinite(v) else "" for v in a], dtype=object)

    def key(self, name: str) -> np.ndarray:
        """The column as group keys: numbers as floats, flags and text as text."""
        a = self._arrays.get(name, np.full(self.n, "", dtype=object))
        if name in self._flags:
            return np.array(["" if np.isnan(v) else ("true" if v else "false") for v in a], dtype=object)
        return a

    def take(self, idx: np.ndarray) -> Columns:
        return Columns({k: v[idx] for k, v in self._arrays.items()}, int(np.size(idx)), self._flags)

    def where(self, mask: np.ndarray) -> Columns:
        return self.take(np.flatnonzero(mask))

    def finished(self) -> Columns:
        """The rows of runs that did not raise."""
        return self.where(self.text("status") != "error")

    def groups(self, names: Sequence[str], order: str = "first") -> Iterator[tuple[tuple[Any, ...], np.ndarray]]:
        """(key, row indices) per distinct combination of ``names``: in the order each first
        appears (``order = "first"``) or sorted by key text (``"sorted"``)."""
        if not names:
            yield (), np.arange(self.n)
            return
        codes = np.zeros(self.n, dtype=np.int64)
        keys: list[np.ndarray] = []
        for name in names:
            col = self.key(name)
            uniq, inv = np.unique(col.astype(str) if col.dtype == object else col, return_inverse=True)
            inv = inv.reshape(-1)
            keys.append(col)
            codes = np.unique(codes * (uniq.size + 1) + inv, return_inverse=True)[1].reshape(-1)
        uniq_codes, first, inv = np.unique(codes, return_index=True, return_inverse=True)
        inv = inv.reshape(-1)
        order_of = np.argsort(first) if order == "first" else np.arange(uniq_codes.size)
        members = np.argsort(inv, kind="stable")
        bounds = np.searchsorted(inv[members], np.arange(uniq_codes.size + 1))
        found = []
        for g in order_of:
            idx = members[bounds[g] : bounds[g + 1]]
            key = tuple(_plain(k[idx[0]]) for k in keys)
            found.append((key, idx))
        if order == "sorted":
            found.sort(key=lambda kv: str(kv[0]))
        yield from found


def _plain(v: Any) -> Any:
    return float(v) if isinstance(v, np.floating) else v
