"""host.identify: accuracy on the paper's plant, refusals, the numerics underneath."""

import numpy as np
import pytest
from scipy import signal

from host import identify as idf
from host.errors import HostError
from host.identify import output_error, sampling

NUM, DEN = idf.PAPER_NUM, idf.PAPER_DEN  # the paper's G(s), rpm per unit duty
DC_GAIN = NUM[-1] / DEN[-1]
prbs_run = idf.prbs_run


@pytest.fixture(scope="module")
def paper_fit():
    t_s, duty, rpm = prbs_run(seed=0)
    return idf.estimate(t_s[1] - t_s[0], duty, rpm, 3, 1)


def test_paper_plant_coefficients_within_the_issue_tolerances(paper_fit):
    # den = s^3 + a2 s^2 + a1 s + a0, num = b1 s + b0
    rel_den = paper_fit.den[1:] / DEN[1:] - 1
    rel_num = paper_fit.num / NUM - 1
    assert abs(rel_den[0]) < 0.005 and abs(rel_den[1]) < 0.005  # a2, a1
    assert abs(rel_num[0]) < 0.005  # b1
    assert abs(rel_den[2]) < 0.05 and abs(rel_num[1]) < 0.05  # a0, b0: the near-cancelling pair
    assert abs(paper_fit.dc_gain / DC_GAIN - 1) < 0.002
    assert paper_fit.initial_state == "zero"  # the record starts at rest: BIC keeps it so


def test_paper_plant_validation_on_fresh_data_matches_the_true_model(paper_fit):
    t_s, duty, rpm = prbs_run(seed=101)
    dt_s = t_s[1] - t_s[0]
    fit_true, _ = idf.compare(NUM, DEN, dt_s, duty, rpm)
    fit_ours, _ = idf.compare(paper_fit.num, paper_fit.den, dt_s, duty, rpm)
    assert fit_true > 98.5  # 40 dB SNR: about 99 %
    assert abs(fit_ours - fit_true) <= 0.2


def test_uncertainty_is_reported_and_covers_the_error(paper_fit):
    unc = paper_fit.uncertainty
    assert unc is not None and unc.den_std[0] == 0
    assert np.all(unc.den_std[1:] > 0) and np.all(unc.num_std > 0)
    # one-sigma values about the Cramer-Rao bound for this input (a0 ~1.6 %): errors within 4
    assert np.all(np.abs(paper_fit.den[1:] - DEN[1:]) < 4 * unc.den_std[1:])
    assert np.all(np.abs(paper_fit.num - NUM) < 4 * unc.num_std)
    assert abs(paper_fit.dc_gain - DC_GAIN) < 4 * unc.dc_gain_std


def test_fit_percent_is_tfest_nrmse():
    rpm = np.array([1.0, 2.0, 3.0, 4.0])
    assert idf.fit_percent(rpm, rpm) == 100.0
    assert idf.fit_percent(rpm, np.full(4, rpm.mean())) == pytest.approx(0.0)
    assert idf.fit_percent(rpm, rpm + 1.0) == pytest.approx(100 * (1 - 2 / np.sqrt(5)))


def test_record_not_at_rest_estimates_the_initial_state():
    t_s, duty, rpm = prbs_run(seed=3)
    start = 1200  # 6 s in: the slow pole (10 s time constant) is still moving
    fit = idf.estimate(t_s[1] - t_s[0], duty[start:], rpm[start:], 3, 1)
    assert fit.initial_state == "estimate"
    assert fit.fit_percent > 98.5
    assert abs(fit.dc_gain / DC_GAIN - 1) < 0.01


def test_identify_splits_and_validates_by_continuing_the_simulation():
    t_s, duty, rpm = prbs_run(seed=4)
    result = idf.identify(idf.prepare(t_s, duty, rpm), 3, 1)
    assert result.split == 8000
    assert result.fit_estimation_percent > 98.5 and result.fit_validation_percent > 98.5
    assert result.rpm_sim.shape == rpm.shape
    assert idf.fit_percent(rpm[8000:], result.rpm_sim[8000:]) == result.fit_validation_percent


