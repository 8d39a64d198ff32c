"""Grid search and applicability maps (grids, batch, sweep, reports.sweeps, cli.grid and
cli.range).

Rollouts here are 0.2 s long (200 steps), so no verdict is expected to pass; the tests
check the data, the parsing, the chunked resumable execution, sharding and the output
layouts. Every simulation in this module (but the sharded subprocess) uses one compiled
shape, a chunk of two environments of 0.2 s.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from diffcapture import Scenario, cli
from diffcapture.batch import ChunkLayout, IncompleteSweep, run_batch
from diffcapture.progress import ProgressBar
from diffcapture.signals import SIGNAL_INDEX
from diffcapture.conditions import (TABLE3_RATES_DEG_S, TABLE3_SPEEDS_CM_S, table3_layout,
                                    target_states)
from diffcapture.errors import (EmptyRangeError, InvalidGainError, NegativeGainError,
                                UnknownColumnError)
from diffcapture.envelope import layout_feasible
from diffcapture.evaluation import evaluate
from diffcapture.gains_io import (GAIN_COLUMNS, gains_batch, gains_toml_text,
                                  load_gains_row, scenario_with_gains, tables_from_row)
from diffcapture.grids import (GainGrid, grid_csv_text, grid_from_csv_text,
                               grid_from_toml_data, load_grid, table2_grid)
from diffcapture.reports.sweeps import write_applicability_outputs, write_grid_outputs
from diffcapture.sweep import GridResult, run_applicability, run_grid

DURATION = 0.2  # s
MAX_BATCH = 2
REPO = Path(__file__).resolve().parent.parent

# Table 2 as printed: four row groups of m_T and c/m, seven k/m ratios each, rotational
# gains ten times the translational ones.
K_RATIOS = (0.05, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5)
GROUPS = ((2.5, 50), (10, 50), (100, 50), (100, 100), (200, 50))


def test_table2_has_the_papers_35_sets():
    g = table2_grid()
    assert len(g) == 35
    m = np.repeat([m for m, _ in GROUPS], 7)
    c = np.repeat([m * r for m, r in GROUPS], 7)
    k = np.concatenate([[m * r for r in K_RATIOS] for m, _ in GROUPS])
    # k_T of the m_T = 200 group is 10, 50, 100, ...: the paper's own values, which its
    # m:c:k column labels 0.05, 0.25, ...
    # The CSV's decimal values against products of the same decimals: each side is at
    # most two float64 roundings (1.1e-16 relative each) from the exact value, so 1e-12
    # (relative, or absolute on values of at most 200) bounds them.
    np.testing.assert_allclose(g.columns["m_T"], m, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g.columns["c_T"], c, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g.columns["k_T"], k, rtol=1e-12)
    for t, r in (("m_T", "m_R"), ("c_T", "c_R"), ("k_T", "k_R")):
        np.testing.assert_allclose(g.columns[r], 10 * g.columns[t], rtol=1e-12)
    pd = Scenario().base_pd  # Table 2 gives no base PD gains: the scenario's are used
    assert g.row(7) == {"m_T": 10.0, "c_T": 500.0, "k_T": 0.5, "m_R": 100.0, "c_R": 5000.0,
                        "k_R": 5.0, "kp_T": pd.kp_T, "kp_R": pd.kp_R, "kd_T": pd.kd_T,
                        "kd_R": pd.kd_R}
    # The Result column: 13 printed passes/fails of each kind, 8 read from lost symbols.
    assert sum(g.paper_pass) == 16 and sum(g.interpreted) == 8
    assert g.paper_symbol.count("×") == 19 and g.paper_symbol.count("\\checkmark") == 8
    assert all(p for p, i in zip(g.paper_pass, g.interpreted) if i)
    assert g.paper_pass[4:7] == (False,) * 3 and not any(g.paper_pass[19:])


def test_table2_round_trips_through_csv(scenario):
    g = table2_grid(scenario)
    back = grid_from_csv_text(grid_csv_text(g), scenario)
    for k in GAIN_COLUMNS:
        np.testing.assert_array_equal(back.columns[k], g.columns[k])
    assert (back.ratio, back.paper_symbol, back.paper_pass, back.interpreted) == \
        (g.ratio, g.paper_symbol, g.paper_pass, g.interpreted)


def test_toml_grid_is_the_cartesian_product_in_tables_order(scenario):
    g = grid_from_toml_data({
        "grid": {"m_T": [2.5, 10], "c_ratio": [50, 100],
                 "k_ratio": {"logspace": [0.05, 1.25, 3]}},
        "base_pd": {"kp_T": [0.5, 1.0]}}, scenario)
    assert len(g) == 2 * 2 * 3 * 2
    # linspace / geomspace and a division: a few float64 roundings (see above)
    np.testing.assert_allclose(g.columns["k_T"][:6:2] / 2.5, [0.05, 0.25, 1.25], rtol=1e-12)
    assert g.row(0)["kp_T"] == 0.5 and g.row(1)["kp_T"] == 1.0  # the last key is fastest
    assert g.row(0)["kd_R"] == scenario.base_pd.kd_R
    last = g.row(len(g) - 1)
    assert (last["m_T"], last["c_T"], last["m_R"], last["c_R"]) == (10, 1000, 100, 10000)
    np.testing.assert_allclose(last["k_R"], 10 * 1.25 * 10, rtol=1e-12)
    assert g.ratio[-1] == "1:100:1.25"
    g = grid_from_toml_data({"grid": {"m_T": 10, "c_T": [100, 200], "k_T": 0.0,
                                      "rotational_factor": 4.0, "m_R": 7.0}}, scenario)
    assert [g.row(i)["c_R"] for i in range(2)] == [400.0, 800.0]
    assert g.row(0)["m_R"] == 7.0


def test_csv_grid_parses_with_optional_base_pd(tmp_path, scenario):
    p = tmp_path / "g.csv"
    p.write_text("# two sets\nm_T,c_T,k_T,m_R,c_R,k_R,kd_T\n1,2,3,4,5,6,7\n10,20,0,40,50,0,\n")
    g = load_grid(p, scenario)
    assert len(g) == 2 and g.paper_pass is None
    assert g.row(0)["kd_T"] == 7.0 and g.row(1)["kd_T"] == scenario.base_pd.kd_T
    assert g.row(1)["kp_R"] == scenario.base_pd.kp_R and g.ratio[0] == "1:2:3"


@pytest.mark.parametrize("text, error", [
    ("m_T,c_T,k_T,m_R,c_R,k_R\n10,-500,0.5,100,5000,5\n", NegativeGainError),
    ("m_T,c_T,k_T,m_R,c_R,k_R,kp_T\n10,500,0.5,100,5000,5,-1\n", NegativeGainError),
    ("m_T,c_T,k_T,m_R,c_R,k_R,stiffness\n10,500,0.5,100,5000,5,1\n", UnknownColumnError),
    ("m_T,c_T,k_T,m_R,c_R,k_R\n", EmptyRangeError),
    ("m_T,c_T,k_T,m_R,c_R,k_R\n0,500,0.5,100,5000,5\n", InvalidGainError),
    ("m_T,c_T,k_T,m_R,c_R,k_R\n10,abc,0.5,100,5000,5\n", InvalidGainError),
])
def test_bad_csv_grids_are_refused_by_name(scenario, text, error):
    with pytest.raises(error):
        grid_from_csv_text(text, scenario)


@pytest.mark.parametrize("data, error, where", [
    ({"grid": {"m_T": [10, -1], "c_ratio": 50, "k_ratio": 0.5}}, NegativeGainError, "m_T"),
    ({"grid": {"m_T": [], "c_ratio": 50, "k_ratio": 0.5}}, EmptyRangeError, "m_T"),
    ({"grid": {"m_T": 10, "c_ratio": {"linspace": [1, 2, 0]}, "k_ratio": 0.5}},
     EmptyRangeError, "c_ratio"),
    ({"grid": {"m_T": 10, "c_ratio": 50, "k_ratio": 0.5, "spring": 1}}, UnknownColumnError,
     "spring"),
    ({"grid": {"m_T": 10, "c_ratio": 50, "k_ratio": {"geomspace": [1, 2, 3]}}},
     UnknownColumnError, "geomspace"),
    ({"grid": {"m_T": 10, "c_ratio": 50, "k_ratio": 0.5}, "target": {}}, UnknownColumnError,
     "target"),
    ({"grid": {"m_T": 10, "c_ratio": 50, "k_ratio": 0.5}, "base_pd": {"kp_T": -2}},
     NegativeGainError, "kp_T"),
])
def test_bad_toml_grids_are_refused_by_name(scenario, data, error, where):
    with pytest.raises(error, match=where):
        grid_from_toml_data(data, scenario)


def test_chunk_layout_is_balanced_and_a_multiple_of_the_devices():
    assert ChunkLayout.plan(35, 64, 1) == ChunkLayout(35, 35, 1)
    assert ChunkLayout.plan(35, 64, 4) == ChunkLayout(35, 36, 1)
    lay = ChunkLayout.plan(10000, 4096, 1)
    assert (lay.size, lay.n_chunks) == (3334, 3)
    assert ChunkLayout.plan(5, 2, 1) == ChunkLayout(5, 2, 3)
    assert [ChunkLayout.plan(5, 2, 1).bounds(c) for c in range(3)] == [(0, 2), (2, 4), (4, 5)]


# ---------------------------------------------------------------------------------------
# Runs (one compiled shape: two environments, 0.2 s)


def _three_sets(scenario) -> GainGrid:
    g = table2_grid(scenario)
    keep = [7, 14, 0]  # m_T = 10, 100, 2.5 at 1:50:0.05
    return GainGrid(columns={k: v[keep] for k, v in g.columns.items()},
                    ratio=tuple(g.ratio[i] for i in keep),
                    paper_symbol=tuple(g.paper_symbol[i] for i in keep),
                    paper_pass=tuple(g.paper_pass[i] for i in keep),
                    interpreted=tuple(g.interpreted[i] for i in keep), source="3 sets")


@pytest.fixture(scope="module")
def uninterrupted(scenario, tmp_path_factory):
    out = tmp_path_factory.mktemp("grid_a")
    res = run_grid(_three_sets(scenario), scenario, duration=DURATION, max_batch=MAX_BATCH,
                   cache_dir=out / "chunks")
    write_grid_outputs(res, scenario, out)
    return res, out


class _Interrupt(Exception):
    pass


def test_interrupted_grid_resumes_to_identical_csv(scenario, uninterrupted, tmp_path):
    res_a, out_a = uninterrupted
    assert res_a.run.layout == ChunkLayout(3, 2, 2) and res_a.run.computed_chunks == [0, 1]

    def stop_after_first_chunk(done, total):
        if done >= 1:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        run_grid(_three_sets(scenario), scenario, duration=DURATION, max_batch=MAX_BATCH,
                 cache_dir=tmp_path / "chunks", progress=stop_after_first_chunk)
    saved = sorted(p.name for p in (tmp_path / "chunks").rglob("*.npz"))
    assert saved == ["chunk_00000.npz"]  # nothing half-written
    log = io.StringIO()  # not a terminal: plain lines
    res_b = run_grid(_three_sets(scenario), scenario, duration=DURATION, max_batch=MAX_BATCH,
                     cache_dir=tmp_path / "chunks", progress=ProgressBar("grid", stream=log))
    assert res_b.run.computed_chunks == [1] and res_b.run.key == res_a.run.key
    lines = log.getvalue().splitlines()
    assert lines[0].startswith("grid: resuming: 1 of 2 chunks reused from an earlier run")
    assert lines[1].startswith("grid: compiling the rollout of 2 x 0.2 s")
    assert lines[-1].startswith("grid: 2.0/2 chunks") and lines[-1].endswith("ETA 0:00:00")
    write_grid_outputs(res_b, scenario, tmp_path)
    for name in ("grid.csv", "grid.md"):
        assert (tmp_path / name).read_bytes() == (out_a / name).read_bytes()


def test_grid_outputs(scenario, uninterrupted):
    res, out = uninterrupted
    rows = (out / "grid.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert len(rows) == 4
    for col in ("m_T", "k_R", "kd_R", "contact_force_met", "hold_margin", "passed", "e_T",
                "e_Rt", "J", "diverged", "paper_pass", "agrees_with_paper"):
        assert col in header
    md = (out / "grid.md").read_text()
    assert "| m_T | c_T | k_T | m_R | c_R | k_R | m:c:k | paper | ours |" in md
    assert "Agreement with the paper:" in md
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_sets"] == 3 and summary["agreement"]["of"] == 3
    # 0.2 s is far too short for the 10 s hold: nothing passes, so no best set is written.
    assert not res.evaluation.passed.any() and not (out / "best.toml").exists()
    # The rollout itself is physical: every set started in contact and moved the target.
    assert np.all(res.evaluation.terms[:, -2] > 0.04) and not res.evaluation.diverged.any()
    for col in ("target_vx_end_cm_s", "target_vy_end_cm_s", "target_rate_end_deg_s"):
        assert col in header


def test_target_end_velocity_is_the_targets_own(scenario, bundle, uninterrupted):
    """The final velocity components are the target's (its dofs are the last three), and
    their magnitude is the final speed requirement 4 judges, measured one step earlier:
    they differ by at most what the plates' peak forces can change in one step."""
    res, _ = uninterrupted
    assert bundle.layout.target_dofs.tolist() == [bundle.nv - 3, bundle.nv - 2, bundle.nv - 1]
    acc = res.run.result.accumulators_tree()
    speed = np.asarray(acc.final[..., SIGNAL_INDEX["target_speed"]])
    peak = np.asarray(acc.peak[..., SIGNAL_INDEX["contact_force_arm1"]]
                      + acc.peak[..., SIGNAL_INDEX["contact_force_arm2"]])
    end = res.evaluation.target_end
    one_step = scenario.simulation.dt * peak / scenario.target.mass
    change = np.abs(np.hypot(end[:, 0], end[:, 1]) - speed)
    assert np.all(change <= one_step) and np.all(speed > 0.04)  # moving, head-on
    # the target came in along -x: after 0.2 s it still moves that way, not sideways
    assert np.all(end[:, 0] < 0) and np.all(np.abs(end[:, 1]) < np.abs(end[:, 0]))


