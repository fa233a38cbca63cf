"""The columns of a session's sample stream: names, types and units (one place for both sides).

Every column name ends in its unit: ``_mm``, ``_n`` (N), ``_nmm`` (N·mm), ``_s``, ``_ms``,
``_vox`` (voxel counts); unitless columns (rotation entries, flags, states) have none. The
same table goes into ``meta.json`` (``columns``) and the Arrow schema's metadata.

Pose: ``T_robot_ee`` as its rotation ``R_robot_ee_<row><col>`` (9 columns, row-major) and
translation ``p_robot_ee_{x,y,z}_mm`` — the matrix itself, so it reads back bit-exact (a
quaternion would not). Per anatomy ``a`` (names in ``meta["anatomies"]``, the column of each
in ``meta["anatomy_columns"]``): ``d_<slug>_mm`` the burr-surface distance, ``far_<slug>`` the
query's far flag (the distance is then a lower bound), ``damaged_<slug>_vox`` the voxels of
that anatomy newly damaged this tick.
"""

from __future__ import annotations

import re
import zlib

import pyarrow as pa

#: Each samples batch's custom metadata key: the CRC-32 of the batch (docs/formats.md).
BATCH_CHECKSUM_KEY = "crc32"


def batch_checksum(batch: pa.RecordBatch) -> str:
    """CRC-32 (8 hex digits) of ``batch``'s uncompressed Arrow IPC message: what the recorder
    stores with the batch and the reader recomputes from what it decoded, so a flipped byte
    anywhere in the batch (its data, its compression frame or its checksum) shows."""
    return f"{zlib.crc32(batch.serialize()):08x}"

#: Columns that do not depend on the anatomies: (name, arrow type, unit, description).
BASE_COLUMNS: list[tuple[str, pa.DataType, str, str]] = [
    ("t_s", pa.float64(), "s", "time since the session start (meta time_base)"),
    ("tick", pa.int64(), "", "loop tick index (consecutive unless ticks were dropped)"),
    ("lateness_ms", pa.float64(), "ms", "wake-up lateness of the tick"),
    *[(f"R_robot_ee_{r}{c}", pa.float64(), "", "rotation of T_robot_ee")
      for r in range(3) for c in range(3)],
    *[(f"p_robot_ee_{a}_mm", pa.float64(), "mm", "translation of T_robot_ee") for a in "xyz"],
    *[(f"p_image_tip_{a}_mm", pa.float64(), "mm", "burr centre, image frame (LPS)")
      for a in "xyz"],
    *[(f"f_raw_ee_{a}_n", pa.float64(), "N", "raw sensor force, ee frame") for a in "xyz"],
    *[(f"m_raw_ee_{a}_nmm", pa.float64(), "N*mm", "raw sensor moment, ee frame") for a in "xyz"],
    *[(f"f_comp_ee_{a}_n", pa.float64(), "N", "load-compensated force, ee frame")
      for a in "xyz"],
    *[(f"m_comp_ee_{a}_nmm", pa.float64(), "N*mm", "load-compensated moment, ee frame")
      for a in "xyz"],
    *[(f"f_hand_robot_{a}_n", pa.float64(), "N", "F_H, hand force, robot frame") for a in "xyz"],
    *[(f"f_sdf_robot_{a}_n", pa.float64(), "N", "F_SDF, fixture force, robot frame")
      for a in "xyz"],
    *[(f"f_c_robot_{a}_n", pa.float64(), "N", "F_C, compliance command, robot frame")
      for a in "xyz"],
    ("nearest_index", pa.int16(), "", "nearest anatomy (index into meta anatomies; -1 none)"),
    ("robot_state", pa.string(), "", "backend operating state"),
    ("safety", pa.string(), "", "safety layer state"),
    ("hold", pa.bool_(), "", "robot held this tick"),
    ("conditions", pa.string(), "", "safety conditions present (comma-separated)"),
    ("faults", pa.string(), "", "fault latched this tick ('; '-separated, '' none)"),
    ("enable", pa.bool_(), "", "operator enable pressed"),
    ("estop", pa.bool_(), "", "operator e-stop engaged"),
    ("vf_on", pa.bool_(), "", "virtual fixture on"),
    ("drill_on", pa.bool_(), "", "drill on"),
    ("burr_radius_mm", pa.float64(), "mm", "burr radius in force"),
    ("pose_age_ms", pa.float64(), "ms", "age of the pose sample"),
    ("force_age_ms", pa.float64(), "ms", "age of the force sample"),
    ("removed_bone_vox", pa.int32(), "voxels", "drillable voxels removed this tick"),
]


def slug(name: str) -> str:
    """``Bony Labyrinth`` → ``bony_labyrinth`` (column-name safe)."""
    return re.sub(r"[^0-9a-z]+", "_", name.lower()).strip("_") or "anatomy"


def anatomy_slugs(names) -> list[str]:
    """A unique slug per anatomy name (its index appended where two would collide, and a
    counter too where that suffix is itself taken: ``Nerve``, ``Nerve 2``, ``nerve`` →
    ``nerve``, ``nerve_2``, ``nerve_2_1``)."""
    out: list[str] = []
    for i, n in enumerate(names):
        s = slug(n)
        if s in out:
            base, k = f"{s}_{i}", 0
            s = base
            while s in out:
                k += 1
                s = f"{base}_{k}"
        out.append(s)
    return out


def columns(names) -> list[tuple[str, pa.DataType, str, str]]:
    """All sample columns for anatomies ``names`` (in order)."""
    cols = list(BASE_COLUMNS)
    slugs = anatomy_slugs(names)
    cols += [(f"d_{s}_mm", pa.float64(), "mm", f"burr-surface distance to {n}")
             for s, n in zip(slugs, names, strict=True)]
    cols += [(f"far_{s}", pa.bool_(), "", f"distance to {n} is a lower bound (far)")
             for s, n in zip(slugs, names, strict=True)]
    cols += [(f"damaged_{s}_vox", pa.int32(), "voxels", f"voxels of {n} newly damaged")
             for s, n in zip(slugs, names, strict=True)]
    return cols


def schema(names, metadata: dict[str, str] | None = None) -> pa.Schema:
    cols = [c for c, _, _, _ in columns(names)]
    if len(set(cols)) != len(cols):  # (anatomy_slugs makes them unique: a guard, not a path)
        raise ValueError(f"sample columns of anatomies {list(names)} collide")
    return pa.schema([(c, t) for c, t, _, _ in columns(names)], metadata=metadata)


def anatomy_columns(names) -> dict[str, dict[str, str]]:
    """Per anatomy name: its distance, far-flag and damage columns."""
    return {n: {"distance": f"d_{s}_mm", "far": f"far_{s}", "damaged": f"damaged_{s}_vox"}
            for n, s in zip(names, anatomy_slugs(names), strict=True)}


def units(names) -> dict[str, str]:
    return {c: u for c, _, u, _ in columns(names)}
