"""Speed of sound: the paper's linear law and Cramer (1993), against published values."""

from __future__ import annotations

import numpy as np
import pytest

from app.acoustics import SpeedOfSoundModel, speed_cramer, speed_linear, water_vapour_fraction
from app.capture import parse_capture


def test_linear_law_is_the_papers() -> None:
    assert speed_linear(0.0) == pytest.approx(331.5)
    assert speed_linear(25.6) == pytest.approx(331.5 + 0.607 * 25.6)
    np.testing.assert_allclose(speed_linear([10.0, 20.0], 330.0, 0.6), [336.0, 342.0])


def test_cramer_dry_air_at_zero_celsius() -> None:
    # Cramer's own reference value: 331.45 m/s for dry air at 0 °C, 101.325 kPa, 314 ppm CO2.
    assert speed_cramer(0.0, 0.0, 101_325.0, 314e-6) == pytest.approx(331.45, abs=0.01)


def test_cramer_humid_air_at_twenty_celsius() -> None:
    # 20 °C, 50 % RH, 101.325 kPa: 343.99 m/s (e.g. NPL's calculator, which implements Cramer).
    assert speed_cramer(20.0, 0.5) == pytest.approx(344.0, abs=0.05)


def test_cramer_agrees_with_the_linear_law_for_dry_air_within_its_error() -> None:
    t = np.linspace(0, 30, 7)
    np.testing.assert_allclose(speed_cramer(t, 0.0), speed_linear(t), rtol=2e-3)  # 0.16 % at 30 °C


def test_humidity_raises_the_speed_monotonically() -> None:
    for t in (0.0, 15.0, 30.0):
        c = speed_cramer(t, np.linspace(0, 1, 11))
        assert np.all(np.diff(c) > 0)
    # A few tenths of a percent at room temperature, as METHOD.md says the linear law ignores.
    assert 0.002 < speed_cramer(25.0, 0.9) / speed_cramer(25.0, 0.0) - 1 < 0.005


def test_temperature_raises_the_speed() -> None:
    assert np.all(np.diff(speed_cramer(np.linspace(0, 30, 31), 0.45)) > 0)


def test_pressure_matters_little_and_through_humidity() -> None:
    dry = speed_cramer(20.0, 0.0, np.array([80_000.0, 101_325.0]))
    assert abs(dry[1] - dry[0]) < 0.05  # dry air: speed is nearly independent of pressure
    humid = speed_cramer(20.0, 0.8, np.array([80_000.0, 101_325.0]))
    assert humid[0] > humid[1]  # same RH at lower pressure is a larger vapour fraction: faster


def test_water_vapour_fraction() -> None:
    # Saturation vapour pressure at 20 °C is 2339 Pa: x_w ≈ 0.5 · 1.004 · 2339 / 101325 ≈ 0.0116.
    assert water_vapour_fraction(20.0, 0.5) == pytest.approx(0.01159, rel=2e-3)
    assert water_vapour_fraction(20.0, 0.0) == 0.0


def test_model_object_and_its_json() -> None:
    lin = SpeedOfSoundModel()
    assert lin.speed(25.6) == pytest.approx(speed_linear(25.6))
    cr = SpeedOfSoundModel("cramer", pressure_pa=95_000.0)
    np.testing.assert_allclose(cr.speed([20.0, 20.0], [0.5, np.nan]),
                               [speed_cramer(20.0, 0.5, 95_000.0), speed_cramer(20.0, 0.0, 95_000.0)])
    assert cr.relative_prior_sigma() < lin.relative_prior_sigma()
    doc = {"format": "tcpcal-capture/1", "rig": {"receivers_mm": [[0, 0, 0], [300, 0, 0], [0, 300, 0]],
                                                  "speed_of_sound": cr.to_json()}, "samples": []}
    assert parse_capture(doc).speed_of_sound == cr
