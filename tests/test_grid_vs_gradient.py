"""The grid-vs-gradient benchmark's own logic: its gain sets, its cost accounting, its
resumable sections (numpy only), and its forward evaluator: the tuner's objective scored
from `run_batch`'s chunked, padded, cached rollouts (one short rollout batch; the
rollouts themselves are tested elsewhere)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "grid_vs_gradient.py"
_spec = importlib.util.spec_from_file_location("grid_vs_gradient", _PATH)
gvg = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gvg)

PD = (2.5, 2.5, 3.16, 3.16)


@pytest.mark.parametrize("factor", [1, 5, 25, 125])
def test_family_grid_size_and_structure(factor):
    rows = gvg.family_grid(35 * factor)
    assert 0.6 * 35 * factor <= len(rows) <= 1.7 * 35 * factor
    m, c, k = rows[:, 0], rows[:, 1], rows[:, 2]
    lo, hi = gvg.BOX["m_T"]
    assert np.all((m >= lo * (1 - 1e-12)) & (m <= hi * (1 + 1e-12)))
    assert np.all((c / m >= 50 - 1e-9) & (c / m <= 100 + 1e-9))
    assert np.all((k / m >= 0.05 - 1e-12) & (k / m <= 1.5 + 1e-12))
    np.testing.assert_allclose(rows[:, 3:], 10 * rows[:, :3])
    assert len(np.unique(rows, axis=0)) == len(rows)


def test_pd_cross_grid_crosses_every_row_with_every_pd_pair():
    imp = gvg.family_grid(35)[:3]
    rows = gvg.pd_cross_grid(imp, n_kp=5, n_kd=4)
    assert rows.shape == (3 * 5 * 4, 10)
    np.testing.assert_array_equal(rows[:, 6], rows[:, 7])  # K_pT = K_pR
    np.testing.assert_array_equal(rows[:, 8], rows[:, 9])  # K_dT = K_dR
    assert len(np.unique(rows[:, 6])) == 5 and len(np.unique(rows[:, 8])) == 4
    assert rows[:, 6].min() == pytest.approx(gvg.BOX["kp"][0])
    assert rows[:, 8].max() == pytest.approx(gvg.BOX["kd"][1])
    for r in imp:
        assert np.sum(np.all(rows[:, :6] == r, axis=1)) == 20


def test_random_sets_box_seed_and_fixed_pd():
    a = gvg.random_sets(500, 3, None)
    assert a.shape == (500, 10)
    np.testing.assert_array_equal(a, gvg.random_sets(500, 3, None))
    assert not np.array_equal(a, gvg.random_sets(500, 4, None))
    assert np.all((a[:, 6:8] >= 1) & (a[:, 6:8] <= 200))
    assert np.all((a[:, 8:] >= 1) & (a[:, 8:] <= 40))
    assert not np.array_equal(a[:, 6], a[:, 7])  # drawn on their own
    fixed = gvg.random_sets(50, 3, PD)
    np.testing.assert_array_equal(fixed[:, 6:], np.broadcast_to(PD, (50, 4)))
    np.testing.assert_allclose(fixed[:, 3:6], 10 * fixed[:, :3])


EVAL_DURATION = 0.3  # s: past first contact, so that the penalty is not trivial


@pytest.fixture(scope="module")
def tuner_objective(bundle):
    """The tuner's own objective of rows of GAINS at the nominal target state (base PD
    tuned, so every column of a row is a parameter), vmapped over the rows."""
    import jax
    import jax.numpy as jnp

    from diffcapture import GainSpace, TargetInitialState, TuneOptions, make_objective

    options = TuneOptions(duration=EVAL_DURATION, tune_base_pd=True)
    space = GainSpace(bundle.scenario.arms.n_arms, tune_base_pd=True)
    f = jax.jit(jax.vmap(make_objective(bundle, space, options), in_axes=(0, 0, None)))
    ics = jax.tree_util.tree_map(jnp.atleast_1d,
                                 TargetInitialState.from_scenario(bundle.scenario))

    def objective(gains):
        loss, aux = f(space.encode(gains), gains, ics)
        return {"loss": np.asarray(loss), "J": np.asarray(aux["J"]),
                "passed": np.asarray(aux["pass_fraction"]) >= 1.0}

    return options, objective


def test_evaluator_scores_the_tuner_objective_from_run_batch_chunks(bundle, tuner_objective,
                                                                    tmp_path):
    import jax

    from diffcapture import table2_grid

    options, objective = tuner_objective
    # Table 2's m_T = 10 sets 8, 11 and 14, each with its own (softer) base PD gains: their
    # commands stay inside every actuator limit over this horizon, where the tuner's
    # rollout and the sweep's take the same steps.
    t2 = table2_grid(bundle.scenario)
    rows = np.array([[t2.row(i)[g] for g in gvg.IMPEDANCE] + [f * v for v in PD]
                     for i, f in ((7, 0.7), (10, 0.8), (13, 0.9))])
    device = jax.devices()[0]
    ev = gvg.Evaluator(bundle.scenario, options, 2, device, cache_dir=tmp_path / "chunks")
    e = ev(rows)
    # run_batch's layout: two chunks of two, the last padded and the pad dropped.
    assert e["batch"] == 2 and len(e["loss"]) == len(rows)
    assert len(list((tmp_path / "chunks").rglob("chunk_*.npz"))) == 2
    ref = objective(ev.gains(rows))
    np.testing.assert_allclose(e["loss"], ref["loss"], rtol=1e-9)
    np.testing.assert_allclose(e["J"], ref["J"], rtol=1e-9)
    np.testing.assert_array_equal(e["passed"], ref["passed"])
    assert np.all(e["loss"] > e["J"])  # the target still moves (requirement 4): penalised
    # Compilation is timed apart, once per chunk size; the run time is the chunks'.
    assert set(ev.compile_s) == set(ev.batch_s) == {2}
    assert e["run_s"] >= 2 * ev.batch_s[2] > 0

    # A rerun loads every chunk from the cache: same scores, its time taken from one
    # chunk run again.
    again = gvg.Evaluator(bundle.scenario, options, 2, device, cache_dir=tmp_path / "chunks")
    e2 = again(rows)
    for k in ("loss", "J", "passed"):
        np.testing.assert_array_equal(e2[k], e[k])
    assert e2["run_s"] > 0
    assert len(list((tmp_path / "chunks").rglob("chunk_*.npz"))) == 2

    # The forward cost at a tuning batch's shape: exactly these rows in one chunk.
    assert ev.batch_seconds(rows) == ev.batch_s[3] > 0


def test_best_passing_prefers_passing_and_ignores_nan():
    loss = np.array([1.0, np.nan, 3.0, 2.0])
    J = np.array([0.5, 0.1, 2.5, 1.5])
    assert gvg.best_passing(loss, J, np.array([False, True, True, True])) == (2.0, 1.5, 3)
    assert gvg.best_passing(loss, J, np.zeros(4, bool)) == (1.0, 0.5, 0)
    obj, j, i = gvg.best_passing(np.full(2, np.nan), np.zeros(2), np.ones(2, bool))
    assert obj == math.inf and i == -1 and math.isnan(j)


def test_best_so_far_and_first_reaching():
    loss = np.array([[5.0, 9.0], [4.0, np.nan], [6.0, 3.0], [2.0, 8.0]])
    passed = np.array([[False, True], [True, True], [True, False], [True, True]])
    curve = gvg.best_so_far(loss, passed)
    np.testing.assert_array_equal(curve, [9.0, 4.0, 4.0, 2.0])
    evals = np.array([10.0, 20.0, 30.0, 40.0])
    assert gvg.first_reaching(curve, evals, 4.0) == 20.0
    assert math.isnan(gvg.first_reaching(curve, evals, 1.0))
    never = gvg.best_so_far(loss[:, :1], np.zeros((4, 1), bool))
    assert np.all(np.isinf(never))


def _start(name, curve, J=1.0):
    return {"name": name, "curve_objective": curve, "best_objective": curve[-1],
            "best_J": J, "passes": True, "tuned_gains": {"m_T": 1.0}}


def test_gradient_runs_costs_each_start_and_the_random_batch():
    section = {"space": "impedance+pd", "rollouts_per_iteration_per_start": 2.5,
               "iterations": 3, "wall_s": 7.0, "starts": [
                   _start("scenario default", [9.0, 8.0, 7.0]),
                   _start(f"{gvg.RANDOM_START} 1", [12.0, 6.0, 6.0], J=0.6),
                   _start(f"{gvg.RANDOM_START} 2", [10.0, 10.0, 5.5], J=0.55)]}
    rows = gvg.gradient_runs(section)
    assert [r["method"] for r in rows] == ["gradient: scenario default",
                                           "gradient: 2 random starts"]
    single, batch = rows
    assert single["curve_evaluations"] == [2.5, 5.0, 7.5]
    assert single["evaluations"] == 7.5 and single["best_objective"] == 7.0
    assert batch["curve_evaluations"] == [5.0, 10.0, 15.0]
    assert batch["curve_objective"] == [10.0, 6.0, 5.5]
    assert batch["best_J"] == 0.55


def test_sections_resume_without_recomputing(tmp_path):
    store = gvg.Sections(tmp_path / "s")
    assert store.run("a/b: c", lambda: {"x": 1}) == {"x": 1}

    def must_not_run():
        raise AssertionError("a finished section was computed again")

    again = gvg.Sections(tmp_path / "s")
    assert again.run("a/b: c", must_not_run) == {"x": 1}
    assert not list((tmp_path / "s").glob("*.tmp"))


def test_gradient_runs_report_a_start_that_never_passes_by_its_best_objective():
    inf = math.inf
    never = {**_start("worst Table 2 (set 7)", [inf, inf]), "best_objective": 260.0,
             "passes": False}
    section = {"space": "impedance", "rollouts_per_iteration_per_start": 1.0,
               "iterations": 2, "wall_s": 1.0, "starts": [never]}
    (row,) = gvg.gradient_runs(section)
    assert row["best_objective"] == 260.0 and row["passes"] is False


def test_gradient_runs_count_the_search_a_refinement_started_from():
    section = {"space": "impedance+pd", "rollouts_per_iteration_per_start": 4.0,
               "iterations": 2, "wall_s": 3.0, "offset_evaluations": 35,
               "starts": [_start("best of random search, 35", [4.6, 4.2])]}
    (row,) = gvg.gradient_runs(section)
    assert row["curve_evaluations"] == [39.0, 43.0] and row["evaluations"] == 43.0


def test_one_batch_splits_into_each_methods_section_at_the_batch_cost():
    shared = {"space": "impedance", "rollouts_per_iteration_per_start": 2.0,
              "iterations": 2, "wall_s": 5.0, "batch_starts": 4, "starts": [
                  _start("scenario default", [9.0, 8.0]),
                  _start(f"{gvg.RANDOM_START} 1", [12.0, 6.0]),
                  _start(f"{gvg.RANDOM_START} 2", [10.0, 7.0]),
                  _start("best of random search, 35", [4.6, 4.2])]}
    parts = gvg.split_gradient_section(shared, {
        "impedance/gradient": {"starts": ["scenario default"]},
        "impedance/gradient, 2 random starts": {
            "starts": [f"{gvg.RANDOM_START} 1", f"{gvg.RANDOM_START} 2"]},
        "impedance/gradient from random 35": {
            "starts": ["best of random search, 35"], "offset_evaluations": 35}})
    named, multi, hybrid = (gvg.gradient_runs(parts[k])
                            for k in ("impedance/gradient",
                                      "impedance/gradient, 2 random starts",
                                      "impedance/gradient from random 35"))
    assert [r["method"] for r in named] == ["gradient: scenario default"]
    assert named[0]["curve_evaluations"] == [2.0, 4.0]
    assert multi[0]["curve_evaluations"] == [4.0, 8.0]
    assert multi[0]["curve_objective"] == [10.0, 6.0]
    assert hybrid[0]["curve_evaluations"] == [37.0, 39.0]
    assert all(p["batch_starts"] == 4 and p["wall_s"] == 5.0 and p["shared_batch"]
               for p in parts.values())
    assert "offset_evaluations" not in parts["impedance/gradient"]
