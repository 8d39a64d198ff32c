"""benchmarks/gpu_kernel_counts.py: a GPU's kernel counts compiled without the GPU. Its
arguments and targets here; the compilation itself needs JAX's CUDA plugin and runs
where one is installed (the lowering it relies on, `Rollout.lower_chunk` with a
sharding, is checked in test_rollout.py)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import gpu_kernel_counts  # noqa: E402


def test_each_named_target_describes_its_gpu():
    names = {p.stem: p for p in gpu_kernel_counts.TARGETS.glob("*.txtpb")}
    assert {"h100", "h200"} <= set(names)
    for name, path in names.items():
        text = path.read_text()
        device = re.search(r'^device_description_str: "([^"]+)"$', text, re.M).group(1)
        assert name.upper() in device
        assert re.search(r"cuda_compute_capability \{\s*major: 9\s*minor: 0\s*\}", text)
        assert gpu_kernel_counts.parse_args(["--target", name]).target_file == path


def test_refuses_bad_arguments_naming_them(capsys):
    for argv, field in ((["--target", "h900"], "--target"), (["--unroll", "1,x"], "--unroll"),
                        (["--unroll", "0"], "--unroll"), (["--chunk-steps", "0"],
                                                          "--chunk-steps"),
                        (["--forward-gradient", "shared,twice"], "--forward-gradient")):
        with pytest.raises(SystemExit):
            gpu_kernel_counts.parse_args(argv)
        assert field in capsys.readouterr().err
    assert gpu_kernel_counts.parse_args(
        ["--forward-gradient", "shared,per_direction"]).primals == ["shared", "per_direction"]


def test_says_how_to_install_the_plugin_when_it_is_missing(monkeypatch):
    monkeypatch.setattr(gpu_kernel_counts, "plugin_version", lambda: None)
    with pytest.raises(SystemExit) as stop:
        gpu_kernel_counts.main(["--target", "h100"])
    assert "jax-cuda12-plugin" in str(stop.value)


@pytest.mark.slow
@pytest.mark.skipif(gpu_kernel_counts.plugin_version() is None,
                    reason="needs JAX's CUDA plugin")
def test_counts_the_step_for_a_gpu_that_is_not_here(tmp_path):
    """The fused step compiled for an H100: only fusions and one copy, no library call
    (it has no matrix product or factorisation left), and the JSON names the target."""
    out = tmp_path / "counts.json"
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_PLATFORMS", "XLA_FLAGS")}
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_kernel_counts.py"),
                          "--target", "h100", "--stages", "step", "--unroll", "",
                          "--set", "simulation.dynamics=fused", "--out", str(out)],
                         env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    result = json.loads(out.read_text())
    assert result["target"] == "NVIDIA H100 80GB HBM3" and result["compiled_without_the_device"]
    (step,) = result["programs"]
    assert step["custom_calls"] == 0 and step["fusions"] > 0
    assert step["kernel_ops"] == {"fusion": step["fusions"], "copy": 1}
