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
6% off at T_1. Hence the weight w of the inverse Gaussian: 1 for CV <= `IG_FULL_CV`, 0
for CV >= `IG_NONE_CV`, a smooth step between.

The two laws are blended in the log of their cumulative hazards, $\ln H = w \ln H_{IG} +
(1 - w) \ln H_W$ ($S = e^{-H}$), not as a mixture of probabilities: their left tails differ
by orders of magnitude (ring of 3, CV 0.81, t = 0.1 T_1: the inverse Gaussian 4e-4, the
Weibull 5e-2), so a mixture is the Weibull's tail as soon as w leaves 1; a clustered
start's escape probability at a short shaking time then jumped with B (row of 3, T = 120,
B = 0.7318-0.7320: ln P(escaped) from -12.3 to -8.0). Against the backward equation
(ring of 3, B = 0.731-0.735, w = 0.97-0.10) the blend in logs is 1.05-1.4 times the
exact P(T <= 0.2 T_1) (the mixture 1.24-1.48) and 2.7-7.7 times at 0.1 T_1 where that
is above 1e-4 (the mixture 3.6-36). The blend keeps the two moments exactly only where w is 0
or 1; between (CV 0.76-0.94), its mean is within 0.4% of T_1 and its CV within 2%
(`tests/inference/test_passage_law.py`).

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


def log_cumulative_hazard_of(log_G, log_S):
    r"""$\ln(-\ln S)$ from a law's (log G, log S) at one time, accurate in both tails: from G
    where G is small ($-\ln(1 - G) = G + G^2/2 + \dots$; ln S would lose it), else from S."""
    G = jnp.exp(jnp.minimum(log_G, 0.0))
    tiny = log_G < -18.0
    mid = ~tiny & (G < 0.5)
    return jnp.where(tiny, log_G + 0.5 * G,
                     jnp.where(mid, jnp.log(-jnp.log1p(-jnp.where(mid, G, 0.25))),
                               jnp.log(jnp.maximum(-log_S, 1e-300))))


def blended_log_cumulative_hazard(t, shape, log_scale0, log_T1, log_T2, weight, log_rate, log_hazard):
    r"""log of the cumulative hazard $-\ln S(t)$ of the blend (module docstring) at t > 0:
    $S(t) = S_0(t R)^c$ with $\ln(-\ln S_0) = w \ln H_{IG} + (1 - w)\,k \ln(t/\lambda_0)$,
    with the Weibull (`shape` k, `log_scale0` ln λ_0) and the inverse Gaussian both of mean
    exp(`log_T1`) and second moment exp(`log_T2`), w = `weight`, ln R = `log_rate`,
    ln c = `log_hazard`. With w = 0 this is k (ln t + ln R - ln λ_0) + ln c, the Weibull's."""
    log_t = jnp.log(jnp.maximum(t, 1e-300)) + log_rate
    log_z = shape * (log_t - log_scale0)  # the Weibull's log cumulative hazard
    log_H_ig = log_cumulative_hazard_of(*inverse_gaussian_log_cdf_and_survival(jnp.exp(log_t), log_T1, log_T2))
    w = jnp.clip(weight, 0.0, 1.0)
    # (The where keeps w = 0 the Weibull's to every digit, whatever the inverse Gaussian's
    # tail does there.)
    return log_hazard + jnp.where(weight > 0, w * log_H_ig + (1.0 - w) * log_z, log_z)


def blended_survival(t, *law_args):
    """S(t) of the blend (`blended_log_cumulative_hazard`'s arguments after t)."""
    return jnp.exp(-jnp.exp(blended_log_cumulative_hazard(t, *law_args)))
