"""Compile the console's numba kernels in a second process at a first start-up.

Numba caches compiled kernels on disk (``cache=True``), so only the first start of a fresh
install compiles them — serially, in the console process, about 15 s on 2 cores. ``vfconsole
run`` starts :func:`main` in a child process beside its own start-up: the child runs the
console's stages (simulator, loop tick, drilling, metrics, meshing) on a coarse phantom, so
their kernels are compiled and cached while the parent builds the distance fields; the
parent then loads them from the cache. A marker file in the cache folder says the kernels of
this installation are warm, and later starts skip the child.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from . import __version__


def marker_path() -> Path:
    """``<cache>/warm-<version>``: written when the child finished compiling."""
    from .anatomy.sdf import cache_dir

    return cache_dir().parent / f"warm-{__version__}"


def start_if_cold() -> subprocess.Popen | None:
    """Start the compiling child unless this installation's kernels are marked warm. On
    Linux the child is ended by the kernel if the console dies first (``PR_SET_PDEATHSIG``),
    so not even a ``kill -9`` of the console leaves it behind."""
    if marker_path().exists():
        return None
    return subprocess.Popen([sys.executable, "-m", "console.warmup"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            preexec_fn=_die_with_parent if sys.platform == "linux" else None)


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the parent dies (Linux prctl)."""
    import ctypes
    import signal

    PR_SET_PDEATHSIG = 1
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)


def compile_kernels() -> None:
    """Run every compiled stage of the console once on a coarse phantom (0.5 mm), the
    stages the parent reaches last first (it builds the distance fields meanwhile)."""
    import tempfile

    import numpy as np

    from .anatomy.meshes import BoneMesher, _block_max, anatomy_meshes
    from .anatomy.phantom import make_phantom
    from .anatomy.sdf import build_sdf
    from .anatomy.segmentation import Segmentation
    from .drilling.metrics import TrialMetrics
    from .drilling.volume import DrillVolume
    from .robots.sim import SimulatedREMS
    from .surface import Console

    seg = make_phantom(0.5)
    _compile_label_checks()
    sim = SimulatedREMS()
    sim.state_command("enable")
    for _ in range(5):
        sim.advance(1e-3)
    names = seg.critical_names()
    drill = DrillVolume.from_segmentation(seg, critical=names)
    # NRRD layers are Fortran-ordered (the phantom's are C): the label statistics compile
    # once for each memory order (the drill volume reads a Fortran layer transposed).
    seg_f = Segmentation([np.asfortranarray(layer) for layer in seg.layers], seg.segments,
                         seg.T_image_ijk, source="warmup")
    seg_f.stats()
    _block_max(np.zeros((3, 3, 3), np.bool_), 2)  # meshes on blocks (a real CT's large ones)
    counts = drill.remove_sphere_counts(np.zeros(3), 1.0)
    TrialMetrics(names, 1.0, 4.0, seg.voxel_volume_mm3).update(1e-3, np.ones(len(names)),
                                                               counts)
    BoneMesher(drill).initial()
    anatomy_meshes(seg, use_cache=False)
    fields = build_sdf(seg, progress=False)
    scratch = tempfile.mkdtemp(prefix="vfconsole-warmup-")  # no sessions in the user's cwd
    console = Console(seg, fields, source="warmup", sessions_dir=scratch)
    console.backend.state_command("enable")
    console.params.request("warmup", drill_on=True)
    for _ in range(20):
        console.loop.tick()


def _compile_label_checks() -> None:
    """The label map loader's checks, for the data types a file gives (float label maps are
    common: jhu_011's) and the layers it keeps (≈4 s of compiling at a first load)."""
    import numpy as np

    from .anatomy import nrrd_io

    for dtype in (np.float32, np.float64):
        nrrd_io._float_flags(np.zeros(3, dtype))
        for out in (np.uint8, np.uint16):  # float label data decoded as they inflate
            nrrd_io._float_labels_chunk(np.zeros(3, dtype), np.zeros(3, out), 0,
                                        np.zeros(4, np.int64))
    for dtype in (np.uint8, np.uint16):
        nrrd_io.present_labels(np.ones(3, dtype))


def compile_two_level_kernels() -> None:
    """The two-level field build's own kernels, which a real CT's fields use (more than
    ``sdf.ONE_LEVEL_MAX_VOXELS`` voxels): ≈18 s of compiling its first start would otherwise
    pay. ``vfconsole prepare`` runs it; the warm-up child does not (a start compiles what it
    builds itself, and the child would only compete with it for the cores). The phantom at
    0.2 mm, so that stride 2's coarse cell fits inside the band; and the coarse phantom on a
    gantry-tilted grid (a tilted CT's fields, docs/distance-fields.md "Sheared grids": the
    lattice transform, ≈3 s of compiling)."""
    import numpy as np

    from .anatomy.phantom import make_phantom
    from .anatomy.sdf import build_sdf
    from .anatomy.segmentation import Segmentation

    build_sdf(make_phantom(0.2), progress=False, stride=2)
    seg = make_phantom(0.5)
    T = seg.T_image_ijk.copy()
    T[:3, 2] = np.linalg.norm(T[:3, 2]) * np.array([0.0, np.sin(0.3), np.cos(0.3)])
    build_sdf(Segmentation(seg.layers, seg.segments, T, source="tilted"), progress=False)


def mark_warm() -> None:
    """Write :func:`marker_path`: the kernels of this installation are compiled."""
    path = marker_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("numba kernels compiled\n")


def main() -> int:
    compile_kernels()
    mark_warm()
    return 0


if __name__ == "__main__":
    sys.exit(main())
