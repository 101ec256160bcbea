import numpy as np
import pytest

import granjax as gj


def test_seed_equation_2_by_hand():
    # 600 beads, r = 1.25 mm, e = 0.97, h = 23 mm, a = 6.5 mm, f = 50 Hz, l = 27.5 mm, N = 2.
    g = 9.80665
    expected = 4 * np.pi * g * 1.25e-3**2 * 0.03**2 * 0.023 / (6.5e-3 * 50) ** 2 * (600 / (0.0275 * 4)) ** 2
    B = gj.B_from_experiment(bead_radius_m=1.25e-3, restitution=0.97, wall_height_m=0.023,
                             amplitude_m=6.5e-3, frequency_hz=50.0, beads=600,
                             box_width_m=0.0275, n_boxes=2)
    np.testing.assert_allclose(B, expected, rtol=1e-14)
    # B grows with wall height, falls as 1/f^2.
    B2 = gj.B_from_experiment(bead_radius_m=1.25e-3, restitution=0.97, wall_height_m=0.046,
                              amplitude_m=6.5e-3, frequency_hz=100.0, beads=600,
                              box_width_m=0.0275, n_boxes=2)
    np.testing.assert_allclose(B2, expected * 2 / 4, rtol=1e-14)


def test_frequency_map_and_inverse():
    fmap = gj.FrequencyMap(kappa=500.0, gamma=2.0)
    f = np.array([10.0, 20.0, 40.0])
    np.testing.assert_allclose(fmap.B(f), 500.0 / f**2, rtol=1e-15)
    np.testing.assert_allclose(fmap.frequency(fmap.B(f)), f, rtol=1e-14)


def test_drive_errors():
    with pytest.raises(ValueError, match=r"FrequencyMap\(kappa=...\)` must be > 0"):
        gj.FrequencyMap(kappa=-1.0)
    with pytest.raises(ValueError, match=r"frequency_hz=...\)` must be > 0"):
        gj.FrequencyMap(kappa=1.0).B(0.0)
    with pytest.raises(ValueError, match="restitution=...\\)` must be in \\[0, 1\\]"):
        gj.B_from_experiment(bead_radius_m=1e-3, restitution=1.5, wall_height_m=0.02, amplitude_m=1e-3,
                             frequency_hz=10.0, beads=10, box_width_m=0.01, n_boxes=2)
