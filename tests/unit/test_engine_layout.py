"""Index maps, shift maps and CSC patterns of the transcription (built once, used by every tick)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sps

import rti_tube as rt

from engine_problems import H_TM, X0_TM, two_mass_p2, two_mass_p3, two_mass_reference
from rti_tube.control.rti import RTIController
from rti_tube.qp.assembly import QPAssembler
from rti_tube.qp.pattern import build_csc_pattern
from rti_tube.transcription.layout import RowLayout, VariableLayout
from rti_tube.transcription.problems import FeedforwardProblem, Reference
from rti_tube.transcription.transcribe import transcribe


@pytest.mark.parametrize("hold, substeps", [("zoh", 1), ("foh", 1), ("zoh", 3), ("foh", 2)])
def test_p3_block_has_4n_2m_4_variables_plus_the_held_input_and_substeps(two_mass, hold, substeps):
    """eq. (51): 4n + 2m + 4 = 14; the zero-order hold adds ddq_left (n), each sub-step 4n more (T1)."""
    tr = transcribe(two_mass_p3(two_mass.design, N=7, input_hold=hold, substeps=substeps))
    n, m = two_mass.model.n, two_mass.model.m
    extra = (n if hold == "zoh" else 0) + 4 * n * (substeps - 1)
    assert tr.var.block == 4 * n + 2 * m + 4 + extra
    assert tr.var.size == 7 * tr.var.block
    assert ("ddq_left" in tr.var) == (hold == "zoh") and ("q_sub" in tr.var) == (substeps > 1)
    # every variable index appears exactly once across kinds
    allidx = np.concatenate([tr.var.index(k).ravel() for k, _ in tr.var.kinds])
    assert np.array_equal(np.sort(allidx), np.arange(tr.var.size))
    # the held input's rows: eq. (8) with the previous input at nodes 1..N-1, node 0 pinned
    rows = tr.nlp.rows
    if hold == "zoh":
        assert rows.kinds["c_mot_left"].instance_node.tolist() == list(range(1, 7))
        assert rows.kinds["left_init"].count == 1
    assert rows.kinds["gen_alpha"].size == 3 * n * substeps


def _dof(tr, rng) -> int:
    """Variables minus the rank of the equality rows (lo == hi), Jacobian at a random point."""
    J = tr.nlp.constraints(rng.normal(size=tr.nlp.n_var), jac=True)[1]
    return tr.nlp.n_var - int(np.linalg.matrix_rank(J[tr.nlp.lo == tr.nlp.hi]))


@pytest.mark.parametrize("hold, substeps", [("zoh", 1), ("foh", 1), ("zoh", 2), ("foh", 3)])
def test_degrees_of_freedom_do_not_depend_on_the_hold_or_substeps(two_mass, rng, hold, substeps):
    """paper-errata 10 item 4: P3 has N(m+1) - m, P1 with a free initial state N m + 2n - m (hard terminal)."""
    n, m, N = two_mass.model.n, two_mass.model.m, 5
    kw = dict(input_hold=hold, substeps=substeps)
    ref = Reference(two_mass_reference().values[:N], h=H_TM)
    p1 = transcribe(FeedforwardProblem(model=two_mass.model, reference=ref, x0=X0_TM, **kw))
    p1.set_state(X0_TM)
    assert _dof(p1, rng) == N * m - m
    p1.release_state()
    assert _dof(p1, rng) == N * m + 2 * n - m
    p2 = transcribe(two_mass_p2(two_mass.model, N=N, **kw))
    p2.set_state(X0_TM)
    assert _dof(p2, rng) == N * m - m
    p3 = transcribe(two_mass_p3(two_mass.design, N=N, **kw))
    p3.set_state(X0_TM)
    p3.set_tube_width(1.0)
    assert _dof(p3, rng) == N * (m + 1) - m


def test_row_layout_covers_every_row_once_and_interleaves_by_node():
    rl = RowLayout([("a", 2, [0, 1, 2]), ("b", 1, [0, 1]), ("c", 3, [2])])
    allr = np.concatenate([rl.index(k).ravel() for k in ("a", "b", "c")])
    assert np.array_equal(np.sort(allr), np.arange(rl.size))
    kinds = rl.kind_of()
    assert kinds[:3] == ["a", "a", "b"]  # node 0 first
    assert rl.index("c")[0, 0] > rl.index("a")[1, 1]


def test_shift_maps():
    vl = VariableLayout([("q", 2), ("u", 1)], 4)
    src = vl.shift_map()
    assert np.array_equal(src[:3], np.arange(3, 6))  # node 0 <- node 1
    assert np.array_equal(src[-3:], np.arange(9, 12))  # last node kept
    rl = RowLayout([("dyn", 2, [0, 1, 2]), ("init", 1, [0])])
    s = rl.shift_map()
    assert np.array_equal(s[rl.index("dyn")[0]], rl.index("dyn")[1])
    assert np.all(s[rl.index("dyn")[2]] == -1)  # no successor: dual reset
    assert s[rl.index("init")[0, 0]] == rl.index("init")[0, 0]
    with pytest.raises(ValueError, match="N"):
        VariableLayout([("q", 1)], 1)


def test_csc_pattern_positions(rng):
    rows = rng.integers(0, 7, size=40)
    cols = rng.integers(0, 5, size=40)
    pat, pos = build_csc_pattern(7, 5, rows, cols)
    vals = rng.normal(size=40)
    data = np.zeros(pat.nnz)
    np.add.at(data, pos, vals)
    dense = np.zeros((7, 5))
    np.add.at(dense, (rows, cols), vals)
    M = pat.matrix(data)
    assert isinstance(M, sps.csc_matrix)
    np.testing.assert_allclose(M.toarray(), dense)
    assert pat.nnz == len({(r, c) for r, c in zip(rows, cols)})


def test_pattern_is_fixed_across_linearizations(two_mass, rng):
    tr = transcribe(two_mass_p3(two_mass.design, N=6))
    tr.set_state(X0_TM)
    x = tr.guess(X0_TM, np.full((6, 1), 7.0))
    asm = QPAssembler(tr.nlp)
    asm.calibrate(x)
    indptr, indices = asm.A.indptr.copy(), asm.A.indices.copy()
    data_id = id(asm.A_data)
    asm.linearize(x + 0.01 * rng.normal(size=x.shape))
    assert np.array_equal(asm.A.indptr, indptr) and np.array_equal(asm.A.indices, indices)
    assert id(asm.A_data) == data_id and np.shares_memory(asm.A.data, asm.A_data)  # values written in place


def test_carried_pseudo_acceleration_keeps_the_shifted_plan_consistent(two_mass):
    prob = dataclasses.replace(two_mass_p3(two_mass.design, N=12), pseudo_acceleration="carry")
    ctrl = RTIController(prob)
    ctrl.reset(X0_TM, 0.0, U=np.full((12, 1), 7.0))
    ctrl.feedback(X0_TM, 0.0)
    plan = ctrl.plan.copy()
    ctrl.prepare(H_TM)
    ra = ctrl.tr.nlp.rows.index("a_init")[0]
    a1 = ctrl.tr.node_values(plan, "a")[1] - ctrl.tr.node_values(plan, "ddq")[1]
    np.testing.assert_allclose(ctrl.tr.nlp.lo[ra], a1)
    np.testing.assert_allclose(ctrl.tr.nlp.hi[ra], a1)
    ctrl.reset(X0_TM, 0.0)  # a reset goes back to a_0 = ddq_0 (A2)
    assert np.all(ctrl.tr.nlp.lo[ra] == 0.0) and np.all(ctrl.tr.nlp.hi[ra] == 0.0)


def test_prepare_after_skipped_ticks_shifts_by_the_elapsed_ticks(two_mass):
    ctrl = RTIController(two_mass_p3(two_mass.design, N=12))
    ctrl.reset(X0_TM, 0.0, U=np.full((12, 1), 7.0))
    ctrl.feedback(X0_TM, 0.0)
    plan = ctrl.plan.copy()
    ctrl.prepare(3 * H_TM)  # ticks 1 and 2 were skipped
    u_plan = ctrl.tr.node_values(plan, "u")[:, 0]
    u_bar = ctrl.tr.node_values(ctrl._xbar, "u")[:, 0]
    np.testing.assert_array_equal(u_bar[:-3], u_plan[3:])
    np.testing.assert_array_equal(u_bar[-3:], u_plan[-1])
    ctrl.feedback(X0_TM, 3 * H_TM)
    with pytest.raises(rt.UsageError, match="time went back"):   # a wrong call order (step() serves it: BAD_TIME)
        ctrl.prepare(H_TM)
    u = ctrl.u.copy()
    assert np.array_equal(ctrl.step(X0_TM, H_TM), u) and ctrl.status is rt.RTIStatus.BAD_TIME


@pytest.mark.parametrize("hold, substeps", [("zoh", 1), ("zoh", 2), ("foh", 1)])
def test_shifted_plan_keeps_its_dynamics_up_to_the_kept_last_node(two_mass, hold, substeps):
    """T2 with the held input: the primal shift moves every per-node kind (ddq_left, interior points)
    with its node, so the shifted plan satisfies eq. (8) and (11)-(13) on every interval but the last
    (whose right node is the kept copy); the dual shift maps each interval-row instance to its successor."""
    N = 8
    tr = transcribe(two_mass_p3(two_mass.design, N=N, input_hold=hold, substeps=substeps))
    tr.set_state(X0_TM)
    x = tr.guess(X0_TM, np.linspace(5.0, 9.0, N)[:, None])
    xs = x[tr.var.shift_map()]
    g = tr.nlp.constraints(xs)[0]
    g0 = tr.nlp.constraints(x)[0]
    rows = tr.nlp.rows
    for kind in [k for k in ("c_mot", "c_mot_left", "c_mot_sub", "gen_alpha") if k in rows]:
        idx = rows.index(kind)
        np.testing.assert_allclose(g[idx[:-1]], g0[idx[1:]], rtol=0, atol=1e-12)  # instance i <- i + 1
        assert np.max(np.abs(g[idx[:-1]])) < 1e-9                                # consistent shifted plan
    src = rows.shift_map()
    for kind in [k for k in ("c_mot_left", "c_mot_sub", "gen_alpha") if k in rows]:
        idx = rows.index(kind)
        np.testing.assert_array_equal(src[idx[:-1]], idx[1:])
        assert np.all(src[idx[-1]] == -1)