def test_auto_prefers_the_smallest_order_that_validates():
    # a second-order plant: 2p0z validates as well as anything bigger, 1p0z does not
    t_s, duty, rpm = prbs_run(seed=5, clock_s=1.0, bits=6, num=np.array([4.0]),
                              den=np.array([1.0, 1.2, 4.0]))
    result = idf.identify_auto(idf.prepare(t_s, duty, rpm), orders=[(1, 0), (2, 0), (2, 1),
                                                                     (3, 1)])
    assert (result.model.n_poles, result.model.n_zeros) == (2, 0)
    assert [c[:2] for c in result.candidates] == [(1, 0), (2, 0), (2, 1), (3, 1)]
    assert result.candidates[0][3] < result.fit_validation_percent - 1


@pytest.mark.parametrize("den", [np.poly([-2.0, -2.0, -2.0]), np.poly([-0.5, -0.5 + 1e-5, -3]),
                                 DEN])
def test_simulation_is_zoh_exact_for_repeated_and_distinct_poles(den):
    # repeated poles take the Schur path, distinct ones the modal path; both are exact
    rng = np.random.default_rng(7)
    duty = np.repeat(rng.standard_normal(100), 20)
    t_s = np.arange(len(duty)) * 0.005
    a, b, _, _ = signal.tf2ss([1.0], den)  # states in reverse order of ours: [w'', w', w]
    ref = signal.lsim((a, b, np.eye(3), np.zeros((3, 1))), duty, t_s, interp=False)[1][:, ::-1]
    ours = sampling.states(den, 0.005, duty[None], 3)[:, 0].T
    assert np.max(np.abs(ours - ref)) < 1e-10 * np.max(np.abs(ref))


# ---------------------------------------------------------------- refusals


def _clean_record(samples=2000):
    t_s = np.arange(samples) * 0.005
    duty = 0.5 + 0.1 * np.sign(np.sin(t_s * 2.0))
    return t_s, duty, np.cumsum(duty) * 0.01


@pytest.mark.parametrize("change, reason", [
    (lambda t, u, y: (t, np.full_like(u, 0.4), y), "no excitation"),
    (lambda t, u, y: (t, np.where(u > 0.5, 1.0, 0.0), y), "saturated throughout"),
    (lambda t, u, y: (t, u, np.full_like(y, 120.0)), "does not respond"),
    (lambda t, u, y: (t[:50], u[:50], y[:50]), "too short"),
    (lambda t, u, y: (t, u, np.where(np.arange(len(y)) == 7, np.nan, y)), "NaN"),
    (lambda t, u, y: (t * (1 + 0.3 * (t > 5)), u, y), "not uniform"),
])
def test_unidentifiable_records_are_refused_with_a_reason(change, reason):
    with pytest.raises(HostError, match=reason):
        idf.prepare(*change(*_clean_record()))


def test_gaps_over_the_limit_are_refused():
    t_s, duty, rpm = _clean_record()
    lost = np.zeros(len(t_s), int)
    lost[500] = idf.MAX_GAP_SAMPLES + 1
    t_gap = t_s + np.where(np.arange(len(t_s)) >= 500, lost[500] * 0.005, 0.0)
    with pytest.raises(HostError, match="gap of 6 lost frames"):
        idf.prepare(t_gap, duty, rpm, lost)
    lost[:] = 0
    lost[100:2000:40] = 1  # 48 single losses of 2048 frames: over 1 %
    t_many = t_s + np.cumsum(lost) * 0.005
    with pytest.raises(HostError, match="frames lost"):
        idf.prepare(t_many, duty, rpm, lost)


def test_small_gaps_are_filled_on_the_grid():
    t_s, duty, rpm = _clean_record()
    keep = np.ones(len(t_s), bool)
    keep[[300, 301, 900]] = False
    lost = np.zeros(len(t_s), int)
    lost[302], lost[901] = 2, 1
    rec = idf.prepare(t_s[keep], duty[keep], rpm[keep], lost[keep])
    assert rec.filled_samples == 3 and len(rec.duty) == len(t_s)
    np.testing.assert_allclose(rec.t_s, t_s, atol=1e-12)
    assert rec.duty[300] == duty[299] and rec.duty[301] == duty[299]  # held
    assert rec.rpm[900] == pytest.approx((rpm[899] + rpm[901]) / 2)  # interpolated


