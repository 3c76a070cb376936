"""Collisional model: the paper's statements, the ellipse formula's stability, lambda roots."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from decimal import Decimal, localcontext

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad
from scipy.optimize import brentq

from photoimpact import cli
from photoimpact.geometry import SECTION_TAIL
from photoimpact.model import (ELLIPSE_SERIES_MAX_Q, MODEL_COLUMNS, PAPER_B0_KG_M2, J1,
                               ModelParameters, TipLaw, collisional_load, gamma_per_m2,
                               h0_model, lambda_roots, predict, shape_factor,
                               shape_factor_ellipse, shape_factor_exact,
                               shape_factor_triangle, torque_integral_J)

B0 = PAPER_B0_KG_M2
TIP = TipLaw()


# --------------------------------------------------------------------------- paper statements
def test_shape_factor_s3_is_tenth_of_width(paper_triangle):
    g = paper_triangle(3.0)
    assert shape_factor_triangle(g.width_m, 3.0) == pytest.approx(g.width_m / 10, rel=1e-15)
    assert shape_factor(g) == pytest.approx(g.width_m / 10, rel=1e-12)   # collision surface
    assert shape_factor(paper_triangle(0.0)) == pytest.approx(g.width_m, rel=1e-14)


def test_side_drag_at_s1(paper_triangle):
    # paper: B0 I(s=1) = 7.6 * 0.0965 / 2 = 0.3667 kg/m; photoelastic side drag measured 0.36
    g = paper_triangle(1.0)
    side = h0_model(g, B0, None)
    assert side == pytest.approx(0.36670, abs=5e-6)
    assert 0.36 <= round(side, 2) <= 0.37
    assert h0_model(g, B0, TIP) == pytest.approx(side + 0.2 * (1 - math.exp(-2.0)), rel=1e-14)


def _gamma(paper_triangle, s, tip):
    return gamma_per_m2(paper_triangle(s), B0, tip)


def test_gamma_changes_sign_where_the_paper_says(paper_triangle):
    # Fig. 9(a): instability from s ~ 0.2 with the tip, s ~ 0.4 without
    assert _gamma(paper_triangle, 0.1, TIP) < 0 < _gamma(paper_triangle, 0.3, TIP)
    assert _gamma(paper_triangle, 0.3, None) < 0 < _gamma(paper_triangle, 0.5, None)
    s_tip = brentq(lambda s: _gamma(paper_triangle, s, TIP), 0.1, 0.3, xtol=1e-4)
    s_no_tip = brentq(lambda s: _gamma(paper_triangle, s, None), 0.3, 0.5, xtol=1e-4)
    assert 0.15 < s_tip < 0.25
    assert 0.35 < s_no_tip < 0.45


def test_flat_nose_is_marginal(paper_triangle):
    flat, pointed = predict(paper_triangle(0.0)), predict(paper_triangle(1.0))
    assert abs(flat["gamma_per_m2"]) < 1e-9 * pointed["gamma_per_m2"]
    assert abs(flat["gamma_no_tip_per_m2"]) < 1e-9 * pointed["gamma_per_m2"]
    assert flat["stable"] and not pointed["stable"]
    # a flat plate's normal forces all pass through the axis: J = 0 at every tilt
    for theta in (0.05, 0.3, -0.7):
        assert abs(torque_integral_J(paper_triangle(0.0), theta)) < 1e-15


@pytest.mark.parametrize("s", np.round(np.arange(0.25, 3.01, 0.25), 2))
def test_lambda_plus_positive_above_s_0_2(paper_triangle, s):
    row = predict(paper_triangle(s))
    assert row["lambda_plus_per_m"] > 0
    assert row["gamma_per_m2"] > 0 and not row["stable"]
    assert row["lambda_minus_per_m"] < 0


def _paper_torque_per_b0(s, w, z_cm, theta):
    """Clark et al. Eq. (l-and-r-torques): (|tau_l| - |tau_r|) / (B0 v^2) of a sharp nose."""
    alpha = math.atan2(1.0, s)                       # half opening angle, tan(alpha) = 1/s

    def side(sign):
        w_proj = w / 2 * math.sqrt(s * s + 1) * math.sin(alpha + sign * theta)
        c_bar = (s * w / 4 - z_cm) * math.cos(theta) + sign * w / 4 * math.sin(theta)
        x_bar = w / 4 * math.cos(theta) - sign * (s * w / 4 - z_cm) * math.sin(theta)
        a = alpha + sign * theta
        return w_proj * (c_bar * math.sin(a) * math.cos(a) - x_bar * math.sin(a) ** 2)
    return side(+1) - side(-1)


@pytest.mark.parametrize("s", [0.1, 0.3, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0])
def test_J1_matches_paper_small_angle_form(paper_triangle, s):
    g = paper_triangle(s, tip_radius_m=0.0)
    w, z_cm, i_mom = g.width_m, g.z_cm_m, g.moment_of_inertia_kg_m2
    h = 1e-5     # the closed form is smooth: central difference error ~h^2
    j1_paper = (_paper_torque_per_b0(s, w, z_cm, h) - _paper_torque_per_b0(s, w, z_cm, -h)) / (2 * h)
    assert J1(g) == pytest.approx(j1_paper, rel=1e-7)
    # with the tip force at the sharp apex: Eq. (tip-torque) and (GammaSqr)
    f_t = TIP.h_tip_kg_m(s)
    gamma_paper = (B0 * j1_paper + f_t * (s * w / 2 - z_cm)) / i_mom
    assert gamma_per_m2(g, B0, TIP) == pytest.approx(gamma_paper, rel=1e-7)
    # finite tilts: the paper's expression is exact for the two sides (only its limit
    # theta -> 0 is taken) while both sides lead, |theta| < alpha = atan(1/s); the real
    # surface adds the tail wall that leads, O(theta^2)
    for theta in (0.05, 0.2, -0.3):
        surf = g.surface(theta)
        sides = surf.section != SECTION_TAIL
        force = -surf.normals * (surf.cos_phi ** 2 * surf.lengths_m)[:, None]
        torque = surf.midpoints[:, 1] * force[:, 0] - surf.midpoints[:, 0] * force[:, 1]
        paper = _paper_torque_per_b0(s, w, z_cm, theta)
        assert torque[sides].sum() == pytest.approx(paper, abs=1e-13 * w * w)
        assert np.count_nonzero(~sides) > 0
        assert torque_integral_J(g, theta) == pytest.approx(torque.sum(), abs=1e-15)
        # the leading wall (length L from the junction up) is pushed inward by sin^2(theta)
        # per length: torque sign(theta) sin^2(theta) L (-z_cm - L / 2), the theta |theta|
        # term that J1's Richardson steps remove
        tail = g.tail_length_m
        wall = math.copysign(math.sin(theta) ** 2, theta) * tail * (-z_cm - tail / 2)
        assert torque[~sides].sum() == pytest.approx(wall, rel=1e-9)


@pytest.mark.parametrize("s", [0.5, 1.0, 3.0])
def test_tip_torque_uses_the_rounded_tip(paper_triangle, s):
    # the tip force acts at the real tip, r (sqrt(1 + s^2) - 1) above the sharp apex
    g = paper_triangle(s)
    lever = s * g.width_m / 2 - 0.0015 * (math.sqrt(1 + s * s) - 1) - g.z_cm_m
    extra = gamma_per_m2(g, B0, TIP) - gamma_per_m2(g, B0, None)
    assert extra == pytest.approx(TIP.h_tip_kg_m(s) * lever / g.moment_of_inertia_kg_m2,
                                  rel=1e-8)


def test_J1_step_converged(paper_triangle, paper_ellipse):
    g = paper_triangle(1.5)
    assert J1(g, step_rad=4e-3) == pytest.approx(J1(g), rel=1e-9)
    assert J1(g, step_rad=2.5e-4) == pytest.approx(J1(g), rel=1e-9)
    # an ellipse polygon's leading set gains chords as it tilts: ~1e-6 of J1
    g = paper_ellipse(0.0965)
    assert J1(g, step_rad=4e-3) == pytest.approx(J1(g), rel=3e-6)


def test_b0_scales_gamma_without_tip(paper_triangle):
    g = paper_triangle(2.0)
    assert gamma_per_m2(g, 2 * B0, None) == pytest.approx(2 * gamma_per_m2(g, B0, None),
                                                          rel=1e-12)


# --------------------------------------------------------------------------- ellipse
PREC = 60


def _atan_decimal(x: Decimal) -> Decimal:
    """arctan by argument halving, atan x = 2 atan(x / (1 + sqrt(1 + x^2))), then Taylor."""
    k = 0
    while x > Decimal("1e-4"):
        x = x / (1 + (1 + x * x).sqrt())
        k += 1
    total, term, n, x2 = x, x, 1, x * x
    tiny = Decimal(10) ** -(PREC + 5)
    while abs(term) > tiny:
        term = -term * x2
        n += 2
        total += term / n
    return total * (2 ** k)


def _ellipse_reference(b: float, a: float) -> float:
    """The paper's I(a, b) in 60-digit decimal arithmetic from the same binary inputs."""
    with localcontext() as ctx:
        ctx.prec = PREC
        b_, a_ = Decimal(b), Decimal(a)
        q = (a_ / b_) ** 2 - 1
        if q == 0:
            return float(4 * b_ / 3)
        if q > 0:
            root = q.sqrt()
            g = _atan_decimal(root) / root
        else:
            y = (-q).sqrt()
            g = ((1 + y) / (1 - y)).ln() / 2 / y
        return float(2 * b_ * ((q + 1) * g - 1) / q)


