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
scikit-learn) on first use; `load`, `WhyteModel`, `QueryPeer` and the
exceptions never do. Every exception whyte raises on purpose is a
`WhyteError` (the tree is drawn in `whyte.core.errors`).
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

# The one version number: pyproject.toml reads it (setuptools dynamic version).
__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "DataError",
    "NoModelError",
    "NotFittedError",
    "QueryPeer",
    "SnapshotError",
    "WhyteError",
    "WhyteEstimator",
    "WhyteModel",
    "__version__",
    "fit",
    "load",
]

# Public name -> the module that owns it, imported on first access.
_HOMES = {
    "fit": "whyte.trainer.estimator",
    "WhyteEstimator": "whyte.trainer.estimator",
    "load": "whyte.query.snapshot",
    "WhyteError": "whyte.core.errors",
    "DataError": "whyte.core.errors",
    "NotFittedError": "whyte.core.errors",
    "SnapshotError": "whyte.core.errors",
    "ConfigError": "whyte.core.settings",
    "NoModelError": "whyte.query.peer",
    "WhyteModel": "whyte.query.model",
    "QueryPeer": "whyte.query.peer",
}

if TYPE_CHECKING:
    from whyte.core.errors import DataError, NotFittedError, SnapshotError, WhyteError
    from whyte.core.settings import ConfigError
    from whyte.query.model import WhyteModel
    from whyte.query.peer import NoModelError, QueryPeer
    from whyte.query.snapshot import load
    from whyte.trainer.estimator import WhyteEstimator, fit


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module 'whyte' has no attribute {name!r}")
    value = getattr(import_module(_HOMES[name]), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(__all__)  # the API only, not this module's helpers or loaded sub-packages
