"""The discrete 2DOF law against its continuous design, and its state handling."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.core.errors import ConfigError
from hil.law.pid2dof import (
    ControllerConfig,
    TwoDofPid,
    continuous_frequency_response,
    deadzone_inverse,
)

CFG = ControllerConfig(kp=12.7534, ki=31.1783, kd=0.1472, omega0=4.7, b=0.6, tau_sp=0.25)


@pytest.mark.parametrize("period", [0.01, 0.002, 0.0005])
def test_discrete_controller_matches_the_continuous_one_up_to_half_nyquist(period: float) -> None:
    # Documented bound (hil/law/pid2dof.py): Tustin throughout. Below a fifth
    # of the Nyquist frequency both paths are within 5 %, up to half of it within 25 %
    # (Tustin's warping tan(ωT/2)/(ωT/2) reaches 1.27 there).
    cfg = CFG.with_(period_s=period)
    nyquist = np.pi / period
    for upper, bound in ((nyquist / 5, 0.05), (nyquist / 2, 0.25)):
        w = np.geomspace(0.05, upper, 400)
        fb_d, ff_d = TwoDofPid(cfg).frequency_response(w)
        fb_c, ff_c = continuous_frequency_response(cfg, w)
        assert np.max(np.abs(fb_d - fb_c) / np.abs(fb_c)) < bound
        assert np.max(np.abs(ff_d - ff_c) / np.abs(ff_c)) < bound


def test_tustin_filters_are_the_continuous_ones_at_the_warped_frequency() -> None:
    cfg = CFG
    w = np.geomspace(0.1, 0.9 * np.pi / cfg.period_s, 200)
    warped = 2 / cfg.period_s * np.tan(w * cfg.period_s / 2)
    fb_d, ff_d = TwoDofPid(cfg).frequency_response(w)
    fb_c, ff_c = continuous_frequency_response(cfg, warped)
    np.testing.assert_allclose(fb_d, fb_c, rtol=1e-9)
    np.testing.assert_allclose(ff_d, ff_c, rtol=1e-9)


def test_bumpless_start_output_is_u0_whatever_the_set_point_weight() -> None:
    for b in (0.0, 0.5, 1.0):
        law = TwoDofPid(CFG.with_(b=b))
        law.reset(0.05, 0.05)
        out = law.update(0.05, 0.05)
        assert abs(out.v) < 1e-12
        assert abs(out.u) < 1e-9


def test_a_reset_starts_the_set_point_filter_at_the_measurement() -> None:
    # After a watchdog trip or a stand-by the controller resets on the piston's position while
    # the reference is elsewhere: the filtered reference must leave from the position and
    # approach the reference at F_sp's pace, bumplessly (v = u0), never step to it.
    cfg = CFG.with_(tau_sp=0.5, b=0.0)
    law = TwoDofPid(cfg)
    law.reset(0.15, 0.05, u0=0.2)
    out = law.update(0.15, 0.05)
    assert abs(out.reference_filtered - 0.05) < 0.1 * cfg.period_s / cfg.tau_sp
    assert abs(out.v - 0.2) < 0.05
    r_f = [float(law.update(0.15, 0.05).reference_filtered) for _ in range(int(0.5 / cfg.period_s))]
    assert all(np.diff(r_f) > 0) and 0.05 < r_f[-1] < 0.15 - 0.3 * 0.1  # ~63 % after one tau
    # without F_sp the reference is used as it is
    plain = TwoDofPid(CFG.with_(tau_sp=0.0))
    plain.reset(0.15, 0.05)
    assert float(plain.update(0.15, 0.05).reference_filtered) == 0.15


def test_gain_change_is_bumpless() -> None:
    law = TwoDofPid(CFG)
    law.reset(0.05, 0.05)
    for _ in range(300):  # settle on an offset so the integral carries a load
        out = law.update(0.08, 0.079)
    before = law.update(0.08, 0.079).v
    law.set_gains(kp=2 * CFG.kp, b=0.3, kd=0.05)
    after = law.update(0.08, 0.079).v
    drift = CFG.period_s * CFG.ki * 0.001  # one period of integration of the 1 mm error
    assert after == pytest.approx(before, abs=3 * drift)
    assert law.config.kp == 2 * CFG.kp
    assert out is not None


def test_terms_add_up_and_are_inspectable() -> None:
    law = TwoDofPid(CFG.with_(overlap=0.0))
    law.reset(0.05, 0.05)
    for _ in range(20):
        out = law.update(0.06, 0.052)
    assert out.v == pytest.approx(out.p_term + out.i_term + out.d_term)
    assert out.p_term == pytest.approx(CFG.kp * (CFG.b * out.reference_filtered
                                                 - out.measurement_filtered))


def test_antiwindup_bounds_the_integral_in_saturation() -> None:
    laws = {aw: TwoDofPid(CFG.with_(antiwindup=aw, tau_sp=0.0)) for aw in (True, False)}
    for aw, law in laws.items():
        law.reset(0.05, 0.05)
        for _ in range(500):
            out = law.update(0.15, 0.05)  # 0.1 m error the valve cannot close in time
        assert out.saturated
        if aw:
            assert abs(law.state.integral) < 2 * CFG.output_limit
        else:
            assert law.state.integral > 10


def test_fresh_false_holds_the_integrator() -> None:
    law = TwoDofPid(CFG)
    law.reset(0.05, 0.05)
    law.update(0.06, 0.05)
    held = float(law.state.integral)
    law.update(0.06, 0.05, fresh=False)
    assert float(law.state.integral) == held
    law.update(0.06, 0.05)
    assert float(law.state.integral) != held


def test_vectorised_law_matches_scalar_laws() -> None:
    refs = np.array([0.06, 0.1, 0.02])
    vec = TwoDofPid(CFG)
    vec.reset(np.full(3, 0.05), np.full(3, 0.05))
    scal = [TwoDofPid(CFG) for _ in refs]
    for law in scal:
        law.reset(0.05, 0.05)
    for k in range(50):
        y = 0.05 + 0.0005 * k
        ov = vec.update(refs, np.full(3, y))
        for i, law in enumerate(scal):
            assert ov.u[i] == pytest.approx(float(law.update(refs[i], y).u), abs=1e-12)


def test_inverse_deadzone_opens_the_valve_by_v_and_is_continuous() -> None:
    d, band = 0.36, 0.005
    v = np.linspace(-0.64, 0.64, 2001)
    u = deadzone_inverse(v, d, band)
    outside = np.abs(v) >= band
    np.testing.assert_allclose(np.sign(u[outside]) * (np.abs(u[outside]) - d), v[outside],
                               atol=1e-12)
    # continuous: no jump at 0 nor at the band edges
    for at in (0.0, band, -band):
        lo, hi = deadzone_inverse(np.array([at - 1e-9, at + 1e-9]), d, band)
        assert abs(hi - lo) < 1e-6
    assert np.all(np.abs(deadzone_inverse(np.array([-5.0, 5.0]), d, band)) == 1.0)


def test_config_file_round_trip_and_errors(tmp_path: Path) -> None:
    path = tmp_path / "controller.toml"
    path.write_text("[pid]\nkp = 12.0\nki = 30.0\nkd = 0.1\n[setpoint]\nb = 0.5\ntau_sp = 0.2\n"
                    "[filter]\nn = 5\nomega0 = 4.0\n[deadzone]\noverlap = 0.36\n"
                    "[design]\nms = 1.1\n")
    cfg = ControllerConfig.load(path, period_s=0.005)
    assert (cfg.kp, cfg.b, cfg.omega0, cfg.period_s) == (12.0, 0.5, 4.0, 0.005)
    path.write_text("[pid]\nkp = 12.0\nki = 30.0\n[filter]\nomega0 = 4.0\n")
    with pytest.raises(ConfigError, match=r"pid\.kd"):
        ControllerConfig.load(path)
    with pytest.raises(ConfigError, match="period_s"):
        CFG.with_(period_s=0.0001)
    with pytest.raises(ConfigError, match="kp"):
        CFG.with_(kp=float("nan"))
    with pytest.raises(ConfigError, match="gains only"):
        TwoDofPid(CFG).set_gains(omega0=3.0)
    with pytest.raises(ConfigError, match="cannot read"):
        ControllerConfig.load(tmp_path / "nope.toml")


# -- the designed derivative filter -----------------------------------------------------------
FILTERED = CFG.with_(derivative_tf=0.02)


def test_filtered_derivative_is_the_designed_controller() -> None:
    from hil.design.controller import pid_response
    from hil.design.loop import noise_filter

    w = np.geomspace(0.1, 0.9 * np.pi / FILTERED.period_s, 200)
    # Continuous: exactly the design's C(s) = kp + ki/s + kd s/(1 + s T_f), times F_n.
    fb_c, _ = continuous_frequency_response(FILTERED, w)
    design = pid_response(FILTERED.kp, FILTERED.ki, FILTERED.kd, 0.02, w) \
        * noise_filter(w, FILTERED.omega0, int(FILTERED.n))
    np.testing.assert_allclose(fb_c, design, rtol=1e-12)
    # Discrete: that one at Tustin's warped frequency; and not the unfiltered law.
    warped = 2 / FILTERED.period_s * np.tan(w * FILTERED.period_s / 2)
    fb_d, ff_d = TwoDofPid(FILTERED).frequency_response(w)
    fb_cw, ff_cw = continuous_frequency_response(FILTERED, warped)
    np.testing.assert_allclose(fb_d, fb_cw, rtol=1e-9)
    np.testing.assert_allclose(ff_d, ff_cw, rtol=1e-9)
    fb_ideal, _ = TwoDofPid(CFG).frequency_response(w)
    assert np.max(np.abs(fb_d / fb_ideal - 1)) > 0.1


def test_filtered_law_starts_bumpless_and_its_derivative_term_lags() -> None:
    law, ideal = TwoDofPid(FILTERED), TwoDofPid(CFG)
    for lw in (law, ideal):
        lw.reset(0.05, 0.05)
        assert abs(lw.update(0.05, 0.05).v) < 1e-12
    # A measurement step: the filtered derivative kick is smaller, and it decays.
    d_f = [law.update(0.05, 0.06).d_term for _ in range(60)]
    d_i = ideal.update(0.05, 0.06).d_term
    assert abs(d_f[0]) < abs(d_i) and abs(d_f[-1]) < 1e-3 * abs(d_f[0])


def test_derivative_tf_in_the_controller_file(tmp_path: Path) -> None:
    f = tmp_path / "ctl.toml"
    f.write_text("[pid]\nkp = 1.8\nki = 2.0\nkd = 0.46\nderivative_tf = 0.0255\n"
                 "[filter]\nn = 5\nomega0 = 10.9\n")
    assert ControllerConfig.load(f).derivative_tf == 0.0255
    assert ControllerConfig.load(None).derivative_tf == 0.0   # the paper's: ideal
    f.write_text("[pid]\nkp = 1.8\nki = 2.0\nkd = 0.46\nderivative_tf = -0.01\n"
                 "[filter]\nomega0 = 10.9\n")
    with pytest.raises(ConfigError, match="derivative_tf"):
        ControllerConfig.load(f)
