"""Reliability through the real command line: bad input refused before any work with one
line naming the field (a generated fuzz of scenario files, --set overrides, gains files
and grids), bad output paths, files the tool did not write left alone, a run killed
after its first chunk resumed to the same CSV, damaged chunks moved aside and computed
again, and an element's numbers independent of the batch layout (bitwise on the CPU).

Every simulation here runs DURATION = 0.2 s, the horizon of test_sweep.py, so both share
one compiled rollout (batch.CPU_CALL_WIDTH elements a call).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diffcapture import cli
from diffcapture.batch import CPU_CALL_WIDTH, ChunkLayout, run_batch, sweep_key
from diffcapture.conditions import repeated_nominal
from diffcapture.gains_io import gains_batch
from diffcapture.grids import table2_grid
from diffcapture.outputs import MANIFEST_NAME
from diffcapture.scenario import Scenario

DURATION = 0.2  # s, as test_sweep.py (one shared compile)
REPO = Path(__file__).resolve().parent.parent
SHORT = ["--duration", str(DURATION), "--allow-short"]


def run_cli(argv, capsys):
    """cli.main(argv) in this process: (exit status, stdout, stderr)."""
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def assert_refused(rc, err, *names):
    """Exit status 2 and exactly one line on stderr, naming every one of `names`."""
    lines = err.strip().splitlines()
    assert rc == 2, f"accepted (rc {rc}); stderr: {err!r}"
    assert "Traceback" not in err and len(lines) == 1, err
    assert lines[0].startswith("diffcapture: error: "), err
    for name in names:
        assert str(name) in lines[0], f"{name!r} not named in {lines[0]!r}"


# ---------------------------------------------------------------------------------------
# Generated malformed input (one process, the CLI's own path, no compile)

# Values that no number field accepts, as TOML text: not finite, beyond float32's
# safe range (scenario.MAX_MAGNITUDE), a bool, a string, a list, a table.
BAD_NUMBERS = ("nan", "inf", "-inf", "1e300", "-1e300", "true", '"10"', "[1.0, 2.0]",
               "{ a = 1 }")
BAD_INTEGERS = ("0", "-3", "1.5", "true", '"4"', "1000000000000", "nan")


def _scenario_fields():
    """(section, key, kind) of every scalar field of the scenario."""
    out = []
    for section in dataclasses.fields(Scenario):
        table = getattr(Scenario(), section.name)
        for f in dataclasses.fields(table):
            v = getattr(table, f.name)
            if isinstance(v, bool):
                out.append((section.name, f.name, "bool"))
            elif isinstance(v, int):
                out.append((section.name, f.name, "int"))
            elif isinstance(v, float) or v is None:
                out.append((section.name, f.name, "float"))
            elif isinstance(v, str):
                out.append((section.name, f.name, "str"))
    return out


def _bad_values(kind):
    return {"float": BAD_NUMBERS, "int": BAD_INTEGERS,
            "bool": ("1", '"yes"', "nan", "[true]"),
            "str": ("1", "true", '"nonsense"', "nan", '["penalty"]')}[kind]


# Integer fields for which 0 is a valid value (no delay; the default noise seed), so "0"
# is not a bad one there.
ZERO_ALLOWED = {"controller.delay_steps", "controller.noise_seed"}
SCALAR_CASES = [(f"{s}.{k}", v) for s, k, kind in _scenario_fields()
                for v in _bad_values(kind)
                if not (v == "0" and f"{s}.{k}" in ZERO_ALLOWED)]
TUPLE_CASES = [
    ("arms.mount_points", "[0.5, 0.5]"), ("arms.mount_points", "[[0.5, 0.5]]"),
    ("arms.mount_points", '[[0.5, "a"], [0.5, -0.5]]'),
    ("arms.mount_points", "[[nan, 0.5], [0.5, -0.5]]"),
    ("arms.mount_points", "[[0.5, 0.5, 0.5], [0.5, -0.5]]"), ("arms.mount_points", "3"),
    ("arms.joint_angles_deg", "[[60.0, -60.0], [-60.0, 60.0]]"),
    ("arms.joint_angles_deg", "[[60.0, -60.0, inf], [-60.0, 60.0, 0.0]]"),
    ("arms.joint_angles_deg", "[60.0, -60.0, 0.0]"),
    ("contact.solref", "[nan, 1.0]"), ("contact.solref", "[0.02]"),
    ("contact.solref", "[true, 1.0]"), ("contact.solref", '["a", "b"]'),
    ("contact.solref", "[-0.02, 1.0]"), ("contact.solref", "[0.02, 0.0]"),
    ("contact.solimp", "[0.9, 0.95]"), ("contact.solimp", "[1.5, 0.95, 0.001]"),
    ("contact.solimp", "[0.9, 0.95, 0.0]"), ("contact.solimp", "[0.9, false, 0.001]"),
    ("contact.solimp", "[0.9, 0.95, nan]"), ("contact.solimp", '"0.9 0.95 0.001"'),
    ("cost.reference_scales", "[1.0, 2.0]"), ("cost.relevance", "[1, 1, 1, 1, 1, 1, nan]"),
    ("controller.base_pose_noise", "[-0.001, 0.0, 0.0]"),
    ("controller.endpoint_rate_noise", "[0.0, 0.0]"),
    ("controller.base_rate_noise", "[0.0, inf, 0.0]"),
    ("controller.endpoint_measurement_bias", "[1.0, 2.0]"),
    ("controller.endpoint_measurement_bias", "[[0.0, 0.0, 0.0], [0.0, 0.0]]"),
    ("controller.base_measurement_bias", "[[0.0, 0.0, 0.0]]"),
    ("cost.reference_scales", "[0.05, 0.03, 10, 10, 10, 0.005, 0.0]"),
    ("arms.links", "[]"), ("arms.links", "[{ mass = 1.0 }]"), ("arms.links", "3"),
    ("arms.links", "[{ mass = 1e-300, length = 1.0, inertia_about_joint = 1.0 }]"),
    ("arms.links", "[{ mass = 20.0, length = 1.1, inertia_about_joint = 1e-300 }]"),
    ("simulation.dt", "1e-300"), ("simulation.dt", "0.5"), ("simulation.duration", "0"),
    ("simulation.duration", "1e12"), ("base.mass", "1e-300"), ("target.inertia", "1e-20"),
    ("plate.inertia", "1e-9"), ("impedance.m_T", "0.0"), ("impedance.c_T", "-5.0"),
    ("contact.exponent", "7.0"), ("base.mass", "1" + "0" * 400),
    ("simulation.chunk_steps", "1" + "0" * 400), ("arms.mount_points", "[[1" + "0" * 400 + ", 0]]"),
    ("cost.relevance", "[" + ", ".join(["1.0"] * 100000) + "]"),
]
OVERRIDE_CASES = SCALAR_CASES + TUPLE_CASES


@pytest.mark.parametrize("dotted, value", OVERRIDE_CASES)
def test_fuzz_set_override_is_refused_by_name(dotted, value, capsys):
    rc, _, err = run_cli(["scenario", "--set", f"{dotted}={value}"], capsys)
    assert_refused(rc, err, dotted.split(".")[0])
    assert dotted.split(".")[1].split("[")[0] in err


@pytest.mark.parametrize("dotted, value", OVERRIDE_CASES[::3])
def test_fuzz_scenario_file_is_refused_by_name(dotted, value, tmp_path, capsys):
    section, key = dotted.split(".")
    path = tmp_path / "bad.toml"
    path.write_text(f"[{section}]\n{key} = {value}\n")
    rc, _, err = run_cli(["export-mjcf", tmp_path / "m.xml", "--scenario", path], capsys)
    assert_refused(rc, err, section, key)
    assert not (tmp_path / "m.xml").exists()


STRUCTURE_CASES = {
    "unknown section": (b"[nonsense]\na = 1\n", "nonsense"),
    "unknown key": (b"[simulation]\nspeed = 1.0\n", "simulation.speed"),
    "duplicate key": (b"[simulation]\ndt = 0.002\ndt = 0.001\n", "bad.toml"),
    "duplicate table": (b"[base]\nmass = 1.0\n[base]\nsize = 1.0\n", "bad.toml"),
    "binary": (b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", "bad.toml"),
    "non-UTF-8": (b"[base]\nmass = 500.0 # \xe9\xe8\n", "bad.toml"),
    "truncated": (b"[simulation]\ndt = ", "bad.toml"),
    "truncated table": (b"[simulation\n", "bad.toml"),
    "section not a table": (b"simulation = 3\n", "simulation"),
    "incomplete link": (b"[[arms.links]]\nmass = 20.0\nlength = 1.1\n",
                        "inertia_about_joint"),
    "link unknown key": (b"[[arms.links]]\nmass = 20.0\nlength = 1.1\n"
                         b"inertia_about_joint = 6.93\nwidth = 1\n", "arms.links[0].width"),
    "link bool": (b"[[arms.links]]\nmass = true\nlength = 1.1\ninertia_about_joint = 6.93\n",
                  "arms.links[0].mass"),
    "empty file is the defaults": None,
}


@pytest.mark.parametrize("name", sorted(STRUCTURE_CASES))
def test_fuzz_malformed_scenario_files(name, tmp_path, capsys):
    path = tmp_path / "bad.toml"
    case = STRUCTURE_CASES[name]
    path.write_bytes(b"" if case is None else case[0])
    rc, out, err = run_cli(["scenario", "--scenario", path], capsys)
    if case is None:  # an empty file leaves every default: accepted, the defaults printed
        assert rc == 0 and "[simulation]" in out
        return
    assert_refused(rc, err, case[1])


SET_SYNTAX_CASES = [
    ("simulation.dt=0.001\nsimulation.duration=5", "--set"),
    ("simulation.dt=0.001\r", "--set"), ("dt=0.001", "--set"), ("simulation.=1", "--set"),
    (".dt=1", "--set"), ("simulation.dt=", "--set"), ("simulation.dt=1 x = 2", "simulation.dt"),
    ("nosuch.dt=1", "nosuch"), ("simulation.dt.x=1", "simulation.dt.x"),
    ("simulation.dt=0x10", "simulation.dt"), ("simulation.dt=1e", "simulation.dt"),
]


@pytest.mark.parametrize("text, name", SET_SYNTAX_CASES)
def test_fuzz_set_syntax(text, name, capsys):
    rc, _, err = run_cli(["scenario", "--set", text], capsys)
    assert_refused(rc, err, name)


GAIN_BAD = ("nan", "inf", "-1.0", "true", '"10"', "1e300", "[1.0, 2.0, 3.0]", "{ a = 1 }")


def _gains_cases():
    cases = [(f"[impedance]\n{k} = {v}\n", f"impedance.{k}")
             for k in ("m_T", "c_T", "k_T", "m_R", "c_R", "k_R") for v in GAIN_BAD]
    cases += [(f"[impedance]\nm_T = 10.0\n[base_pd]\n{k} = {v}\n", f"base_pd.{k}")
              for k in ("kp_T", "kp_R", "kd_T", "kd_R") for v in GAIN_BAD[::2]]
    cases += [("[impedance]\nm_T = 0.0\n", "impedance.m_T"),
              ("[impedance]\nm_T = 1e-300\n", "impedance.m_T"),
              # per arm: one value for each of the two arms, each in range
              ("[impedance]\nm_T = [10.0, 20.0, 30.0]\n", "impedance.m_T"),
              ("[impedance]\nm_T = [10.0, -1.0]\n", "impedance.m_T"),
              ("[impedance]\nq_T = 1.0\n", "impedance.q_T"),
              ("[impedance]\nm_T = 1.0\n[extra]\na = 1\n", "extra"),
              ("[base_pd]\nkp_T = 1.0\n", "[impedance]"),
              ("[impedance]\nm_T = 1.0\nm_T = 2.0\n", "gains.toml"),
              ("[impedance]\nm_T = ", "gains.toml"),
              (b"\x00\x01\x02\xff", "gains.toml"),
              (b"[impedance]\nm_T = 1.0 # \xff\n", "gains.toml"),
              ("impedance = 3\n", "impedance")]
    return cases


GAINS_CASES = _gains_cases()


@pytest.mark.parametrize("k", range(len(GAINS_CASES)))
def test_fuzz_gains_file_is_refused_naming_file_and_field(k, tmp_path, capsys):
    text, name = GAINS_CASES[k]
    path = tmp_path / "gains.toml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    # --max-steps 1 makes any silently accepted file stop at the step budget (named
    # there, not the gains field: the assertion fails) instead of simulating.
    rc, _, err = run_cli(["range", "--gains", path, "--out", tmp_path / "o",
                          "--max-steps", "1", *SHORT, "--quiet"], capsys)
    assert_refused(rc, err, "gains.toml", name)
    assert not (tmp_path / "o").exists()


GRID_CASES = [
    ("m_T,c_T,k_T,m_R,c_R,k_R\n10,500,0.5,100,5000,5,7\n", "grid.csv set 1"),
    ("m_T,c_T,k_T,m_R,c_R,k_R\n10,500,0.5,100,5000\n", "grid.csv set 1"),
    ("m_T,c_T,k_T,m_R,c_R,k_R,m_T\n10,500,0.5,100,5000,5,20\n", "m_T"),
    ("m_T,c_T,k_T,m_R,c_R\n10,500,0.5,100,5000\n", "k_R"),
    ("m_T,c_T,k_T,m_R,c_R,k_R\nnan,500,0.5,100,5000,5\n", "m_T"),
    ("m_T,c_T,k_T,m_R,c_R,k_R\ntrue,500,0.5,100,5000,5\n", "m_T"),
    ("m_T,c_T,k_T,m_R,c_R,k_R\n10,500,0.5,100,inf,5\n", "c_R"),
    ("m_T,c_T,k_T,m_R,c_R,k_R\n10,-500,0.5,100,5000,5\n", "c_T"),
    ("m_T,c_T,k_T,m_R,c_R,k_R,speed\n10,500,0.5,100,5000,5,1\n", "speed"),
    ("m_T,c_T,k_T,m_R,c_R,k_R\n", "no gain sets"),
    ("", "grid.csv"),
    (b"\x89PNG\r\n\x1a\n\x00\xff", "grid.csv"),
    ('m_T,c_T,k_T,m_R,c_R,k_R\n"10,500,0.5,100,5000,5\n', "grid.csv"),
]
GRID_TOML_CASES = [
    ("[grid]\nm_T = true\nc_ratio = 50\nk_ratio = 0.05\n", "m_T"),
    ('[grid]\nm_T = "10"\nc_ratio = 50\nk_ratio = 0.05\n', "m_T"),
    ("[grid]\nm_T = 10\nc_ratio = 50\nk_ratio = { linspace = [0, 1, 1000000000] }\n",
     "k_ratio"),
    ("[grid]\nm_T = 10\nc_ratio = 50\nk_ratio = 0.05\nspeed = 3\n", "grid.speed"),
    ("[grid]\nm_T = 10\nm_T = 20\nc_ratio = 50\nk_ratio = 0.05\n", "grid.toml"),
    ("[grid]\nm_T = nan\nc_ratio = 50\nk_ratio = 0.05\n", "m_T"),
    (b"[grid]\nm_T = 10\xff\n", "grid.toml"),
    ("[grid]\nc_ratio = 50\nk_ratio = 0.05\n", "grid.m_T"),
]


@pytest.mark.parametrize("k", range(len(GRID_CASES) + len(GRID_TOML_CASES)))
def test_fuzz_grid_file_is_refused_naming_file_and_field(k, tmp_path, capsys):
    suffix = ".csv" if k < len(GRID_CASES) else ".toml"
    text, name = (GRID_CASES + GRID_TOML_CASES)[k]
    path = tmp_path / f"grid{suffix}"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    rc, _, err = run_cli(["grid", "--grid", path, "--out", tmp_path / "o", "--max-steps",
                          "1", *SHORT, "--quiet"], capsys)
    assert_refused(rc, err, f"grid{suffix}", name)
    assert not (tmp_path / "o").exists()


def test_fuzz_has_at_least_200_generated_cases():
    n = (len(OVERRIDE_CASES) + len(OVERRIDE_CASES[::3]) + len(STRUCTURE_CASES)
         + len(SET_SYNTAX_CASES) + len(GAINS_CASES) + len(GRID_CASES) + len(GRID_TOML_CASES))
    assert n >= 200, n


# ---------------------------------------------------------------------------------------
# Command-line numbers, the step budget and the hold time, refused before any compile

@pytest.mark.parametrize("argv, name", [
    (["grid", "--duration", "0"], "--duration"),
    (["grid", "--duration", "-1"], "--duration"),
    (["grid", "--duration", "nan"], "--duration"),
    (["grid", "--duration", "inf"], "--duration"),
    (["range", "--duration", "0"], "--duration"),
    (["range", "--duration", "1e-9"], "--duration"),
    (["grid", "--duration", "5"], "hold_time"),  # shorter than the hold, not asked for
    (["grid", "--duration", "1000"], "--max-steps"),  # 500 000 steps at 2 ms
    (["grid", "--set", "simulation.dt=1e-6"], "--max-steps"),
    (["grid", "--max-batch", "0"], "--max-batch"),
    (["range", "--fine", "0", "3"], "--fine"),
    (["range", "--fine", "3", "3", "--directions", "0"], "--directions"),
    (["range", "--fine", "3", "3", "--direction-span", "nan"], "--direction-span"),
    (["nominal", "--duration", "0"], "--duration"),
    (["nominal", "--duration", "0.05", "--allow-short"], "log_every"),
    (["nominal", "--set", "simulation.log_every=1000", "--duration", "1",
      "--allow-short"], "log_every"),
    (["tune", "--iterations", "0"], "--iterations"),
    (["tune", "--starts", "0"], "--starts"),
    (["tune", "--spread", "nan"], "--spread"),
    (["tune", "--duration", "inf"], "--duration"),
    (["tune", "--chunk-steps", "0"], "--chunk-steps"),
    (["tune", "--seed", "-1"], "--seed"),
    (["tune", "--robust", "--robust-speeds", "5,nan"], "--robust-speeds"),
    (["tune", "--grid-best", "/nonexistent/best.toml"], "/nonexistent/best.toml"),
    (["grid", "--max-steps", "0", "--duration", "20"], "--max-steps"),
    (["grid", "--max-batch", "9" * 30], "--max-batch"),
])
def test_command_line_numbers_are_refused_before_any_work(argv, name, tmp_path, capsys):
    out = tmp_path / "o"
    rc, _, err = run_cli(argv + ["--out", out], capsys)
    assert_refused(rc, err, name)
    assert not out.exists()  # never an empty output folder


@pytest.mark.parametrize("command", ["grid", "range", "tune", "nominal"])
@pytest.mark.parametrize("layout", ["out is a file", "parent is a file"])
def test_bad_output_folders_are_refused(command, layout, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("mine")
    out = f if layout == "out is a file" else f / "sub"
    rc, _, err = run_cli([command, "--out", out, *SHORT], capsys)
    assert_refused(rc, err, str(f))
    assert f.read_text() == "mine"


@pytest.mark.parametrize("argv", [
    ["export-mjcf", "{missing}/m.xml"], ["export-mjcf", "{dir}"],
    ["export-mjcf", "{file}/m.xml"], ["scenario", "--write", "{missing}/s.toml"],
    ["scenario", "--write", "{dir}"], ["scenario", "--write", "{file}/s.toml"],
])
def test_bad_output_files_are_refused(argv, tmp_path, capsys):
    (tmp_path / "file").write_text("mine")
    paths = {"missing": tmp_path / "missing", "dir": tmp_path, "file": tmp_path / "file"}
    rc, _, err = run_cli([a.format(**paths) for a in argv], capsys)
    assert_refused(rc, err)
    assert (tmp_path / "file").read_text() == "mine" and not paths["missing"].exists()


@pytest.mark.parametrize("argv", [["scenario", "--write", "{file}"], ["export-mjcf", "{file}"]])
def test_an_existing_output_file_is_replaced_only_with_force(argv, tmp_path, capsys):
    """A file named on the command line may be the user's edited copy: refused by name
    unless --force, which then replaces it."""
    f = tmp_path / "mine.toml"
    f.write_text("mine")
    args = [a.format(file=f) for a in argv]
    rc, _, err = run_cli(args, capsys)
    assert_refused(rc, err, str(f), "--force")
    assert f.read_text() == "mine"
    rc, _, _ = run_cli(args + ["--force"], capsys)
    assert rc == 0 and f.read_text() != "mine"


def test_internal_error_prints_one_line_and_writes_the_traceback(monkeypatch, capsys):
    import diffcapture.scenario_io as sio

    def boom(_):
        raise RuntimeError("synthetic failure\nsecond line")

    monkeypatch.setattr(sio, "scenario_to_toml", boom)
    rc, _, err = run_cli(["scenario"], capsys)
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1 and "Traceback" not in err
    assert "internal error: RuntimeError: synthetic failure second line" in lines[0]
    path = Path(lines[0].rsplit("full traceback in ", 1)[1])
    text = path.read_text()
    path.unlink()
    assert "Traceback" in text and "boom" in text


# ---------------------------------------------------------------------------------------
# Bitwise independence of the batch layout (CPU)

def test_results_do_not_depend_on_chunking_padding_or_company(scenario):
    """The same 35 gain sets as 5 chunks of 7, one chunk of 35, and scattered through a
    batch of 43 with other sets: bitwise identical numbers (every chunk runs as calls of
    CPU_CALL_WIDTH elements, so no element's arithmetic sees the layout)."""
    grid = table2_grid(scenario)
    rows = [grid.row(i) for i in range(len(grid))]
    others = [dict(rows[i], c_T=rows[i]["c_T"] * 1.5, k_R=rows[i]["k_R"] * 0.5)
              for i in range(8)]
    n = scenario.arms.n_arms

    def run(rows_, max_batch):
        return run_batch(scenario, gains_batch(rows_, n), repeated_nominal(scenario, len(rows_)),
                         duration=DURATION, max_batch=max_batch).result

    as_7 = run(rows, 7)
    as_35 = run(rows, 35)
    mixed_rows = others[:3] + rows[::-1] + others[3:]  # reversed, offset by three
    mixed = run(mixed_rows, 9)
    assert CPU_CALL_WIDTH == 8 and ChunkLayout.plan(35, 7).n_chunks == 5
    back = np.arange(3, 38)[::-1]  # where row i of `rows` sits in `mixed`
    for name in as_7.accumulators:
        np.testing.assert_array_equal(as_7.accumulators[name], as_35.accumulators[name], name)
        np.testing.assert_array_equal(as_7.accumulators[name],
                                      mixed.accumulators[name][back], name)
    for name in ("final_qpos", "final_qvel", "diverged", "diverged_at"):
        np.testing.assert_array_equal(getattr(as_7, name), getattr(as_35, name), name)
        np.testing.assert_array_equal(getattr(as_7, name), getattr(mixed, name)[back], name)


def test_chunk_key_covers_the_code(scenario, monkeypatch):
    import diffcapture.batch as batch

    grid = table2_grid(scenario)
    g = gains_batch([grid.row(0)], scenario.arms.n_arms)
    x = repeated_nominal(scenario, 1)
    layout = ChunkLayout.plan(1, 1)
    key = sweep_key(scenario, DURATION, "float64", g, x, layout)
    fingerprint = batch.code_fingerprint()
    assert len(fingerprint) == 64
    monkeypatch.setattr(batch, "code_fingerprint", lambda: "other code")
    assert sweep_key(scenario, DURATION, "float64", g, x, layout) != key


# ---------------------------------------------------------------------------------------
# Resume, damaged chunks, files the tool did not write (the real CLI, a tiny grid)

GRID_CSV = ("m_T,c_T,k_T,m_R,c_R,k_R\n10,500,0.5,100,5000,5\n2.5,125,0.125,25,1250,1.25\n"
            "100,5000,5,1000,50000,50\n")


@pytest.fixture(scope="module")
def grid_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("grid") / "tiny.csv"
    path.write_text(GRID_CSV)
    return path


def grid_argv(grid_file, out):
    # --max-batch 1: one chunk per set, so a run can stop between chunks
    return ["grid", "--grid", grid_file, "--out", out, "--max-batch", "1", *SHORT, "--quiet"]


@pytest.fixture(scope="module")
def reference(grid_file, tmp_path_factory):
    """grid.csv of one uninterrupted run."""
    out = tmp_path_factory.mktemp("reference")
    assert cli.main([str(a) for a in grid_argv(grid_file, out)]) == 0
    return out


def chunk_files(out):
    return sorted((out / "chunks").glob("*/chunk_*.npz"))


def test_short_run_reports_the_hold_as_not_judged(reference):
    lines = (reference / "grid.csv").read_text().splitlines()
    header = lines[0].split(",")
    col = header.index("hold_met")
    assert all(r.split(",")[col] == "not judged" for r in lines[1:])
    assert "diverged_at" in header
    summary = json.loads((reference / "summary.json").read_text())
    # the actuators are not limited in this scenario: requirement 6 is not judged either
    assert summary["not_judged"] == ["hold", "actuators"]
    note = (reference / "grid.md").read_text()
    assert "Not judged: 5 hold (the run is shorter than requirements.hold_time); " \
           "6 actuators (actuators.limits or requirements.judge_actuators is off)" in note


_KILL_AFTER_FIRST_CHUNK = """
import os, signal, sys
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
from diffcapture import batch, cli
save = batch.save_chunk
def save_then_die(path, piece):
    save(path, piece)
    os.kill(os.getpid(), signal.SIGKILL)
batch.save_chunk = save_then_die
sys.exit(cli.main(sys.argv[2:]))
"""


def test_a_run_killed_after_its_first_chunk_resumes_to_the_same_csv(grid_file, reference,
                                                                    tmp_path, capsys):
    out = tmp_path / "killed"
    argv = [str(a) for a in grid_argv(grid_file, out)]
    env = dict(os.environ, PYTHONPATH=str(REPO / "src"), JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", _KILL_AFTER_FIRST_CHUNK,
                           str(REPO / ".jax_cache"), *argv], env=env, capture_output=True,
                          text=True)
    assert proc.returncode == -9, proc.stderr
    assert [p.name for p in chunk_files(out)] == ["chunk_00000.npz"]
    assert not (out / "grid.csv").exists()
    rc, _, err = run_cli(argv, capsys)
    assert rc == 0, err
    assert (out / "grid.csv").read_text() == (reference / "grid.csv").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["chunks"]["computed"] == 2  # the first chunk came from the killed run


