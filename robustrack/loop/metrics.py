"""Tracking and consistency figures, accumulated from every record of a run.

:class:`MetricsAccumulator` is a sink for :func:`robustrack.sim.simulate.run`: it
sees every record at full resolution (whatever the logging stride) and keeps
only running reductions, so memory does not grow with the run. Names are the
JSON keys of ``robustrack run --json``; units are in the names.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy import stats

from robustrack.model.arm import ELBOW, ORIENTATION, POSITION
from robustrack.model.layout import StateLayout

__all__ = [
    "METRICS",
    "PARAM_METRICS",
    "PARAM_UNITS",
    "POSE_ONLY",
    "WORST",
    "MetricsAccumulator",
    "nees_band",
    "nees_verdict",
    "summarise",
    "to_arrays",
    "true_states",
]

#: Direction of "worst" for each scalar metric in the summary table.
WORST: dict[str, str] = {
    "tracking_error_max_m": "max",
    "tracking_error_max_after_10s_m": "max",
    "tracking_error_final_m": "max",
    "torque_max_Nm": "max",
    "elbow_min_rad": "min",
    "elbow_max_rad": "max",
    "link1_turns": "min",
    "position_estimate_error_max_m": "max",
    "position_estimate_error_final_m": "max",
    "within_3sigma_fraction": "min",
    "nees_mean": "max",
    "orientation_error_max_after_10s_rad": "max",
}


#: Units and long name of every per-trial metric (the keys of ``robustrack run --json``'s per_trial entries).
METRICS: dict[str, tuple[str, str]] = {
    "tracking_error_max_m": ("m", "largest distance between the reference and the end effector (position)"),
    "tracking_error_max_after_10s_m": ("m", "largest tracking error after the first 10 s"),
    "tracking_error_final_m": ("m", "mean tracking error over the last 10 % of the run"),
    "torque_max_Nm": ("N m", "largest absolute joint torque"),
    "elbow_min_rad": ("rad", "smallest elbow angle q2"),
    "elbow_max_rad": ("rad", "largest elbow angle q2"),
    "link1_turns": ("1", "turns of the first link over the run"),
    "position_estimate_error_max_m": ("m", "largest end-effector position estimation error"),
    "position_estimate_error_final_m": ("m", "mean end-effector position estimation error over the last 10 %"),
    "within_3sigma_fraction": ("1", "fraction of records with every state error inside 3 sigma"),
    "nees_mean": ("1", "mean normalised estimation error squared of the estimated states (the paper: 9)"),
    "orientation_error_max_after_10s_rad": ("rad", "pose task only: largest orientation error after the first 10 s"),
}
#: Metrics of the pose task (a 3-link arm) only.
POSE_ONLY = ("orientation_error_max_after_10s_rad",)
#: Per-parameter metrics: name -> long name; one value per model parameter (the paper: PARAM_NAMES).
PARAM_METRICS = {
    "param_error_final": "final estimation error of",
    "param_std_final": "final estimated standard deviation of",
}
PARAM_UNITS = {"a": "kg m^2", "b": "kg m^2", "d": "kg m^2", "L1": "m", "L2": "m"}


def param_unit(name: str) -> str:
    """Unit of model parameter ``name``: a link length (``L1`` ..) [m], else a base parameter [kg m^2]."""
    return PARAM_UNITS.get(name, "m" if name.startswith("L") else "kg m^2")


def to_arrays(per_trial: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Per-trial metrics (:meth:`MetricsAccumulator.per_trial`) as arrays (T,): NaN where a metric is None.

    Per-parameter metrics become one array per parameter, ``param_error_final_a`` and so on.
    """
    out: dict[str, np.ndarray] = {}
    for name in METRICS:
        if name in per_trial[0]:
            out[name] = np.asarray([np.nan if m[name] is None else m[name] for m in per_trial], dtype=float)
    for name in PARAM_METRICS:
        if name in per_trial[0]:
            for p in per_trial[0][name]:
                v = [m[name][p] for m in per_trial]
                out[f"{name}_{p}"] = np.asarray([np.nan if x is None else x for x in v], dtype=float)
    return out


