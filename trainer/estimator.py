"""`WhyteEstimator`: the fit behind `whyte.fit`, in scikit-learn's manner where it fits.

Where it follows scikit-learn: it is a ``BaseEstimator``; the
hyper-parameters are `FitOptions`' fields (its ``seed`` named
``random_state``), given as keyword arguments and only stored by
``__init__``; ``fit`` validates them and the data and returns ``self``;
learned state ends in ``_``; ``get_params``/``set_params`` work (so
``sklearn.base.clone`` does) and ``check_is_fitted`` knows a fitted one;
using an unfitted estimator raises `whyte.NotFittedError` (a ValueError and
an AttributeError, as scikit-learn's, in whyte's own tree so that robots
catch it without scikit-learn); the same ``random_state`` gives the same model.

Where it does not, and why:

- ``fit(t, x, y)`` takes detections, not a feature matrix ``X`` and a target
  ``y`` (here ``y`` is a coordinate); there is no ``predict`` or ``score``.
  ``rate(x, y, t)`` asks for a place, then a time.
- Times are Unix seconds (float), places metres in the site's frame.
- ``fit`` also needs to know *when and where was watched* (``observed``,
  ``bounds``, ``closed``, ``tz``): unobserved time is not "no people".
- ``random_state`` is an int only (the fit is reproducible by design), not
  a ``RandomState`` or None.
- A model is persisted with ``save``/``whyte.load`` as a versioned msgpack
  snapshot of plain arrays, never pickled. Loading gives the query side's
  `WhyteModel` (numpy only, what robots run), not an estimator: it answers
  the same questions, bit-identically, but cannot be refitted.
"""

from __future__ import annotations

import difflib
import inspect
import os
import warnings
from collections.abc import Mapping
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from sklearn.base import BaseEstimator

from whyte.core.errors import NotFittedError
from whyte.query import snapshot
from whyte.query.coverage import WeekCoverage
from whyte.query.model import WhyteModel
from whyte.trainer.domain import Domain, default_watch, detections_box
from whyte.trainer.fit import FitOptions, validate_detections
from whyte.trainer.fit import fit as fit_model

# FitOptions' fields under scikit-learn's names where they differ.
RENAMED = {"seed": "random_state"}
# The parameters: FitOptions' fields, in order, with their defaults.
PARAMS: dict[str, Any] = {
    RENAMED.get(f.name, f.name): getattr(FitOptions(), f.name) for f in fields(FitOptions)
}
COLUMNS = ("t", "x", "y")


