"""The metrics on synthetic chunks whose every answer is known by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robustrack.loop.metrics import MetricsAccumulator, nees_band, summarise

pytestmark = pytest.mark.unit

R, T, DT = 20, 2, 1.0  # 20 records at t = 0..19 s, two trials
TRUE_PARAMS = np.array([[1.0, 2.0, 3.0, 4.0, 5.0], [1.0, 2.0, 3.0, 4.0, 5.0]])


def _chunk() -> dict[str, np.ndarray]:
    k = np.arange(R, dtype=float)
    z = np.zeros((R, T, 2))
    z[:, 0, 0] = k / 100  # trial 0: tracking error k/100 m
    z[:, 1, 0] = (R - 1 - k) / 100  # trial 1: (19 - k)/100 m
    u = np.zeros((R, T, 2))
    u[4, 0, 1] = -0.3  # |u| max 0.3 N m, negative
    u[9, 1, 0] = 0.2
    q = np.zeros((R, T, 2))
    q[:, :, 0] = (1.5 * 2 * math.pi * k / (R - 1))[:, None]  # link 1 turns 1.5 times
    q[:, 0, 1] = 1.0 + k / 10  # elbow 1.0 .. 2.9 rad
    q[:, 1, 1] = 2.0
    w = np.zeros((R, T, 2))
    truth = np.concatenate([q, w, np.broadcast_to(TRUE_PARAMS, (R, T, 5))], axis=-1)
    err = np.zeros((R, T, 9))
    err[:5, 0, 0] = 2.5  # inside 3 sigma, outside 2 sigma (sigma = 1)
    err[5:8, 0, 0] = 3.5  # outside 3 sigma
    err[-1, :, 4:] = [[0.1, -0.2, 0.3, -0.4, 0.5], [0.0, 0.0, 0.0, 0.0, 0.0]]
    nees = np.stack([np.full(R, 9.0), np.full(R, 5.0)], axis=1)
    nees[3] = 40.0  # one step whose trial average leaves the 95 % band
    z_hat = z.copy()
    z_hat[7, 0, 1] += 0.05  # position estimate off by 5 cm once
    return {
        "t": k * DT,
        "z_ref": np.zeros((R, 2)),
        "z": z,
        "u": u,
        "q": q,
        "w": w,
        "x_hat": truth + err,
        "P_diag": np.ones((R, T, 9)),
        "nees": nees,
        "z_hat": z_hat,
    }


def _metrics(split: int = R, records_run: int | None = None, n_records: int = R) -> list[dict]:
    acc = MetricsAccumulator(n_records, T, DT, filter_mode=True)
    acc.set_truth(TRUE_PARAMS)
    chunk = _chunk()
    for lo, hi in ((0, split), (split, R)):  # the answer must not depend on the chunking
        if hi > lo:
            acc(lo, {key: v[lo:hi] for key, v in chunk.items()})
    return acc.per_trial(["ok", "ok"], records_run), acc.run_level()


@pytest.mark.parametrize("split", [R, 7, 1])
def test_every_metric_equals_its_hand_computed_value(split: int) -> None:
    (m0, m1), run = _metrics(split)
    assert m0["tracking_error_max_m"] == pytest.approx(0.19) and m1["tracking_error_max_m"] == pytest.approx(0.19)
    assert m0["tracking_error_max_after_10s_m"] == pytest.approx(0.19)
    assert m1["tracking_error_max_after_10s_m"] == pytest.approx(0.09)  # t >= 10 s: k = 10 .. 19
    # The final 10 % of 20 records is k = 18, 19.
    assert m0["tracking_error_final_m"] == pytest.approx(0.185) and m1["tracking_error_final_m"] == pytest.approx(0.005)
    assert m0["torque_max_Nm"] == pytest.approx(0.3) and m1["torque_max_Nm"] == pytest.approx(0.2)
    assert (m0["elbow_min_rad"], m0["elbow_max_rad"]) == pytest.approx((1.0, 2.9))
    assert m0["link1_turns"] == pytest.approx(1.5)
    assert m0["position_estimate_error_max_m"] == pytest.approx(0.05) and m1["position_estimate_error_max_m"] == 0.0
    assert m0["position_estimate_error_final_m"] == 0.0
    assert m0["param_error_final"] == pytest.approx({"a": 0.1, "b": -0.2, "d": 0.3, "L1": -0.4, "L2": 0.5})
    assert m0["param_std_final"] == pytest.approx(dict.fromkeys(("a", "b", "d", "L1", "L2"), 1.0))
    # 3 sigma: 3 of 20 records outside (the 3.5 sigma ones), 17 inside.
    assert m0["within_3sigma_fraction"] == pytest.approx(17 / 20) and m1["within_3sigma_fraction"] == 1.0
    assert m0["nees_mean"] == pytest.approx((19 * 9 + 40) / 20) and m1["nees_mean"] == pytest.approx((19 * 5 + 40) / 20)
    assert run["nees_mean"] == pytest.approx((19 * 7 + 40) / 20)
    assert run["nees_band_95"] == pytest.approx(list(nees_band(9, T)))
    assert run["nees_in_band_fraction"] == pytest.approx(19 / 20)  # only the step averaging 40 is out


def test_nees_band_is_the_chi_square_interval_of_the_trial_average() -> None:
    lo, hi = nees_band(9, 50)
    # 50 trials: 50 * mean ~ chi2(450). Wilson-Hilferty's closed form, k (1 - 2/(9k) -+ z sqrt(2/(9k)))^3 with
    # z = 1.959964, is accurate to about 0.01 at k = 450: 393.12 and 510.67.
    k, z = 450, 1.959964
    wh = [k * (1 - 2 / (9 * k) + sign * z * math.sqrt(2 / (9 * k))) ** 3 for sign in (-1, 1)]
    assert (lo * 50, hi * 50) == pytest.approx(wh, abs=0.05)


def test_what_a_run_cannot_compute_is_none_not_zero() -> None:
    # A 9 s run (records 0..9 s): nothing after 10 s.
    acc = MetricsAccumulator(10, T, DT, filter_mode=True)
    acc.set_truth(TRUE_PARAMS)
    acc(0, {key: v[:10] for key, v in _chunk().items()})
    m0, _ = acc.per_trial(["ok", "ok"])
    assert m0["tracking_error_max_after_10s_m"] is None and m0["tracking_error_max_m"] == pytest.approx(0.09)
    # A run that stopped early (every trial failed at record 12 of 20): no final window.
    (m0, _), _ = _metrics(records_run=12)
    assert m0["tracking_error_final_m"] is None and m0["within_3sigma_fraction"] is None
    # A failed trial has no numbers at all, and the summary skips it.
    acc = MetricsAccumulator(R, T, DT, filter_mode=True)
    acc.set_truth(TRUE_PARAMS)
    acc(0, _chunk())
    ok, failed = acc.per_trial(["ok", "diverged at step 3 (t = 3.00 s)"])
    assert all(v is None for k, v in failed.items() if k not in ("status", "param_error_final", "param_std_final"))
    assert all(v is None for v in failed["param_error_final"].values())
    s = summarise([ok, failed])["torque_max_Nm"]
    assert s["n"] == 1 and s["mean"] == pytest.approx(0.3) and s["worst_trial"] == 0


def test_summary_worst_follows_each_metrics_direction() -> None:
    per_trial = [
        {"tracking_error_max_m": 0.1, "elbow_min_rad": 1.3, "param_error_final": {"a": -0.5}, "status": "ok"},
        {"tracking_error_max_m": 0.3, "elbow_min_rad": 1.2, "param_error_final": {"a": 0.2}, "status": "ok"},
        {"tracking_error_max_m": None, "elbow_min_rad": None, "param_error_final": {"a": None}, "status": "x"},
    ]
    s = summarise(per_trial)
    assert (s["tracking_error_max_m"]["worst"], s["tracking_error_max_m"]["worst_trial"]) == (0.3, 1)
    assert (s["elbow_min_rad"]["worst"], s["elbow_min_rad"]["worst_trial"]) == (1.2, 1)  # smaller is worse
    assert (s["param_error_final.a"]["worst"], s["param_error_final.a"]["worst_trial"]) == (-0.5, 0)  # |.| max
    assert s["tracking_error_max_m"]["median"] == pytest.approx(0.2) and s["tracking_error_max_m"]["n"] == 2
    none = summarise([per_trial[2]])["tracking_error_max_m"]
    assert none == {"n": 0, "mean": None, "std": None, "median": None, "worst": None, "worst_trial": -1}
