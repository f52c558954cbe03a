"""System identification: discretisation, excitation, round trips on known plants, bad data."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from numpy.testing import assert_allclose

from tracker.errors import InputError
from tracker.sysid.data import MIN_SAMPLES, load_npz, save_npz, validate
from tracker.sysid.identify import detrend, fit_ar, fit_percent, identify, residual_tests, xcorr
from tracker.sysid.model import ProcessModel, load_process_model, simulate, state_responses
from tracker.tomlio import dumps_toml
from tracker.sysid.signals import SawtoothSpec, sawtooth_input, simulate_experiment, simulate_plant

PAPER = ProcessModel(Kp=1.0015, Tz=-0.58354, Tp1=100.0, Tp2=9.7257, Td=2.0)
FAST_SPEC = SawtoothSpec(period_min_s=10.0, period_max_s=60.0)


def _ident(exp):
    return identify(validate(exp.t_s, exp.u, exp.y_mm))


# --- the model and its discretisation ------------------------------------------------------


@pytest.mark.parametrize("Td", [0.0, 2.0, 1.234, 0.05])
def test_fractional_delay_discretisation_matches_independent_simulation(Td):
    # model.simulate (closed-form ZOH with a fractional delay) against signals.simulate_plant
    # (scipy's ZOH on a sub-step with the delay an exact shift): two implementations.
    m = ProcessModel(Kp=1.3, Tz=-0.7, Tp1=40.0, Tp2=6.0, Td=Td)
    rng = np.random.default_rng(1)
    u = np.repeat(rng.normal(size=60), 25)
    u[:40] = 0.0  # at rest before and at the start, so "u before t=0" agrees for both
    assert_allclose(simulate(m, u, 0.1), simulate_plant(m, u, 0.1), atol=1e-9 * np.abs(u).max())


def test_free_response_basis_is_the_state_transition():
    X, P = state_responses(30.0, 4.0, 0.0, 0.1, np.zeros(500))
    assert_allclose(X, 0.0)
    from tracker.sysid.model import discretise

    Phi = discretise(30.0, 4.0, 0.0, 0.1).Phi
    powers = [np.linalg.matrix_power(Phi, k)[0] for k in (0, 1, 7, 499)]
    assert_allclose(P[[0, 1, 7, 499]], powers, rtol=1e-9, atol=1e-14)


def test_equal_time_constants_are_no_special_case():
    u = np.ones(3000)
    y_eq = simulate(ProcessModel(1.0, 0.0, 5.0, 5.0, 0.0), u, 0.1)
    y_near = simulate(ProcessModel(1.0, 0.0, 5.0, 5.0 * (1 + 1e-9), 0.0), u, 0.1)
    t = np.arange(3000) * 0.1
    assert_allclose(y_eq, 1 - (1 + t / 5.0) * np.exp(-t / 5.0), atol=1e-9)
    assert_allclose(y_eq, y_near, atol=1e-8)


def test_model_rejects_nonphysical_parameters():
    with pytest.raises(InputError, match="time constants"):
        ProcessModel(1.0, 0.0, -1.0, 2.0, 0.0)
    with pytest.raises(InputError, match="dead time"):
        ProcessModel(1.0, 0.0, 1.0, 2.0, -0.5)
    with pytest.raises(InputError, match="finite"):
        ProcessModel(float("nan"), 0.0, 1.0, 2.0, 0.5)


def test_toml_writer_round_trips_through_tomllib(tmp_path):
    tables = {"model": PAPER.as_dict(), "fit": {"fit_percent": 87.35, "samples": 8800},
              "identification": {"data": 'a "b"\\c.npz', "ok": True, "band_hz": [0.001, 0.5]},
              "controller.paper": {"pi_kp": 3.79}}
    text = dumps_toml(tables, header="line one\nline two")
    back = tomllib.loads(text)
    assert back["model"] == PAPER.as_dict()
    assert back["fit"] == {"fit_percent": 87.35, "samples": 8800}
    assert back["identification"] == {"data": 'a "b"\\c.npz', "ok": True, "band_hz": [0.001, 0.5]}
    assert back["controller"]["paper"]["pi_kp"] == 3.79
    p = tmp_path / "m.toml"
    p.write_text(text)
    assert load_process_model(p) == PAPER


def test_load_model_errors(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text("[model]\nKp = 1.0\nTz = 0.0\n")
    with pytest.raises(InputError, match="lacks Tp1, Tp2, Td"):
        load_process_model(p)
    p.write_text("[model\n")
    with pytest.raises(InputError, match="not valid TOML"):
        load_process_model(p)
    with pytest.raises(InputError, match="no such file"):
        load_process_model(tmp_path / "absent.toml")


# --- the excitation and the simulated experiment --------------------------------------------


def test_sawtooth_is_band_limited_within_range_and_reproducible():
    spec = SawtoothSpec()
    u = sawtooth_input(8800, 0.1, spec, np.random.default_rng(3))
    assert u.min() >= spec.u_low and u.max() <= spec.u_high
    assert np.ptp(u) > 0.5 * (spec.u_high - spec.u_low)
    assert_allclose(u, sawtooth_input(8800, 0.1, spec, np.random.default_rng(3)))
    # Band-limited: next to no power above twice the cut-off.
    spectrum = np.abs(np.fft.rfft((u - u.mean()) * np.hanning(len(u)))) ** 2
    f = np.fft.rfftfreq(len(u), 0.1)
    assert spectrum[f > 2 * spec.cutoff_hz].sum() < 1e-6 * spectrum.sum()
    # Sawtooth: slow rises and fast falls.
    du = np.diff(u)
    assert np.mean(du > 0) > 0.8
    assert -du.min() > 10 * np.median(du[du > 0])


def test_experiment_starts_mid_motion():
    exp = simulate_experiment(PAPER, noise_mm=0.0, seed=2)
    assert len(exp.t_s) == 8800 and exp.t_s[1] - exp.t_s[0] == pytest.approx(0.1)
    # Not at rest at t=0: the record differs from the same input applied from rest.
    from_rest = 245.1 + simulate_plant(PAPER, exp.u, 0.1)
    assert abs(exp.y_true_mm[0] - from_rest[0]) > 1.0
    assert abs(exp.y_true_mm[0] - (245.1 + PAPER.Kp * exp.u[0])) > 0.5
    assert_allclose(exp.y_mm, exp.y_true_mm)


# --- round trips -------------------------------------------------------------------------


def test_round_trip_paper_plant_meets_the_targets():
    exp = simulate_experiment(PAPER, seed=0)
    r = _ident(exp)
    m = r.model
    assert m.Kp == pytest.approx(PAPER.Kp, rel=0.03)
    assert m.Tp1 == pytest.approx(PAPER.Tp1, rel=0.10)
    assert m.Tp2 == pytest.approx(PAPER.Tp2, rel=0.10)
    assert m.effective_delay_s == pytest.approx(PAPER.effective_delay_s, abs=0.3)
    assert r.fit_percent >= 85.0
    # The noise is white: residuals should look white and independent of the input.
    assert r.resid.acf_outside <= 3
    assert r.resid.ccf_outside <= 3
    assert r.mse == pytest.approx(0.3**2, rel=0.1)
    assert r.fpe > r.mse
    # Td and the small zero cannot be told apart with 0.3 mm of noise.
    assert r.profile.interval_s[1] - r.profile.interval_s[0] > 2.0


def test_round_trip_noise_free_recovers_all_five_parameters():
    exp = simulate_experiment(PAPER, noise_mm=0.0, seed=1)
    r = _ident(exp)
    assert r.zero_supported
    got = r.model
    assert_allclose([got.Kp, got.Tz, got.Tp1, got.Tp2, got.Td],
                    [PAPER.Kp, PAPER.Tz, PAPER.Tp1, PAPER.Tp2, PAPER.Td], rtol=1e-3, atol=1e-3)
    assert r.fit_percent > 99.9


def test_round_trip_identifiable_rhp_zero_with_uncertainty():
    true = ProcessModel(Kp=2.0, Tz=-4.0, Tp1=30.0, Tp2=5.0, Td=1.0)
    exp = simulate_experiment(true, seconds=600.0, noise_mm=0.1, seed=4, spec=FAST_SPEC)
    r = _ident(exp)
    assert r.zero_supported
    m, s = r.model, r.pem.std
    for name in ("Kp", "Tz", "Tp1", "Tp2", "Td"):
        # Within 4 sigma of the truth, and sigma small: an honest, informative covariance.
        assert abs(getattr(m, name) - getattr(true, name)) < 4 * s[name] + 1e-6, name
    assert_allclose([m.Kp, m.Tz, m.Tp1, m.Tp2, m.Td], [2.0, -4.0, 30.0, 5.0, 1.0], rtol=0.02, atol=0.02)


def test_left_half_plane_zero_needs_zero_mode_any():
    true = ProcessModel(Kp=1.0, Tz=3.0, Tp1=20.0, Tp2=4.0, Td=0.8)
    exp = simulate_experiment(true, seconds=400.0, noise_mm=0.05, seed=7, spec=FAST_SPEC)
    d = validate(exp.t_s, exp.u, exp.y_mm)
    free = identify(d, zero="any")
    assert free.zero_supported
    assert_allclose([free.model.Tz, free.model.Td, free.model.Tp2], [3.0, 0.8, 4.0], rtol=0.03, atol=0.03)
    # The default allows only a right-half-plane zero (as the paper's): none here.
    rhp = identify(d)
    assert rhp.model.Tz == 0.0 and not rhp.zero_supported
    assert rhp.fit_percent < free.fit_percent
    off = identify(validate(*_paper_noisefree()), zero="off")
    assert off.model.Tz == 0.0
    with pytest.raises(InputError, match="zero mode"):
        identify(d, zero="lhp")


def _paper_noisefree():
    exp = simulate_experiment(PAPER, noise_mm=0.0, seed=1, seconds=300.0)
    return exp.t_s, exp.u, exp.y_mm


def test_round_trip_fractional_delay_without_zero():
    true = ProcessModel(Kp=0.5, Tz=0.0, Tp1=20.0, Tp2=3.0, Td=1.234)
    exp = simulate_experiment(true, seconds=400.0, noise_mm=0.05, seed=5, spec=FAST_SPEC)
    r = _ident(exp)
    assert not r.zero_supported and r.model.Tz == 0.0
    assert_allclose([r.model.Kp, r.model.Tp1, r.model.Tp2, r.model.Td], [0.5, 20.0, 3.0, 1.234],
                    rtol=0.02, atol=0.03)


def test_negative_gain_and_offset_are_recovered():
    true = ProcessModel(Kp=-0.8, Tz=0.0, Tp1=15.0, Tp2=2.0, Td=0.5)
    exp = simulate_experiment(true, seconds=300.0, noise_mm=0.05, seed=6, spec=FAST_SPEC, rest_mm=300.0)
    r = _ident(exp)
    assert r.model.Kp == pytest.approx(-0.8, rel=0.02)
    d = r.data
    rest = d.y_mm.mean() + r.pem.offset_mm - r.model.Kp * d.u.mean()
    assert rest == pytest.approx(300.0, abs=0.3)


# --- pieces of the pipeline --------------------------------------------------------------


def test_detrend_removes_mean_and_slope():
    t = np.arange(1000) * 0.1
    x = 3.0 + 0.25 * t + np.sin(t)
    xd, tr = detrend(t, x)
    assert abs(xd.mean()) < 1e-12
    assert abs(np.polyfit(t, xd, 1)[0]) < 0.01
    assert tr.slope_per_s == pytest.approx(0.25, abs=0.01)


def test_xcorr_finds_a_shift_and_ar_whitens():
    rng = np.random.default_rng(0)
    a = rng.normal(size=5000)
    b = np.concatenate([np.zeros(7), a[:-7]])
    lags, r = xcorr(a - a.mean(), b - b.mean(), 20)
    assert lags[np.argmax(r)] == 7 and r.max() == pytest.approx(1.0, abs=0.01)
    import scipy.signal

    x = scipy.signal.lfilter([1.0], [1.0, -0.9], rng.normal(size=20000))
    ar = fit_ar(x, 20)
    assert ar[1] == pytest.approx(-0.9, abs=0.02)
    assert np.max(np.abs(ar[2:])) < 0.03


def test_residual_tests_flag_coloured_residuals():
    rng = np.random.default_rng(0)
    u = rng.normal(size=4000)
    white = residual_tests(rng.normal(size=4000), u)
    assert white.acf_outside <= 3
    import scipy.signal

    coloured = residual_tests(scipy.signal.lfilter([1.0], [1.0, -0.8], rng.normal(size=4000)), u)
    assert coloured.acf_outside >= 10
    leaky = residual_tests(0.5 * np.concatenate([[0, 0, 0], u[:-3]]) + rng.normal(size=4000), u)
    assert leaky.ccf_outside >= 1


def test_fit_percent_matches_definition():
    y = np.array([1.0, 2.0, 3.0, 4.0])
    assert fit_percent(y, y) == 100.0
    assert fit_percent(y, np.full(4, 2.5)) == pytest.approx(0.0)


# --- bad data ----------------------------------------------------------------------------


def _good(n=MIN_SAMPLES):
    t = np.arange(n) * 0.1
    return t, np.sin(t), np.cos(t)


@pytest.mark.parametrize("mutate, message", [
    (lambda t, u, y: (t, u[:-1], y), "unequal lengths"),
    (lambda t, u, y: (t[::-1].copy(), u, y), "not increasing"),
    (lambda t, u, y: (np.where(np.arange(len(t)) > 100, t + 0.05, t), u, y), "not uniformly sampled"),
    (lambda t, u, y: (t, np.where(np.arange(len(t)) == 17, np.nan, u), y), "NaN"),
    (lambda t, u, y: (t[:50], u[:50], y[:50]), "too short"),
    (lambda t, u, y: (t, u.reshape(-1, 2), y), "1-D"),
    (lambda t, u, y: (t, u.astype(str), y), "numeric"),
])
def test_validate_rejects_bad_records(mutate, message):
    with pytest.raises(InputError, match=message):
        validate(*mutate(*_good()))


def test_load_npz_errors(tmp_path):
    p = tmp_path / "d.npz"
    np.savez(p, t=np.arange(300.0), u=np.zeros(300))
    with pytest.raises(InputError, match="missing array.*y"):
        load_npz(p)
    with pytest.raises(InputError, match="no such file"):
        load_npz(tmp_path / "absent.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a readable"):
        load_npz(bad)
    t, u, y = _good(400)
    save_npz(p, t, u, y)
    d = load_npz(p)
    assert d.n == 400 and d.dt_s == pytest.approx(0.1)


def test_constant_input_is_an_input_error():
    t, _, y = _good(400)
    with pytest.raises(InputError, match="constant"):
        identify(validate(t, np.ones_like(t), y))