class WhyteEstimator(BaseEstimator):
    """A warped-hypertime model of human presence, fitted to detections.

    Parameters are `whyte.trainer.options.FitOptions`' fields, keyword only,
    with its defaults (``clusters=3``, ``periods_s=None`` (searched),
    ``disc_diameter_m=0.5``, ``cell_m=0.5``, ``bin_s=1800``, …), its ``seed``
    named ``random_state`` (an int, default 0).

    Attributes (after ``fit``)
    --------------------------
    model_ : WhyteModel — the fitted model; ``save`` writes it, ``whyte.load`` reads it.
    periods_ : (p,) periods found (seconds), in the order of the hypertime axes.
    means_ : (c, 2 + 2p) cluster centres in space-hypertime.
    covariances_ : (c, 2 + 2p, 2 + 2p) cluster covariances.
    alphas_ : (c,) weights α_j = m_j / v_j: expected detections per basic volume
        (``cell_m``² × ``bin_s``) at a cluster's peak. Not mixing proportions
        (they do not sum to 1), hence not ``weights_``.
    n_clusters_ : int — clusters used (chosen on held-out data if ``clusters=None``).
    domain_ : Domain — where and when the fit took the data as watched.
    rmsd_ : float — the fitted model's RMSD over the observed training bins (eq. 6).
    """

    def __init__(self, **params: Any) -> None:
        unknown = [name for name in params if name not in PARAMS]
        if unknown:
            raise TypeError(_unknown_message(unknown[0]))
        for name, default in PARAMS.items():
            setattr(self, name, params.get(name, default))

    # -- scikit-learn protocol --------------------------------------------------
    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """The hyper-parameters as given (``deep`` is accepted; nothing nests)."""
        return {name: getattr(self, name) for name in PARAMS}

    def set_params(self, **params: Any) -> WhyteEstimator:
        """Change hyper-parameters; returns self. Fitted attributes stay until the next fit."""
        for name in params:
            if name not in PARAMS:
                raise ValueError(_unknown_message(name))
        for name, value in params.items():
            setattr(self, name, value)
        return self

    def __repr__(self) -> str:
        params = self.get_params().items()
        changed = [f"{name}={value!r}" for name, value in params if not _is_default(name, value)]
        return f"{type(self).__name__}({', '.join(changed)})"

    def __getattr__(self, name: str) -> Any:
        # Only reached for missing attributes: a fitted one asked for too early.
        if name.endswith("_") and not name.startswith("_"):
            raise NotFittedError(
                f"this {type(self).__name__} is not fitted yet (no {name}): call fit(t, x, y) first"
            )
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    # -- fitting ----------------------------------------------------------------
    def fit(
        self,
        t: Any,
        x: ArrayLike | None = None,
        y: ArrayLike | None = None,
        *,
        weights: ArrayLike | None = None,
        observed: ArrayLike | str | Domain | None = None,
        bounds: tuple[float, float, float, float] | None = None,
        closed: str | tuple[float, float] | None = None,
        tz: str = "UTC",
    ) -> WhyteEstimator:
        """Fit to detections; returns self.

        Detections are ``t, x, y`` (Unix s, metres, metres) as three 1-D
        arrays, or one table: an (n, 3) array of (t, x, y) rows, or any
        object with columns ``"t"``, ``"x"``, ``"y"`` (a dict of arrays, a
        DataFrame, a structured array). ``weights`` (n,): counts each
        detection stands for (default 1).

        Where and when was watched (nothing outside teaches the model):

        - ``observed=None``: each local day (``tz``) from its first to its
          last detection, as ``whyte-trainer evaluate`` reads a detection
          file without a range header. Quiet hours *inside* that span count
          as watched and empty; a night between two days does not count.
        - ``observed=[(t0, t1), …]``: the spans really watched (a robot's
          coverage), Unix s, half-open. Detections outside are not used (a
          warning says how many).
        - ``observed="detections"``: the paper's estimate, the union of
          ±15 min around each detection.
        - ``observed=Domain(...)``: a `whyte.trainer.domain.Domain`, as is
          (its ``tz``, not the argument, is the site's zone).

        ``tz`` is the site's IANA zone: its local days, its closed hours and
        the wall clock the model keeps (``model_.clock_tz``: 10:00 is 10:00
        in summer and in winter).

        ``bounds=(xmin, xmax, ymin, ymax)`` in metres (default: the
        detections' box grown by the disc's radius, as ``whyte-trainer fit``
        takes it; with ``space="data"`` only cells within
        1 m of a detection count). ``closed="19:00-07:00"`` declares local
        hours empty: watched, with no one there.
        """
        options = self._options()
        t, x, y = _columns(t, x, y)
        t, x, y, w = validate_detections(t, x, y, weights)
        domain = _domain(t, x, y, observed, bounds, closed, tz, 0.5 * options.disc_diameter_m)
        model = fit_model(t, x, y, weights=w, domain=domain, options=options)
        dropped = float(model.metadata.get("dropped", 0.0))
        if dropped > 0:
            warnings.warn(
                f"{dropped:g} of {w.sum():g} detections (by weight) fall outside the observed "
                "spans or bounds and were not used",
                UserWarning,
                stacklevel=2,
            )
        self._set_fitted(model, domain)
        self.tz_ = domain.tz  # the site's zone: its days, closed hours and the model's clock
        return self

    def __sklearn_is_fitted__(self) -> bool:
        return "model_" in vars(self)

    def _options(self) -> FitOptions:
        params = self.get_params()
        seed = params["random_state"]
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
            raise ValueError(f"random_state must be an int, got {seed!r}")
        names = {new: old for old, new in RENAMED.items()}
        return FitOptions(**{names.get(k, k): v for k, v in params.items()})  # validates all

    def _set_fitted(self, model: WhyteModel, domain: Domain) -> None:
        self.model_ = model
        self.periods_ = model.periods_
        self.means_ = model.means_
        self.covariances_ = model.covariances_
        self.alphas_ = model.alphas_
        self.n_clusters_ = model.n_clusters
        self.domain_ = domain
        self.rmsd_ = float(min(model.metadata["rmsd"]))

    # -- predictions (the fitted WhyteModel's, unchanged) ---------------------
    def rate(self, x: ArrayLike, y: ArrayLike, t: ArrayLike) -> np.ndarray:
        """Expected detections per m² per hour at places (x, y) (m) and times t (Unix s).

        The model's intensity: ``density`` over the basic volume
        ``cell_m``² × ``bin_s``, in m² · h. Broadcasts; note the order (a
        place, then a time), unlike ``fit(t, x, y)``.
        """
        return self._fitted().rate(x, y, t)

    def density(self, x: ArrayLike, y: ArrayLike, t: ArrayLike) -> np.ndarray:
        """Expected detections per basic volume ``cell_m``² × ``bin_s`` around (x, y, t)."""
        return self._fitted().density(x, y, t)

    def box_counts(
        self,
        x0: ArrayLike,
        x1: ArrayLike,
        y0: ArrayLike,
        y1: ArrayLike,
        t0: ArrayLike,
        t1: ArrayLike,
    ) -> np.ndarray:
        """Expected detections in boxes [x0, x1] × [y0, y1] × [t0, t1); broadcasts."""
        return self._fitted().box_counts(x0, x1, y0, y1, t0, t1)

    def map(self, x_edges: ArrayLike, y_edges: ArrayLike, t: ArrayLike) -> np.ndarray:
        """``rate`` at the cell centres of a map: (nx, ny) for a scalar t, else (nt, nx, ny)."""
        return self._fitted().map(x_edges, y_edges, t)

    # -- persistence ------------------------------------------------------------
    def to_bytes(self, version: int = 0) -> bytes:
        """The model as a snapshot (``version``: its sequence number; the trainer counts from 1)."""
        return snapshot.dumps(self._fitted(), version, **self._coverage())

    def _coverage(self) -> dict[str, Any]:
        """The zone, training span and week of watched (and closed) hours the snapshot keeps."""
        domain, tz = self.domain_, self.tz_
        spans = np.concatenate([domain.observed, domain.closed])
        return {
            "tz": tz,
            "training_span": [float(spans[:, 0].min()), float(spans[:, 1].max())],
            "week": WeekCoverage.from_spans(domain.observed, tz, domain.closed).to_plain(),
        }

    def save(self, path: str | os.PathLike, version: int = 0) -> None:
        """Write the snapshot to ``path`` (atomically: a reader never sees half a file)."""
        data = self.to_bytes(version)
        target = Path(path)
        part = target.with_name(target.name + ".part")
        part.write_bytes(data)
        os.replace(part, target)

    def _fitted(self) -> WhyteModel:
        return self.model_  # NotFittedError before fit (``__getattr__``)


