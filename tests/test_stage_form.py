"""The stage-by-stage rewrite of the nonconvex NLP (benchmarks/stage_form.py) is the same
problem: the same objective and constraints at every point where the copies agree, and
gap rows that tie every copy to its original."""

from __future__ import annotations

import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from scipy import sparse
from scipy.sparse import csgraph

from railmpc import load_scenario
from railmpc.scenario import build

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from stage_form import node_of, stage_form


@pytest.mark.parametrize("last_controls", [True, False])
def test_stage_form_is_the_same_nlp(last_controls: bool) -> None:
    # TP2: rate-limited actuators, so the time region's rows reach back a node (the first-
    # order hold starts each period from the previous command) and a variable is carried
    f = build(load_scenario("thesis-tp2-min-energy-short")).controller.formulation
    sol = f.prepare(f.min_tau_intervals)
    oracle = sol.solver.oracle()
    x, p = ca.SX.sym("x", sol.nx), ca.SX.sym("p", oracle.size1_in(1))
    out = oracle(x=x, p=p)
    n_cc = sol.layout["s"].stop - sol.layout["s"].start - sol.n_tau - 1
    form = stage_form(x, p, out["f"], out["g"], node_of(sol.layout, n_cc), last_controls)
    st = form.structure
    assert len(st["nx"]) == len(st["nu"]) == len(st["ng"]) == st["N"] + 1 == sol.n_tau + n_cc + 1
    assert last_controls or st["nu"][-1] == 0
    assert max(st["nx"]) < 12  # a state per stage, not a copy of the horizon
    rng = np.random.default_rng(0)
    lifted = ca.Function("lifted", [form.nlp["x"], p], [form.nlp["f"], form.nlp["g"]])
    xv, pv = rng.uniform(0.5, 2.0, sol.nx), rng.uniform(0.5, 2.0, oracle.size1_in(1))
    fo, go = (np.asarray(a).ravel() for a in oracle(xv, pv)[:2])
    X = xv[form.copy_of]
    fl, gl = (np.asarray(a).ravel() for a in lifted(X, pv))
    assert fl[0] == pytest.approx(fo[0], rel=1e-12)
    gap = form.row_of < 0
    assert np.all(gl[gap] == 0.0)
    np.testing.assert_allclose(gl[~gap], go[form.row_of[~gap]], rtol=1e-12, atol=1e-12)
    assert np.array_equal(np.sort(form.row_of[~gap]), np.arange(go.size))  # every row once
    np.testing.assert_array_equal(X[form.primary], xv)
    # the gap rows tie every copy to its original: each is x_a - x_b, and the copies they
    # connect are those of one variable, with its own copy among them
    jac = ca.Function("gap_jacobian", [form.nlp["x"], p], [ca.jacobian(form.nlp["g"], form.nlp["x"])])
    J = sparse.csr_matrix(jac(X, pv).sparse())[np.flatnonzero(gap)]
    assert np.all(np.diff(J.indptr) == 2) and set(np.unique(J.data)) == {-1.0, 1.0}
    pairs = J.indices.reshape(-1, 2)  # the two columns of each row
    graph = sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(X.size, X.size))
    n, label = csgraph.connected_components(graph, directed=False)
    for c in range(n):
        members = np.flatnonzero(label == c)
        assert np.unique(form.copy_of[members]).size == 1
        assert np.isin(members, form.primary).sum() == 1
