r"""The law of a clustered start's first-passage time to its escape point, from the
passage's mean $T_1$ and coefficient of variation (`passage_time_moments`).

Two laws with those two moments, blended by the CV:

* Weibull, $S(t) = e^{-(t/\lambda)^k}$ (`passage_time_law`): exact for Kramers' escape over
  a barrier (CV -> 1, k -> 1: an exponential law, with a short delay);
* inverse Gaussian with mean $\mu = T_1$ and shape $\lambda_{IG} = T_1/\mathrm{CV}^2$,
  the first passage of a drifting diffusion: the law of a nearly deterministic passage
  (through the fold's ghost below B_sn, or over a barrier of a few kT just above it).

Why: against the passage law of the line's own diffusion (its backward equation solved
in time: tests/inference/test_passage_law.py), a clustered start of the ring of 3 at
P = 600 through the ghost (B = 0.66-0.73, CV 0.1-0.73) has P(T <= T_1) 0.49-0.63; the
Weibull gives 0.45-0.58 (7-15% low) and the inverse Gaussian 0.52-0.63 (1-4%); at 0.6
T_1 (B = 0.70) the Weibull is 19 times the true probability and the inverse Gaussian
3.6 times: a Weibull of large k is skewed to the left, a drifting passage to the right.
Over a barrier (B = 0.74, CV 0.985) the Weibull is within 1% and the inverse Gaussian
6% off at T_1. Hence the weight of the inverse Gaussian: 1 for CV <= `IG_FULL_CV`, 0
for CV >= `IG_NONE_CV`, a smooth step between; both laws keep the two moments, so the
blend does too.

Langer's N-1 dimensional prefactor acts on the blended law as it does on the Weibull's
scale: time runs faster by the growth-rate ratio R^w and the hazard is multiplied by the
transverse factor c, $S(t) = S_0(t R^w)^c$.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.scipy.special import log_ndtr

# The inverse Gaussian's weight in the blend: full up to this CV, none from IG_NONE_CV.
IG_FULL_CV = 0.75
IG_NONE_CV = 0.95
LOG_TINY = -1e4  # log of an empty probability: finite, so that gradients stay finite
_HALF_LOG_2PI = 0.5 * jnp.log(2.0 * jnp.pi)


def smoothstep(u):
    """$u^2 (3 - 2u)$ for u in [0, 1]: 0 and 1 at the ends with zero slope there, so a
    blend phased in by it is continuously differentiable (callers clip u)."""
    return u * u * (3.0 - 2.0 * u)


def inverse_gaussian_weight(log_T1, log_T2):
    """The inverse Gaussian's weight in the blend, from the CV of the passage time."""
    cv = jnp.sqrt(jnp.expm1(jnp.clip(log_T2 - 2 * log_T1, 2e-4, 2.5)))
    return smoothstep(jnp.clip((IG_NONE_CV - cv) / (IG_NONE_CV - IG_FULL_CV), 0.0, 1.0))