B_M = 0.04825
RATIOS = np.concatenate([
    np.logspace(-6, 6, 121),
    1 + np.array([-1e-12, -1e-9, -1e-6, -1e-3, 1e-12, 1e-9, 1e-6, 1e-3]),
    # both sides of the series/closed-form switch |q| = ELLIPSE_SERIES_MAX_Q
    np.sqrt(1 + ELLIPSE_SERIES_MAX_Q * np.array([1 - 1e-9, 1 + 1e-9])),
    np.sqrt(1 - ELLIPSE_SERIES_MAX_Q * np.array([1 - 1e-9, 1 + 1e-9])),
])


def test_ellipse_accuracy_over_twelve_decades():
    worst = 0.0
    for ratio in RATIOS:
        a = float(ratio * B_M)
        ref = _ellipse_reference(B_M, a)
        got = shape_factor_ellipse(B_M, a)
        assert math.isfinite(got)
        worst = max(worst, abs(got / ref - 1))
    assert worst < 1e-10


def test_ellipse_exact_circle_and_limits():
    for r_m in (B_M, 1.0, 3e-7, 12345.0):
        assert shape_factor_ellipse(r_m, r_m) == 4.0 * r_m / 3.0          # exactly
    # flat limit: I -> W = 2b; needle limit: I ~ pi b^2 / a
    assert shape_factor_ellipse(B_M, 1e-9 * B_M) == pytest.approx(2 * B_M, rel=1e-8)
    assert shape_factor_ellipse(B_M, 1e9 * B_M) == pytest.approx(math.pi * B_M / 1e9, rel=1e-8)


