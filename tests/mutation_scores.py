"""The scope of ``make mutation`` and the mutation score of each module, from mutmut's results.

``python tests/mutation_scores.py --patterns MODULE`` prints the mutant name patterns of one
module (what the Makefile passes to ``mutmut run``); ``python tests/mutation_scores.py
[MODULE ...]`` prints each module's counts and its surviving mutants by name, to be checked
against the equivalent mutants listed in docs/mutation.md. Run from the repository root.
"""

from __future__ import annotations

import collections
import fnmatch
import subprocess
import sys
from pathlib import Path

_MPC = "fbmpc_gym.agents.mpc.xǁMPCAgentǁ"
MODULES: dict[str, tuple[str, ...]] = {
    "metrics": ("fbmpc_gym.evaluation.metrics.*",),
    "tables": ("fbmpc_gym.evaluation.tables.*",),
    "task": ("fbmpc_gym.envs.task.*",),
    "estimation": ("fbmpc_gym.agents.estimation.*",),
    "reach": ("fbmpc_gym.agents.reach.*",),
    # the MPC agent's parameter and command code (the rest of mpc.py builds the solvers)
    "mpc": tuple(f"{_MPC}{f}__*" for f in (
        "_weight_templates", "node_parameters", "_parameter_block", "_ramp_translation",
        "solve_parameters", "_start_reach", "_fallback", "_command"))
    + ("fbmpc_gym.agents.mpc.xǁTorqueFeedbackMPCǁ_command__*",),
}
"""Module -> the mutmut name patterns of its mutants."""


def results() -> dict[str, str]:
    """mutant name -> its status (killed, survived, no tests, timeout, ...)."""
    mutmut = Path(sys.executable).with_name("mutmut")
    out = subprocess.run([str(mutmut), "results", "--all", "true"], capture_output=True,
                         text=True, check=True).stdout
    statuses = {}
    for line in out.splitlines():
        name, sep, status = line.strip().partition(": ")
        if sep and "__mutmut_" in name:
            statuses[name] = status.strip()
    return statuses


def main(argv: list[str]) -> int:
    if argv[:1] == ["--patterns"]:
        print(" ".join(MODULES[argv[1]]))
        return 0
    statuses = results()
    for module in argv or list(MODULES):
        names = {n: s for n, s in statuses.items()
                 if any(fnmatch.fnmatchcase(n, p) for p in MODULES[module])}
        counts = collections.Counter(names.values())
        killed = counts.get("killed", 0) + counts.get("timeout", 0)
        others = ", ".join(f"{n} {s}" for s, n in sorted(counts.items()) if s not in ("killed", "timeout"))
        print(f"{module}: {len(names)} mutants, {killed} killed" + (f", {others}" if others else ""))
        for name, status in sorted(names.items()):
            if status not in ("killed", "timeout"):
                print(f"    {status}: {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
