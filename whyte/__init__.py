"""whyte: warped-hypertime models of human presence for service robots.

Fit a model to detections (t in Unix seconds, x and y in metres), ask it for
the expected rate of detections per m² per hour at a place and a time, and
hand it to robots as a snapshot that numpy alone evaluates:

>>> import whyte
>>> from whyte.ingest.sim import Simulator
>>> day = Simulator(seed=3, detections_per_day=3000).sample(1_796_601_600, days=1)
>>> model = whyte.fit({"t": day.t, "x": day.x, "y": day.y})   # or fit(t, x, y), or (n, 3) rows
>>> model
WhyteEstimator()
>>> robot = whyte.load(model.to_bytes())                      # a WhyteModel, as robots hold it
>>> noon = 1_796_601_600 + 12.5 * 3600
>>> print(robot.rate(0.0, 8.0, noon) == model.rate(0.0, 8.0, noon))
True

Importing whyte is light: `fit` and `WhyteEstimator` load the trainer (and
scikit-learn) on first use; `load`, `WhyteModel` and `QueryPeer` never do.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

# The one version number: pyproject.toml reads it (setuptools dynamic version).
__version__ = "0.1.0"

__all__ = [
    "NotFittedError",
    "QueryPeer",
    "SnapshotError",
    "WhyteEstimator",
    "WhyteModel",
    "fit",
    "load",
]

# Public name -> the module that owns it, imported on first access.
_HOMES = {
    "fit": "whyte.trainer.estimator",
    "WhyteEstimator": "whyte.trainer.estimator",
    "NotFittedError": "whyte.trainer.estimator",
    "load": "whyte.query.snapshot",
    "SnapshotError": "whyte.query.snapshot",
    "WhyteModel": "whyte.query.model",
    "QueryPeer": "whyte.query.peer",
}

if TYPE_CHECKING:
    from whyte.query.model import WhyteModel
    from whyte.query.peer import QueryPeer
    from whyte.query.snapshot import SnapshotError, load
    from whyte.trainer.estimator import NotFittedError, WhyteEstimator, fit


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module 'whyte' has no attribute {name!r}")
    value = getattr(import_module(_HOMES[name]), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
