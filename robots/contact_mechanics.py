"""Contact mechanics of an elastic layer bonded to a rigid base: the references and the kernel.

Everything here is linear elasticity of a layer of thickness h (Young's modulus E, Poisson
ratio nu) perfectly bonded to a rigid base, loaded by normal surface tractions (frictionless
indenter), in the small-strain theory:

- **The layer's surface compliance in Fourier (Hankel) space.** A normal surface traction of
  transform p(k) gives the surface displacement w(k) = 2 (1 - nu^2) / (E k) * Q(k h) p(k), with
  Q(t) = (kappa sinh 2t - 2t) / (kappa cosh 2t + 2t^2 + (1 + kappa^2)/2), kappa = 3 - 4 nu
  (the bonded-base kernel; e.g. Li & Chou 1997, Int. J. Solids Struct. 34(35):4463; it goes to
  1 for a half-space, t -> inf, and to the confined-modulus Winkler layer h / M for t -> 0).
- **The point-load Green's function** of the layer's surface, w(r) / P (`point_load_green`):
  Boussinesq's (1 - nu^2) / (pi E r) less a smooth correction from the base.
- **The flat punch** (`bonded_punch_force_N`): a rigid circular punch of radius a; Sneddon
  (1965, Int. J. Eng. Sci. 3:47) for the half-space, F = 2 E a d / (1 - nu^2), times the
  bonded-layer factor kappa(a/h, nu) of Hayes, Keer, Herrmann & Mockros (1972, J. Biomech.
  5:541), computed as they did: the dual integral equations reduce to a Fredholm equation of
  the second kind for Copson's function, solved here by Nystrom quadrature.
- **The sphere** (`dimitriadis_sphere_force_N`): Hertz's (4/3) E/(1 - nu^2) R^1/2 d^3/2 with
  the finite-thickness series of Dimitriadis, Horkay, Maresca, Kachar & Chadwick (2002,
  Biophys. J. 82:2798, eq. 12 with their bonded-sample alpha_0, beta_0), and the same
  Fredholm solution with the sphere's profile (`bonded_sphere_force_N`), which checks the
  kernel against their series (docs/physics.md).

All functions take SI units and return SI units.
"""

from __future__ import annotations

import functools

import numpy as np
import numpy.typing as npt
from scipy.special import j0

FloatArray = npt.NDArray[np.float64]

# Quadrature of the kernel integrals over u = k h: 1 - Q(u) decays like u^2 e^{-2u}, so 40 is
# far past where it matters (e^{-80}); the step resolves cos(u y) and J0(u y) for y <= 40.
_U_MAX = 40.0
_U_STEP = 0.004
_NYSTROM_POINTS = 64


def effective_modulus_Pa(youngs_modulus_Pa: float, poisson_ratio: float) -> float:
    """Plane-strain modulus E / (1 - nu^2) [Pa] of the layer against a rigid indenter."""
    return youngs_modulus_Pa / (1.0 - poisson_ratio**2)


def one_minus_kernel(u: npt.ArrayLike, poisson_ratio: float) -> FloatArray:
    """1 - Q(u) of the bonded layer (see the module docstring), in a form that does not overflow.

    Args:
        u: Wavenumber times thickness, k h [-], >= 0.
        poisson_ratio: nu [-], below 0.5.
    """
    u = np.asarray(u, dtype=float)
    kap = 3.0 - 4.0 * poisson_ratio
    c = 0.5 * (1.0 + kap * kap) + 2.0 * u * u
    em = np.exp(-2.0 * np.minimum(u, 350.0))
    # Q = (kap sinh 2u - 2u) / (kap cosh 2u + c): 1 - Q = (kap e^{-2u} + c + 2u) / (kap cosh 2u + c)
    return (kap * em + c + 2.0 * u) / (0.5 * kap * (1.0 / em + em) + c)


@functools.lru_cache(maxsize=16)
def _quadrature(poisson_ratio: float) -> tuple[FloatArray, FloatArray]:
    u = np.arange(0.0, _U_MAX + 0.5 * _U_STEP, _U_STEP)
    w = np.full_like(u, _U_STEP)
    w[0] = w[-1] = 0.5 * _U_STEP
    return u, w * one_minus_kernel(u, poisson_ratio)


@functools.lru_cache(maxsize=16)
def _green_table(poisson_ratio: float) -> tuple[FloatArray, FloatArray]:
    """rho = r / h and G(rho) = int_0^inf (1 - Q(u)) J0(u rho) du on a table up to rho = 40."""
    u, wq = _quadrature(poisson_ratio)
    rho = np.concatenate([np.linspace(0.0, 4.0, 801), np.linspace(4.0, 40.0, 361)[1:]])
    g = np.array([float(j0(u * r) @ wq) for r in rho])
    return rho, g


