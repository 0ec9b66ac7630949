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
from scipy import special

from robustrack.core.xp import namespace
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
    # chi2(dof)'s quantiles, as scipy.stats.chi2.ppf computes them (without importing scipy.stats: 1 s a process).
    lo, hi = 2.0 * special.gammaincinv(dof / 2.0, np.asarray([(1 - level) / 2, (1 + level) / 2]))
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


def true_states(q: Any, w: Any, true_params: Any, layout: StateLayout | None = None) -> Any:
    """The true estimated states (..., n_state) from q, w (..., n) and the trials' parameters (..., n_model)
    (a logged chunk: (R, T, n) and (T, n_model)), in the namespace of its arguments."""
    layout = StateLayout() if layout is None else layout
    xp = namespace(q, true_params)
    model = xp.broadcast_to(true_params, (*q.shape[:-1], true_params.shape[-1]))
    return layout.augment(xp.concat([q, w], axis=-1), model)


def _norm(v: Any) -> Any:
    xp = namespace(v)
    return xp.sqrt(xp.sum(v * v, axis=-1))


def record_values(
    rec: dict[str, Any], truth: Any, layout: StateLayout, pose: bool, filter_mode: bool
) -> dict[str, Any]:
    """What the metrics reduce, per trial, from records ``rec`` (one step's, or a chunk's (S, T, ...)).

    Every array has the records' leading shape ``L`` (the JAX driver's step: (); a numpy chunk: (S, T)):
    the scalars track (tracking error [m]), torque (largest |u| [N m]), q1, q2 [rad], theta (pose only,
    orientation error [rad]), est (position estimation error [m]), inside (every state error within 3 sigma),
    nees; and the vectors x_hat, P_diag, truth (L + (n_state,)). ``truth`` are the trials' true model
    parameters, broadcastable to L + (n_model,); shared records (the reference) broadcast against ``L``.
    The namespace is the records' (numpy, JAX, or the JAX driver's trials-last wrapper).
    """
    xp = namespace(rec["z"])
    v: dict[str, Any] = {
        "track": _norm(rec["z_ref"][..., POSITION] - rec["z"][..., POSITION]),
        "torque": xp.max(xp.abs(rec["u"]), axis=-1),
        "q1": rec["q"][..., 0],
        "q2": rec["q"][..., ELBOW],
    }
    if pose:
        v["theta"] = xp.abs(rec["z_ref"][..., ORIENTATION] - rec["z"][..., ORIENTATION])[..., 0]
    if filter_mode:
        v["est"] = _norm(rec["z_hat"][..., POSITION] - rec["z"][..., POSITION])
        truth_states = true_states(rec["q"], rec["w"], truth, layout)
        err = rec["x_hat"] - truth_states
        v["inside"] = xp.all(xp.abs(err) <= 3.0 * xp.sqrt(rec["P_diag"]), axis=-1)
        v.update(nees=rec["nees"], x_hat=rec["x_hat"], P_diag=rec["P_diag"], truth=truth_states)
    return v


#: Values of :func:`record_values` kept as the last record's, not reduced.
LAST = ("x_hat", "P_diag", "truth")


def initial_state(trials: int, n_state: int, pose: bool, filter_mode: bool, xp: Any = np) -> dict[str, Any]:
    """The running reductions before the first record: (T,) each, (T, n_state) the last record's vectors."""
    T = trials
    zeros, nan = xp.zeros(T), xp.full((T, n_state), math.nan)
    state = {
        "track_max": zeros,
        "track_max_after": zeros,
        "track_final_sum": zeros,
        "torque_max": zeros,
        "elbow_min": xp.full(T, math.inf),
        "elbow_max": xp.full(T, -math.inf),
        "q1_first": zeros,
        "q1_last": zeros,
    }
    if pose:
        state["theta_max_after"] = zeros
    if filter_mode:
        state.update(est_max=zeros, est_final_sum=zeros, inside_count=zeros, nees_sum=zeros, nees_count=zeros)
        state.update({f"last_{k}": nan for k in LAST})
    return state


