"""The Poisson refinement's objective is the IPP log-likelihood over the observed domain."""

import numpy as np
import pytest
from model_helpers import BOUNDS, DAY_S, sim_sample

from whyte.trainer.domain import Domain
from whyte.trainer.fit import FitOptions, fit, predicted_histogram, prepare


def _ipp(rate_per_volume, data, expected: float) -> float:
    """Σ log λ(z_i) − ∫_observed λ (λ per basic volume, the integral given)."""
    return float(np.log(rate_per_volume(data.x, data.y, data.t)).sum() - expected)


@pytest.fixture(scope="module")
def fits():
    # No disc and fewer detections than the refinement's sample: its objective
    # is then exactly Σ log λ(z_i) − Σ_β f_β λ(z_β) on these detections.
    sim, det = sim_sample(5, per_day=3000.0)
    domain = Domain.from_coverage(det.coverage, BOUNDS)
    out = {}
    for iters in (0, 30):
        opt = FitOptions(
            clusters=3, periods_s=(DAY_S,), select=False, poisson_iter=iters, disc_diameter_m=0.0
        )
        out[iters] = fit(det.t, det.x, det.y, domain=domain, options=opt)
    data = prepare(det.t, det.x, det.y, np.ones(det.t.size), domain, opt)
    assert det.t.size < opt.subsample
    return sim, data, out, opt


def test_refinement_raises_the_training_ipp_log_likelihood(fits):
    _sim, data, models, _opt = fits
    em, refined = (
        _ipp(m.density, data, float(predicted_histogram(m, data).sum()))
        for m in (models[0], models[30])
    )
    assert refined > em + 50.0  # measured: −8720 → −8540 nats


def test_refinement_moves_toward_the_true_intensity(fits):
    sim, data, models, opt = fits
    volume_h = opt.cell_m**2 * opt.bin_s / 3600.0
    gx, gy = np.meshgrid(data.xc, data.yc, indexing="ij")
    at = (gx[None], gy[None], data.tc[:, None, None])
    truth = sim.intensity(*at)  # per m² per hour, the simulator's closed form
    inside = data.inside[None] & (data.frac[:, None, None] > 0)

    def error(model) -> float:
        return float(
            np.sqrt(np.mean(((model.rate(*at) - truth)[np.broadcast_to(inside, truth.shape)]) ** 2))
        )

    assert error(models[30]) < 0.98 * error(models[0])  # measured: 1.08 → 1.04 per m² h
    # and its likelihood comes closer to the truth's on the same detections
    true_integral = float((truth * volume_h * data.frac[:, None, None] * data.inside).sum())
    true_ll = _ipp(lambda x, y, t: sim.intensity(x, y, t) * volume_h, data, true_integral)
    em, refined = (
        _ipp(m.density, data, float(predicted_histogram(m, data).sum()))
        for m in (models[0], models[30])
    )
    assert abs(true_ll - refined) < abs(true_ll - em)
