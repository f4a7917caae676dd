"""The nonconvex NLP of ``formulations/nonconvex/build.py`` rewritten stage by stage, for
the structure-exploiting solvers (fatrop, HPIPM inside an SQP) of
``nonconvex_solvers.py --shadow``.

Those solvers need an optimal control problem: variables ``x_0, u_0, x_1, u_1, ...,
x_N, u_N``; constraints stage by stage, each stage's first rows closing the gap to the
next states (``x_{k+1} = f_k(x_k, u_k)``), the rest depending on ``x_k, u_k`` only; and an
objective that is a sum of stage terms. The NLP as built has neither: its rows couple
neighbouring nodes implicitly (the trapezoidal rule), and its global variables (the
trip-time scale, the arrival's slacks) enter every stage. The rewrite is mechanical:

- every variable belongs to a node (``NODE_OF``) or is global;
- a row or objective term touching nodes ``j..k+1`` belongs to stage ``k`` (one node
  only: that node's stage; none: stage 0);
- a variable of node ``k+1`` used in stage ``k`` is a state of node ``k+1``: stage ``k``
  holds a copy of it among its controls, and the gap row makes the state equal to it;
- a variable of an earlier node used in stage ``k`` is carried there as a state
  (``x_{m+1} = x_m``), and the global variables are carried through every stage.

Each variable of the rewritten NLP is a copy of one of the original's, so a start and
bounds map over by indexing (``copy_of``), and a solution maps back through each
original variable's own copy (``primary``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

# the layout's variables: "global", or the node of entry i as (offset into the nodes)
NODE_OF: dict[str, str] = {
    **dict.fromkeys(("h", "late", "early", "over", "under", "comfort", "lam", "pp_slack"), "global"),
    # s and v per node; u per time-region step (node j to j + 1); the slacks of the
    # committed nodes' limits; the control change per interval (time, then tau region)
    **dict.fromkeys(("s", "v", "u", "vover", "d"), "from the first node"),
    # per tau node (F, e, res) or tau interval (rres)
    **dict.fromkeys(("F", "e", "res", "rres"), "from the first tau node"),
}
GLOBAL = -1


def node_of(layout: dict[str, slice], n_cc: int) -> np.ndarray:
    """The node of each variable of ``layout`` (GLOBAL for the global ones)."""
    node = np.full(max(s.stop for s in layout.values()), -2)
    for name, where in layout.items():
        if name not in NODE_OF:
            raise KeyError(f"stage_form.NODE_OF does not know the NLP's variable {name!r}")
        n = where.stop - where.start
        kind = NODE_OF[name]
        node[where] = GLOBAL if kind == "global" else np.arange(n) + (n_cc if kind == "from the first tau node" else 0)
    return node


def _terms(e: ca.SX, scale: float = 1.0) -> list[tuple[float, ca.SX]]:
    """``e`` split into scaled terms of its sums (constant factors taken out)."""
    if e.is_op(ca.OP_ADD):
        return _terms(e.dep(0), scale) + _terms(e.dep(1), scale)
    if e.is_op(ca.OP_SUB):
        return _terms(e.dep(0), scale) + _terms(e.dep(1), -scale)
    if e.is_op(ca.OP_NEG):
        return _terms(e.dep(0), -scale)
    if e.is_op(ca.OP_MUL):
        a, b = e.dep(0), e.dep(1)
        if a.is_constant():
            return _terms(b, scale * float(a))
        if b.is_constant():
            return _terms(a, scale * float(b))
    return [(scale, e)]


def _columns(rows: ca.SX, x: ca.SX) -> list[np.ndarray]:
    """The variables each row of ``rows`` depends on."""
    t = ca.jacobian(rows, x).sparsity().T
    colind, row = t.colind(), t.row()
    return [np.array(row[colind[i] : colind[i + 1]], dtype=int) for i in range(rows.numel())]


def _stage(cols: np.ndarray, node: np.ndarray) -> int:
    nodes = node[cols]
    nodes = nodes[nodes >= 0]
    if nodes.size == 0:
        return 0
    hi, lo = int(nodes.max()), int(nodes.min())
    return hi - 1 if hi > lo else hi


@dataclass
class StageForm:
    """The rewritten NLP (``nlp`` for ``ca.nlpsol``), its stage structure (``structure``:
    N, nx, nu, ng as fatrop and HPIPM take them), and the maps between the two."""

    nlp: dict[str, Any]
    structure: dict[str, Any]
    copy_of: np.ndarray  # the original variable each new one copies
    primary: np.ndarray  # each original variable's own copy
    row_of: np.ndarray  # the original row of each new row (-1: a gap row, = 0)

    def inputs(self, x0: Any, lbx: Any, ubx: Any, lbg: Any, ubg: Any) -> dict[str, np.ndarray]:
        """The original problem's start and bounds, for the rewritten one."""
        c, r = self.copy_of, self.row_of
        lbg, ubg = (np.asarray(a, dtype=float).ravel() for a in (lbg, ubg))
        return {
            "x0": np.asarray(x0, dtype=float).ravel()[c],
            "lbx": np.asarray(lbx, dtype=float).ravel()[c],
            "ubx": np.asarray(ubx, dtype=float).ravel()[c],
            "lbg": np.where(r < 0, 0.0, lbg[np.maximum(r, 0)]),
            "ubg": np.where(r < 0, 0.0, ubg[np.maximum(r, 0)]),
        }


