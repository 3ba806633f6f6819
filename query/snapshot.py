"""Versioned msgpack snapshot of a `WhyteModel`: plain arrays and metadata, never pickle.

Layout (msgpack map, string keys)::

    {"whyte": FORMAT_VERSION, "body": <bin>, "crc32": <int>}

`body` is itself a msgpack map::

    {"v": model version (int), "p": periods_s (raw little-endian float64),
     "mu": means, "cov": covariance upper triangles (row-major, per cluster),
     "a": alpha (raw little-endian float32: the model holds them at float32
     precision), "c": clusters, "cell": cell_m, "bin": bin_s,
     "meta": {…plain values…},
     # format 2: what the model covers, each optional, validated on load
     "site": str, "area": str, "tz": IANA zone, "span": [t0, t1] of training,
     "week": {"tz", "bin_s", "observed": <bits>, "closed": <bits>},
     # optional in format 2: the counts' over-dispersion (absent: Poisson)
     "dispersion": float >= 0,
     # optional in format 2: the dispersion by box volume (query/dispersion.py)
     "dtab": [[volume_m2s, dispersion], ...],
     # optional in format 2: the per-cell spatial layer (query/spatial.py)
     "sp": {"x0", "y0", "cell", "nx", "ny", "q": <zlib int8 codes>},
     # optional in format 2: the hours of day the training watched (query/watch.py)
     "hold": {"bin": bin_s, "bits": <packed bits>},
     # format 3, optional: the zone whose wall-clock time the model keeps
     "clock": IANA zone,
     # format 4: a level per weekday over the mixture (query/levels.py)
     "wk": [7 numbers, Monday first]}

Format 2 adds the coverage fields; they come from, and load back into, the
metadata keys ``site``, ``area``, ``tz``, ``training_span`` and ``week`` (the
plain form of `whyte.query.coverage.WeekCoverage`). Format 1 snapshots (no
coverage fields) still load: their answers say the coverage is unknown.
``dispersion`` (metadata key ``dispersion``) is the negative binomial
dispersion of the answers' intervals, measured on held-out training days; a
snapshot without it (written before it was measured) answers with Poisson
intervals, as it did. ``dtab`` (metadata key ``dispersion_table``) is that
dispersion measured at several box volumes; an answer interpolates it for
its own box. A snapshot without it answers every box with ``dispersion``,
and a build that predates it ignores it and does the same.
A body without ``sp`` has no spatial layer, one without ``hold`` no
fallback outside the watched hours: the mixture alone answers, as before
either existed.

Format 3 changes what time means: a model with a ``clock`` zone projects
wall-clock seconds of that zone (`WhyteModel.clock_tz`); without one it
projects UTC seconds. Formats 1 and 2 were all fitted on UTC seconds, so
they load with no clock whatever their ``tz`` says, and answer as before.

Format 4 is format 3 with weekday levels (``wk``), and only a model that has
them is written as format 4: a build that predates them refuses the
snapshot ("format version 4 is not supported") instead of answering every
weekday at the mixture's level without a word; a model without levels stays
format 3, readable by every robot that reads format 3.

The crc32 covers the body bytes, so any flipped bit is caught before the body
is parsed. Only upper triangles of the covariances are stored (a 3-cluster,
2-period model is about 0.7 KiB with its metadata). Arrays round-trip
bit-exactly, so a loaded model predicts exactly what the trainer's did.
"""

from __future__ import annotations

import os
import zlib
from pathlib import Path
from typing import Any, BinaryIO

import msgpack
import numpy as np

from whyte.core.errors import SnapshotError
from whyte.core.timeparse import site_zone
from whyte.query.coverage import WeekCoverage
from whyte.query.dispersion import DispersionTable, check_dispersion
from whyte.query.levels import WeekdayLevels
from whyte.query.model import WhyteModel
from whyte.query.spatial import SpatialLayer
from whyte.query.watch import DailyWatch

FORMAT_VERSION = 3  # of a model without weekday levels
LEVELS_FORMAT = 4  # of a model with them
READABLE_VERSIONS = (1, 2, 3, 4)
SNAPSHOT_SCHEMA = "whyte/snapshot/3"  # the zenoh encoding schema of a published snapshot
MAX_SNAPSHOT_BYTES = 1 << 20  # unpack bound: a model is a few KiB
MAX_VERSION = (1 << 53) - 1  # versions count retrains; beyond this a JSON reader loses digits