def test_damaged_chunks_are_named_moved_aside_and_recomputed(grid_file, reference, tmp_path,
                                                             capsys):
    out = tmp_path / "damaged"
    argv = grid_argv(grid_file, out)
    assert run_cli(argv, capsys)[0] == 0
    first, second, third = chunk_files(out)
    first.write_bytes(first.read_bytes()[:100])  # truncated
    second.write_bytes(b"")  # empty
    np.savez(third, diverged=np.zeros(5, bool))  # readable, but not a chunk
    rc, _, err = run_cli(argv, capsys)
    assert rc == 0, err
    for p in (first, second, third):
        assert str(p) in err and p.with_name(p.name + ".damaged").exists()
    assert (out / "grid.csv").read_text() == (reference / "grid.csv").read_text()
    assert json.loads((out / "summary.json").read_text())["chunks"]["computed"] == 3


def test_files_the_tool_did_not_write_are_never_clobbered(grid_file, reference, tmp_path,
                                                          capsys):
    out = tmp_path / "mine"
    (out / "chunks").mkdir(parents=True)
    (out / "best.toml").write_text("# my own notes\n")
    (out / "chunks" / "mine.txt").write_text("my data")
    (out / "notes.md").write_text("my notes")
    rc, _, err = run_cli(grid_argv(grid_file, out), capsys)
    assert_refused(rc, err, str(out / "best.toml"), "--force")
    assert not chunk_files(out)  # refused before anything ran
    # --no-resume removes only what the tool wrote; --force lets it replace best.toml
    for extra in (["--force"], ["--force", "--no-resume"]):
        rc, _, err = run_cli(grid_argv(grid_file, out) + extra, capsys)
        assert rc == 0, err
        assert (out / "chunks" / "mine.txt").read_text() == "my data"
        assert (out / "notes.md").read_text() == "my notes"
        assert (out / "grid.csv").read_text() == (reference / "grid.csv").read_text()
    assert "kept" in err and "mine.txt" in err
    assert len(chunk_files(out)) == 3
    written = json.loads((out / MANIFEST_NAME).read_text())["files"]
    assert "grid.csv" in written and "notes.md" not in written
    # no set passes in 0.2 s, so the user's best.toml is still theirs: refused again
    # without --force; once it is gone, the files the tool wrote are replaced freely
    assert (out / "best.toml").read_text() == "# my own notes\n"
    assert run_cli(grid_argv(grid_file, out), capsys)[0] == 2
    (out / "best.toml").unlink()
    assert run_cli(grid_argv(grid_file, out), capsys)[0] == 0
