"""Predicted presence as a nav2 costmap-filter mask: PGM + YAML files, or an OccupancyGrid.

The cost of a cell over an interval [t0, t1) is the probability, in percent,
of at least one people detection in that cell during the interval, from the
model's expected count λ of the cell (Poisson): ``cost = round(100 (1 − e^−λ))``,
0 (nobody expected) .. 100 (certain).

Files follow nav2 map_server's loader (``nav2_map_server/src/map_io.cpp``):
``PREFIX.pgm`` is a binary 8-bit greyscale image whose row 0 is the top of the
map (the largest y) and whose column 0 is the smallest x; ``PREFIX.yaml``
names it with ``mode: raw``, in which map_server takes each pixel value as the
cell's occupancy value (0..100 kept, anything else unknown) — so the mask
cell is exactly the cost, with no thresholds involved (``negate``,
``occupied_thresh`` and ``free_thresh`` are written because the loader
requires them; raw mode ignores them). ``origin`` is the world position of
the lower-left corner of the lower-left cell, yaw 0.

Hours nobody watched are not free: when most of [t0, t1) falls in hours the
model never observed (`Exposure.unobserved` ≥ ``UNWATCHED_SHARE``), every
cell is unknown (pixel 255, which raw mode reads as −1, "unknown", and a
speed or keepout filter does not read as "no limit") or a conservative cost
the operator declares (``--unobserved 60``); a partly unwatched interval
keeps its prediction with a warning. A snapshot without coverage is warned
about and kept.

The live output is the same grid as a ``nav_msgs/msg/OccupancyGrid`` in CDR
(hand-encoded here, numpy only; tested against rosbags' deserializer):
``data[i + width * j]`` is cell (x index i, y index j), row-major from the
origin, as map_server publishes it.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from whyte.query.coverage import Exposure
from whyte.query.questions import p_any

__all__ = [
    "OCCUPANCY_GRID",
    "OCCUPANCY_GRID_HASH",
    "ROS_DISTRO",
    "UNKNOWN",
    "Mask",
    "add_unobserved_argument",
    "covered_mask",
    "mask_from_counts",
    "occupancy_grid_cdr",
    "parse_unobserved",
    "write_map",
]

ROS_DISTRO = "jazzy"
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
# RIHS01 type hash (REP-2016) of nav_msgs/msg/OccupancyGrid in ROS 2 Jazzy, computed with
# rosbags' Typestore.hash_rihs01 on its Jazzy store (the test recomputes it, and checks the
# same computation gives std_msgs/msg/String the hash printed in rmw_zenoh's design.md).
OCCUPANCY_GRID_HASH = "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7"


UNKNOWN = 255  # map_server (mode raw) keeps 0..100 and reads anything else as unknown (-1)
UNWATCHED_SHARE = 0.5  # an interval at least this unobserved is not predicted at all


def add_unobserved_argument(parser: Any) -> None:
    """`--unobserved` of `map --format nav2` and `costmap`: the value of hours nobody watched."""
    parser.add_argument(
        "--unobserved",
        default="unknown",
        metavar="unknown|COST",
        help="nav2 masks: every cell's value when most of the interval falls in hours the "
        "model never observed: unknown (pixel 255, -1 in the grid; default) or a "
        "conservative cost 0..100; never 'free'",
    )


def parse_unobserved(text: str) -> int:
    """`--unobserved`: ``unknown`` (255 → −1) or a cost 0..100 declared for unwatched hours."""
    if str(text).strip().lower() == "unknown":
        return UNKNOWN
    try:
        cost = int(text)
    except ValueError:
        cost = -1
    if not 0 <= cost <= 100:
        raise ValueError(f"--unobserved expects 'unknown' or a cost 0..100, got {text!r}")
    return cost


@dataclass(frozen=True)
class Mask:
    """A cost grid: ``cost[i, j]`` (0..100) for x cell i and y cell j, square cells."""

    cost: np.ndarray  # (nx, ny) uint8
    origin_x: float
    origin_y: float
    resolution: float

    @property
    def width(self) -> int:
        return int(self.cost.shape[0])

    @property
    def height(self) -> int:
        return int(self.cost.shape[1])

    def unknown_cells(self) -> int:
        return int((self.cost == UNKNOWN).sum())

    def max_known_cost(self) -> int | None:
        """The highest cost of a known cell; None when every cell is unknown."""
        known = self.cost[self.cost != UNKNOWN]
        return int(known.max()) if known.size else None

    def summary(self) -> str:
        """'max cost 37' (and how many cells are unknown), for log lines."""
        top, unknown = self.max_known_cost(), self.unknown_cells()
        if top is None:
            return "every cell unknown"
        return f"max cost {top}" + (f", {unknown} cells unknown" if unknown else "")


def mask_from_counts(counts: np.ndarray, x_edges: np.ndarray, y_edges: np.ndarray) -> Mask:
    """The mask of expected detections per cell (nx, ny) over an interval."""
    counts = np.asarray(counts, dtype=float)
    dx, dy = float(x_edges[1] - x_edges[0]), float(y_edges[1] - y_edges[0])
    if not math.isclose(dx, dy, rel_tol=1e-9):
        raise ValueError(f"nav2 maps need square cells, got {dx:g} x {dy:g} m")
    if counts.shape != (x_edges.size - 1, y_edges.size - 1):
        raise ValueError("counts do not match the grid's edges")
    lam = np.clip(np.nan_to_num(counts, nan=0.0, posinf=1e300), 0.0, None)
    cost = np.rint(100.0 * p_any(lam)).astype(np.uint8)  # whyte-query map --quantity p-any
    return Mask(cost, float(x_edges[0]), float(y_edges[0]), dx)


def covered_mask(mask: Mask, exposure: Exposure | None, fill: int) -> tuple[Mask, str | None]:
    """The mask, every cell `fill` when the interval was mostly never observed; and the
    warning to show (None when all of it was observed or declared closed)."""
    if exposure is None:
        return mask, "note: this snapshot records no coverage: the mask may cover unwatched hours"
    if not exposure.any_unobserved:
        return mask, None
    share = f"{exposure.unobserved:.0%} of this interval falls in hours the model never observed"
    if exposure.unobserved < UNWATCHED_SHARE:
        return mask, f"WARNING: {share}: the cost there is an extrapolation"
    what = "unknown (-1)" if fill == UNKNOWN else f"cost {fill} (declared for unwatched hours)"
    filled = Mask(np.full_like(mask.cost, fill), mask.origin_x, mask.origin_y, mask.resolution)
    return filled, f"WARNING: {share}: every cell is {what}, not free"


def pgm_bytes(mask: Mask) -> bytes:
    """Binary PGM (P5, maxval 255): row 0 = the largest y, column 0 = the smallest x."""
    image = mask.cost.T[::-1]  # (height, width), top row first
    head = f"P5\n# whyte presence mask: cost = pixel (mode raw)\n{mask.width} {mask.height}\n255\n"
    return head.encode("ascii") + np.ascontiguousarray(image, dtype=np.uint8).tobytes()


def yaml_text(mask: Mask, image_name: str) -> str:
    """map_server's map YAML for `image_name` (a file beside the YAML)."""
    return (
        f"image: {image_name}\n"
        "mode: raw\n"
        f"resolution: {mask.resolution!r}\n"
        f"origin: [{mask.origin_x!r}, {mask.origin_y!r}, 0.0]\n"
        "negate: 0\n"
        "occupied_thresh: 0.65\n"
        "free_thresh: 0.25\n"
    )