def fold(state: dict[str, Any], v: dict[str, Any], idx: Any, after_start: Any, final_start: Any) -> dict[str, Any]:
    """``state`` after the records ``idx`` (S,) whose :func:`record_values` are ``v``: scalars (S, T), the
    vectors of :data:`LAST` (S, ...) in any layout (the last one is kept).

    Pure and in the values' namespace: the numpy accumulator folds a chunk, the JAX driver one step (S = 1)
    on the device. A failed trial's NaN records make its maxima NaN (reported as None).
    """
    xp = namespace(v["track"], idx)
    after, final = (idx >= after_start)[:, None], (idx >= final_start)[:, None]
    track = v["track"]
    new = {
        "track_max": xp.maximum(state["track_max"], xp.max(track, axis=0)),
        "track_max_after": xp.maximum(state["track_max_after"], xp.max(xp.where(after, track, 0.0), axis=0)),
        "track_final_sum": state["track_final_sum"] + xp.sum(xp.where(final, track, 0.0), axis=0),
        "torque_max": xp.maximum(state["torque_max"], xp.max(v["torque"], axis=0)),
        "elbow_min": xp.minimum(state["elbow_min"], xp.min(v["q2"], axis=0)),
        "elbow_max": xp.maximum(state["elbow_max"], xp.max(v["q2"], axis=0)),
        "q1_first": xp.where(idx[0] == 0, v["q1"][0], state["q1_first"]),
        "q1_last": v["q1"][-1],
    }
    if "theta_max_after" in state:
        new["theta_max_after"] = xp.maximum(state["theta_max_after"], xp.max(xp.where(after, v["theta"], 0.0), axis=0))
    if "nees_sum" in state:
        good = xp.isfinite(v["nees"])
        new.update(
            est_max=xp.maximum(state["est_max"], xp.max(v["est"], axis=0)),
            est_final_sum=state["est_final_sum"] + xp.sum(xp.where(final, v["est"], 0.0), axis=0),
            inside_count=state["inside_count"] + xp.sum(xp.astype(v["inside"], track.dtype), axis=0),
            nees_sum=state["nees_sum"] + xp.sum(xp.where(good, v["nees"], 0.0), axis=0),
            nees_count=state["nees_count"] + xp.sum(xp.astype(good, track.dtype), axis=0),
        )
        new.update({f"last_{k}": v[k][-1] for k in LAST})
    return new


def trial_sums(nees: Any, real: Any) -> tuple[Any, Any]:
    """The NEES summed over the trials (last axis) of each record, and the trials with a finite one: (...,) each.

    ``real`` (T,) excludes the JAX driver's padding trials. From these the batch's average NEES per record
    is checked against its band (:meth:`MetricsAccumulator.add_trial_sums`).
    """
    xp = namespace(nees)
    good = xp.isfinite(nees) & real
    return xp.sum(xp.where(good, nees, 0.0), axis=-1), xp.sum(xp.astype(good, nees.dtype), axis=-1)