def test_ellipse_continuous_across_branches():
    # I(a/b) is smooth: across a = b and the series switch, neighbours differ only by
    # the slope times the step
    b = B_M
    for r0 in (1.0, math.sqrt(1 + ELLIPSE_SERIES_MAX_Q), math.sqrt(1 - ELLIPSE_SERIES_MAX_Q)):
        for step in (1e-13, 1e-10, 1e-7):
            lo, mid, hi = (shape_factor_ellipse(b, (r0 + k * step) * b) for k in (-1, 0, 1))
            slope = (hi - lo) / (2 * step * b)
            assert abs(hi - mid - slope * step * b) < 1e-12 * mid + 1e-3 * abs(slope * step * b)
            assert abs(mid - lo - slope * step * b) < 1e-12 * mid + 1e-3 * abs(slope * step * b)
    # and it decreases monotonically through a = b
    vals = [shape_factor_ellipse(b, r * b) for r in np.linspace(0.5, 1.5, 1001)]
    assert np.all(np.diff(vals) < 0)


@pytest.mark.parametrize("ratio", [0.05, 0.3, 0.9, 1.0, 1.1, 2.0, 20.0])
def test_ellipse_against_quadrature(ratio):
    # defining integral I = b int_{-1}^{1} (1 - t^2) / (1 + q t^2) dt, q = (a/b)^2 - 1
    q = ratio * ratio - 1
    peak = [1 / math.sqrt(q)] if q > 1 else None       # width of the needle's peak
    val, err = quad(lambda t: (1 - t * t) / (1 + q * t * t), 0.0, 1.0, epsabs=0.0,
                    epsrel=1e-13, limit=200, points=peak)
    assert shape_factor_ellipse(B_M, ratio * B_M) == pytest.approx(2 * B_M * val, rel=1e-12)


