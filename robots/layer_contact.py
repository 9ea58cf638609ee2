"""A rigid indenter on the bonded elastic layer: boundary elements under the indenter only.

The indenter's underside is sampled by rectangular cells (nodes at their centres). The layer's
surface response to a uniform pressure on cell j, read at node i, is the influence coefficient

    C_ij = (1 - nu^2) / (pi E) * [ L_ij / A_j - G(r_ij) ]      [m/N]

with L_ij Love's (1929) closed-form integral of 1/r over the rectangle (Boussinesq's half-space
exactly) and G the smooth correction of the rigid base (robots.contact_mechanics). Contact is
the linear complementarity problem w = C f = delta on the loaded nodes, f >= 0, solved by an
active set: nodes whose force would pull are let go until none does. The layer is taken as
laterally unbounded: the answer does not depend on where the indenter lands (away from the
tissue's edges), which a mesh-resolved contact cannot promise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from robots.contact_mechanics import green_correction, point_load_green

FloatArray = npt.NDArray[np.float64]

_MAX_ACTIVE_SET_ROUNDS = 25


def _love_primitive(x: FloatArray, y: FloatArray) -> FloatArray:
    """F(x, y) = x asinh(y/|x|) + y asinh(x/|y|) (= x ln(y + r) + y ln(x + r) up to terms in x
    or y alone), whose mixed second difference is the integral of 1/r over a rectangle."""
    ax, ay = np.abs(x), np.abs(y)
    t1 = np.where(ax > 0.0, x * np.arcsinh(y / np.where(ax > 0.0, ax, 1.0)), 0.0)
    t2 = np.where(ay > 0.0, y * np.arcsinh(x / np.where(ay > 0.0, ay, 1.0)), 0.0)
    return t1 + t2


def love_integral(
    dx: FloatArray, dy: FloatArray, half_x: FloatArray, half_y: FloatArray
) -> FloatArray:
    """Integral of 1/r [m] over rectangles of half sizes (half_x, half_y) centred (dx, dy) away
    from the evaluation point (Love 1929; the Boussinesq displacement of a uniform pressure)."""
    x1, x2 = dx - half_x, dx + half_x
    y1, y2 = dy - half_y, dy + half_y
    return (
        _love_primitive(x2, y2)
        - _love_primitive(x1, y2)
        - _love_primitive(x2, y1)
        + _love_primitive(x1, y1)
    )


@dataclass(frozen=True)
class LayerMaterial:
    """The layer: Young's modulus [Pa], Poisson ratio [-], thickness above the base [m]."""

    youngs_modulus_Pa: float
    poisson_ratio: float
    thickness_m: float


def influence(
    eval_xy: FloatArray,
    cell_xy: FloatArray,
    cell_half: FloatArray,
    material: LayerMaterial,
) -> FloatArray:
    """Surface deflection at eval points per unit force spread over each cell [m/N].

    Args:
        eval_xy: (m, 2) evaluation points in the surface plane [m].
        cell_xy: (n, 2) cell centres [m].
        cell_half: (n, 2) cell half sizes along the same axes [m].
        material: The layer.

    Returns:
        (m, n) influence matrix.
    """
    d = eval_xy[:, None, :] - cell_xy[None, :, :]
    hx, hy = cell_half[None, :, 0], cell_half[None, :, 1]
    love = love_integral(-d[..., 0], -d[..., 1], hx, hy) / (4.0 * hx * hy)
    r = np.hypot(d[..., 0], d[..., 1])
    nu = material.poisson_ratio
    corr = green_correction(r, material.thickness_m, nu)
    return (1.0 - nu**2) / (np.pi * material.youngs_modulus_Pa) * (love - corr)


def deflection_field(
    eval_xy: FloatArray,
    cell_xy: FloatArray,
    cell_half: FloatArray,
    forces_N: FloatArray,
    material: LayerMaterial,
) -> FloatArray:
    """Surface deflection [m] (positive down) at many points (m, 2) under cell forces (n,).

    The same sum as `influence` @ forces, made cheap enough to run for a render mesh every
    frame: each cell is a point load (the Green's function) except where a point is within
    two cell sizes of it (Love's exact rectangle there), and points farther than three loaded
    extents from the load's centre see the total force as one point load at its centre
    (the next multipole term, the force's spread, is under (extent / r)^2 of it).
    """
    eval_xy = np.asarray(eval_xy, dtype=float)
    out = np.zeros(len(eval_xy))
    total = float(np.sum(forces_N))
    weights = np.abs(forces_N)
    if weights.sum() == 0.0:
        return out
    centre = (weights @ cell_xy) / float(weights.sum())
    extent = float(np.max(np.ptp(cell_xy, axis=0)) + 2.0 * np.max(cell_half))
    r_c = np.hypot(eval_xy[:, 0] - centre[0], eval_xy[:, 1] - centre[1])
    near = r_c < 3.0 * extent
    far = ~near
    mat = material
    out[far] = total * point_load_green(
        r_c[far], mat.youngs_modulus_Pa, mat.poisson_ratio, mat.thickness_m
    )
    if near.any():
        d = eval_xy[near][:, None, :] - cell_xy[None, :, :]
        r = np.hypot(d[..., 0], d[..., 1])
        close = r < 2.0 * float(np.max(cell_half)) * 2.0
        w = point_load_green(
            np.maximum(r, 1e-9), mat.youngs_modulus_Pa, mat.poisson_ratio, mat.thickness_m
        )
        if close.any():
            i, j = np.nonzero(close)
            hx, hy = cell_half[j, 0], cell_half[j, 1]
            love = love_integral(-d[i, j, 0], -d[i, j, 1], hx, hy) / (4.0 * hx * hy)
            corr = green_correction(r[i, j], mat.thickness_m, mat.poisson_ratio)
            w[i, j] = (1.0 - mat.poisson_ratio**2) / (np.pi * mat.youngs_modulus_Pa) * (love - corr)
        out[near] = w @ forces_N
    return out


