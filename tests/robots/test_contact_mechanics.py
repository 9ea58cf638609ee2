"""The tissue obeys the contact mechanics of its parameters (docs/physics.md): the bonded layer's
kernel, its sphere and flat-punch forces against the closed forms, the simulated tool against
them, landing-point independence, refinement, Coulomb friction, damping, grasp and the mesh."""

from __future__ import annotations

import numpy as np
import pytest

from robots import contact_mechanics as cm
from robots import tissue_validation as tv
from robots.layer_contact import (
    IndenterContact,
    LayerMaterial,
    circular_punch_force_N,
    disk_cells,
    grid_cells,
    love_integral,
    paraboloid_force_N,
)
from robots.probe import ToolProbe
from robots.scene_config import InstrumentConfig, SceneConfig, TissueConfig
from robots.simulation import SlaveSimulation

# The goal band of the tissue issue: simulated / reference force.
BAND = (0.75, 1.33)
# (E [Pa], nu, h [m]) spanning E = 2-100 kPa, nu = 0.3-0.49, h = 10-40 mm.
MATERIALS = [(2.0e3, 0.3, 0.01), (3.0e4, 0.49, 0.02), (1.0e5, 0.45, 0.04), (8.0e3, 0.4, 0.015)]


# --- the kernel and the closed forms --------------------------------------------------------
def test_kernel_has_the_half_space_and_thin_layer_limits() -> None:
    """1 - Q(kh) -> 0 for a thick layer (Boussinesq) and, to first order in kh, Q -> kh (1-2nu)
    / (2 (1-nu)^2), which is the confined-modulus Winkler layer w = h p / M."""
    for nu in (0.3, 0.45, 0.49):
        assert cm.one_minus_kernel(30.0, nu) < 1e-20
        t = 1e-4
        q = 1.0 - float(cm.one_minus_kernel(t, nu))
        assert q == pytest.approx(t * (1 - 2 * nu) / (2 * (1 - nu) ** 2), rel=1e-3)


def test_love_integral_is_the_square_closed_form_and_the_far_point_load() -> None:
    """The integral of 1/r over a centred square of side s is 4 s ln(1 + sqrt 2); far away it is
    the area over the distance."""
    s = 1e-3
    assert love_integral(np.array(0.0), np.array(0.0), np.array(s / 2), np.array(s / 2)) == (
        pytest.approx(4 * s * np.log(1 + np.sqrt(2)), rel=1e-12)
    )
    far = love_integral(np.array(0.05), np.array(0.02), np.array(s / 2), np.array(s / 2))
    assert far == pytest.approx(s * s / np.hypot(0.05, 0.02), rel=1e-4)


def test_fredholm_sphere_agrees_with_dimitriadis() -> None:
    """The bonded-layer kernel, solved exactly (Fredholm), gives Dimitriadis et al.'s sphere
    force within 3 % for chi = sqrt(R d)/h <= 0.3, and within 15 % up to chi = 0.63 where their
    truncated series is known to fall behind."""
    for nu in (0.3, 0.45, 0.49):
        for h, r, d in [(0.02, 0.004, 0.001), (0.02, 0.004, 0.008), (0.01, 0.002, 0.004)]:
            f, _ = cm.bonded_sphere_force_N(4e3, nu, h, r, d)
            assert f == pytest.approx(cm.dimitriadis_sphere_force_N(4e3, nu, h, r, d), rel=0.03)
        f, _ = cm.bonded_sphere_force_N(4e3, nu, 0.01, 0.01, 0.004)
        ratio = f / cm.dimitriadis_sphere_force_N(4e3, nu, 0.01, 0.01, 0.004)
        assert 1.0 < ratio < 1.15


def test_punch_factor_is_one_on_a_half_space_and_grows_towards_incompressible() -> None:
    """Hayes et al.'s kappa: 1 as a/h -> 0, above 1 on a layer, larger for nu near 0.5."""
    assert cm.bonded_punch_factor(1e-4, 0.45) == pytest.approx(1.0, abs=1e-3)
    k3, k49 = cm.bonded_punch_factor(0.5, 0.3), cm.bonded_punch_factor(0.5, 0.49)
    assert 1.2 < k3 < k49 < 3.0


