"""From shaker settings to the model's B (seed eq. 2) and the calibratable map B = kappa / f^gamma."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._core import as_float64, check_n_boxes, is_concrete


STANDARD_GRAVITY = 9.80665  # m / s^2


def B_from_experiment(
    *,
    bead_radius_m,
    restitution,
    wall_height_m,
    amplitude_m,
    frequency_hz,
    beads,
    box_width_m,
    n_boxes: int,
    gravity=STANDARD_GRAVITY,
):
    r"""B of seed eq. (2) for a 2-D gas of disks, in SI units:

    $$B = 4\pi g\, r^2 (1-e)^2\, \frac{h}{(a f)^2} \left(\frac{P}{l N^2}\right)^2 .$$

    Conventions (the seed's, stated because other papers differ): the shaking velocity
    is `a f` (not `2 pi a f`), with `a` the amplitude in metres and `f` the frequency in
    Hz; `l` is the width of *one* box, so `l N` is the width of the whole row. For 3-D
    experiments the form B ∝ h/(a f)^2 survives but the constant does not: calibrate it
    with `FrequencyMap` instead.
    """
    N = check_n_boxes("B_from_experiment", n_boxes)
    values = {
        "bead_radius_m": bead_radius_m,
        "wall_height_m": wall_height_m,
        "amplitude_m": amplitude_m,
        "frequency_hz": frequency_hz,
        "beads": beads,
        "box_width_m": box_width_m,
        "gravity": gravity,
    }
    arrays = {}
    for name, value in values.items():
        x = as_float64("B_from_experiment", name, value)
        if is_concrete(x) and not bool(jnp.all(x > 0)):
            raise ValueError(f"`B_from_experiment({name}=...)` must be > 0, got {name}={value!r}.")
        arrays[name] = x
    e = as_float64("B_from_experiment", "restitution", restitution)
    if is_concrete(e) and not bool(jnp.all((e >= 0) & (e <= 1))):
        raise ValueError(f"`B_from_experiment(restitution=...)` must be in [0, 1], got {restitution!r}.")
    r, h, a, f = (arrays[k] for k in ("bead_radius_m", "wall_height_m", "amplitude_m", "frequency_hz"))
    P, l, g = arrays["beads"], arrays["box_width_m"], arrays["gravity"]
    return 4 * jnp.pi * g * r**2 * (1 - e) ** 2 * h / (a * f) ** 2 * (P / (l * N**2)) ** 2


class FrequencyMap(eqx.Module):
    r"""The calibratable drive map $B = \kappa / f^\gamma$ (f in Hz).

    Seed eq. (2) gives γ = 2 with a known κ in 2-D; in 3-D experiments κ is unknown and
    must be fitted, and γ may be freed too (granular temperature in vibrated beds
    scales with a power of the shaking velocity that differs from 2; see PHYSICS-NOTES).
    """

    kappa: jax.Array = eqx.field(converter=lambda k: as_float64("FrequencyMap", "kappa", k))
    gamma: jax.Array = eqx.field(
        converter=lambda g: as_float64("FrequencyMap", "gamma", g), default=2.0
    )

    def __check_init__(self):
        for name in ("kappa", "gamma"):
            v = getattr(self, name)
            if is_concrete(v) and not bool(jnp.all(v > 0)):
                raise ValueError(f"`FrequencyMap({name}=...)` must be > 0, got {name}={v}.")

    def B(self, frequency_hz):
        f = as_float64("FrequencyMap.B", "frequency_hz", frequency_hz)
        if is_concrete(f) and not bool(jnp.all(f > 0)):
            raise ValueError(f"`FrequencyMap.B(frequency_hz=...)` must be > 0, got {frequency_hz!r}.")
        return self.kappa / f**self.gamma

    def frequency(self, B):
        """Inverse map f = (kappa / B)^(1/gamma) in Hz."""
        B = as_float64("FrequencyMap.frequency", "B", B)
        return (self.kappa / B) ** (1 / self.gamma)