def test_best_set_is_the_passing_one_with_smallest_J(scenario, uninterrupted, tmp_path):
    res, _ = uninterrupted
    # 0.2 s cannot meet the 10 s hold, so mark two sets as passing by hand: the best set
    # must be the one of those two with the smaller J, even if the third has a smaller J.
    ev = res.evaluation
    order = np.argsort(ev.J)
    passing = np.zeros(3, bool)
    passing[order[1:]] = True
    relaxed = GridResult(grid=res.grid, evaluation=dataclasses.replace(ev, passed=passing),
                         run=res.run, wall_s=res.wall_s)
    best = int(order[1])
    assert relaxed.best == best
    write_grid_outputs(relaxed, scenario, tmp_path)
    s = scenario_with_gains(tmp_path / "best.toml", scenario)
    assert s.impedance.m_T == res.grid.row(best)["m_T"]
    assert s.impedance.k_R == res.grid.row(best)["k_R"]
    assert s.base_pd.kd_T == res.grid.row(best)["kd_T"]
    assert "**✓**" in (tmp_path / "grid.md").read_text()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["best"]["set"] == best + 1


def test_diverged_element_is_marked_and_changes_nothing_else(scenario, uninterrupted):
    res, _ = uninterrupted
    rows = [res.grid.row(0), dict(res.grid.row(1), m_T=1e-9, m_R=1e-9, c_T=0.0, c_R=0.0)]
    gains = gains_batch(rows, scenario.arms.n_arms)
    ics = target_states([180.0, 180.0], [5.0, 5.0], [1.0, 1.0])
    run = run_batch(scenario, gains, ics, duration=DURATION, max_batch=MAX_BATCH)
    assert run.result.diverged.tolist() == [False, True]
    ev = evaluate(run.result, scenario)
    # A diverged element's metrics describe a frozen state: NaN, and when it diverged.
    assert not ev.passed[1] and np.isnan(ev.J[1]) and np.isnan(ev.terms[1]).all()
    assert all(np.isnan(ev.margins[k][1]) for k in ev.margins)
    assert 0.0 < ev.diverged_at[1] <= DURATION and np.isnan(ev.diverged_at[0])
    row = ev.rows()[1]
    assert row["diverged"] and row["diverged_at"] == ev.diverged_at[1]
    assert np.isnan(row["J"]) and np.isnan(ev.rows()[0]["diverged_at"])
    assert np.isnan(row["target_vy_end_cm_s"]) and np.isfinite(ev.rows()[0]["target_vy_end_cm_s"])
    for k, v in run.result.accumulators.items():
        np.testing.assert_array_equal(v[0], res.run.result.accumulators[k][0], err_msg=k)


