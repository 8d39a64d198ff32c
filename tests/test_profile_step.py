"""benchmarks/profile_step.py's reading of compiled HLO: the kernel counts and each
fusion's source modules, on a small function compiled here (CPU)."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import profile_step  # noqa: E402


def _two_fusions_and_a_dot(x):
    y = jnp.exp(x) * 3.0 + 1.0
    z = jnp.dot(y, y.T)
    return jnp.tanh(z) - 2.0 * z


def test_every_fusion_is_counted_and_traced_to_this_file():
    counts = profile_step.compiled_counts(jax, _two_fusions_and_a_dot,
                                          (jnp.ones((8, 8)),), sources=True)
    assert counts["fusions"] >= 1
    assert len(counts["fusion_sources"]) == counts["fusions"]
    for fusion in counts["fusion_sources"]:
        assert set(fusion["modules"]) == {Path(__file__).name}, fusion
    assert counts["fusions_by_modules"] == {Path(__file__).name: counts["fusions"]}
    # The dot launches too: as a fusion of its own, a dot or a library call.
    assert counts["kernels"] == sum(counts["kernel_ops"].values()) >= 2
    assert counts["kernel_ops"].get("fusion", 0) == counts["fusions"]


def _a_reduction(x):
    return jnp.sum(jnp.exp(x) * 3.0, axis=1)


def test_each_fusion_names_its_kind_and_root():
    counts = profile_step.compiled_counts(jax, _a_reduction, (jnp.ones((8, 8)),),
                                          sources=True)
    assert sum(counts["fusions_by_root"].values()) == counts["fusions"] >= 1
    for fusion in counts["fusion_sources"]:
        assert fusion["kind"] and fusion["kind"].startswith("k"), fusion
    # The reduction is fused with the exponential, and roots its kernel.
    assert any(f["root"] == "reduce" for f in counts["fusion_sources"]), counts


def test_trace_events_are_counted_per_thread_and_name(tmp_path):
    import gzip
    import json
    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 7,
             "args": {"name": "Stream #14(Compute)"}},
            {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}}]
    kernels = [{"ph": "X", "pid": 1, "tid": 7, "name": name, "dur": 1.5}
               for _ in range(4) for name in ("loop_add_fusion", "loop_add_fusion", "memcpy")]
    host = [{"ph": "X", "pid": 2, "tid": 3, "name": "WhileThunk"}] * 4
    with gzip.open(tmp_path / "x.trace.json.gz", "wt") as fh:
        json.dump({"traceEvents": meta + kernels + host}, fh)
    out = profile_step.count_trace_events(tmp_path, steps=4)
    assert out["gpu_events_per_step"] == 3.0
    gpu = out["threads"][0]
    assert gpu["thread"] == "Stream #14(Compute)" and gpu["per_step"] == 3.0
    assert gpu["names_per_step"] == {"loop_add_fusion": 2.0, "memcpy": 1.0}
    assert gpu["busy_us_per_step"] == 4.5
    assert out["threads"][1]["names_per_step"] == {"WhileThunk": 1.0}


def test_a_loop_body_is_counted_on_its_own():
    def many_steps(x):
        def body(carry, _):
            return jnp.sin(carry) * 2.0 + jnp.sum(carry), None
        return jax.lax.scan(body, x, None, length=1000)[0]  # too long to unroll

    counts = profile_step.compiled_counts(jax, many_steps, (jnp.ones(8),))
    (loop,) = counts["loop_bodies"]
    assert loop["kernels"] == sum(loop["kernel_ops"].values()) >= 1
    # The body's launches are among the whole program's.
    for op, n in loop["kernel_ops"].items():
        assert counts["kernel_ops"][op] >= n
