"""``vfconsole prepare``: the first start's slow work done once, right after install.

A fresh installation's first ``vfconsole run`` would compile every numba kernel (about a
minute and a half on 2 cores: the compiled control tick alone is ≈35 s, the two-level
field build that a real CT's fields need ≈18 s) and build the embedded
phantom's distance fields and meshes. Run once after ``pip install`` (README's Quickstart
does), this does all of it and caches it, so that the first ``vfconsole run`` on the
phantom loads everything and starts in a few seconds, and one on a new anatomy only builds
that anatomy's fields and meshes. Without it, ``vfconsole run`` still works: its warm-up
child (``console/warmup.py``) compiles beside the start-up, which then takes about a
minute.

The caches: numba's own (``__pycache__`` beside the sources, or ``NUMBA_CACHE_DIR``) and
``$VFCONSOLE_CACHE`` (fields, meshes and the marker that says the kernels are compiled).
"""

from __future__ import annotations

from ..anatomy.sdf import DEFAULT_MARGIN_MM
from .startup import Steps

#: The anatomy ``vfconsole run`` starts on by default.
DEFAULT_SOURCE = "phantom"


def prepare(load=None, source: str = DEFAULT_SOURCE, margin_mm: float = DEFAULT_MARGIN_MM,
            out=None) -> float:
    """Compile the kernels (and mark this installation warm), then build and cache the
    distance fields of the anatomy ``load()`` returns (``source`` names it; default the
    embedded phantom) and its meshes at both scene details. Prints numbered steps with
    their own durations to ``out`` (stdout); returns the total (s)."""
    from ..anatomy.meshes import load_or_build_meshes
    from ..anatomy.sdf import load_or_build
    from ..anatomy.sources import load_source
    from ..ui.scene import SCENE_DETAILS
    from ..warmup import compile_kernels, compile_two_level_kernels, mark_warm

    steps = Steps(3, out=out)
    with steps.step("compiling the console's numba kernels (once per installation)"):
        compile_kernels()
        compile_two_level_kernels()
        mark_warm()
    with steps.step(f"distance fields of {source}"):
        seg = load() if load is not None else load_source(source)
        fields, cached = load_or_build(seg, None, margin_mm, progress=False)
        steps.say(f"      {', '.join(fields.names)}: "
                  f"{'already cached' if cached else 'built and cached'}")
    with steps.step(f"anatomy meshes of {source} ({', '.join(SCENE_DETAILS)} scene)"):
        # The fields' own record of the voxels' hash (load_or_build hashed them already).
        seg_hash = fields.info.get("segmentation_hash") or seg.content_hash()
        for detail in SCENE_DETAILS.values():
            load_or_build_meshes(seg, list(fields.names), seg_hash=seg_hash,
                                 **detail.mesh_budget())
    steps.say(f"prepared in {steps.elapsed_s:.1f} s: `vfconsole run` now starts without "
              "compiling" + (" and loads the phantom from the cache"
                             if source == DEFAULT_SOURCE else ""))
    return steps.elapsed_s