def nees_band(n_states: int, trials: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided chi-square band of the NEES averaged over ``trials`` trials.

    ``trials * mean NEES ~ chi2(n_states * trials)`` for a consistent filter.
    """
    dof = n_states * trials
    lo, hi = stats.chi2.ppf([(1 - level) / 2, (1 + level) / 2], dof)
    return float(lo / trials), float(hi / trials)


def nees_verdict(mean: float, band: tuple[float, float]) -> str:
    """What a mean NEES says against its band: below it the filter's covariance is larger than its errors
    (underconfident, conservative), above it smaller (overconfident), inside it consistent."""
    lo, hi = band
    if mean < lo:
        return "below the band: the filter is underconfident (conservative), its covariance larger than its errors"
    if mean > hi:
        return "above the band: the filter is overconfident, its covariance smaller than its errors"
    return "inside the band: the filter is consistent"


def true_states(q: np.ndarray, w: np.ndarray, true_params: np.ndarray, layout: StateLayout | None = None) -> np.ndarray:
    """The true estimated states (R, T, n_state) from logged q, w (R, T, n) and the trials' parameters (T, n_model)."""
    layout = StateLayout() if layout is None else layout
    model = np.broadcast_to(true_params, (*q.shape[:-1], true_params.shape[-1]))
    return layout.augment(np.concatenate([q, w], axis=-1), model)


class MetricsAccumulator:
    """Running reductions over records ``0 .. n_records - 1`` of ``trials`` trials."""

    def __init__(
        self,
        n_records: int,
        trials: int,
        dt: float,
        filter_mode: bool,
        final_fraction: float = 0.1,
        layout: StateLayout | None = None,
        pose: bool = False,
    ):
        """``pose``: the task output is (x, y, theta) (a 3-link arm), else (x, y)."""
        self.layout = StateLayout() if layout is None else layout
        n = self.layout.n_state
        self.n_records = n_records
        self.trials = trials
        self.dt = dt
        self.filter_mode = filter_mode
        self.final_start = n_records - max(1, math.ceil(final_fraction * n_records))
        self.after_start = round(10.0 / dt)
        T = trials
        self.track_max = np.zeros(T)
        self.track_max_after = np.zeros(T)
        self.pose = pose
        self.theta_max_after = np.zeros(T)
        self.track_final_sum = np.zeros(T)
        self.torque_max = np.zeros(T)
        self.elbow_min = np.full(T, np.inf)
        self.elbow_max = np.full(T, -np.inf)
        self.q1_first = np.zeros(T)
        self.q1_last = np.zeros(T)
        self.final_count = 0
        self.est_max = np.zeros(T)
        self.est_final_sum = np.zeros(T)
        self.inside_count = np.zeros(T)
        self.nees_sum = np.zeros(T)
        self.nees_count = np.zeros(T)
        self.nees_avg_in_band = 0
        self.nees_avg_steps = 0
        self.band = nees_band(n, trials)
        self.last_x_hat = np.full((T, n), np.nan)
        self.last_P_diag = np.full((T, n), np.nan)
        self.last_truth = np.full((T, n), np.nan)
        self.true_params: np.ndarray | None = None

    def set_truth(self, true_params: np.ndarray) -> None:
        """The trials' true model parameters (T, n_model), needed for the estimation errors."""
        self.true_params = np.asarray(true_params)

    def __call__(self, start: int, chunk: dict[str, np.ndarray]) -> None:
        S = chunk["t"].shape[0]
        idx = np.arange(start, start + S)
        # The tracking error is the position's (x, y) [m]; a pose's orientation is its own metric.
        track = np.linalg.norm(chunk["z_ref"][:, None, POSITION] - chunk["z"][..., POSITION], axis=-1)  # (S, T)
        self.track_max = np.maximum(self.track_max, track.max(axis=0))
        after = idx >= self.after_start
        if after.any():
            self.track_max_after = np.maximum(self.track_max_after, track[after].max(axis=0))
            if self.pose:
                theta = np.abs(chunk["z_ref"][after, None, ORIENTATION] - chunk["z"][after][..., ORIENTATION])[..., 0]
                self.theta_max_after = np.maximum(self.theta_max_after, theta.max(axis=0))
        final = idx >= self.final_start
        self.final_count += int(final.sum())
        self.track_final_sum += track[final].sum(axis=0)
        self.torque_max = np.maximum(self.torque_max, np.abs(chunk["u"]).max(axis=(0, 2)))
        q2 = chunk["q"][..., ELBOW]
        self.elbow_min = np.minimum(self.elbow_min, q2.min(axis=0))
        self.elbow_max = np.maximum(self.elbow_max, q2.max(axis=0))
        if start == 0:
            self.q1_first = chunk["q"][0, :, 0].copy()
        self.q1_last = chunk["q"][-1, :, 0].copy()
        if not self.filter_mode:
            return
        if self.true_params is None:
            raise RuntimeError("MetricsAccumulator.set_truth() must be called before the first chunk")
        est = np.linalg.norm(chunk["z_hat"][..., POSITION] - chunk["z"][..., POSITION], axis=-1)
        self.est_max = np.maximum(self.est_max, est.max(axis=0))
        self.est_final_sum += est[final].sum(axis=0)
        truth = true_states(chunk["q"], chunk["w"], self.true_params, self.layout)
        err = chunk["x_hat"] - truth
        sd = np.sqrt(chunk["P_diag"])
        self.inside_count += np.all(np.abs(err) <= 3.0 * sd, axis=-1).sum(axis=0)
        nees = chunk["nees"]
        good = np.isfinite(nees)
        self.nees_sum += np.where(good, nees, 0.0).sum(axis=0)
        self.nees_count += good.sum(axis=0)
        all_good = good.all(axis=1)
        avg = nees[all_good].mean(axis=1)
        self.nees_avg_steps += int(all_good.sum())
        self.nees_avg_in_band += int(((avg >= self.band[0]) & (avg <= self.band[1])).sum())
        self.last_x_hat = chunk["x_hat"][-1]
        self.last_P_diag = chunk["P_diag"][-1]
        self.last_truth = truth[-1]

    def per_trial(self, status: list[str], records_run: int | None = None) -> list[dict[str, Any]]:
        """One dict of metrics per trial.

        A number the run cannot give is None (``null`` in JSON, ``n/a`` in
        tables), never 0 or NaN: every metric of a failed trial, the maximum
        after 10 s of a run that ends before 10 s, and the final-window means
        of a run that stopped early.
        """
        records_run = self.n_records if records_run is None else records_run
        complete = records_run == self.n_records
        has_after = records_run > self.after_start
        out = []
        n_final = max(self.final_count, 1)
        for i in range(self.trials):
            ok = status[i] == "ok"

            def val(v: Any, computable: bool = True, ok: bool = ok) -> float | None:
                v = float(v)
                return v if ok and computable and math.isfinite(v) else None

            m: dict[str, Any] = {
                "tracking_error_max_m": val(self.track_max[i]),
                "tracking_error_max_after_10s_m": val(self.track_max_after[i], has_after),
                "tracking_error_final_m": val(self.track_final_sum[i] / n_final, complete),
                "torque_max_Nm": val(self.torque_max[i]),
                "elbow_min_rad": val(self.elbow_min[i]),
                "elbow_max_rad": val(self.elbow_max[i]),
                "link1_turns": val((self.q1_last[i] - self.q1_first[i]) / (2 * math.pi)),
            }
            if self.pose:
                m["orientation_error_max_after_10s_rad"] = val(self.theta_max_after[i], has_after)
            if self.filter_mode:
                err = self.last_x_hat[i] - self.last_truth[i]
                m["position_estimate_error_max_m"] = val(self.est_max[i])
                m["position_estimate_error_final_m"] = val(self.est_final_sum[i] / n_final, complete)
                # A parameter the filter does not estimate has neither (None).
                names = self.layout.model_params
                at = {n: self.layout.index(n) for n in names if self.layout.estimated(n)}
                m["param_error_final"] = {n: val(err[at[n]]) if n in at else None for n in names}
                m["param_std_final"] = {
                    n: val(math.sqrt(self.last_P_diag[i, at[n]])) if n in at else None for n in names
                }
                m["within_3sigma_fraction"] = val(self.inside_count[i] / self.n_records, complete)
                m["nees_mean"] = val(self.nees_sum[i] / self.nees_count[i] if self.nees_count[i] else math.nan)
            m["status"] = status[i]
            out.append(m)
        return out

    def run_level(self) -> dict[str, Any]:
        """Metrics of the whole batch (NEES band for the number of trials); None where nothing was counted."""
        if not self.filter_mode:
            return {}
        count = self.nees_count.sum()
        return {
            "nees_mean": float(self.nees_sum.sum() / count) if count else None,
            "nees_band_95": list(self.band),
            "nees_in_band_fraction": self.nees_avg_in_band / self.nees_avg_steps if self.nees_avg_steps else None,
        }


def _flatten(m: dict[str, Any]) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for key, val in m.items():
        if isinstance(val, dict):
            for sub, v in val.items():
                out[f"{key}.{sub}"] = v
        elif val is None or (isinstance(val, (int, float)) and not isinstance(val, bool)):
            out[key] = None if val is None else float(val)
    return out


def summarise(per_trial: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Mean, std, median, worst value and worst trial of every scalar metric over the trials that have it.

    ``n`` counts those trials; with none, every statistic is None and the worst trial -1.
    """
    flat = [_flatten(m) for m in per_trial]
    out: dict[str, dict[str, Any]] = {}
    for key in flat[0]:
        vals = np.asarray([np.nan if f[key] is None else f[key] for f in flat], dtype=float)
        good = np.isfinite(vals)
        if not good.any():
            out[key] = {"n": 0, "mean": None, "std": None, "median": None, "worst": None, "worst_trial": -1}
            continue
        direction = WORST.get(key.split(".")[0], "absmax")
        masked = np.where(good, vals, np.nan)
        if direction == "max":
            i = int(np.nanargmax(masked))
        elif direction == "min":
            i = int(np.nanargmin(masked))
        else:
            i = int(np.nanargmax(np.abs(masked)))
        v = vals[good]
        out[key] = {
            "n": int(good.sum()),
            "mean": float(v.mean()),
            "std": float(v.std()),
            "median": float(np.median(v)),
            "worst": float(vals[i]),
            "worst_trial": i,
        }
    return out