def test_circle_scene_numeric_shape_factor(repo_root):
    from photoimpact.geometry import IntruderGeometry
    from photoimpact.scene import load_scene
    for name in ("circle.toml", "ellipse_flat.toml", "ellipse_long.toml"):
        g = IntruderGeometry(load_scene(repo_root / "pipelines" / name).intruder)
        exact = shape_factor_exact(g)
        assert shape_factor(g) == pytest.approx(exact, rel=1e-5)   # polygon, 0.4 mm chords
        if name == "circle.toml":
            assert exact == pytest.approx(4 * g.width_m / 2 / 3, rel=1e-15)


def test_circle_torque_through_its_centre(paper_ellipse):
    # all normals of a circle meet at its centre (the junction), so the collisional force
    # acts there: J1 = I z_j with z_j = -z_cm the junction's depth below the COM
    g = paper_ellipse(0.0965 / 2)
    assert J1(g) == pytest.approx(shape_factor_exact(g) * -g.z_cm_m, rel=2e-5)


# --------------------------------------------------------------------------- lambda roots
def _exact_roots(h0, m, gamma):
    with localcontext() as ctx:
        ctx.prec = 80
        beta = Decimal(h0) / (2 * Decimal(m))
        disc = beta * beta + Decimal(gamma)
        plus = beta + disc.sqrt()
        return float(plus), float(-Decimal(gamma) / plus)    # product of roots = -Gamma


H0, MASS = 0.54, 0.219
BETA = H0 / (2 * MASS)


def test_lambda_complex_roots():
    for gamma in (-BETA ** 2 * (1 + 1e-12), -10.0, -1e8, -1e300):
        plus, minus, stable = lambda_roots(H0, MASS, gamma)
        assert plus == minus == pytest.approx(BETA, rel=1e-15)
        assert stable


def test_lambda_near_zero_gamma():
    for gamma in (1e-3, 1e-9, 1e-14, -1e-14, -1e-9, -1e-3):
        plus, minus, stable = lambda_roots(H0, MASS, gamma)
        ref_plus, ref_minus = _exact_roots(H0, MASS, gamma)
        assert plus == pytest.approx(ref_plus, rel=1e-15)
        assert minus == pytest.approx(ref_minus, rel=1e-14)             # no cancellation
        assert minus == pytest.approx(-gamma * MASS / H0, rel=abs(gamma) * 2 / BETA ** 2 + 1e-14)
        assert stable == (gamma <= 0)
    plus, minus, stable = lambda_roots(H0, MASS, 0.0)
    assert (plus, minus, stable) == (H0 / MASS, 0.0, True)
    assert math.copysign(1.0, minus) == 1.0                            # not -0.0


def test_lambda_huge_gamma_and_double_root():
    for gamma in (1e10, 1e200, 1e306):
        plus, minus, stable = lambda_roots(H0, MASS, gamma)
        assert math.isfinite(plus) and math.isfinite(minus) and not stable
        assert plus == pytest.approx(math.sqrt(gamma), rel=2 * BETA / math.sqrt(gamma) + 1e-15)
        assert plus * minus == pytest.approx(-gamma, rel=1e-14)
    plus, minus, stable = lambda_roots(H0, MASS, -BETA ** 2)
    assert plus == pytest.approx(BETA, rel=1e-7) and minus == pytest.approx(BETA, rel=1e-7)
    assert lambda_roots(0.0, MASS, 0.0) == (0.0, 0.0, True)
    with pytest.raises(ValueError):
        lambda_roots(H0, 0.0, 1.0)
    with pytest.raises(ValueError):
        lambda_roots(H0, MASS, math.nan)


@settings(max_examples=200, deadline=None)
@given(h0=st.floats(1e-3, 10.0), m=st.floats(1e-3, 10.0),
       gamma=st.floats(-1e6, 1e6, allow_subnormal=False))