class IndenterContact:
    """Frictionless normal contact of a rigid indenter's cells with the layer.

    Args:
        cell_xy: (n, 2) cell centres in a frame of the surface plane [m].
        cell_half: (n, 2) cell half sizes [m].
        material: The layer.
    """

    def __init__(self, cell_xy: FloatArray, cell_half: FloatArray, material: LayerMaterial):
        self.cell_xy = np.asarray(cell_xy, dtype=float)
        self.cell_half = np.asarray(cell_half, dtype=float)
        self.material = material
        self.compliance = influence(self.cell_xy, self.cell_xy, self.cell_half, material)
        # (n, n) [m/N]: symmetric up to the cells' sizes; the full inverse serves the common
        # case of every cell pressed (a flat face pushed square on).
        self.stiffness_full = np.linalg.inv(self.compliance)  # (n, n) [N/m]

    @property
    def n(self) -> int:
        return len(self.cell_xy)

    def solve(self, penetration_m: FloatArray) -> FloatArray:
        """Cell forces f >= 0 [N] (n,) for penetrations delta (n,) [m] (positive: below the
        undeformed surface): C f = delta where f > 0, and no cell pulls."""
        return self.solve_with_rate(penetration_m, None)[0]

    def solve_with_rate(
        self, penetration_m: FloatArray, rate_m_s: FloatArray | None
    ) -> tuple[FloatArray, FloatArray]:
        """`solve`, and the forces per unit time C_A^-1 d(delta)/dt [N/s] (n,) of the cells
        it loads (the Kelvin-Voigt part, zero elsewhere)."""
        delta = np.asarray(penetration_m, dtype=float)
        rate = np.zeros(self.n) if rate_m_s is None else np.asarray(rate_m_s, dtype=float)
        f = np.zeros(self.n)
        g = np.zeros(self.n)
        active = delta > 0.0
        if not active.any():
            return f, g
        if active.all():
            f_all = self.stiffness_full @ delta
            if (f_all >= 0.0).all():
                return f_all, self.stiffness_full @ rate
            active = f_all > 0.0
        for _ in range(_MAX_ACTIVE_SET_ROUNDS):
            idx = np.flatnonzero(active)
            if len(idx) == 0:
                break
            sub = np.linalg.solve(
                self.compliance[np.ix_(idx, idx)], np.column_stack([delta[idx], rate[idx]])
            )
            if (sub[:, 0] >= 0.0).all():
                f[idx] = sub[:, 0]
                g[idx] = sub[:, 1]
                return f, g
            # Let go of the cells that pull; the rest carry the load next round.
            active[idx[sub[:, 0] < 0.0]] = False
        return f, g

    def solve_bonded(self, displacement_m: FloatArray) -> FloatArray:
        """Cell forces [N] (n,) for a face bonded to the surface: C f = delta, of either sign."""
        return self.stiffness_full @ np.asarray(displacement_m, dtype=float)


def grid_cells(
    half_x_m: float, half_y_m: float, nx: int, ny: int, centre_xy: tuple[float, float] = (0, 0)
) -> tuple[FloatArray, FloatArray]:
    """Centres (nx*ny, 2) and half sizes of an nx x ny grid of cells over a rectangle [m]."""
    hx, hy = half_x_m / nx, half_y_m / ny
    xs = centre_xy[0] - half_x_m + hx * (2 * np.arange(nx) + 1)
    ys = centre_xy[1] - half_y_m + hy * (2 * np.arange(ny) + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    return xy, np.tile([hx, hy], (len(xy), 1))


def disk_cells(radius_m: float, spacing_m: float) -> tuple[FloatArray, FloatArray]:
    """Square cells of side `spacing_m` whose centres lie inside a disk of `radius_m`."""
    n = int(np.ceil(radius_m / spacing_m))
    xs = spacing_m * (np.arange(-n, n) + 0.5)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    keep = np.hypot(gx, gy) <= radius_m
    xy = np.column_stack([gx[keep], gy[keep]])
    return xy, np.full((len(xy), 2), 0.5 * spacing_m)


def paraboloid_force_N(
    material: LayerMaterial, radius_m: float, depth_m: float, cells_per_contact: int = 14
) -> float:
    """Force [N] of a rigid sphere (Hertz's paraboloid, z = r^2 / 2R) pressed `depth_m` into
    the layer, by this module's boundary elements: the references' indenter (docs/physics.md).

    Args:
        material: The layer.
        radius_m: Sphere radius R [m].
        depth_m: Indentation d [m].
        cells_per_contact: Cells across the Hertzian contact radius sqrt(R d).
    """
    a_hertz = float(np.sqrt(radius_m * depth_m))
    extent = 1.3 * a_hertz  # the layer's contact is a little smaller than Hertz's
    xy, half = disk_cells(extent, a_hertz / cells_per_contact)
    r2 = xy[:, 0] ** 2 + xy[:, 1] ** 2
    contact = IndenterContact(xy, half, material)
    return float(contact.solve(depth_m - r2 / (2.0 * radius_m)).sum())


def circular_punch_force_N(
    material: LayerMaterial, radius_m: float, depth_m: float, cells_per_radius: int = 10
) -> float:
    """Force [N] of a rigid flat circular punch of `radius_m` pressed `depth_m`, by boundary
    elements (square cells inside the circle, so the loaded area is about pi a^2)."""
    xy, half = disk_cells(radius_m, radius_m / cells_per_radius)
    return float(IndenterContact(xy, half, material).solve(np.full(len(xy), depth_m)).sum())