def fit(
    t: Any,
    x: ArrayLike | None = None,
    y: ArrayLike | None = None,
    *,
    weights: ArrayLike | None = None,
    observed: ArrayLike | str | Domain | None = None,
    bounds: tuple[float, float, float, float] | None = None,
    closed: str | tuple[float, float] | None = None,
    tz: str = "UTC",
    **params: Any,
) -> WhyteEstimator:
    """``WhyteEstimator(**params).fit(t, x, y, …)``: see both for the arguments."""
    return WhyteEstimator(**params).fit(
        t, x, y, weights=weights, observed=observed, bounds=bounds, closed=closed, tz=tz
    )


WhyteEstimator.__init__.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
    [inspect.Parameter("self", inspect.Parameter.POSITIONAL_OR_KEYWORD)]
    + [
        inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=default)
        for name, default in PARAMS.items()
    ]
)


# -- input ----------------------------------------------------------------------
def _columns(t: Any, x: Any, y: Any) -> tuple[Any, Any, Any]:
    """(t, x, y) from three arrays or one table; ValueError naming what was expected."""
    if x is not None and y is not None:
        return _seconds(t), x, y
    if x is not None or y is not None:
        raise ValueError("pass t, x and y (three arrays), or one table of t, x, y")
    table = t
    if _has_columns(table):
        missing = [c for c in COLUMNS if not _has_column(table, c)]
        if missing:
            raise ValueError(
                f"a table of detections needs columns 't', 'x', 'y'; missing {missing}"
            )
        t, x, y = (np.asarray(table[c]) for c in COLUMNS)
        return _seconds(t), x, y
    try:
        rows = np.asarray(table, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(
            "detections must be t, x, y arrays, an (n, 3) array of (t, x, y) rows, "
            f"or a table with columns t, x, y; got {type(table).__name__}"
        ) from None
    if rows.ndim != 2 or rows.shape[1] != 3:
        raise ValueError(f"rows of detections must have shape (n, 3) for t, x, y, got {rows.shape}")
    return rows[:, 0], rows[:, 1], rows[:, 2]


def _seconds(t: Any) -> Any:
    if np.asarray(t).dtype.kind == "M":
        raise ValueError(
            "t must be Unix seconds (float), got datetime64: convert with "
            "t.astype('datetime64[ns]').astype('int64') / 1e9"
        )
    return t


def _has_columns(table: Any) -> bool:
    if isinstance(table, np.ndarray):
        return table.dtype.names is not None
    return isinstance(table, Mapping) or hasattr(table, "columns")


def _has_column(table: Any, name: str) -> bool:
    if isinstance(table, np.ndarray):
        return name in table.dtype.names
    if isinstance(table, Mapping):
        return name in table
    return name in list(table.columns)


def _domain(
    t: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    observed: Any,
    bounds: Any,
    closed: Any,
    tz: str,
    pad_m: float,
) -> Domain:
    """The observed domain the fit sums over (see `WhyteEstimator.fit`); by default the
    one `whyte-trainer fit` takes for a file that does not say (`default_watch`, the
    detections' box grown by the disc's radius `pad_m`)."""
    if isinstance(observed, Domain):
        if bounds is not None or closed is not None:
            raise ValueError("with observed=Domain(...), give bounds and closed hours in it")
        return observed
    if isinstance(observed, str) and observed == "detections":
        return Domain.from_data(t, x, y, bounds=bounds, closed_hours=closed, tz=tz)
    if isinstance(observed, str):
        raise ValueError(
            f"observed must be None, 'detections', spans or a Domain, got {observed!r}"
        )
    if bounds is None:
        bounds = detections_box(x, y, pad_m)
    if observed is None:
        observed = default_watch(t, tz)
    return Domain.from_coverage(observed, bounds, closed, tz)


def _unknown_message(name: str) -> str:
    near = [RENAMED[name]] if name in RENAMED else difflib.get_close_matches(name, PARAMS, n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    names = ", ".join(PARAMS)
    return f"unknown parameter {name!r}{hint}; parameters are FitOptions' fields: {names}"


def _is_default(name: str, value: Any) -> bool:
    default = PARAMS[name]
    try:
        return value is default or bool(value == default)
    except (TypeError, ValueError):  # an array compared with a tuple or None
        return False