def test_lambda_roots_solve_the_quadratic(h0, m, gamma):
    plus, minus, stable = lambda_roots(h0, m, gamma)
    beta = h0 / (2 * m)
    assert stable == (gamma <= 0)
    if gamma < -beta * beta:
        assert plus == minus == beta
        return
    assert plus >= minus
    ref_plus, ref_minus = _exact_roots(h0, m, gamma)
    scale = beta + math.sqrt(abs(gamma))
    assert abs(plus - ref_plus) <= 1e-7 * scale
    assert abs(minus - ref_minus) <= 1e-7 * scale
    if abs(gamma) < 0.5 * beta * beta:               # well-separated roots: full precision
        assert minus == pytest.approx(ref_minus, rel=1e-13, abs=1e-300)


# --------------------------------------------------------------------------- predict and CLI
def test_predict_columns_and_consistency(paper_triangle, paper_ellipse):
    for g in (paper_triangle(1.5), paper_ellipse(0.0965)):
        row = predict(g)
        assert tuple(row) == MODEL_COLUMNS
        assert row["h0_model_kg_m"] == pytest.approx(h0_model(g), rel=1e-15)
        plus, minus, stable = lambda_roots(row["h0_model_kg_m"], g.mass_kg, row["gamma_per_m2"])
        assert (row["lambda_plus_per_m"], row["lambda_minus_per_m"], row["stable"]) == \
            (plus, minus, stable)
        assert row["gamma_no_tip_per_m2"] == pytest.approx(
            B0 * row["J1_m2"] / row["I_mom_kg_m2"], rel=1e-15)
        for key in MODEL_COLUMNS[3:-1]:
            assert isinstance(row[key], float) and math.isfinite(row[key])
    tri = predict(paper_triangle(1.5))
    assert tri["gamma_per_m2"] > tri["gamma_no_tip_per_m2"]        # the tip destabilises
    no_tip = predict(paper_triangle(1.5), ModelParameters(tip=None))
    assert no_tip["gamma_per_m2"] == no_tip["gamma_no_tip_per_m2"] == tri["gamma_no_tip_per_m2"]
    ell = predict(paper_ellipse(0.0965))
    assert ell["slope"] is None and ell["nose_length_m"] == 0.0965
    assert ell["gamma_per_m2"] == ell["gamma_no_tip_per_m2"]


def test_model_csv_command(repo_root, capsys, paper_triangle):
    scene = repo_root / "pipelines" / "triangle_s1.5.toml"
    assert cli.main(["model", "--scene", str(scene), "--csv"]) == 0
    out = capsys.readouterr().out
    rows = list(csv.reader(io.StringIO(out)))
    assert rows[0] == list(MODEL_COLUMNS)
    assert len(rows) == 2
    row = dict(zip(MODEL_COLUMNS, rows[1]))
    assert all(row[c] != "" for c in MODEL_COLUMNS if c != "nose_length_m")
    assert row["nose_length_m"] == ""
    assert row["shape"] == "triangle" and float(row["slope"]) == 1.5 and row["stable"] == "false"
    expect = predict(paper_triangle(1.5))
    for c in MODEL_COLUMNS[3:-1]:
        assert float(row[c]) == pytest.approx(expect[c], rel=1e-11), c