def test_punch_profile_is_sneddons_on_a_half_space() -> None:
    """Outside a punch on a (very thick) layer the surface follows (2 d / pi) asin(a / r)."""
    r = np.array([0.003, 0.006, 0.02])
    w = cm.bonded_punch_profile_m(r, 4e3, 0.3, 10.0, 0.002, 0.001)
    np.testing.assert_allclose(w, 2 / np.pi * 0.001 * np.arcsin(0.002 / r), rtol=3e-3)


# --- boundary elements against the references -----------------------------------------------
@pytest.mark.parametrize("e_pa,nu,h", MATERIALS)
def test_sphere_force_within_the_band_of_the_bonded_layer_references(
    e_pa: float, nu: float, h: float
) -> None:
    """A rigid sphere, R = 2-10 mm, d = 1-8 mm with d <= 0.4 h: within 2 % of the exact
    (Fredholm) solution and inside the issue's 0.75-1.33 band of Dimitriadis et al."""
    mat = LayerMaterial(e_pa, nu, h)
    for r in (0.002, 0.005, 0.01):
        for d in (0.001, 0.004, 0.008):
            if d > 0.4 * h:
                continue
            f = paraboloid_force_N(mat, r, d)
            exact, _ = cm.bonded_sphere_force_N(e_pa, nu, h, r, d)
            ref = cm.dimitriadis_sphere_force_N(e_pa, nu, h, r, d)
            assert f == pytest.approx(exact, rel=0.02), (r, d)
            assert BAND[0] < f / ref < BAND[1], (r, d, f / ref)


def test_circular_punch_matches_hayes() -> None:
    """A rigid flat circular punch by boundary elements is within 2 % of Sneddon x kappa."""
    for e_pa, nu, h in MATERIALS:
        for a in (0.0015, 0.0028, 0.004):
            cells_xy, half = disk_cells(a, a / 10)
            a_eq = float(np.sqrt(len(cells_xy) * (a / 10) ** 2 / np.pi))
            f = circular_punch_force_N(LayerMaterial(e_pa, nu, h), a, 0.002)
            ref = cm.bonded_punch_force_N(e_pa, nu, h, a_eq, 0.002)
            assert f == pytest.approx(ref, rel=0.02), (e_pa, nu, h, a)


def test_contact_is_frictionless_complementarity() -> None:
    """No cell pulls, loaded cells sit exactly on the indenter, free cells clear it: a tilted
    punch lifts its high edge off the surface."""
    mat = LayerMaterial(3e4, 0.49, 0.02)
    xy, half = grid_cells(0.0025, 0.0024, 10, 10)
    contact = IndenterContact(xy, half, mat)
    delta = 0.0004 + 0.3 * xy[:, 0]  # 17 degrees of tilt: the -x edge is above the surface
    f = contact.solve(delta)
    w = contact.compliance @ f
    assert (f >= 0).all() and (f[delta < 0] == 0).all() and (delta < 0).sum() >= 10
    np.testing.assert_allclose(w[f > 0], delta[f > 0], atol=1e-12)
    assert (w[f == 0] >= delta[f == 0] - 1e-12).all()


# --- the simulated tool --------------------------------------------------------------------
@pytest.mark.parametrize("e_pa,nu,h", MATERIALS[:3])
def test_simulated_tool_follows_the_bonded_flat_punch(e_pa: float, nu: float, h: float) -> None:
    """The instrument pressed down at 2 mm/s: its Fz against the bonded punch of the jaws'
    face (equal-area circle) stays within 10 % for d = 1-8 mm (d <= 0.4 h), so it grows
    linearly with depth, as a flat punch's does."""
    rows = tv.press_ramp(TissueConfig(youngs_modulus_Pa=e_pa, poisson_ratio=nu, thickness_m=h))
    assert len(rows) >= 3
    for row in rows:
        assert row.ratio == pytest.approx(1.0, abs=0.1), row


def test_force_does_not_depend_on_where_the_tool_lands() -> None:
    """Pressed 4 mm at the centre, off-centre and on a yawed tissue: F/d varies by under 5 %
    (the layer has no mesh cells to land between)."""
    assert tv.landing_variation() < 0.05