class MetricsAccumulator:
    """Running reductions over records ``0 .. n_records - 1`` of ``trials`` trials.

    A sink of a run (numpy: called with each chunk of records); the JAX driver instead folds every step
    on the device with the same :func:`record_values` and :func:`fold` and hands over the result
    (:meth:`absorb`), so no record leaves the device for the metrics.
    """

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
        self.pose = pose
        self.state = initial_state(trials, n, pose, filter_mode)
        self.nees_avg_in_band = 0
        self.nees_avg_steps = 0
        self.band = nees_band(n, trials)
        self.true_params: np.ndarray | None = None

    def set_truth(self, true_params: np.ndarray) -> None:
        """The trials' true model parameters (T, n_model), needed for the estimation errors."""
        self.true_params = np.asarray(true_params)

    def __call__(self, start: int, chunk: dict[str, np.ndarray]) -> None:
        """Fold the records ``start ..`` of ``chunk`` ((S, T, ...) each; (S, ...) the shared ones)."""
        if self.filter_mode and self.true_params is None:
            raise RuntimeError("MetricsAccumulator.set_truth() must be called before the first chunk")
        S = chunk["t"].shape[0]
        rec = {k: v[:, None] if k in ("z_ref",) else v for k, v in chunk.items()}
        truth = self.true_params if self.filter_mode else None
        v = record_values(rec, truth, self.layout, self.pose, self.filter_mode)
        self.state = fold(self.state, v, np.arange(start, start + S), self.after_start, self.final_start)
        if self.filter_mode:
            self.add_trial_sums(*trial_sums(chunk["nees"], np.ones(self.trials, dtype=bool)))

    def add_trial_sums(self, nees_sum: np.ndarray, good: np.ndarray) -> None:
        """Count the records (S,) whose NEES is finite in every trial and whose trial average is in the band."""
        all_good = good == self.trials
        avg = nees_sum[all_good] / self.trials
        self.nees_avg_steps += int(all_good.sum())
        self.nees_avg_in_band += int(((avg >= self.band[0]) & (avg <= self.band[1])).sum())

    def absorb(self, state: dict[str, np.ndarray]) -> None:
        """Take the reductions the JAX driver folded on the device (numpy, the trials first)."""
        self.state = {k: np.asarray(v) for k, v in state.items()}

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
        n_final = self.n_records - self.final_start  # records in the final window (>= 1)
        st = self.state
        for i in range(self.trials):
            ok = status[i] == "ok"

            def val(v: Any, computable: bool = True, ok: bool = ok) -> float | None:
                v = float(v)
                return v if ok and computable and math.isfinite(v) else None

            m: dict[str, Any] = {
                "tracking_error_max_m": val(st["track_max"][i]),
                "tracking_error_max_after_10s_m": val(st["track_max_after"][i], has_after),
                "tracking_error_final_m": val(st["track_final_sum"][i] / n_final, complete),
                "torque_max_Nm": val(st["torque_max"][i]),
                "elbow_min_rad": val(st["elbow_min"][i]),
                "elbow_max_rad": val(st["elbow_max"][i]),
                "link1_turns": val((st["q1_last"][i] - st["q1_first"][i]) / (2 * math.pi)),
            }
            if self.pose:
                m["orientation_error_max_after_10s_rad"] = val(st["theta_max_after"][i], has_after)
            if self.filter_mode:
                err = st["last_x_hat"][i] - st["last_truth"][i]
                m["position_estimate_error_max_m"] = val(st["est_max"][i])
                m["position_estimate_error_final_m"] = val(st["est_final_sum"][i] / n_final, complete)
                # A parameter the filter does not estimate has neither (None).
                names = self.layout.model_params
                at = {n: self.layout.index(n) for n in names if self.layout.estimated(n)}
                m["param_error_final"] = {n: val(err[at[n]]) if n in at else None for n in names}
                m["param_std_final"] = {
                    n: val(math.sqrt(st["last_P_diag"][i, at[n]])) if n in at else None for n in names
                }
                m["within_3sigma_fraction"] = val(st["inside_count"][i] / self.n_records, complete)
                m["nees_mean"] = val(st["nees_sum"][i] / st["nees_count"][i] if st["nees_count"][i] else math.nan)
            m["status"] = status[i]
            out.append(m)
        return out

    def run_level(self) -> dict[str, Any]:
        """Metrics of the whole batch (NEES band for the number of trials); None where nothing was counted."""
        if not self.filter_mode:
            return {}
        st = self.state
        count = st["nees_count"].sum()
        return {
            "nees_mean": float(st["nees_sum"].sum() / count) if count else None,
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