def inverse_gaussian_log_cdf_and_survival(t, log_mean, log_T2):
    r"""(log G(t), log S(t)) of the inverse Gaussian with mean $\mu$ = exp(`log_mean`) and
    second moment exp(`log_T2`), so shape $\lambda = \mu^3/V$, for t > 0:

    $$G(t) = \Phi(a) + e^{2\lambda/\mu}\,\Phi(-b),\quad a = \sqrt{\lambda/t}\,(t/\mu - 1),\
    b = \sqrt{\lambda/t}\,(t/\mu + 1).$$

    log G in log space (`log_ndtr`); log S where G > 1/2 through Mills' ratio
    $M(x) = \Phi(-x)/\varphi(x)$: since $e^{2\lambda/\mu}\varphi(b) = \varphi(a)$,
    $S = \varphi(a)\,[M(a) - M(b)]$ exactly, with no difference of nearly equal numbers
    in the right tail, where both terms underflow."""
    cv2 = jnp.expm1(jnp.clip(log_T2 - 2 * log_mean, 2e-4, 2.5))
    lam_over_mu = 1.0 / cv2  # λ/μ = μ²/V
    # t/μ in logs (over a high barrier μ overflows), cut where G and S are 0 or 1 to
    # every digit anyway (|ln(t/μ)| = 40 puts a or b past 1e8).
    log_r = jnp.clip(jnp.log(jnp.maximum(t, 1e-300)) - log_mean, -40.0, 40.0)
    r = jnp.exp(log_r)
    root = jnp.sqrt(lam_over_mu) * jnp.exp(-0.5 * log_r)  # sqrt(λ/t)
    a = root * (r - 1.0)
    b = root * (r + 1.0)
    log_G = jnp.logaddexp(log_ndtr(a), 2.0 * lam_over_mu + log_ndtr(-b))
    log_G = jnp.clip(log_G, LOG_TINY, 0.0)
    left = log_G < jnp.log(0.5)
    # Mills' ratio only where it is used (a > -1 there: t is past about half the mean).
    a_safe = jnp.where(left, 1.0, a)
    b_safe = jnp.where(left, 2.0, b)
    log_phi_a = -0.5 * a_safe**2 - _HALF_LOG_2PI
    log_M = lambda x: log_ndtr(-x) + 0.5 * x**2 + _HALF_LOG_2PI  # noqa: E731
    log_M_a, log_M_b = log_M(a_safe), log_M(b_safe)
    log_right = log_phi_a + log_M_a + jnp.log(-jnp.expm1(jnp.minimum(log_M_b - log_M_a, -1e-300)))
    log_S = jnp.where(left, jnp.log1p(-jnp.exp(jnp.where(left, log_G, -1.0))), log_right)
    return log_G, jnp.maximum(log_S, LOG_TINY)


def blended_log_cumulative_hazard(t, shape, log_scale0, log_T1, log_T2, weight, log_rate, log_hazard):
    r"""log of the cumulative hazard $-\ln S(t)$ of the blend (module docstring) at t > 0:
    $S(t) = S_0(t R)^c$, $S_0 = w\,S_{IG} + (1 - w)\,e^{-(t/\lambda_0)^k}$, with the
    Weibull (`shape` k, `log_scale0` ln λ_0) and the inverse Gaussian both of mean
    exp(`log_T1`) and second moment exp(`log_T2`), w = `weight`, ln R = `log_rate`,
    ln c = `log_hazard`. With w = 0 this is k (ln t + ln R - ln λ_0) + ln c, the Weibull's."""
    log_t = jnp.log(jnp.maximum(t, 1e-300)) + log_rate
    log_z = shape * (log_t - log_scale0)  # the Weibull's log cumulative hazard
    z = jnp.exp(jnp.minimum(log_z, 700.0))
    log_G_ig, log_S_ig = inverse_gaussian_log_cdf_and_survival(jnp.exp(log_t), log_T1, log_T2)
    w = jnp.clip(weight, 1e-300, 1.0)
    log_w, log_1mw = jnp.log(w), jnp.log1p(-jnp.minimum(w, 1.0 - 1e-16))
    # log G_W = log(1 - e^{-z}), accurate for small z (log z - z/2).
    log_G_w = jnp.where(log_z < -20.0, log_z - 0.5 * jnp.exp(jnp.minimum(log_z, -20.0)),
                        jnp.log(-jnp.expm1(-jnp.maximum(z, 1e-300))))
    log_G0 = jnp.logaddexp(log_w + log_G_ig, log_1mw + log_G_w)
    log_S0 = jnp.logaddexp(log_w + log_S_ig, log_1mw - z)
    G0 = jnp.exp(jnp.minimum(log_G0, 0.0))
    # -ln S_0: from G_0 where G_0 is small (ln S_0 = ln(1 - G_0) would lose it), else -ln S_0.
    tiny = log_G0 < -18.0
    mid = ~tiny & (G0 < 0.5)
    log_H0 = jnp.where(tiny, log_G0 + 0.5 * G0,  # -ln(1 - G) = G + G^2/2 + ...
                       jnp.where(mid, jnp.log(-jnp.log1p(-jnp.where(mid, G0, 0.25))),
                                 jnp.log(jnp.maximum(-log_S0, 1e-300))))
    return log_hazard + jnp.where(weight > 0, log_H0, log_z)


def blended_survival(t, *law_args):
    """S(t) of the blend (`blended_log_cumulative_hazard`'s arguments after t)."""
    return jnp.exp(-jnp.exp(blended_log_cumulative_hazard(t, *law_args)))