def test_refining_the_face_cells_changes_the_force_under_10_percent() -> None:
    """The jaws' face at 1 mm, 0.5 mm (default) and 0.25 mm cells: each refinement moves the
    4 mm stiffness by under 10 % (converged)."""
    k = [tv.stiffness_at_N_per_m(TissueConfig(contact_cell_m=c)) for c in (1e-3, 5e-4, 2.5e-4)]
    assert abs(k[1] / k[0] - 1) < 0.10
    assert abs(k[2] / k[1] - 1) < 0.10


@pytest.mark.parametrize("mu", [0.3, 0.6])
def test_sliding_friction_plateaus_at_mu(mu: float) -> None:
    """Pressed 4 mm and slid 10 mm at 5 mm/s: it sticks first (the ratio starts below mu), and
    once it slides |F_t| / F_n stays within 15 % of the configured mu (Coulomb)."""
    ratio = tv.slide_ratio(TissueConfig(friction=mu))
    late = ratio[len(ratio) // 2 :]
    assert ratio[5] < 0.8 * mu
    assert np.all(np.abs(late / mu - 1.0) < 0.15), (late.min(), late.max())


def test_kelvin_voigt_hysteresis_grows_with_speed() -> None:
    """Loading then unloading 8 mm: the lost share of the loading work grows with speed and is
    near the Kelvin-Voigt value 4 tau v / (D + 2 tau v) (docs/physics.md)."""
    slow, fast = (tv.hysteresis(TissueConfig(), v) for v in (0.002, 0.010))
    assert fast.loss > 2.0 * slow.loss > 0.0
    for cycle in (slow, fast):
        assert 0.5 * cycle.kelvin_voigt < cycle.loss < 1.6 * cycle.kelvin_voigt, cycle


def test_grasped_patch_lifted_pulls_with_the_layers_compliance() -> None:
    """Lifting a grasped patch 10 mm pulls back with the bonded punch's stiffness of the face
    times the lift (within 15 %), without slipping; opening releases it to below 0.05 N."""
    lift = tv.grasp_lift(TissueConfig())
    assert lift.held and lift.slips == 0 and lift.lift_m > 0.008
    assert lift.tension_N == pytest.approx(lift.reference_N, rel=0.15)
    assert lift.after_release_N < 0.05


def test_grip_slips_above_its_limit_and_says_so() -> None:
    """With a weak grip (2 mu F_grip = 0.36 N, below the lift's tension) the tissue slips out
    of the jaws, the slip is counted, and the force drops to nothing."""
    lift = tv.grasp_lift(TissueConfig(), grip_force_N=0.3)
    assert not lift.held and lift.slips == 1
    assert lift.lift_m > 0.008 and abs(lift.tension_N) < 0.05
    assert InstrumentConfig(grip_force_N=0.3).grip_force_N * 2 * TissueConfig().friction < 0.4


def test_rendered_surface_follows_the_tool_and_the_layers_dimple() -> None:
    """The surface mesh under the pressed tool sits at the tip's depth within 0.5 mm, and the
    dimple's half-depth radius is the bonded punch's (within 15 %)."""
    sim = SlaveSimulation(SceneConfig(), render=True)
    st = ToolProbe(sim).press_to_depth(0.006)
    tc = sim.config.tissue
    verts = sim.surface_vertices_m()
    tip = st.tip_pos_m
    dist = np.hypot(verts[:, 0] - tip[0], verts[:, 1] - tip[1])
    under = verts[dist < 0.001, 2]
    assert np.abs(under - tip[2]).max() < 0.0005
    depth = tc.pos_m[2] - tip[2]
    # Half-depth radius: along the line through the tip, where the dip is half the depth.
    ring = np.abs(verts[:, 1] - tip[1]) < 1e-9 + 0.5 * tc.mesh_spacing_m
    xs = dist[ring]
    dips = tc.pos_m[2] - verts[ring, 2]
    order = np.argsort(xs)
    xs, dips = xs[order], dips[order]
    r_half = float(np.interp(-0.5 * depth, -dips, xs))
    r = np.linspace(0.003, 0.02, 400)
    ref = cm.bonded_punch_profile_m(
        r, tc.youngs_modulus_Pa, tc.poisson_ratio, tc.thickness_m, tv.face_radius_m(sim), depth
    )
    r_ref = float(np.interp(-0.5 * depth, -ref, r))
    assert r_half == pytest.approx(r_ref, rel=0.15)
    frame = sim.render()[0]
    assert frame.std() > 5
    sim.close()
