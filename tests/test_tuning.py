"""gcs_formation.control.tuning: the flight profile and the sampled-loop stability check.

The spectral radius is checked against an independent time-domain simulation of the same
sampled loop (plant with lag, measurement latency, zero-order hold, prediction), and against the
real FormationController driving a real FormationLaw.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.config import load_config
from gcs_formation.control import PAPER_GAINS, FormationLaw, Obstacles, Switches
from gcs_formation.control.controller import FormationController, LoopSettings
from gcs_formation.control.stability import check_stability
from gcs_formation.control.tuning import (
    DEFAULT_SETPOINT_FORM,
    KV_T_PRODUCT,
    LOOP_PROFILES,
    flight_gains,
    follower_loop_gains,
    gains_for_config,
    loop_settings,
    max_stable_kv,
    max_stable_latency,
    spectral_radius,
    spectral_radius_kpkv,
)
from gcs_formation.errors import SafetyError

PAPER_FIVE = Path(__file__).resolve().parents[1] / "vehicles" / "paper-five.yaml"


def test_paper_gains_linearise_to_the_stiff_loop_of_the_errata():
    kp, kv = follower_loop_gains(PAPER_GAINS)
    # alpha/b^0.9 + k1*alpha2 and alpha*gamma/b^0.9 + k4*alpha5 (ERRATA §1, DESIGN.md).
    assert kp == pytest.approx(10 / 0.01**0.9 + 500, rel=1e-12)
    assert kv == pytest.approx(30 / 0.01**0.9 + 50, rel=1e-12)
    assert 1100 < kp < 1150 and 1900 < kv < 1960


@pytest.mark.parametrize("latency", [0.0, 0.02, 0.05])
@pytest.mark.parametrize("predict", [False, True])
def test_paper_gains_are_unstable_at_20ms(latency, predict):
    for lag in (0.0, 0.05):
        assert spectral_radius(PAPER_GAINS, 0.02, latency, lag, predict=predict) > 1.0


def test_flight_profile_at_50hz_is_in_the_design_range_and_stable():
    g = flight_gains(0.02, 0.02, 0.05)
    kp, kv = follower_loop_gains(g)
    assert 8 <= kv <= 12 and 6 <= kp <= 10
    assert kv * 0.02 == pytest.approx(KV_T_PRODUCT)
    # The leader reference keeps the paper's gains (same reference path at any loop rate).
    for name in ("alpha1", "alpha4", "alpha5", "alpha6", "d_tmin", "d_o", "eta", "r_goal"):
        assert getattr(g, name) == getattr(PAPER_GAINS, name)
    rho = spectral_radius(g, 0.02, 0.02, 0.05)
    assert rho < 1.0
    ring5 = np.roll(np.eye(5), 1, axis=1) + np.roll(np.eye(5), -1, axis=1)
    assert spectral_radius(g, 0.02, 0.02, 0.05, adjacency=ring5) < 1.0


def test_flight_profile_respects_the_stability_bound_when_latency_is_large():
    g = flight_gains(0.04, 0.1, 0.1, predict=False)
    _kp, kv = follower_loop_gains(g)
    assert kv < KV_T_PRODUCT / 0.04
    assert kv <= max_stable_kv(0.04, 0.1, 0.1, predict=False) / 2.5 * 1.001
    assert spectral_radius(g, 0.04, 0.1, 0.1, predict=False) < 1.0


def test_prediction_raises_the_stable_velocity_gain():
    # DESIGN.md: ~30 s^-1 bound at T = L = 0.02 s without prediction, prediction raises it.
    plain = max_stable_kv(0.02, 0.02, 0.05, predict=False)
    pred = max_stable_kv(0.02, 0.02, 0.05, predict=True)
    assert 25 < plain < 40
    assert pred > 1.3 * plain


def _simulate_axis(kp: float, kv: float, T: float, L: float, tau: float, predict: bool,
                   ticks: int, h: float = 2e-4) -> np.ndarray:
    """Independent time-domain model of the sampled loop: |state| at every tick."""
    sub = round(T / h)
    lag_steps = round(L / h)
    e, ev, a = 1e-3, 0.0, 0.0
    hist = [(e, ev)] * (lag_steps + 1)
    u = 0.0
    out = []
    for _ in range(ticks):
        em, evm = hist[-(lag_steps + 1)]
        if predict:
            em, evm = em + evm * L + 0.5 * u * L * L, evm + u * L
        u = -kp * em - kv * evm
        for _ in range(sub):
            if tau > 0:
                a += (u - a) * (1 - math.exp(-h / tau))
            else:
                a = u
            ev += a * h
            e += ev * h
            hist.append((e, ev))
        del hist[: len(hist) - (lag_steps + 1)]
        out.append(math.hypot(e, ev))
    return np.array(out)


@pytest.mark.parametrize("case", ["flight", "paper"])
def test_time_domain_loop_agrees_with_the_spectral_radius(case):
    T, L, tau = 0.02, 0.02, 0.05
    gains = flight_gains(T, L, tau) if case == "flight" else PAPER_GAINS
    kp, kv = follower_loop_gains(gains)
    rho = spectral_radius_kpkv(kp, kv, T, L, tau)
    ticks = 400 if case == "flight" else 40
    traj = _simulate_axis(kp, kv, T, L, tau, True, ticks)
    # Growth per tick over the second half of the run (the dominant pole by then).
    half = ticks // 2
    rate = (np.log(traj[-1]) - np.log(traj[half])) / (ticks - 1 - half)
    assert rate == pytest.approx(np.log(rho), rel=0.1, abs=0.004)
    if case == "flight":
        assert rho < 1 and traj[-1] < 1e-2 * traj[0]
    else:
        assert rho > 1 and traj[-1] > 1e6 * traj[0]


def _one_vehicle_law(gains):
    return FormationLaw(gains=gains, switches=Switches.for_variant("improved"),
                        offsets_m=np.zeros((1, 3)), adjacency=np.zeros((1, 1)),
                        pinning=np.ones(1), obstacles=Obstacles.none(),
                        target_m=np.zeros(3))


@pytest.mark.parametrize("case", ["flight", "paper"])
def test_the_real_controller_converges_or_diverges_as_predicted(case):
    """FormationController + FormationLaw on a lagged double integrator, latency 0.02 s."""
    T, L, tau, h = 0.02, 0.02, 0.05, 1e-3
    gains = flight_gains(T, L, tau) if case == "flight" else PAPER_GAINS
    ctl = FormationController(_one_vehicle_law(gains), leader_start_m=np.zeros(3),
                              settings=LoopSettings(period_s=T, predict=True), seed=1)
    x = np.array([[0.004, -0.003, 0.002]])   # inside sal's linear zone for both gain sets
    v = np.zeros((1, 3))
    a = np.zeros((1, 3))
    delay = round(L / h)
    hist = [(x.copy(), v.copy())] * (delay + 1)
    err = []
    for k in range(int(4.0 / h)):
        if k % round(T / h) == 0:
            xm, vm = hist[0]
            u = ctl.tick(k * h, xm, vm, np.full(1, L), np.ones(1, dtype=bool)).accel_mps2
        a = a + (u - a) * (1 - math.exp(-h / tau))
        v = v + a * h
        x = x + v * h
        hist = [*hist[1:], (x.copy(), v.copy())]
        err.append(float(np.linalg.norm(x)))
    err = np.array(err)
    if case == "flight":
        assert err[-1] < 0.1 * err[0]
    else:
        # Past the linear zone sal is bounded, so the "divergence" saturates into a chatter
        # far larger than the initial error (the ERRATA's 20 ms failure).
        assert err[int(1.0 / h):].max() > 10 * err[0]


def _config(tmp_path, **control):
    cfg = load_config(PAPER_FIVE)
    return dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, **control))


def test_check_stability_accepts_the_flight_profile_and_refuses_the_paper_gains(tmp_path):
    flight = _config(tmp_path, loop_period_s=0.02, latency_s=0.02, plant_lag_s=0.05,
                     gain_profile="flight")
    report = check_stability(flight)
    assert report.stable and report.spectral_radius < 1 and report.gain_margin > 2
    assert "stable" in report.verdict and "T=0.02" in report.verdict
    paper = _config(tmp_path, loop_period_s=0.02, latency_s=0.02, plant_lag_s=0.05,
                    gain_profile="config")
    with pytest.raises(SafetyError, match=r"UNSTABLE.*refusing to run it"):
        check_stability(paper)
    forced = check_stability(paper, force=True)
    assert not forced.stable and forced.spectral_radius > 1 and forced.gain_margin < 1
    continuous = _config(tmp_path, loop_period_s=None)
    assert check_stability(continuous).stable


def test_loop_settings_follow_the_file_or_the_autopilot_profile(tmp_path):
    cfg = _config(tmp_path, loop_period_s=None, gain_profile="flight", setpoint_form="accel")
    plain = loop_settings(cfg)
    assert plain.period_s == pytest.approx(1 / cfg.station.rate_hz)
    assert plain.setpoint_form == "accel" and plain.law_input == "measured"
    for pilot, prof in LOOP_PROFILES.items():
        s = loop_settings(cfg, pilot)
        assert s.setpoint_form == prof["setpoint_form"] and s.law_input == prof["law_input"]
        assert s.drag_ff_per_s == prof.get("drag_ff_per_s", 0.0)
        assert DEFAULT_SETPOINT_FORM[pilot] == prof["setpoint_form"]
    with pytest.raises(SafetyError, match="autopilot"):
        loop_settings(cfg, "inav")


def test_check_stability_of_a_law_on_the_model_ignores_link_latency(tmp_path):
    # A latency and lag the measured loop cannot survive with these gains ...
    cfg = _config(tmp_path, loop_period_s=0.02, latency_s=0.2, plant_lag_s=0.3,
                  gain_profile="config")
    g = flight_gains(0.02, 0.02, 0.05)
    with pytest.raises(SafetyError):
        check_stability(cfg, gains=g)
    # ... is irrelevant when the law runs on the ideal model and the autopilot tracks it.
    s = LoopSettings(period_s=0.02, setpoint_form="pos_vel_accel", law_input="model")
    report = check_stability(cfg, gains=g, settings=s)
    assert report.stable and "ideal model" in report.verdict


def test_a_law_on_the_model_gets_the_model_profile(tmp_path):
    cfg = _config(tmp_path, loop_period_s=0.02, latency_s=0.05, plant_lag_s=0.1,
                  gain_profile="flight")
    measured = follower_loop_gains(gains_for_config(cfg))
    on_model = follower_loop_gains(gains_for_config(cfg, loop_settings(cfg, "px4")))
    assert on_model == pytest.approx((16.0, 12.0))       # T-only, zeta = 1.5
    assert measured[1] < 12.0                            # the link's L and lag cost gain
    report = check_stability(cfg, settings=loop_settings(cfg, "px4"))
    assert report.stable and report.kp == pytest.approx(16.0)


def test_the_latency_margin_is_where_the_loop_loses_stability():
    g = flight_gains(0.02, 0.02, 0.05)
    kp, kv = follower_loop_gains(g)
    lat = max_stable_latency(kp, kv, 0.02, 0.05)
    assert 0.02 < lat < 1.0
    assert spectral_radius_kpkv(kp, kv, 0.02, lat - 0.002, 0.05) < 1.0
    assert spectral_radius_kpkv(kp, kv, 0.02, lat + 0.002, 0.05) >= 1.0
    assert max_stable_latency(*follower_loop_gains(PAPER_GAINS), 0.02, 0.05) == 0.0