def green_correction(r_m: npt.ArrayLike, thickness_m: float, poisson_ratio: float) -> FloatArray:
    """G(r) = (1/h) int_0^inf (1 - Q(u)) J0(u r/h) du [1/m]: what the base takes from 1/r."""
    rho, g = _green_table(float(poisson_ratio))
    r = np.asarray(r_m, dtype=float) / thickness_m
    # Past rho = 40 the layer's response and Boussinesq's both are 1/r to well under 1e-6.
    far = r > rho[-1]
    out = np.interp(r, rho, g)
    return np.where(far, 1.0 / np.maximum(r, 1e-300), out) / thickness_m


def point_load_green(
    r_m: npt.ArrayLike, youngs_modulus_Pa: float, poisson_ratio: float, thickness_m: float
) -> FloatArray:
    """Surface displacement per unit normal point load at distance r, w(r) / P [m/N].

    w(r) = (1 - nu^2) / (pi E) * (1/r - G(r)); singular (Boussinesq) at r = 0.
    """
    r = np.asarray(r_m, dtype=float)
    scale = (1.0 - poisson_ratio**2) / (np.pi * youngs_modulus_Pa)
    return scale * (1.0 / r - green_correction(r, thickness_m, poisson_ratio))


@functools.lru_cache(maxsize=16)
def _n_cos_table(poisson_ratio: float) -> tuple[FloatArray, FloatArray]:
    """n(y) on a table y in [0, 10] (the Fredholm kernel below)."""
    u, wq = _quadrature(poisson_ratio)
    y = np.linspace(0.0, 10.0, 4001)
    n = np.concatenate(
        [np.cos(np.multiply.outer(y[i : i + 500], u)) @ wq for i in range(0, 4001, 500)]
    )
    return y, n


def _n_cos(y: FloatArray, poisson_ratio: float) -> FloatArray:
    """n(y) = int_0^inf (1 - Q(u)) cos(u y) du, the Fredholm kernel, for an array of y."""
    table_y, table_n = _n_cos_table(poisson_ratio)
    flat = np.abs(np.ravel(y))
    out = np.interp(flat, table_y, table_n)
    far = flat > table_y[-1]
    if np.any(far):
        u, wq = _quadrature(poisson_ratio)
        out[far] = np.cos(np.multiply.outer(flat[far], u)) @ wq
    return out.reshape(np.shape(y))


