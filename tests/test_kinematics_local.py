"""The local cutoff of :func:`photoimpact.kinematics.differentiate` against exact impacts.

The trajectories are integrated here with scipy, a flat nose's force law with an entry
transient, ``m a = m g - K z - h(z) v^2`` with ``h(z) = H0 + H_ENTRY exp(-z / Z_ENTRY)``
(the deceleration peaks at the entry and falls by a factor ~3 within a few
centimetres, as the default study's flat and blunt noses do), sampled like the default
study's camera (20 kHz, 0.75 mm/px) with 0.03 px of white pose noise (the tracked
depth's band noise while the intruder's top is out of the frame, measured on the
default study's flat nose).
"""

import math

import numpy as np
import pytest

from photoimpact.fit.forcelaw import TrajectorySamples, fit_force_law
from photoimpact.kinematics import differentiate

from test_kinematics import exact_impact

FPS = 20000.0
M_PER_PX = 7.5e-4
NOISE_PX = 0.03
MASS_KG, G = 0.219, 9.81
K_N_M = 110.0                  # the synthetic world's static force gradient (study report)
H0_KG_M, H_ENTRY_KG_M, Z_ENTRY_M = 0.7, 1.5, 0.006
N_PRE, N_POST, IMPACT_OFFSET = 60, 100, 0.3
SPEEDS_M_S = (3.0, 4.0, 5.0, 6.0)
SEEDS = range(4)


def _h(z):
    return H0_KG_M + H_ENTRY_KG_M * np.exp(-np.maximum(z, 0.0) / Z_ENTRY_M)


def _impact(v0):
    """Exact t, z, v, a of one impact with rest, and the impact and stop positions."""
    return exact_impact(v0, _h, K_N_M, fps=FPS, n_pre=N_PRE, n_post=N_POST,
                        impact_offset=IMPACT_OFFSET, mass_kg=MASS_KG, g=G, rtol=1e-10,
                        atol=1e-12)


@pytest.fixture(scope="module")
def impacts():
    return {v0: _impact(v0) for v0 in SPEEDS_M_S}


def _noisy(imp, seed):
    rng = np.random.default_rng(seed)
    return imp["z"] + rng.normal(0.0, NOISE_PX * M_PER_PX, len(imp["z"]))


def test_local_cutoff_keeps_the_relative_accuracy(impacts):
    """Beyond the entry the acceleration error shrinks with the deceleration."""
    ratios = []
    for v0, imp in impacts.items():
        t, a = imp["t"], imp["a"]
        moving = (t >= 0) & (t < imp["t_stop"])
        peak = np.abs(a[moving]).max()
        # the slow part: the deceleration below half its peak, away from the stop
        slow = moving & (np.abs(a) < 0.5 * peak) & (t < imp["t_stop"] - 0.002)
        err_fixed, err_local = [], []
        for seed in SEEDS:
            z = _noisy(imp, seed)
            _, vz, az, info = differentiate(t, z, FPS, breaks=imp["breaks"], local_cutoff=True,
                                            return_info=True)
            _, vz_fixed, az_fixed = differentiate(t, z, FPS, breaks=imp["breaks"],
                                                  local_cutoff=False)
            fc = info["local_cutoff_hz"]
            k0 = int(math.floor(imp["breaks"][0]))
            # the peak and the impact keep the base cutoff ...
            assert fc[k0 + 1] == pytest.approx(info["cutoff_hz"])
            assert fc[moving][np.argmax(np.abs(a[moving]))] == pytest.approx(info["cutoff_hz"])
            # ... and so the impact speed
            frac = imp["breaks"][0] - k0
            v_imp = (1 - frac) * vz[k0] + frac * vz[k0 + 1]
            v_imp_fixed = (1 - frac) * vz_fixed[k0] + frac * vz_fixed[k0 + 1]
            assert v_imp == pytest.approx(v_imp_fixed, rel=1e-9)
            err_fixed.append(np.sqrt(np.mean((az_fixed[slow] - a[slow]) ** 2)))
            err_local.append(np.sqrt(np.mean((az[slow] - a[slow]) ** 2)))
        ratios.append(np.mean(err_local) / np.mean(err_fixed))
    # measured: 1.02, 0.74, 0.68, 0.67 of the fixed cutoff's error at 3, 4, 5, 6 m/s (the
    # least where the deceleration falls least: at 3 m/s the base cutoff is already 144 Hz,
    # and the intervals of the second rule let a bias of up to their width through)
    assert max(ratios) < 1.05 and np.mean(ratios) < 0.8


def test_intervals_lower_the_noise_where_the_deceleration_is_slow(impacts, monkeypatch):
    """The second rule (intersection of confidence intervals) against the first alone:
    on the slow part its acceleration error is lower (measured 0.91 of the first rule's
    over the four speeds; 1.06, 0.88, 0.88, 0.89 at 3, 4, 5, 6 m/s)."""
    from photoimpact import kinematics as kin
    err = {}
    for sigmas in (0.0, kin.LOCAL_ICI_SIGMAS):
        monkeypatch.setattr(kin, "LOCAL_ICI_SIGMAS", sigmas)
        total = []
        for imp in impacts.values():
            t, a = imp["t"], imp["a"]
            moving = (t >= 0) & (t < imp["t_stop"])
            slow = (moving & (np.abs(a) < 0.5 * np.abs(a[moving]).max())
                    & (t < imp["t_stop"] - 0.002))
            for seed in SEEDS:
                _, _, az = differentiate(t, _noisy(imp, seed), FPS, breaks=imp["breaks"],
                                         local_cutoff=True)
                total.append(np.sqrt(np.mean((az[slow] - a[slow]) ** 2)))
        err[sigmas] = np.mean(total)
    assert err[kin.LOCAL_ICI_SIGMAS] < 0.95 * err[0.0]


def _force_law(impacts, seed, local):
    samples = []
    for i, imp in enumerate(impacts.values()):
        t = imp["t"]
        _, vz, az = differentiate(t, _noisy(imp, 10 * seed + i), FPS, breaks=imp["breaks"],
                                  local_cutoff=local)
        m = (t >= 0) & (t <= imp["t_stop"])
        samples.append(TrajectorySamples(imp["z"][m], vz[m], az[m]))
    return fit_force_law(samples, MASS_KG, G)


#: f(z) is checked beyond the entry transient: six entry lengths, where h(z) is within
#: 0.6 % of H0 and a bin's regression is not bent by h varying across it
F_CHECK_FROM_M = 6 * Z_ENTRY_M


def test_f_of_z_from_exact_impacts(impacts):
    """f(z) of four exact impacts beyond the entry, against the world's K z.

    Over eight noise draws, the bins beyond the entry within 10 % of the truth
    (issue 5's target): measured 135 of 136 with the local cutoff and with the fixed.
    """
    within = {False: 0, True: 0}
    total = 0
    for seed in range(8):
        for local in (False, True):
            law = _force_law(impacts, seed, local)
            sel = (law.n >= 4) & (law.z_m > F_CHECK_FROM_M)
            rel = np.abs(law.f_N[sel] / (K_N_M * law.z_m[sel]) - 1.0)
            within[local] += int((rel <= 0.1).sum())
            total += int(sel.sum()) if local else 0
    assert total >= 100
    assert within[True] >= 0.95 * total
    assert within[True] >= within[False]
