"""One entry point for every anatomy SOURCE the commands accept.

``SOURCE`` is ``phantom`` (the embedded phantom), a ``.nrrd``/``.seg.nrrd`` file (Slicer
segmentation or label map) or a folder of FIVRS PNG slices. ``labels`` (a label table) and
``spacing_mm`` (voxel size) are accepted for every kind and used where the kind needs them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .labels import LabelTable, read_label_table
from .segmentation import Segmentation, SegmentationError

PHANTOM = "phantom"


def load_source(source: str | Path, labels: str | Path | LabelTable | None = None,
                spacing_mm=None, header_json: str | Path | None = None) -> Segmentation:
    """Load ``source`` into a :class:`Segmentation` (image frame LPS mm).

    Args:
        source: ``"phantom"``, a NRRD file, or a PNG-stack folder.
        labels: label table path (or a read table); required for PNG stacks, optional for
            label maps, ignored (with a warning) for Slicer segmentations.
        spacing_mm: voxel size (one or three numbers, mm); required for PNG stacks without a
            header JSON; for the phantom it sets the grid spacing; refused for NRRD files,
            whose header defines it.
        header_json: NRRD header JSON giving a PNG stack's orientation and origin.
    """
    table = read_label_table(labels) if isinstance(labels, (str, Path)) else labels
    if str(source) == PHANTOM:
        from .phantom import make_phantom

        if spacing_mm is None:
            return make_phantom()
        values = {float(v) for v in np.atleast_1d(spacing_mm)}
        if len(values) != 1:
            raise SegmentationError("phantom: --spacing must be one number (isotropic mm)")
        return make_phantom(values.pop())
    path = Path(source)
    if path.is_dir():
        from .png_stack import read_png_stack

        if table is None:
            raise SegmentationError(f"{path}: a PNG stack needs --labels (e.g. labels.csv) to "
                                    "map its colours to anatomies")
        return read_png_stack(path, table, spacing_mm, header_json)
    if path.is_file():
        if not path.name.lower().endswith((".nrrd", ".nhdr")):
            raise SegmentationError(f"{path}: unsupported file type; expected .seg.nrrd or "
                                    ".nrrd, a PNG-stack folder, or 'phantom'")
        if spacing_mm is not None:
            raise SegmentationError(f"{path}: --spacing is only for PNG stacks and the "
                                    "phantom; a NRRD file's header gives its geometry")
        from .nrrd_io import read_nrrd_segmentation

        return read_nrrd_segmentation(path, table)
    raise SegmentationError(f"{source}: no such file or folder (and not 'phantom')")