@functools.lru_cache(maxsize=256)
def _nystrom(lam: float, poisson_ratio: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Nodes, weights on [0, 1] and the inverse of (I - K W) for a / h = lam."""
    x, w = np.polynomial.legendre.leggauss(_NYSTROM_POINTS)
    t, wt = 0.5 * (x + 1.0), 0.5 * w
    kern = (lam / np.pi) * (
        _n_cos(lam * (t[:, None] - t[None, :]), poisson_ratio)
        + _n_cos(lam * (t[:, None] + t[None, :]), poisson_ratio)
    )
    inv = np.asarray(np.linalg.inv(np.eye(len(t)) - kern * wt[None, :]), dtype=float)
    return t, wt, inv


def _copson(lam: float, poisson_ratio: float, rhs: FloatArray) -> tuple[FloatArray, float]:
    """phi on the Nystrom nodes and phi(1) for phi(t) - (lam/pi) int_0^1 [...] phi = rhs(t)."""
    t, wt, inv = _nystrom(lam, poisson_ratio)
    phi = inv @ rhs
    edge = (lam / np.pi) * (
        _n_cos(lam * (1.0 - t), poisson_ratio) + _n_cos(lam * (1.0 + t), poisson_ratio)
    )
    return phi, float(edge @ (wt * phi))


def bonded_punch_factor(radius_over_thickness: float, poisson_ratio: float) -> float:
    """kappa = F / F_Sneddon for a rigid flat circular punch on the bonded layer [-] (Hayes 1972).

    1 on a half-space (a/h -> 0); it grows with a/h, and faster towards nu = 0.5.
    """
    lam = float(radius_over_thickness)
    if lam <= 0.0:
        return 1.0
    t, wt, _ = _nystrom(lam, float(poisson_ratio))
    phi, _ = _copson(lam, float(poisson_ratio), np.ones_like(t))
    return float(wt @ phi)


def sneddon_punch_force_N(
    youngs_modulus_Pa: float, poisson_ratio: float, radius_m: float, depth_m: float
) -> float:
    """Rigid flat circular punch on a half-space, F = 2 E a d / (1 - nu^2) [N] (Sneddon 1965)."""
    return 2.0 * effective_modulus_Pa(youngs_modulus_Pa, poisson_ratio) * radius_m * depth_m


def bonded_punch_force_N(
    youngs_modulus_Pa: float,
    poisson_ratio: float,
    thickness_m: float,
    radius_m: float,
    depth_m: float,
) -> float:
    """Rigid flat circular punch on the bonded layer [N]: Sneddon times Hayes et al.'s kappa."""
    kappa = bonded_punch_factor(radius_m / thickness_m, poisson_ratio)
    return kappa * sneddon_punch_force_N(youngs_modulus_Pa, poisson_ratio, radius_m, depth_m)


def hertz_sphere_force_N(
    youngs_modulus_Pa: float, poisson_ratio: float, radius_m: float, depth_m: float
) -> float:
    """Rigid sphere on a half-space, F = (4/3) E/(1 - nu^2) R^1/2 d^3/2 [N] (Hertz)."""
    e_star = effective_modulus_Pa(youngs_modulus_Pa, poisson_ratio)
    return 4.0 / 3.0 * e_star * np.sqrt(radius_m) * max(depth_m, 0.0) ** 1.5


def dimitriadis_sphere_force_N(
    youngs_modulus_Pa: float,
    poisson_ratio: float,
    thickness_m: float,
    radius_m: float,
    depth_m: float,
) -> float:
    """Rigid sphere on the bonded layer [N]: Hertz times Dimitriadis et al.'s (2002) series.

    The series in chi = sqrt(R d) / h is theirs for a sample bonded to its substrate (their
    eq. 12, alpha_0 and beta_0 as functions of nu); they give it for chi up to about 1.
    """
    nu = poisson_ratio
    a0 = -(1.2876 - 1.4678 * nu + 1.3442 * nu**2) / (1.0 - nu)
    b0 = (0.6387 - 1.0277 * nu + 1.5164 * nu**2) / (1.0 - nu)
    chi = np.sqrt(radius_m * max(depth_m, 0.0)) / thickness_m
    pi = np.pi
    series = (
        1.0
        - 2.0 * a0 / pi * chi
        + 4.0 * a0**2 / pi**2 * chi**2
        - 8.0 / pi**3 * (a0**3 + 4.0 * pi**2 / 15.0 * b0) * chi**3
        + 16.0 * a0 / pi**4 * (a0**3 + 3.0 * pi**2 / 5.0 * b0) * chi**4
    )
    return float(hertz_sphere_force_N(youngs_modulus_Pa, nu, radius_m, depth_m) * series)


def bonded_sphere_force_N(
    youngs_modulus_Pa: float,
    poisson_ratio: float,
    thickness_m: float,
    radius_m: float,
    depth_m: float,
) -> tuple[float, float]:
    """Rigid sphere on the bonded layer by the Fredholm solution: (force [N], contact radius [m]).

    The contact radius a is where Copson's function vanishes (no edge singularity); by
    linearity g = d g1 - (a^2/R) g2 with unit and t^2 right-hand sides, so each trial a gives
    its own depth d(a) and the search walks a until d(a) = depth_m.
    """
    if depth_m <= 0.0:
        return 0.0, 0.0
    nu = float(poisson_ratio)
    c = 2.0 * (1.0 - nu**2) / youngs_modulus_Pa
    a = np.sqrt(radius_m * depth_m)
    force = 0.0
    for _ in range(60):
        lam = round(a / thickness_m, 12)
        t, wt, _ = _nystrom(lam, nu)
        phi1, edge1 = _copson(lam, nu, np.ones_like(t))
        phi2, edge2 = _copson(lam, nu, t * t)
        d_a = (a * a / radius_m) * (1.0 + edge2) / (1.0 + edge1)
        g_int = a * (d_a * float(wt @ phi1) - (a * a / radius_m) * float(wt @ phi2))
        force = 4.0 * g_int / c
        if abs(d_a / depth_m - 1.0) < 1e-9:
            break
        a *= float(np.sqrt(depth_m / d_a))
    return force, float(a)


def bonded_punch_profile_m(
    r_m: npt.ArrayLike,
    youngs_modulus_Pa: float,
    poisson_ratio: float,
    thickness_m: float,
    radius_m: float,
    depth_m: float,
) -> FloatArray:
    """Surface deflection [m] around a rigid flat circular punch on the bonded layer.

    d inside the punch; outside, w(r) = (2 d a / pi) int_0^1 phi(t) K(r, a t) dt with Copson's
    phi of `bonded_punch_factor` and K(r, t) = int_0^inf Q(k h) J0(k r) cos(k t) dk, which is
    1 / sqrt(r^2 - t^2) (Sneddon's half-space, w = (2 d / pi) asin(a / r)) less the base's part.
    """
    del youngs_modulus_Pa  # the shape is independent of the modulus
    r = np.atleast_1d(np.asarray(r_m, dtype=float))
    nu, h, a = float(poisson_ratio), thickness_m, radius_m
    lam = a / h
    t, wt, _ = _nystrom(lam, nu)
    phi, _ = _copson(lam, nu, np.ones_like(t))
    u, wq = _quadrature(nu)
    out = np.full(r.shape, float(depth_m))
    for i, ri in enumerate(r):
        if ri <= a:
            continue
        half_space = 1.0 / np.sqrt(ri**2 - (a * t) ** 2)
        base = (j0(np.multiply.outer(u, ri / h)).T * wq) @ np.cos(np.multiply.outer(u, a * t / h))
        kern = half_space - np.ravel(base) / h
        out[i] = 2.0 * depth_m * a / np.pi * float(wt @ (phi * kern))
    return out
