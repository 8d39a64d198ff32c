"""The nominal capture under both contact laws, side by side (issue: simulator core).

    python experiments/compare_contact_laws.py --out out/contact_laws

Runs the default scenario with contact.law = "penalty" (the smooth JAX law, default) and
"mjx" (MuJoCo's soft contact through explicit pairs, fixed solver iterations) and writes
a Markdown table and JSON of the Section 4.1 quantities, the verdicts and the Eq. 15 cost.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import jax

from diffcapture import (COST_TERMS, REQUIREMENTS, Rollout, Scenario, TargetInitialState,
                         build_model, evaluate, make_gains, scenario_from_dict, stack_gains)


def run(law: str, duration: float) -> dict:
    s = scenario_from_dict({"contact": {"law": law}}, Scenario())
    bundle = build_model(s)
    gains = stack_gains([make_gains(s)])
    ic = jax.tree_util.tree_map(lambda x: x[None], TargetInitialState.from_scenario(s))
    t0 = time.perf_counter()
    result = Rollout(bundle, duration=duration)(gains, ic)
    wall = time.perf_counter() - t0
    ev = evaluate(result, s)
    return {
        "law": law, "wall_s": wall,
        "peak_contact_force_N": [float(result.signal("peak", f"contact_force_arm{k}")[0]) for k in (1, 2)],
        "contact_lost_s": [float(x) for x in ev.contact_lost_at[0]],
        "max_gap_cm": 100 * float(max(result.signal("peak", "gap_arm1")[0], result.signal("peak", "gap_arm2")[0])),
        "max_base_displacement_cm": 100 * float(result.signal("peak", "base_displacement")[0]),
        "max_base_attitude_deg": math.degrees(float(result.signal("peak", "base_attitude")[0])),
        "final_target_speed_cm_s": 100 * float(result.signal("final", "target_speed")[0]),
        "final_target_rate_deg_s": math.degrees(float(result.signal("final", "target_rate")[0])),
        "hold_from_s": float(ev.hold_from[0]),
        "met": {k: bool(ev.met[k][0]) for k in REQUIREMENTS},
        "passed": bool(ev.passed[0]), "diverged": bool(ev.diverged[0]),
        "terms": dict(zip(COST_TERMS, map(float, ev.terms[0]))), "J": float(ev.J[0]),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--out", default="runs/contact_laws")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    rows = [run(law, args.duration) for law in ("penalty", "mjx")]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "contact_laws.json").write_text(json.dumps({"device": jax.devices()[0].device_kind,
                                                       "duration_s": args.duration, "runs": rows}, indent=1))
    keys = [k for k in rows[0] if k not in ("law", "met", "terms")]
    lines = ["| quantity | penalty (default) | mjx |", "| --- | --- | --- |"]
    for k in keys:
        fmt = lambda v: (", ".join(f"{x:.3g}" for x in v) if isinstance(v, list) else
                         (f"{v:.4g}" if isinstance(v, float) else str(v)))
        lines.append(f"| {k} | {fmt(rows[0][k])} | {fmt(rows[1][k])} |")
    for k in REQUIREMENTS:
        lines.append(f"| requirement {k} | {rows[0]['met'][k]} | {rows[1]['met'][k]} |")
    text = "\n".join(lines) + "\n"
    (out / "contact_laws.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