def test_model_command_summary_and_parameters(repo_root, capsys):
    scenes = [repo_root / "pipelines" / n for n in ("triangle_s0.toml", "triangle_s1.toml",
                                                    "circle.toml")]
    args = ["model"] + [a for p in scenes for a in ("--scene", str(p))]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert "B0 = 7.6 kg/m^2" in out and "[1/m^2]" in out and "[kg/m]" in out
    lines = [ln for ln in out.splitlines() if ln.startswith(("triangle", "ellipse"))]
    assert len(lines) == 3
    assert lines[0].split()[-1] == "yes" and lines[1].split()[-1] == "no"
    # --b0 and the tip law reach the model
    assert cli.main(args[:3] + ["--csv", "--b0", "3.8", "--tip-a", "0", "--tip-b", "2"]) == 0
    row = dict(zip(MODEL_COLUMNS, capsys.readouterr().out.splitlines()[1].split(",")))
    assert float(row["h0_model_kg_m"]) == pytest.approx(3.8 * 0.0965, rel=1e-10)
    for bad in (["--b0", "-1"], ["--b0", "nan"], ["--tip-a", "-0.1"]):
        assert cli.main(args[:3] + bad) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and bad[0] in err
    # a B0 whose prediction overflows (a round nose's Gamma): one line, not a traceback
    circle = str(Path(__file__).parents[1] / "pipelines" / "circle.toml")
    assert cli.main(["model", "--scene", circle, "--b0", "1e308"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--b0" in err


@pytest.mark.parametrize("slope", [0.5, 3.0])
def test_submerged_side_drag_is_the_load_of_the_part_inside(paper_triangle, slope):
    """The cumulative table equals collisional_load restricted to the immersion, halves and
    tilts alike; nothing before impact, the whole sides once the nose is in."""
    from photoimpact.model import submerged_side_drag
    geom = paper_triangle(slope)
    e = np.array([-0.01, 0.0, 0.004, 0.02, 0.05, 0.1, 0.3])
    for th in (0.0, 0.15, -0.3):
        left, right = submerged_side_drag(geom, th, e, b0_kg_m2=B0)
        for k, ek in enumerate(e):
            load = collisional_load(geom, th, b0_kg_m2=B0, tip=None, immersion_m=float(ek))
            assert left[k] == pytest.approx(load.fz_left_kg_m, abs=1e-12)
            assert right[k] == pytest.approx(load.fz_right_kg_m, abs=1e-12)
        whole = collisional_load(geom, th, b0_kg_m2=B0, tip=None)
        assert left[-1] == pytest.approx(whole.fz_left_kg_m, abs=1e-12)
        assert right[-1] == pytest.approx(whole.fz_right_kg_m, abs=1e-12)
        assert left[0] == right[0] == 0.0
    assert collisional_load(geom, 0.0, immersion_m=-0.01).f_tip_kg_m == 0.0
    assert collisional_load(geom, 0.0, immersion_m=0.001).f_tip_kg_m == \
        collisional_load(geom, 0.0).f_tip_kg_m


@pytest.mark.parametrize("slope", [0.5, 3.0])
def test_submerged_load_table_is_the_load_of_the_part_inside(paper_triangle, slope):
    """The one tilt x immersion table (the synthetic world's dynamics and the fit's entry
    correction read it): on its grid points it is collisional_load restricted to the
    immersion, tip included, and its sides are submerged_side_drag; between them bilinear;
    nothing at or above the bed."""
    from photoimpact.model import SubmergedLoad, submerged_side_drag
    geom = paper_triangle(slope)
    tip = TipLaw()
    tab = SubmergedLoad.build(geom, B0, tip, tilt_max_rad=0.4, tilt_step_rad=0.05,
                              immersion_step_m=1e-3)
    assert len(tab.theta_grid) == 17 and tab.theta_grid[8] == 0.0
    for i in (2, 8, 13):
        th = float(tab.theta_grid[i])
        left, right = submerged_side_drag(geom, th, tab.immersion_grid, b0_kg_m2=B0)
        np.testing.assert_allclose(tab.fz_left[i], left, atol=1e-12)
        np.testing.assert_allclose(tab.fz_right[i], right, atol=1e-12)
        for j in (1, 7, len(tab.immersion_grid) - 1):
            e = float(tab.immersion_grid[j])
            load = collisional_load(geom, th, b0_kg_m2=B0, tip=tip, immersion_m=e)
            fx, fz, tq = tab.at(th, e)
            assert fx == pytest.approx(load.fx_kg_m, abs=1e-12)
            assert fz == pytest.approx(load.fz_up_kg_m, abs=1e-12)
            assert tq == pytest.approx(load.torque_kg, abs=1e-12)
        assert tab.lowest_depth_m(th) == pytest.approx(geom.lowest_depth_m(th), abs=1e-15)
    # bilinear between grid points, 0 at and above the bed
    th, e = 0.125, 0.0105
    s = tab.fz_left + tab.fz_right
    expect = 0.25 * (s[10, 10] + s[10, 11] + s[11, 10] + s[11, 11])
    assert tab.side_drag(th, e) == pytest.approx(expect, rel=1e-12)
    assert tab.at(th, 0.0) == (0.0, 0.0, 0.0)
    np.testing.assert_array_equal(tab.side_drag([0.0, 0.1], [0.0, -0.01]), [0.0, 0.0])
    with pytest.raises(ValueError):
        SubmergedLoad.build(geom, B0, tip, tilt_max_rad=0.4, tilt_step_rad=0.03,
                            immersion_step_m=1e-3)
