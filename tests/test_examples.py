"""The examples run as scripts (smoke tests, with shortened episodes) and print what they promise."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def run_example(name: str, duration_s: float, *args: str, timeout: float = 600) -> str:
    """Run ``examples/<name>`` with ``FBMPC_EXAMPLE_DURATION`` set; return its stdout."""
    env = {**os.environ, "FBMPC_EXAMPLE_DURATION": str(duration_s), "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args], cwd=ROOT, env=env, capture_output=True,
        text=True, timeout=timeout,
    )
    assert proc.returncode == 0, f"{name} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def number_after(pattern: str, text: str) -> float:
    match = re.search(pattern + r"\s*(-?[0-9.]+(?:e-?[0-9]+)?|nan|inf)", text)
    assert match, f"{pattern!r} not found in:\n{text}"
    return float(match.group(1))


def test_gravity_compensation_example():
    out = run_example("gravity_compensation.py", 0.6)
    assert math.isfinite(number_after(r"mean \|τ̂ - τd\| over 300 steps:", out))


def test_mpc_episode_example():
    out = run_example("mpc_episode.py", 1.5)  # past the contact switch at 1 s
    assert "solves: 750, failed:" in out
    error = number_after(r"mean \|force error\| after t = 1 s:", out)
    assert math.isfinite(error) and error >= 0.0


def test_demo_example_writes_table_and_figures(tmp_path):
    out = tmp_path / "demo"
    text = run_example("demo.py", 3.02, "--out", str(out), "--workers", "2")
    assert "Table III — with low-level torque PID" in text
    assert "runs: 3, failed:" in text
    controllers = ("classical", "torque", "force")
    stems = [f"{c}_pid-on_tilt+4.0_seed000" for c in controllers]
    files = ["table.md", "table.csv", "table.json", "runs.csv", "figures/bars.png",
             "figures/vs_tilt.png"]
    files += [f"runs/{s}.{ext}" for s in stems for ext in ("json", "npz")]
    files += [f"figures/runs/{s}.png" for s in stems]
    for name in files:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    records = [json.loads((out / "runs" / f"{s}.json").read_text()) for s in stems]
    ok = [r for r in records if r["status"] == "ok"]
    assert ok, [r["reason"] for r in records]
    for r in ok:
        assert r["metrics"]["n_samples"] == 11  # t = 3.000 ... 3.020 s
        assert all(math.isfinite(r["metrics"][m]) for m in ("position_mae_mm", "force_mae_n"))
        # the events: the landing, the lift-offs, the circle's start (its first 21 ms here)
        for m in ("landing_overshoot_n", "liftoff_max_ms", "circle_start_error_n", "circle_settle_s"):
            assert math.isfinite(r["metrics"][m]), m
        assert r["metrics"]["liftoff_samples"] >= 0 and r["env_id"] == "fbmpc_gym/IiwaPolishing-v1"
    assert "events: landing overshoot" in text and "on fbmpc_gym/IiwaPolishing-v1" in text
    assert "landing overshoot (N), median / max" in text
    for r in records:
        assert r["status"] == "ok" or r["reason"], r
