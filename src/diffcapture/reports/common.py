"""What every report shares: number formatting, atomic text files, CSV, JSON-safe values
and the device a result came from."""

from __future__ import annotations

import datetime
import math
import os
import platform
from pathlib import Path
from typing import Any, Mapping

import jax
import numpy as np

from diffcapture.outputs import MANIFEST_NAME, record_written, write_text_file


def format_value(v: Any) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.10g}"
    return str(v)


def write_text(path: Path, text: str) -> None:
    """An atomic text file, recorded in its folder's manifest of files the tool wrote
    (`outputs`): only recorded files are replaced or removed by later runs."""
    write_text_file(path, text)


def record_files(paths) -> None:
    """Records files written by other means (figures, npz) in their folders' manifests."""
    for p in paths:
        record_written(p)


def csv_text(rows: list[dict[str, Any]]) -> str:
    header = list(rows[0])
    lines = [",".join(header)]
    for r in rows:
        lines.append(",".join(csv_cell(format_value(r[h])) for h in header))
    return "\n".join(lines) + "\n"


def csv_cell(s: str) -> str:
    return f'"{s}"' if ("," in s or '"' in s) else s


def run_environment() -> dict[str, Any]:
    """Where and how a benchmark ran, for its JSON: the UTC date and time, the first
    device's kind and platform, the device count, the host's CPUs and processor, the
    JAX version and JAX's default float type."""
    dev = jax.devices()[0]
    return {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
            "device": dev.device_kind, "platform": dev.platform,
            "device_count": jax.device_count(), "host_cpus": os.cpu_count(),
            "processor": platform.processor(), "jax": jax.__version__,
            "dtype": str(np.dtype(jax.numpy.result_type(float)))}


def device_info(n_devices: int) -> dict[str, Any]:
    devs = jax.local_devices()
    return {"backend": jax.default_backend(), "device_kind": devs[0].device_kind,
            "local_devices": len(devs), "devices_used": n_devices}


# Units of the gains (Eqs. 4 and 8), as gains files and summaries write them.
GAIN_UNITS = {"m_T": "kg", "c_T": "N s/m", "k_T": "N/m", "m_R": "kg m^2",
              "c_R": "N m s/rad", "k_R": "N m/rad", "kp_T": "s^-2", "kp_R": "s^-2",
              "kd_T": "s^-1", "kd_R": "s^-1"}


def write_readme(out: Path, title: str, files: Mapping[str, str]) -> None:
    """README.md in an output folder: one line per file saying what it is."""
    lines = [f"# {title}", "", "What each file in this folder is:", ""]
    lines += [f"- `{name}`: {text}." for name, text in files.items()]
    lines.append(f"- `{MANIFEST_NAME}`: the list of files this tool wrote here; only those "
                 "are ever replaced or removed by a later run.")
    write_text(Path(out) / "README.md", "\n".join(lines) + "\n")


def json_default(v):
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return str(v)




def json_safe(x: Any) -> Any:
    """NaN and inf become null (JSON has neither); numpy scalars and arrays become lists."""
    if isinstance(x, Mapping):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer, int)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    return x