def test_table3_layout(scenario, tmp_path):
    lay = table3_layout()
    assert lay.shape == (1, 5, 6)
    res = run_applicability([("nominal", table2_grid(scenario).row(7))], scenario, lay,
                            duration=DURATION, max_batch=MAX_BATCH)
    write_applicability_outputs(res, scenario, tmp_path, stem="table3")
    md = (tmp_path / "table3.md").read_text().splitlines()
    head = md.index("| V0 (cm/s) \\ ω0 (deg/s) | 0.5 | 1 | 1.5 | 2 | 2.5 | 3 |")
    body = md[head + 2:head + 7]
    assert [r.split("|")[1].strip() for r in body] == ["2.5", "5", "7.5", "10", "12.5"]
    assert all(len(r.strip("|").split("|")) == 7 for r in body)
    assert md[head + 7] == ""
    # Cells outside the impulse bound carry a dagger, and the count line names how many
    # the bound allows (envelope.layout_feasible, 20 of 30 for the default pose).
    feasible = layout_feasible(scenario, lay)[0]
    daggers = np.array([[c.strip().endswith("†") for c in r.strip("|").split("|")[1:]]
                        for r in body])
    np.testing.assert_array_equal(daggers, ~feasible)
    assert f"the impulse bound allows {int(feasible.sum())} of them" in md[head + 8]
    summary = json.loads((tmp_path / "table3_summary.json").read_text())
    assert summary["n_feasible"] == int(feasible.sum()) == 20
    rows = (tmp_path / "table3.csv").read_text().splitlines()
    header = rows[0].split(",")
    cells = [dict(zip(header, r.split(","))) for r in rows[1:]]
    assert len(cells) == 30
    assert [(float(c["speed_cm_s"]), float(c["rate_deg_s"])) for c in cells] == \
        [(s, r) for s in TABLE3_SPEEDS_CM_S for r in TABLE3_RATES_DEG_S]
    # Each cell ran its own initial state: the mean target speed follows V0.
    e_Tt = res.cube(res.evaluation.terms[:, -2])[0, 0]
    assert np.all(np.diff(e_Tt[:, 0]) > 0.02)


