"""A synthetic world of exact trajectories (no video) for the fit tests, and the run readers.

The world integrates the force law ``m a = m g - f(z) - h(z) v^2`` with hidden
``f(z) = f0 + k z`` and ``h(z) = h_sub(z) + A h0 exp(-z / L)``: ``h_sub`` the drag
of the part of the nose already in (tip at once, sides as their part inside the bed,
:func:`photoimpact.model.submerged_side_drag` at zero tilt, ``h0 = B0 I + h_tip``
once submerged) and an impact transient of blunt noses
as in :mod:`photoimpact.synth.dynamics`, together with the tilt
driven by the collisional model's torque, ``I_mom theta'' = tau(theta) v^2``
(:func:`photoimpact.model.collisional_load` with the world's B0 and tip law,
tabulated against theta). Photoelastic forces are the model's section forces
times ``v^2``, with the sides in contact only as deep as the nose has entered,
and multiplicative fluctuations; the acceleration carries coloured fluctuations
and the tilt white noise, as a tracked trajectory would.

Other fit tests import :func:`simulate`, :func:`write_run` and :class:`World`
from here.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
import pandas as pd
import pytest
from scipy.integrate import solve_ivp
from scipy.signal import lfilter

from photoimpact.errors import InputError
from photoimpact.geometry import IntruderGeometry
from photoimpact.model import (TipLaw, collisional_load, gamma_per_m2, lambda_roots,
                              submerged_side_drag)
from photoimpact.scene import Bed, Camera, Intruder, Scene

W_M, A_M2, M_KG, TIP_R_M = 0.0965, 0.0107, 0.219, 0.0015   # the paper's intruders (Sec. III B)
GRAIN_D_M = 0.0052
G = 9.81


def triangle(s: float) -> Intruder:
    return Intruder("triangle", W_M, A_M2, M_KG, slope=float(s), tip_radius_m=TIP_R_M)


def ellipse(nose_length_m: float) -> Intruder:
    return Intruder("ellipse", W_M, A_M2, M_KG, nose_length_m=float(nose_length_m))


@dataclass(frozen=True)
class World:
    """Hidden parameters of the synthetic world (SI units)."""

    b0_kg_m2: float = 7.6
    tip_a_kg_m: float = 0.2
    tip_b: float = 2.0
    f0_N: float = 0.5
    k_N_m: float = 40.0
    transient: float = 1.5          # h(0) excess of a flat nose over h0, in units of h0 ...
    transient_crossover: float = 1.0  # ... falling linearly to 0 at this nose aspect ratio
    transient_min_length_m: float = 0.01  # decay length: the nose height, at least this
    fps: float = 10000.0
    accel_noise_m_s2: float = 2.0   # rms of the coloured acceleration fluctuations
    accel_corr_s: float = 1e-3      # their correlation time
    speed_noise_m_s: float = 2e-3
    depth_noise_m: float = 5e-5
    theta_noise_rad: float = 5e-4
    force_fluct: float = 0.2        # relative rms of the force fluctuations
    theta0_rad: float = math.radians(0.6)
    growing_mode: bool = True       # start on the growing solution (omega0 = lambda+ v0 theta0)
    omega0_rad_s: float | None = None
    pre_frames: int = 20
    post_frames: int = 30

    @property
    def tip(self) -> TipLaw:
        return TipLaw(self.tip_a_kg_m, self.tip_b)


def submerged(geom: IntruderGeometry) -> float:
    return float(geom.tip_body[1] - geom.junction_body[1])


@lru_cache(maxsize=64)
def _tables(intruder: Intruder, b0: float, a: float, b: float):
    geom = IntruderGeometry(intruder)
    tip = TipLaw(a, b)
    th = np.linspace(-1.2, 1.2, 121)
    loads = [collisional_load(geom, float(t), b0_kg_m2=b0, tip=tip) for t in th]
    tab = {k: np.array([getattr(l, k) for l in loads]) for k in
           ("torque_kg", "fn_left_kg_m", "fn_right_kg_m", "fz_left_kg_m", "fz_right_kg_m")}
    return geom, th, tab


def truth(world: World, intruder: Intruder) -> dict:
    """The world's true constants for one intruder."""
    geom, _, tab = _tables(intruder, world.b0_kg_m2, world.tip_a_kg_m, world.tip_b)
    h_tip = world.tip.h_tip_kg_m(intruder.slope) if intruder.has_tip else 0.0
    load0 = collisional_load(geom, 0.0, b0_kg_m2=world.b0_kg_m2, tip=None)
    side = load0.fz_left_kg_m + load0.fz_right_kg_m
    h0 = side + h_tip
    gamma = gamma_per_m2(geom, world.b0_kg_m2, world.tip if intruder.has_tip else None)
    lam = lambda_roots(h0, intruder.mass_kg, gamma)
    return {"geom": geom, "h0": h0, "h_side": side, "h_tip": h_tip, "gamma": gamma,
            "lambda_plus": lam[0], "lambda_minus": lam[1], "z_sub": submerged(geom)}