def stage_form(x: ca.SX, p: ca.SX, f: ca.SX, g: ca.SX, node: np.ndarray, last_controls: bool = True) -> StageForm:
    """The NLP ``min f(x, p) s.t. g(x, p)`` stage by stage, ``node`` the node of each entry
    of ``x``; without ``last_controls`` the last node's variables are all states (HPIPM
    has no controls at the last stage)."""
    nx, n_nodes = x.numel(), int(node.max()) + 1
    terms = _terms(f)
    gcols, tcols = _columns(g, x), _columns(ca.vertcat(*[t for _, t in terms]), x)
    gstage, tstage = [_stage(c, node) for c in gcols], [_stage(c, node) for c in tcols]
    # the variables each node's states hold (its own, carried ones); globals everywhere
    held: list[set[int]] = [set() for _ in range(n_nodes)]
    for cols, k in [*zip(gcols, gstage, strict=True), *zip(tcols, tstage, strict=True)]:
        for i in cols[node[cols] >= 0]:
            j = int(node[i])
            if j > k + 1:
                raise ValueError(f"a row of stage {k} reaches node {j}")
            # node k + 1's own variable: its state; an earlier node's: carried to node k
            for m in [j] if j == k + 1 else range(j + 1, k + 1):
                held[m].add(int(i))
    if not last_controls:
        held[-1] |= {int(i) for i in np.flatnonzero(node == n_nodes - 1)}
    glob = [int(i) for i in np.flatnonzero(node == GLOBAL)]
    xs, us, see, copy_of = [], [], [], []
    primary = np.full(nx, -1)
    for k in range(n_nodes):
        xk = sorted(held[k]) + glob
        own = [int(i) for i in np.flatnonzero(node == k) if int(i) not in held[k]]
        ahead = sorted(i for i in held[k + 1] if node[i] == k + 1) if k + 1 < n_nodes else []
        X, U = ca.SX.sym(f"x{k}", len(xk)), ca.SX.sym(f"u{k}", len(own) + len(ahead))
        start = len(copy_of)
        for a, i in enumerate(xk):
            if node[i] == k or (node[i] == GLOBAL and k == 0):
                primary[i] = start + a
        for a, i in enumerate(own):
            primary[i] = start + len(xk) + a
        copy_of += xk + own + ahead
        # stage k's view of the variables: its states, its controls, the next states' copies
        view = {i: X[a] for a, i in enumerate(xk)} | {i: U[a] for a, i in enumerate(own + ahead)}
        xs.append((X, xk))
        us.append(U)
        see.append(view)
    rows: list[ca.SX] = []
    row_of: list[int] = []
    ng = []
    for k in range(n_nodes):
        if k + 1 < n_nodes:
            X1, x1 = xs[k + 1]
            rows += [X1[a] - see[k][i] for a, i in enumerate(x1)]
            row_of += [-1] * len(x1)
        mine = [r for r, s in enumerate(gstage) if s == k]
        ng.append(len(mine))
        if mine:
            rows.append(_seen(ca.vertcat(*[g[r] for r in mine]), x, see[k]))
            row_of += mine
    parts = []
    for k in range(n_nodes):
        mine = [a for a, s in enumerate(tstage) if s == k]
        if mine:
            parts.append(_seen(sum(terms[a][0] * terms[a][1] for a in mine), x, see[k]))
    X_all = ca.vertcat(*[v for X, U in zip((X for X, _ in xs), us, strict=True) for v in (X, U)])
    assert (primary >= 0).all()
    structure = {"N": n_nodes - 1, "nx": [X.numel() for X, _ in xs], "nu": [U.numel() for U in us], "ng": ng}
    nlp = {"x": X_all, "p": p, "f": sum(parts), "g": ca.vertcat(*rows)}
    return StageForm(nlp, structure, np.array(copy_of), primary, np.array(row_of))


def _seen(e: ca.SX, x: ca.SX, view: dict[int, ca.SX]) -> ca.SX:
    """``e`` with the original variables replaced by their copies in one stage."""
    return ca.substitute(e, ca.vertcat(*[x[i] for i in view]), ca.vertcat(*view.values()))