def write_map(prefix: str | Path, mask: Mask) -> tuple[Path, Path]:
    """Write PREFIX.pgm and PREFIX.yaml (each atomically); returns both paths."""
    prefix = Path(prefix)
    pgm, yml = prefix.with_name(prefix.name + ".pgm"), prefix.with_name(prefix.name + ".yaml")
    _atomic_write(pgm, pgm_bytes(mask))
    _atomic_write(yml, yaml_text(mask, pgm.name).encode())
    return pgm, yml


def _atomic_write(path: Path, data: bytes) -> None:
    """A planner reloading the mask never sees half a file."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


# -- nav_msgs/msg/OccupancyGrid in CDR (little endian) ------------------------------------


def _cdr_string(text: str, pos: int) -> tuple[bytes, int]:
    """A CDR string at body position `pos` (4-aligned): length incl. NUL, bytes, NUL."""
    data = text.encode("utf-8") + b"\0"
    pad = (-pos) % 4
    return b"\0" * pad + struct.pack("<I", len(data)) + data, pos + pad + 4 + len(data)


def occupancy_grid_cdr(mask: Mask, stamp_s: float, frame_id: str = "map") -> bytes:
    """The mask as a serialised ``nav_msgs/msg/OccupancyGrid`` (encapsulation CDR_LE)."""
    sec = math.floor(stamp_s)
    nsec = min(round((stamp_s - sec) * 1e9), 999_999_999)
    body = bytearray(struct.pack("<iI", sec, nsec))  # header.stamp
    frame, pos = _cdr_string(frame_id, len(body))
    body += frame
    pad = (-pos) % 4
    body += b"\0" * pad + struct.pack("<iI", sec, nsec)  # info.map_load_time
    body += struct.pack("<fII", mask.resolution, mask.width, mask.height)
    body += b"\0" * ((-len(body)) % 8)  # origin: Pose, 8-aligned doubles
    body += struct.pack("<7d", mask.origin_x, mask.origin_y, 0.0, 0.0, 0.0, 0.0, 1.0)
    cells = np.ascontiguousarray(mask.cost.T, dtype=np.int8).tobytes()  # row j = y index
    body += struct.pack("<I", len(cells)) + cells
    return b"\x00\x01\x00\x00" + bytes(body)