def _coloured(rng, n: int, dt: float, corr_s: float, rms: float) -> np.ndarray:
    """Exponentially correlated noise (AR(1)) of the given rms."""
    if rms == 0 or n == 0:
        return np.zeros(n)
    r = math.exp(-dt / corr_s)
    e = rng.standard_normal(n) * rms * math.sqrt(1 - r * r)
    e[0] = rng.standard_normal() * rms
    return lfilter([1.0], [1.0, -r], e)       # x[i] = r x[i-1] + e[i]


def simulate(world: World, intruder: Intruder, v0: float, seed: int = 0, *,
             theta_sign: float | None = None) -> tuple[dict, dict]:
    """One trajectory: SPEC trajectory.csv columns and the run.json numbers."""
    rng = np.random.default_rng(seed)
    tr = truth(world, intruder)
    geom, th_grid, tab = _tables(intruder, world.b0_kg_m2, world.tip_a_kg_m, world.tip_b)
    m, i_mom = intruder.mass_kg, geom.moment_of_inertia_kg_m2
    h0, z_sub, h_tip, h_side = tr["h0"], tr["z_sub"], tr["h_tip"], tr["h_side"]
    aspect = 2.0 * geom.nose_height_m / geom.width_m
    amp = world.transient * max(0.0, 1.0 - aspect / world.transient_crossover)
    ell = max(world.transient_min_length_m, geom.nose_height_m)

    # the sides' share inside the bed at zero tilt (the model's, as in the video world)
    e_grid = np.linspace(0.0, max(z_sub, 1e-6) * 1.05, 400)
    l_sub, r_sub = submerged_side_drag(geom, 0.0, e_grid, b0_kg_m2=1.0)
    share = (l_sub + r_sub) / (l_sub[-1] + r_sub[-1])

    def sub_of(z):
        if z_sub <= 0:
            return (np.asarray(z) >= 0) * 1.0
        return np.interp(np.asarray(z, float), e_grid, share, left=0.0, right=1.0)

    def h_sub(z):
        return h_tip * (np.asarray(z) > 0) + h_side * sub_of(z)

    def h_of(z):
        return h_sub(z) + amp * h0 * np.exp(-np.maximum(z, 0.0) / ell)

    def f_of(z):
        return world.f0_N + world.k_N_m * np.maximum(z, 0.0)

    def rhs(t, y):
        z, v, th, om = y
        a = G - (f_of(z) + h_of(z) * v * v) / m
        tau = np.interp(th, th_grid, tab["torque_kg"])
        return [v, a, om, tau * v * v / i_mom]

    def stop(t, y):
        return y[1]
    stop.terminal, stop.direction = True, -1

    sign = theta_sign if theta_sign is not None else (1.0 if rng.random() < 0.5 else -1.0)
    th0 = sign * world.theta0_rad
    if world.omega0_rad_s is not None:
        om0 = world.omega0_rad_s
    elif world.growing_mode:
        om0 = tr["lambda_plus"] * v0 * th0
    else:
        om0 = 0.0
    sol = solve_ivp(rhs, (0.0, 2.0), [0.0, v0, th0, om0], events=stop, dense_output=True,
                    rtol=1e-9, atol=1e-12, max_step=1e-3)
    t_stop = float(sol.t_events[0][0]) if len(sol.t_events[0]) else float(sol.t[-1])
    dt = 1.0 / world.fps
    k_imp = world.pre_frames
    t_phase = rng.uniform(0, dt)          # impact between frames
    n_move = int(math.floor((t_stop - t_phase) / dt)) + 1
    n = k_imp + n_move + world.post_frames
    t = (np.arange(n) - k_imp) * dt + t_phase
    z = np.empty(n); v = np.empty(n); a = np.empty(n); th = np.empty(n); om = np.empty(n)
    pre = t < 0
    mov = (t >= 0) & (t <= t_stop)
    post = t > t_stop
    z[pre], v[pre], a[pre] = v0 * t[pre] + 0.5 * G * t[pre] ** 2, v0 + G * t[pre], G
    th[pre], om[pre] = th0 + om0 * t[pre], om0
    y = sol.sol(t[mov])
    z[mov], v[mov], th[mov], om[mov] = y
    a[mov] = G - (f_of(y[0]) + h_of(y[0]) * y[1] ** 2) / m
    ys = sol.sol(t_stop)
    z[post], v[post], a[post], th[post], om[post] = ys[0], 0.0, 0.0, ys[2], 0.0
    v2 = np.where(mov, v * v, 0.0)
    fl = lambda: 1.0 + _coloured(rng, n, dt, world.accel_corr_s, world.force_fluct)  # noqa: E731
    sub = sub_of(z)
    with np.errstate(invalid="ignore", divide="ignore"):
        enh = np.where(h_sub(z) > 0, h_of(z) / h_sub(z), 1.0)   # the transient's excess
    fn_l = np.interp(th, th_grid, tab["fn_left_kg_m"]) * v2 * sub * enh * fl()
    fn_r = np.interp(th, th_grid, tab["fn_right_kg_m"]) * v2 * sub * enh * fl()
    with np.errstate(invalid="ignore", divide="ignore"):
        rl = np.nan_to_num(np.interp(th, th_grid, tab["fz_left_kg_m"])
                           / np.interp(th, th_grid, tab["fn_left_kg_m"]))
        rr = np.nan_to_num(np.interp(th, th_grid, tab["fz_right_kg_m"])
                           / np.interp(th, th_grid, tab["fn_right_kg_m"]))
    f_tip = h_tip * v2 * enh * fl() * (z >= 0)
    f_z = rl * fn_l + rr * fn_r + f_tip
    a_meas = a + np.where(mov, _coloured(rng, n, dt, world.accel_corr_s,
                                         world.accel_noise_m_s2), 0.0)
    cols = {
        "frame": np.arange(n),
        "t_s": t,
        "x_m": np.zeros(n),
        "z_m": z + rng.normal(0, world.depth_noise_m, n),
        "theta_rad": th + rng.normal(0, world.theta_noise_rad, n),
        "vx_m_s": np.zeros(n),
        "vz_m_s": v + rng.normal(0, world.speed_noise_m_s, n) * mov,
        "az_m_s2": a_meas,
        "omega_rad_s": om,
        "F_left_N": fn_l,
        "F_right_N": fn_r,
        "F_tip_N": f_tip,
        "F_z_N": f_z,
        "cluster_size": np.where(mov, 4.0 + rng.normal(0, 0.5, n), np.nan),
        # truth, for the tests
        "theta_true": th,
        "z_true": z,
    }
    meta = {"v0_m_s": v0, "t_stop_s": t_stop, "z_stop_m": float(ys[0]), "frames": n,
            "impact_frame": k_imp - t_phase / dt}
    return cols, meta