def dumps(model: WhyteModel, version: int, **meta: Any) -> bytes:
    """Serialise `model` as snapshot `version` (the model's sequence number).

    Extra keyword metadata is merged over `model.metadata`; values must be
    plain msgpack types (numbers, strings, lists, dicts).
    """
    if isinstance(version, bool) or not isinstance(version, int) or not 0 <= version <= MAX_VERSION:
        raise ValueError(f"version must be an integer in 0..{MAX_VERSION}, got {version!r}")
    c, d = model.means_.shape
    iu = np.triu_indices(d)
    metadata = _plain({**model.metadata, **meta})
    fields = _coverage_fields(metadata)
    body = {
        "v": version,
        "c": c,
        "cell": model.cell_m,
        "bin": model.bin_s,
        "p": _raw(model.periods_),
        "mu": _raw(model.means_, "<f4"),
        "cov": _raw(model.covariances_[:, iu[0], iu[1]], "<f4"),
        "a": _raw(model.alphas_, "<f4"),
        "meta": metadata,
        **fields,
    }
    if model.spatial is not None:
        body["sp"] = model.spatial.to_plain()
    if model.watch is not None:
        body["hold"] = model.watch.to_plain()
    if model.clock_tz is not None:
        body["clock"] = model.clock_tz
    if model.levels is not None:
        body["wk"] = model.levels.to_plain()
    try:
        body_bytes = msgpack.packb(body, use_bin_type=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"snapshot metadata must be plain msgpack values: {exc}") from None
    return msgpack.packb(
        {
            "whyte": FORMAT_VERSION if model.levels is None else LEVELS_FORMAT,
            "body": body_bytes,
            "crc32": zlib.crc32(body_bytes),
        },
        use_bin_type=True,
    )