def test_orders_are_checked():
    t_s, duty, rpm = prbs_run(seed=0, duration_s=10, clock_s=0.25, bits=5)
    with pytest.raises(HostError, match="zeros < poles"):
        idf.estimate(0.005, duty, rpm, 2, 2)
    with pytest.raises(HostError, match="too short"):
        idf.identify(idf.prepare(t_s[:300], duty[:300], rpm[:300]), 6, 5)


# ---------------------------------------------------------------- numerical trouble


def _diode_bench_log(seconds=30.0, fs_hz=200.0):
    """The bench motor with the old diode-only driver under host excite's default PRBS
    (+-0.15 around 0.40, 50 ms bits, order 10): it cannot brake, so no linear model fits, and
    the output-error search used to hit NaN inside _lstsq."""
    from hil_sim.plants import make_plant

    plant = make_plant("bench", seed=1, synchronous=False)
    samples, dt_us = int(seconds * fs_hz), int(round(1e6 / fs_hz))
    seq = signal.max_len_seq(10)[0]
    hold = int(round(0.05 * fs_hz))
    duty = 0.40 + 0.15 * (2.0 * np.repeat(np.tile(seq, samples // (len(seq) * hold) + 1),
                                          hold)[:samples] - 1)
    for _ in range(int(fs_hz)):  # 1 s to settle at the operating duty
        plant.advance(0.40, dt_us)
    rpm = np.empty(samples)
    for k in range(samples):
        plant.advance(float(duty[k]), dt_us)
        rpm[k] = plant.rpm
    return np.arange(samples) / fs_hz, duty, rpm


def _static_quantised_log(samples=6000, fs_hz=200.0):
    """A static response with drift, quantised to whole rpm: no dynamics for the poles to fit,
    so the search drives them to infinity (it used to hit NaN too)."""
    t_s = np.arange(samples) / fs_hz
    seq = signal.max_len_seq(7)[0]
    duty = 0.5 + 0.1 * (2.0 * np.repeat(np.tile(seq, 10), 20)[:samples] - 1)
    return t_s, duty, np.round(10.0 * (duty - 0.5) + 1.0 * t_s)


@pytest.mark.parametrize("log", [_diode_bench_log, _static_quantised_log])
def test_numerical_trouble_in_the_search_gives_a_finite_model(log):
    result = idf.identify(idf.prepare(*log()), 3, 1)
    model = result.model
    assert np.all(np.isfinite(model.num)) and np.all(np.isfinite(model.den))
    assert np.all(np.isfinite(result.rpm_sim)) and np.isfinite(result.fit_validation_percent)
    assert model.evaluations <= 100  # the search stops even when a pole runs off to infinity


def test_an_unusable_trial_model_is_rejected_not_raised():
    t_s, duty, rpm = prbs_run(seed=0, duration_s=10, clock_s=0.25, bits=5)
    st = output_error.Structure(1, t_s[1] - t_s[0], free=False)
    overflowing = np.array([800.0, 0.0, 0.0, 0.5])  # exp(800) = inf in A(s)
    assert output_error._trial(st, overflowing, 0.5, duty, rpm, {}) is None
    nan_data = np.where(np.arange(len(rpm)) == 7, np.nan, rpm)
    assert output_error._trial(st, np.zeros(4), 0.5, duty, nan_data, {}) is None


def test_a_model_with_a_pole_at_zero_has_no_dc_gain_spread_and_no_nan():
    import warnings

    from host.identify.fit import _uncertainty

    cov = np.diag([1e-6, 1e-4, 1e-2])  # den[1:] (a1, a0), then num (b0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a divide by zero was a RuntimeWarning, then a NaN
        unc = _uncertainty(cov, np.array([5.0]), np.array([1.0, 2.0, 0.0]))
    assert unc is not None and unc.dc_gain_std is None
    finite = _uncertainty(cov, np.array([5.0]), np.array([1.0, 2.0, 4.0]))
    assert finite is not None and finite.dc_gain_std is not None and finite.dc_gain_std > 0
