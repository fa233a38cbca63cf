"""The results of a fixed set of ``--fast`` trials on the phantom, as JSON on stdout.

Used by ``bench/loop.py`` to check that a change of the loop leaves the trials' results
bit-identical: it runs this script once with the working tree and once with another commit
(``PYTHONPATH`` pointing at that tree) and compares the documents. Only the API every
version of the console has (``run_trial``, ``TrialSpec``) is used, and floats are written
exactly (``float.hex``).

    python bench/trial_results.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)  # (bench/console.py would shadow the package: the tree is PYTHONPATH's)

from console.anatomy.phantom import make_phantom  # noqa: E402
from console.anatomy.sdf import load_or_build  # noqa: E402

try:
    from console.app.trial import TrialSpec, run_trial  # noqa: E402
except ImportError:  # a tree from before the layers (console/trial.py)
    from console.trial import TrialSpec, run_trial  # noqa: E402

#: (scenario, vf_on, command, seed, seconds, preset): the fixture on and off, both command
#: paths, both scenarios, another seed, the other preset.
SPECS = [
    ("novice", True, "compliance", 0, None, "dental_stone"),
    ("novice", False, "compliance", 0, None, "dental_stone"),
    ("novice", True, "velocity", 0, None, "dental_stone"),
    ("novice", False, "velocity", 0, None, "dental_stone"),
    ("expert", True, "compliance", 0, None, "dental_stone"),
    ("novice", True, "compliance", 3, 6.0, "dental_stone"),
    ("novice", True, "compliance", 1, None, "temporal_bone"),
]


def exact(x):
    """Floats as their exact hex form, recursively (JSON would round them)."""
    if isinstance(x, float):
        return float.hex(x)
    if isinstance(x, dict):
        return {k: exact(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [exact(v) for v in x]
    return x


def main() -> int:
    seg = make_phantom()
    fields, _ = load_or_build(seg, progress=False)
    out = []
    for scenario, vf, command, seed, seconds, preset in SPECS:
        r = run_trial(seg, fields, TrialSpec(scenario=scenario, vf_on=vf, command=command,
                                             seed=seed, seconds=seconds, preset=preset))
        out.append({"spec": [scenario, vf, command, seed, seconds, preset],
                    "drilled_mm3": exact(r["drilled_mm3"]),
                    "damage_mm3": exact(r["damage_mm3"]),
                    "min_distance_mm": exact(r["min_distance_mm"]),
                    "ticks": r["ticks"], "faults": r["faults"]})
    json.dump(out, sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