def loads(data: bytes, max_bytes: int = MAX_SNAPSHOT_BYTES) -> WhyteModel:
    """Parse a snapshot; raises SnapshotError with a clear message if it is unusable."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise SnapshotError(f"snapshot must be bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise SnapshotError(f"snapshot of {len(data)} bytes exceeds {max_bytes}")
    outer = _unpack(bytes(data), "snapshot")
    if not isinstance(outer, dict) or "whyte" not in outer:
        raise SnapshotError("not a whyte snapshot (no 'whyte' format field)")
    if outer["whyte"] not in READABLE_VERSIONS or isinstance(outer["whyte"], bool):
        raise SnapshotError(
            f"snapshot format version {outer['whyte']!r} is not supported "
            f"(this build reads versions {', '.join(map(str, READABLE_VERSIONS))})"
        )
    body_bytes, crc = outer.get("body"), outer.get("crc32")
    if not isinstance(body_bytes, bytes) or not isinstance(crc, int):
        raise SnapshotError("snapshot lacks its body or checksum")
    if zlib.crc32(body_bytes) != crc:
        raise SnapshotError("snapshot checksum mismatch: the data is corrupt")
    body = _unpack(body_bytes, "snapshot body")
    try:
        fmt = outer["whyte"]
        return _model(body, _clock(body) if fmt >= 3 else None, _levels(body, fmt))
    except (KeyError, TypeError, ValueError) as exc:
        raise SnapshotError(f"snapshot body is malformed: {exc}") from None


def load(source: bytes | bytearray | memoryview | str | os.PathLike | BinaryIO) -> WhyteModel:
    """A model from snapshot bytes, a snapshot file's path, or a binary file object.

    Raises SnapshotError (naming the file) if the content is not a usable
    snapshot, OSError if the file cannot be read.
    """
    if isinstance(source, bytes | bytearray | memoryview):
        return loads(source)
    if isinstance(source, str | os.PathLike):
        path = Path(source)
        with path.open("rb") as file:
            return _load_file(file, str(path))
    if hasattr(source, "read"):
        return _load_file(source, getattr(source, "name", "file"))
    raise TypeError(
        f"load takes snapshot bytes, a path or a binary file, got {type(source).__name__}"
    )


def _load_file(file: BinaryIO, name: str) -> WhyteModel:
    data = file.read(MAX_SNAPSHOT_BYTES + 1)  # bounded: a bigger file is refused unread
    if not isinstance(data, bytes):
        raise TypeError(f"{name}: open the snapshot in binary mode ('rb')")
    if len(data) > MAX_SNAPSHOT_BYTES:
        raise SnapshotError(f"{name}: larger than {MAX_SNAPSHOT_BYTES} bytes, not a snapshot")
    try:
        return loads(data)
    except SnapshotError as exc:
        raise SnapshotError(f"{name}: {exc}") from None


def snapshot_version(data: bytes) -> int:
    """The model version stored in a snapshot (validates it fully)."""
    return int(loads(data).metadata["version"])


def _clock(body: dict) -> str | None:
    """The format-3 model clock: an IANA zone, or None (UTC seconds) when absent."""
    if "clock" not in body:
        return None
    clock = body["clock"]
    if not isinstance(clock, str) or not clock:
        raise ValueError("field 'clock' must be a non-empty string")
    _check_zone(clock)
    return clock


def _levels(body: dict, fmt: int) -> WeekdayLevels | None:
    """The weekday levels: in format 4, and only there (a format-3 reader would drop them)."""
    if fmt < LEVELS_FORMAT:
        if "wk" in body:
            raise ValueError(f"weekday levels ('wk') need format {LEVELS_FORMAT}, not {fmt}")
        return None
    if "wk" not in body:
        raise ValueError(f"a format-{LEVELS_FORMAT} snapshot must have its weekday levels ('wk')")
    return WeekdayLevels.from_plain(body["wk"])


def _model(body: dict, clock_tz: str | None, levels: WeekdayLevels | None) -> WhyteModel:
    c = int(body["c"])
    periods = _array(body["p"], "p")
    p = periods.size
    d = 2 + 2 * p
    means = _array(body["mu"], "mu", "<f4").reshape(c, d)
    tri = _array(body["cov"], "cov", "<f4").reshape(c, d * (d + 1) // 2)
    covs = np.zeros((c, d, d))
    iu = np.triu_indices(d)
    covs[:, iu[0], iu[1]] = tri
    covs[:, iu[1], iu[0]] = tri
    version = body["v"]
    if isinstance(version, bool) or not isinstance(version, int) or not 0 <= version <= MAX_VERSION:
        raise ValueError(f"version must be an integer in 0..{MAX_VERSION}, got {version!r}")
    meta = dict(body.get("meta") or {})
    meta.update(_coverage_meta(body))
    meta["version"] = version
    return WhyteModel(
        periods,
        means,
        covs,
        _array(body["a"], "a", "<f4"),
        float(body["cell"]),
        float(body["bin"]),
        meta,
        SpatialLayer.from_plain(body["sp"]) if "sp" in body else None,
        DailyWatch.from_plain(body["hold"]) if "hold" in body else None,
        clock_tz=clock_tz,
        levels=levels,
    )


COVERAGE_KEYS = ("site", "area", "tz", "training_span", "week")


def _coverage_fields(metadata: dict[str, Any]) -> dict[str, Any]:
    """Pop the coverage keys and the dispersions out of `metadata` into checked body fields."""
    fields: dict[str, Any] = {}
    for name in ("site", "area", "tz"):
        value = metadata.pop(name, None)
        if value is not None:
            if not isinstance(value, str) or not value:
                raise ValueError(f"snapshot {name} must be a non-empty string, got {value!r}")
            fields[name] = value
    span = metadata.pop("training_span", None)
    if span is not None:
        fields["span"] = _span(span)
    week = metadata.pop("week", None)
    if week is not None:
        fields["week"] = WeekCoverage.from_plain(week).to_plain()
    if "tz" in fields:
        _check_zone(fields["tz"])
    dispersion = metadata.pop("dispersion", None)
    if dispersion is not None:
        fields["dispersion"] = check_dispersion(dispersion)
    table = metadata.pop("dispersion_table", None)
    if table is not None:
        fields["dtab"] = DispersionTable.from_plain(table).to_plain()
    return fields


def _coverage_meta(body: dict) -> dict[str, Any]:
    """The format-2 coverage fields and the dispersions as metadata; absent ones stay absent."""
    meta: dict[str, Any] = {}
    for name in ("site", "area", "tz"):
        if name in body:
            if not isinstance(body[name], str) or not body[name]:
                raise ValueError(f"field {name!r} must be a non-empty string")
            meta[name] = body[name]
    if "tz" in meta:
        _check_zone(meta["tz"])
    if "span" in body:
        meta["training_span"] = _span(body["span"])
    if "week" in body:
        meta["week"] = WeekCoverage.from_plain(body["week"]).to_plain()
    if "dispersion" in body:
        meta["dispersion"] = check_dispersion(body["dispersion"])
    if "dtab" in body:
        meta["dispersion_table"] = DispersionTable.from_plain(body["dtab"]).to_plain()
    return meta


def _span(value: Any) -> list[float]:
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise ValueError(f"training span must be [t0, t1], got {value!r}")
    t0, t1 = (float(v) for v in value)
    if not (np.isfinite(t0) and np.isfinite(t1) and t0 <= t1):
        raise ValueError(f"training span must be finite with t0 <= t1, got {value!r}")
    return [t0, t1]


def _check_zone(name: str) -> None:
    site_zone(name)


def _unpack(data: bytes, what: str) -> Any:
    unpacker = msgpack.Unpacker(
        raw=False, strict_map_key=True, max_buffer_size=MAX_SNAPSHOT_BYTES, max_ext_len=0
    )
    try:
        unpacker.feed(data)
        value = unpacker.unpack()
    except msgpack.OutOfData:
        raise SnapshotError(f"{what} is not valid msgpack: truncated") from None
    except (
        msgpack.FormatError,
        msgpack.StackError,
        msgpack.BufferFull,
        ValueError,
        TypeError,
    ) as exc:
        raise SnapshotError(f"{what} is not valid msgpack: {exc}") from None
    try:
        unpacker.unpack()
    except msgpack.OutOfData:
        return value
    except (msgpack.FormatError, msgpack.StackError, ValueError, TypeError):
        pass
    raise SnapshotError(f"{what} is not valid msgpack: extra bytes after the data")


def _raw(a: np.ndarray, dtype: str = "<f8") -> bytes:
    return np.ascontiguousarray(a, dtype=dtype).tobytes()


def _array(raw: Any, name: str, dtype: str = "<f8") -> np.ndarray:
    size = np.dtype(dtype).itemsize
    if not isinstance(raw, bytes) or len(raw) % size:
        raise ValueError(f"field {name!r} must be {dtype} bytes")
    return np.frombuffer(raw, dtype=dtype).astype(float)


def _plain(value: Any) -> Any:
    """numpy scalars and arrays → plain Python values msgpack can store."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value