def test_range_command_with_a_gains_file_and_a_fine_map(scenario, tmp_path, capsys):
    gains = tmp_path / "mine.toml"
    gains.write_text(gains_toml_text(tables_from_row(table2_grid(scenario).row(14))))
    out = tmp_path / "range"
    rc = cli.main(["range", "--out", str(out), "--gains", str(gains), "--fine", "2", "2",
                   "--directions", "2", "--duration", str(DURATION), "--allow-short",
                   "--max-batch", str(MAX_BATCH), "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "estimated" in text and "mine: 0 of 30 Table 3 cells pass" in text
    assert "## Gains: mine" in (out / "table3.md").read_text()
    rows = (out / "map.csv").read_text().splitlines()
    assert len(rows) == 1 + 8
    dirs = sorted({float(r.split(",")[1]) for r in rows[1:]})
    assert dirs == [135.0, 225.0]
    for png in ("map_verdict.png", "map_margin.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"


def test_gains_batch_takes_one_value_or_one_per_arm(scenario):
    row = dict(table2_grid(scenario).row(14))
    per_arm = dict(row, m_T=[10.0, 25.0], k_R=[5.0, 7.5])
    g = gains_batch([row, per_arm], 2)
    np.testing.assert_array_equal(g.impedance.m_T, [[row["m_T"]] * 2, [10.0, 25.0]])
    np.testing.assert_array_equal(g.impedance.k_R, [[row["k_R"]] * 2, [5.0, 7.5]])
    np.testing.assert_array_equal(g.impedance.c_T, [[row["c_T"]] * 2] * 2)
    np.testing.assert_array_equal(g.base_pd.kp_T, [row["kp_T"]] * 2)
    with pytest.raises(InvalidGainError, match=r"impedance.m_T = \[1.0, 2.0, 3.0\] is out "
                                               r"of range: allowed one number or 2"):
        gains_batch([dict(row, m_T=[1.0, 2.0, 3.0])], 2)


def test_range_maps_a_per_arm_gain_set_and_a_grid_refuses_it(scenario, tmp_path, capsys):
    tables = tables_from_row(table2_grid(scenario).row(14))
    tables["impedance"]["m_T"] = [10.0, 25.0]
    path = tmp_path / "asym.toml"
    path.write_text(gains_toml_text(tables))
    with pytest.raises(InvalidGainError, match="allowed one number for both arms in a grid"):
        load_gains_row(path, scenario)
    out = tmp_path / "range"
    rc = cli.main(["range", "--out", str(out), "--gains", str(path), "--duration",
                   str(DURATION), "--allow-short", "--max-batch", str(MAX_BATCH), "--quiet"])
    assert rc == 0
    assert "m_T = [10, 25]" in (out / "table3.md").read_text()
    summary = json.loads((out / "table3_summary.json").read_text())
    assert summary["gain_sets"]["asym"]["m_T"] == [10.0, 25.0]
    # The map's cells are the rollouts of the per-arm set: the same compiled chunks give
    # the same numbers, and the CSV's 10 significant digits round by at most 5e-10.
    d, sp, r = table3_layout().states()
    row = load_gains_row(path, scenario, per_arm=True)
    own = run_batch(scenario, gains_batch([row] * len(d), 2), target_states(d, sp, r),
                    duration=DURATION, max_batch=MAX_BATCH)
    lines = (out / "table3.csv").read_text().splitlines()
    col = lines[0].split(",").index("J")
    J = np.array([float(line.split(",")[col]) for line in lines[1:]])
    np.testing.assert_allclose(J, evaluate(own.result, scenario).J, rtol=5e-10, atol=0)
    # and the arms' m_T mattered: the symmetric set of arm 1's value maps otherwise
    sym = run_batch(scenario, gains_batch([dict(row, m_T=10.0)] * len(d), 2),
                    target_states(d, sp, r), duration=DURATION, max_batch=MAX_BATCH)
    assert not np.array_equal(J, evaluate(sym.result, scenario).J)


_SHARDED = textwrap.dedent("""
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_compilation_cache_dir", sys.argv[1])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    import numpy as np
    from diffcapture import Scenario, gains_batch, run_batch, table2_grid, target_states
    s = Scenario()
    g = table2_grid(s)
    rows = [g.row(i) for i in (0, 7, 14, 28)]
    gains = gains_batch(rows, 2)
    ics = target_states([180.0, 170.0, 190.0, 180.0], [5.0, 2.5, 10.0, 12.5],
                         [1.0, 0.5, 2.0, 3.0])
    kw = dict(duration=0.02, max_batch=4)
    many = run_batch(s, gains, ics, devices=jax.devices(), **kw)
    one = run_batch(s, gains, ics, devices=jax.devices()[:1], **kw)
    a, b = many.result, one.result
    rel = lambda x, y: float(np.max(np.abs(x - y)) / max(np.max(np.abs(y)), 1e-300))
    diffs = {k: rel(a.accumulators[k], b.accumulators[k]) for k in a.accumulators}
    diffs["final_qpos"] = rel(a.final_qpos, b.final_qpos)
    diffs["final_qvel"] = rel(a.final_qvel, b.final_qvel)
    diffs["diverged"] = float(np.any(a.diverged != b.diverged))
    print(json.dumps({"devices": len(jax.devices()), "used": many.n_devices,
                      "diffs": diffs, "same_key": many.key == one.key}))
""")


def test_sharded_over_four_devices_equals_one_device(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", _SHARDED, str(REPO / ".jax_cache")],
                          env=env, capture_output=True, text=True, timeout=900,
                          cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4 and out["used"] == 4 and out["same_key"]
    # Each device runs the same per-environment program on its slice. The results agree
    # to rounding, not bit for bit: XLA vectorises a slice of one environment differently
    # from a batch of four (measured: 3e-12 N on a 36 N peak force, relative 1e-13).
    for name, d in out["diffs"].items():
        assert d <= 1e-10, (name, d)


def test_parts_compute_disjoint_chunks_and_merge(scenario, uninterrupted, tmp_path):
    res_a, out_a = uninterrupted
    kw = dict(duration=DURATION, max_batch=MAX_BATCH, cache_dir=tmp_path / "chunks")
    with pytest.raises(IncompleteSweep) as err:
        run_grid(_three_sets(scenario), scenario, part=(1, 2), **kw)
    assert err.value.missing == [0]
    res = run_grid(_three_sets(scenario), scenario, part=(0, 2), **kw)
    assert res.run.computed_chunks == [0]
    write_grid_outputs(res, scenario, tmp_path)
    assert (tmp_path / "grid.csv").read_bytes() == (out_a / "grid.csv").read_bytes()