SPEC_COLUMNS = ("frame", "t_s", "x_m", "z_m", "theta_rad", "vx_m_s", "vz_m_s", "az_m_s2",
                "omega_rad_s", "F_left_N", "F_right_N", "F_tip_N", "F_z_N", "cluster_size")


def write_run(path, intruder: Intruder, cols: dict, meta: dict, *, fps: float = 10000.0,
              drop=(), m_per_px: float = 5e-4) -> None:
    """Write trajectory.csv and run.json as ``process`` does (SPEC.md)."""
    path.mkdir(parents=True, exist_ok=True)
    names = [c for c in SPEC_COLUMNS if c not in drop]
    pd.DataFrame({c: cols[c] for c in names}).to_csv(path / "trajectory.csv", index=False,
                                                       float_format="%.17g", na_rep="")
    scene = Scene(Camera(fps, m_per_px), Bed(120.0, GRAIN_D_M), intruder)
    stages = {"pose": "ran", "forces": "ran" if "F_z_N" not in drop else "skipped: not asked",
              "clusters": "ran"}
    run = {**meta, "stages": stages, "timings_s": {"pose": 0.1}, "scene": scene.to_dict(),
           "version": "test"}
    (path / "run.json").write_text(json.dumps(run))


def make_runs(tmp_path, world: World, intruders, speeds, *, seed0: int = 0, prefix="run"):
    """Simulate and write one run per (intruder, speed); returns (dirs, {dir: cols})."""
    dirs, all_cols = [], {}
    k = seed0
    for it in intruders:
        for v0 in speeds:
            cols, meta = simulate(world, it, v0, seed=k)
            d = tmp_path / f"{prefix}_{it.label().replace(' ', '_')}_v{v0:g}_{k}"
            write_run(d, it, cols, meta, fps=world.fps)
            dirs.append(d)
            all_cols[d.name] = (cols, meta)
            k += 1
    return dirs, all_cols


