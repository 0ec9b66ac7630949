"""How much a sensor set can learn about the arm: the Cramer-Rao bound beside the filter's error.

:func:`identify` runs a scenario's closed loop (the trials and truths ``robustrack run`` draws) with a
:class:`BoundSink` that, chunk by chunk, evaluates the process and measurement Jacobians on each trial's true
trajectory (central differences, robustrack.estimation.ekf: the same on numpy and JAX) and runs the bound's
recursion (robustrack.estimation.bound) and the measurements' Fisher information. At a log-spaced set of
records it keeps, per trial, the bound's variances, the filter's squared errors and its reported variances;
the report reduces them over the trials that did not fail: the bound's std ``sqrt(mean B_ii)`` (each trial's
recursion linearised at its true state), the RMS error and the reported std ``sqrt(mean P_ii)``, so that
efficiency = RMS error / bound and honesty = reported std / RMS error; beside them, one recursion of the trials'
mean information. Neither is a strict lower bound for this nonlinear model (docs/identify.md).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from robustrack.estimation import bound, ekf
from robustrack.loop import closed_loop
from robustrack.sim import simulate
from robustrack.sim.system import System, compose

if TYPE_CHECKING:
    from robustrack.config.scenario import Scenario

__all__ = ["PROCESS_NOISE", "BoundSink", "Identified", "dataset", "default_times", "identify", "report", "save_records"]


def save_records(n_steps: int, times_s: Sequence[float], dt: float, points: int = 120) -> np.ndarray:
    """Record indices kept for the report and the figures: 0, ``points`` log-spaced ones up to ``n_steps``, and
    the records nearest ``times_s``."""
    grid = np.round(np.logspace(0.0, np.log10(max(n_steps, 1)), points)).astype(int)
    chosen = np.clip(np.round(np.asarray(times_s, dtype=float) / dt).astype(int), 0, n_steps)
    return np.unique(np.concatenate([[0], grid, chosen]))


class BoundSink:
    """A sink (robustrack.sim.driver.Sink) that runs the bound along the trials' true trajectories.

    Per trial: ``B`` (T, n, n) the bound's covariance, ``info`` (T, n, n) the measurements' information about
    the initial state of the noise-free model and ``Phi`` (T, n, n) the state's sensitivity to it; ``Q`` the
    process noise the bound assumes (default: the scenario's, as the filter assumes it). At each kept
    record (``keep``, sorted indices) it stores ``bound`` (the diagonal of B after that record's measurements),
    ``err2`` (the filter's squared error) and ``reported`` (its variances), each (len(keep), T, n).
    """

    def __init__(self, system: System, keep: np.ndarray, Q: np.ndarray | None = None):
        p, tr = system.params, system.trial
        self.Q = p.Q if Q is None else Q  # the process noise the bound assumes (n, n)
        T, n = system.trials, system.layout.n_state
        self.system, self.keep = system, keep
        self.B = np.broadcast_to(np.asarray(tr.P0, dtype=float), (T, n, n)).copy()
        self.info = np.zeros((T, n, n))
        self.Phi = np.broadcast_to(np.eye(n), (T, n, n)).copy()
        self.r = {s.name: np.broadcast_to(np.asarray(tr.std[s.name], dtype=float) ** 2, (T, s.dim)) for s in p.sensors}
        self.stored = {k: np.full((len(keep), T, n), np.nan) for k in ("bound", "err2", "reported")}
        self.B_last = np.full((T, n, n), np.nan)  # B at the last kept record
        # The posterior bound of the batch: one recursion, its information averaged over the trials.
        P0 = np.asarray(tr.P0, dtype=float)
        self.Bbar = P0 if P0.ndim == 2 else P0.mean(axis=0)
        self.stored_mean = np.full((len(keep), n), np.nan)
        self.seconds = 0.0

    def __call__(self, start: int, chunk: dict[str, np.ndarray]) -> None:
        t0 = time.perf_counter()
        self._chunk(start, chunk)
        self.seconds += time.perf_counter() - t0  # the bound's own cost, apart from the loop it accompanies

    def _chunk(self, start: int, chunk: dict[str, np.ndarray]) -> None:
        p, lay = self.system.params, self.system.layout
        truth = np.broadcast_to(self.system.trial.truth, (*chunk["q"].shape[:2], self.system.trial.truth.shape[-1]))
        z = lay.augment(np.concatenate([chunk["q"], chunk["w"]], axis=-1), truth)  # (S, T, n) true states
        d = ekf.steps(z)
        points = ekf.stencil(z, d)
        F = ekf.jacobian(closed_loop.process_model(p, chunk["u"])(points), d)[1]
        H = {s.name: ekf.jacobian(closed_loop.measurement_model(s, p)(points), d)[1] for s in p.sensors}
        fired = {s.name: ~np.isnan(chunk[s.record][..., 0]) for s in p.sensors}
        for i in range(len(chunk["t"])):
            self._measure(i, H, fired)
            self._store(start + i, z[i], chunk, i)
            self.B = bound.predict(self.B, F[i], self.Q)
            self.Bbar = bound.predict(self.Bbar, F[i].mean(axis=0), self.Q)
            self.Phi = F[i] @ self.Phi

    def _measure(self, i: int, H: dict[str, np.ndarray], fired: dict[str, np.ndarray]) -> None:
        for s in self.system.params.sensors:
            now = fired[s.name][i]
            if not now.any():  # host-side shortcut: no trial measured with this sensor at this record
                continue
            sel, Hs, r = now[:, None, None], H[s.name][i], self.r[s.name]
            self.B = np.where(sel, bound.update(self.B, Hs, r), self.B)
            self.info = np.where(sel, bound.fisher_step(self.info, self.Phi, Hs, r), self.info)
            gained = np.mean(np.where(sel, np.swapaxes(Hs, -1, -2) @ (Hs / r[..., :, None]), 0.0), axis=0)
            self.Bbar = bound.add_information(self.Bbar, gained)

    def _store(self, k: int, z: np.ndarray, chunk: dict[str, np.ndarray], i: int) -> None:
        j = np.searchsorted(self.keep, k)
        if j == len(self.keep) or self.keep[j] != k:
            return
        if j == len(self.keep) - 1:  # the last kept record: the whole matrix, for a design criterion
            self.B_last = self.B.copy()
        self.stored["bound"][j] = np.diagonal(self.B, axis1=-2, axis2=-1)
        self.stored_mean[j] = np.diagonal(self.Bbar)
        self.stored["err2"][j] = (chunk["x_hat"][i] - z) ** 2
        self.stored["reported"][j] = chunk["P_diag"][i]


@dataclass(frozen=True)
class Identified:
    """One scenario's identification: the kept records' statistics over the trials that did not fail.

    ``bound_std``, ``rms_error``, ``reported_std`` (len(times_s), n_state) in each state's unit; ``fisher``
    the measurements' information about the estimated parameters, the joint states a nuisance (n_params,
    n_params), averaged over the trials; ``ok`` (T,) the trials that did not fail.
    """

    state_names: tuple[str, ...]
    units: tuple[str, ...]  # of each state (UDUNITS)
    param_names: tuple[str, ...]
    times_s: np.ndarray
    bound_std: np.ndarray  # sqrt of the mean over the trials of each trajectory's own recursion (linearised at truth)
    bound_std_mean_information: np.ndarray  # one recursion of the trials' mean information and mean Jacobian
    rms_error: np.ndarray
    reported_std: np.ndarray
    fisher: np.ndarray
    nominal: np.ndarray
    ok: np.ndarray
    wall_s: float = 0.0  # the whole run, the bound's sink included [s]
    bound_s: float = 0.0  # of which the bound's [s]


def default_times(duration_s: float) -> tuple[float, ...]:
    """The report's times when none are asked for: 1 s, 10 s, 100 s, ... before the end, and the end [s]."""
    decades = [10.0**k for k in range(0, 9) if 10.0**k < duration_s * (1 - 1e-9)]
    return (*decades, float(duration_s))


#: The process noise the bound may assume: the scenario's (the filter's model: the joint rates' noise and the
#: parameters' random walk), or none (the plant as simulated: deterministic, its parameters constant).
PROCESS_NOISE = ("scenario", "none")


def identify(
    scenario: Scenario,
    times_s: Sequence[float] = (),
    backend: str = "numpy",
    progress: Any = None,
    process_noise: str = "scenario",
) -> Identified:
    """Run ``scenario`` (mode 'filter') with the bound beside it; see the module's docstring.

    ``progress(records_done)`` as for :func:`robustrack.sim.simulate.run`; ``process_noise`` one of
    :data:`PROCESS_NOISE`."""
    system = compose([scenario])
    lay, dt = system.layout, system.params.dt
    keep = save_records(system.n_steps, times_s, dt)
    sink = BoundSink(system, keep, None if process_noise == "scenario" else 0.0 * system.params.Q)
    result = simulate.run_system(system, [sink], progress=progress, backend=backend)
    ok = np.asarray(result.failure) == 0
    kept = keep < result.records_run  # a run stops early when every trial failed

    def rms(a: np.ndarray) -> np.ndarray:
        return np.sqrt(np.mean(a[kept][:, ok], axis=1)) if ok.any() else np.full(a[kept][:, 0].shape, np.nan)

    n_joint = lay.n_joint_state
    fisher = (
        bound.schur(sink.info[ok].mean(axis=0), slice(0, n_joint)) if ok.any() else np.full((lay.n_params,) * 2, np.nan)
    )
    nominal = lay.select_params(np.asarray(scenario.spec().nominal, dtype=float))
    return Identified(
        state_names=lay.names,
        units=tuple(_unit(n, lay.length_params) for n in lay.names),
        param_names=lay.params,
        times_s=keep[kept] * dt,
        bound_std=rms(sink.stored["bound"]),
        bound_std_mean_information=np.sqrt(sink.stored_mean[kept]),
        rms_error=rms(sink.stored["err2"]),
        reported_std=rms(sink.stored["reported"]),
        fisher=fisher,
        nominal=nominal,
        ok=ok,
        wall_s=result.wall_time_s,
        bound_s=sink.seconds,
    )


def _unit(name: str, lengths: tuple[str, ...]) -> str:
    return "m" if name in lengths else "rad" if name[0] == "q" else "rad/s" if name[0] == "w" else "kg m^2"


def _at(r: Identified, times_s: Sequence[float]) -> np.ndarray:
    """Indices of the kept records nearest ``times_s``."""
    return np.asarray([int(np.argmin(np.abs(r.times_s - t))) for t in times_s], dtype=int)


def _ratio(a: np.ndarray, b: np.ndarray) -> list[float | None]:
    with np.errstate(divide="ignore", invalid="ignore"):
        q = a / b
    return [float(v) if np.isfinite(v) else None for v in q]


def report(r: Identified, scenario: Scenario, source: str, times_s: Sequence[float]) -> dict[str, Any]:
    """The JSON report of one scenario's identification at ``times_s`` (the kept records nearest them)."""
    j = _at(r, times_s)
    params: dict[str, Any] = {}
    for name, nominal in zip(r.param_names, r.nominal, strict=True):
        i = r.state_names.index(name)
        b, e, s = r.bound_std[j, i], r.rms_error[j, i], r.reported_std[j, i]
        params[name] = {
            "unit": r.units[i],
            "nominal": float(nominal),
            "bound_std": [float(v) for v in b],
            "bound_std_mean_information": [float(v) for v in r.bound_std_mean_information[j, i]],
            "rms_error": [float(v) for v in e],
            "reported_std": [float(v) for v in s],
            "efficiency": _ratio(e, b),
            "honesty": _ratio(s, e),
        }
    fisher = bound.weak_directions(r.fisher, r.param_names, np.abs(r.nominal)) if r.ok.any() else None
    sensors = [n for n in type(scenario.sensors).model_fields if getattr(scenario.sensors, n).enabled]
    return {
        "scenario": source,
        "sensors": sensors,
        "filter": scenario.filter.kind,
        "truth": scenario.simulation.truth,
        "trials": int(r.ok.size),
        "trials_failed": int((~r.ok).sum()),
        "times_s": [float(v) for v in r.times_s[j]],
        # The bound's cost beside the closed loop's (the rest of the wall time, JAX's compilation included).
        "wall_time_s": r.wall_s,
        "bound_s": r.bound_s,
        "params": params,
        "fisher": fisher,
    }


def dataset(results: Sequence[tuple[str, Identified]], attrs: dict[str, Any]) -> Any:
    """The identifications as one xarray Dataset: ``bound_std``, ``rms_error``, ``reported_std`` (scenario, time,
    state), the kept records' times joined (NaN where a scenario has no record), and ``fisher`` (scenario, param,
    param_) the measurements' information about the estimated parameters."""
    import xarray as xr

    # The states of every scenario, in order of appearance (arms of different sizes: NaN where one has none).
    units = {n: u for _, r in results for n, u in zip(r.state_names, r.units, strict=True)}
    params = list(dict.fromkeys(p for _, r in results for p in r.param_names))
    parts = []
    for name, r in results:
        dims = ("time", "state")
        coords = {"time": r.times_s, "state": list(r.state_names)}
        names = list(r.param_names)
        fisher = xr.DataArray(r.fisher, dims=("param", "param_"), coords={"param": names, "param_": names})
        parts.append(
            xr.Dataset(
                {
                    "bound_std": xr.DataArray(r.bound_std, dims=dims, coords=coords),
                    "bound_std_mean_information": xr.DataArray(r.bound_std_mean_information, dims=dims, coords=coords),
                    "rms_error": xr.DataArray(r.rms_error, dims=dims, coords=coords),
                    "reported_std": xr.DataArray(r.reported_std, dims=dims, coords=coords),
                    "fisher": fisher,
                }
            )
            .reindex(state=list(units), param=params, param_=params)
            .expand_dims(scenario=[name])
        )
    ds = xr.concat(parts, dim="scenario", join="outer", coords="minimal")
    ds = ds.assign_coords(state_units=("state", [units[n] for n in ds["state"].values]))
    # Fixed-width strings: the coordinate a netCDF or Zarr reader of any language reads.
    ds = ds.assign_coords(scenario=np.array([n for n, _ in results], dtype=str))
    descriptions = {
        "bound_std": "the linearised Cramer-Rao bound's std: sqrt of the mean over the trials that did not fail of "
        "each trajectory's recursion with the Jacobians at its true state (unit: state_units)",
        "bound_std_mean_information": "one recursion of all trials' mean information and mean Jacobian "
        "(unit: state_units)",
        "rms_error": "the filter's RMS error over the trials that did not fail (unit: state_units)",
        "reported_std": "the filter's reported std, sqrt of its mean variance over those trials (unit: state_units)",
        "fisher": "the measurements' Fisher information about the estimated parameters, joint states a nuisance, "
        "mean over the trials (unit: inverse products of the parameters' units)",
    }
    for k, v in descriptions.items():
        ds[k].attrs["description"] = v
    ds.attrs.update(attrs)
    return ds