# ---------------------------------------------------------------------------
# the world itself and the readers

def test_world_obeys_its_force_law():
    w = replace(World(), accel_noise_m_s2=0.0, speed_noise_m_s=0.0, depth_noise_m=0.0)
    cols, meta = simulate(w, triangle(1.0), 4.0, seed=1)
    t, z, v = cols["t_s"], cols["z_m"], cols["vz_m_s"]
    mov = (t >= 0) & (t <= meta["t_stop_s"])
    # dv/dt from the samples agrees with the tabulated a (central differences)
    dvdt = np.gradient(v[mov], t[mov])
    assert np.allclose(dvdt[2:-2], cols["az_m_s2"][mov][2:-2], atol=0.05)
    assert 0.05 < meta["z_stop_m"] < 0.4 and 0.02 < meta["t_stop_s"] < 0.3


def test_read_run_and_grouping(tmp_path):
    from photoimpact.fit import group_runs, load_runs, read_run
    w = World()
    dirs, _ = make_runs(tmp_path, w, [triangle(1.0), ellipse(0.04825)], [3.0, 4.0])
    run = read_run(dirs[0])
    assert run.v0_m_s == 3.0 and run.has("F_z_N", "theta_rad")
    assert run.scene.intruder == triangle(1.0)
    runs, problems = load_runs([tmp_path])          # a folder of runs is expanded
    assert len(runs) == 4 and not problems
    groups = group_runs(runs)
    assert [g.name for g in groups] == ["ellipse L=48.2mm", "triangle s=1"]
    assert all(len(g.runs) == 2 for g in groups)


def test_bad_runs_are_reported_not_raised(tmp_path):
    from photoimpact.fit import load_runs
    w = World()
    good, _ = make_runs(tmp_path, w, [triangle(1.0)], [3.0])
    cols, meta = simulate(w, triangle(1.0), 3.5, seed=5)
    write_run(tmp_path / "no_accel", triangle(1.0), cols, meta, drop=("az_m_s2",))
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "trajectory.csv").write_text("t_s,z_m\n0,0\n")
    (tmp_path / "broken" / "run.json").write_text("{not json")
    (tmp_path / "empty").mkdir()
    runs, problems = load_runs([good[0], tmp_path / "no_accel", tmp_path / "broken",
                                tmp_path / "empty", tmp_path / "nowhere"])
    assert [r.path for r in runs] == [good[0]]
    assert len(problems) == 4
    assert "missing column az_m_s2" in problems[0]
    assert "invalid JSON" in problems[1]
    assert "file not found" in problems[2]
    assert "not a run directory" in problems[3]
    assert all("\n" not in p for p in problems)


def test_no_valid_run_is_input_error(tmp_path):
    from photoimpact.fit import run_fit
    (tmp_path / "r").mkdir()
    with pytest.raises(InputError, match="no usable run"):
        run_fit([tmp_path / "r"], tmp_path / "out")
    assert not (tmp_path / "out" / "summary.csv").exists()


def test_same_run_twice_counts_once(tmp_path):
    from photoimpact.fit import load_runs
    dirs, _ = make_runs(tmp_path / "a", World(), [triangle(1.0)], [3.0])
    other, _ = make_runs(tmp_path / "b", World(), [triangle(1.0)], [3.0])   # same name
    runs, problems = load_runs([dirs[0], dirs[0], other[0]])
    assert len(runs) == 2 and not problems
    assert runs[0].name != runs[1].name
