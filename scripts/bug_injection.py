"""Apply single-line bugs one at a time, run the test suite, report which test caught each (docs/testing.md).

Each bug is one exact line of robustrack's source and its replacement. The
script applies it to the working tree, runs ``pytest -x`` with this checkout
first on the path (so the installed copy does not hide the bug), records the
first failing test, and restores the file, also when interrupted.

    python scripts/bug_injection.py              # every bug
    python scripts/bug_injection.py --only 3 7   # some of them
    python scripts/bug_injection.py --no-jax     # as the README's test command: without JAX's tests
    python scripts/bug_injection.py --only 22 --tests tests/test_three_link.py   # against some test files
    python scripts/bug_injection.py --table-first  # first the test docs/testing.md names, the suite if it passes

A bug that no test catches is printed as 'NOT CAUGHT' and the exit code is 1. With --table-first, a bug is
caught when the test its row in docs/testing.md names fails under it (that test is part of the suite, so the
suite fails); when it passes, the whole suite runs as without the option and the row is flagged as stale.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Bug:
    file: str
    line: str
    replacement: str
    what: str


BUGS = [
    # The four of issue 11.
    Bug(
        "robustrack/estimation/estimator.py",
        "return _diag(namespace(y, std), std * std)",
        "return _diag(namespace(y, std), std)",
        "the sensors' R set to sigma instead of sigma^2 (covariance-form UKF)",
    ),
    Bug(
        "robustrack/loop/closed_loop.py",
        "return (k % every) == 0",
        "return ((k + 1) % every) == 0",
        "off-by-one in the sensors' schedule",
    ),
    Bug(
        "robustrack/estimation/ukf.py",
        "wc = xp.asarray(w.wc, dtype=x.dtype)",
        "wc = xp.asarray(w.wm, dtype=x.dtype)",
        "Wm instead of Wc in the update's cross-covariance",
    ),
    Bug(
        "robustrack/loop/metrics.py",
        'v["inside"] = xp.all(xp.abs(err) <= 3.0 * xp.sqrt(rec["P_diag"]), axis=-1)',
        'v["inside"] = xp.all(xp.abs(err) <= 2.0 * xp.sqrt(rec["P_diag"]), axis=-1)',
        "2-sigma instead of 3-sigma bound in the consistency metric",
    ),
    # Ten more of our own.
    Bug(
        "robustrack/model/two_link.py",
        "r1 = u1 + bs2 * w2 * (2.0 * w1 + w2)",
        "r1 = u1 - bs2 * w2 * (2.0 * w1 + w2)",
        "sign of the Coriolis torque on joint 1",
    ),
    Bug(
        "robustrack/core/primitives.py",
        "x = x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)",
        "x = x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k3)",
        "RK4 combines k3 where k4 belongs",
    ),
    Bug(
        "robustrack/estimation/ukf.py",
        "wc[0] = lam / (n + lam) + 1.0 - alpha * alpha + beta",
        "wc[0] = lam / (n + lam) + 1.0 - alpha + beta",
        "Wc0 with alpha instead of alpha^2",
    ),
    Bug(
        "robustrack/estimation/ukf.py",
        "P_new = P - A - xp.matrix_transpose(A) + matmul(matmul(K, S), xp.matrix_transpose(K))",
        "P_new = P - A - xp.matrix_transpose(A) + matmul(K, xp.matrix_transpose(A))",
        "Joseph form's K S K^T replaced by K (K P)^T (drops R)",
    ),
    Bug(
        "robustrack/model/control_law.py",
        "return e_int + dt * (z_ref - z_hat)",
        "return e_int + dt * (z_hat - z_ref)",
        "integral error integrated with the wrong sign",
    ),
    Bug(
        "robustrack/model/reference.py",
        "dphi = p.omega0 + p.omega_dot * c - p.omega_dot * p.nu * t * s",
        "dphi = p.omega0 + p.omega_dot * c",
        "reference speed without the product rule's second term",
    ),
    Bug(
        "robustrack/model/sensors.py",
        "return arm.position(x[..., layout.q], p[..., layout.model_lengths])",
        "return arm.position(x[..., layout.q], p[..., 2:4])",
        "position sensor model reads d, L1 instead of L1, L2",
    ),
    Bug(
        "robustrack/sim/simulate.py",
        "[np.random.default_rng(sensors.noise_seed(s, n)) for s in seeds]",
        "[np.random.default_rng(sensors.noise_seed(seeds[0], n)) for s in seeds]",
        "every trial gets the same noise stream",
    ),
    Bug(
        "robustrack/loop/metrics.py",
        "self.final_start = n_records - max(1, math.ceil(final_fraction * n_records))",
        "self.final_start = n_records - max(1, math.floor(final_fraction * n_records)) - 1",
        "final-error window one record too long",
    ),
    Bug(
        "robustrack/io/outpath.py",
        "fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)",
        "fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)",
        "output lock shared instead of exclusive",
    ),
    Bug(
        "robustrack/config/scenario.py",
        'model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False)',
        'model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)',
        "NaN and inf accepted in scenario fields",
    ),
    # The square-root UKF's (issue 13).
    Bug(
        "robustrack/estimation/srukf.py",
        "below = (col[..., 1:] + sign * s[..., None] * x[..., 1:]) / c[..., None]",
        "below = (col[..., 1:] + s[..., None] * x[..., 1:]) / c[..., None]",
        "Cholesky downdate's subdiagonal rotated with the update's sign",
    ),
    Bug(
        "robustrack/estimation/srukf.py",
        "first = 1 if w.wc0_negative else 0",
        "first = 0",
        "a negative Wc0 point enters the QR as well as the downdate (so it drops out)",
    ),
    Bug(
        "robustrack/estimation/srukf.py",
        "C = matmul(xp.matrix_transpose((sig - x[..., None, :]) * wc[:, None]), dy)  # (..., n, m)",
        "C = matmul(xp.matrix_transpose((sig - x[..., None, :]) * wm[:, None]), dy)  # (..., n, m)",
        "Wm instead of Wc in the square-root update's cross-covariance (seen only with propagated sigma points)",
    ),
    # The n-link arm model's (issue 13); invisible to every n = 2 test.
    Bug(
        "robustrack/model/chain.py",
        "outboard[k] = outboard[k + 1] + m[k + 1]",
        "outboard[k] = m[k + 1]",
        "mass beyond a link counts only the next link",
    ),
    Bug(
        "robustrack/model/chain.py",
        "g[i, j] = bj * (lengths[..., i] / lengths[..., j - 1])",
        "g[i, j] = bj * (lengths[..., i] / lengths[..., j])",
        "coupling of non-adjacent links scaled by the wrong link length",
    ),
    Bug(
        "robustrack/model/chain.py",
        "            d = d - L[j, k] * U[j, k]",
        "            d = d - L[j, k] * L[j, k]",
        "L D L^T pivot computed without D",
    ),
    # The arm in the loop (issue 13): the 3-link pose task.
    Bug(
        "robustrack/model/control_law.py",
        "det = e(0, 0) * C[0][0] + e(0, 1) * C[0][1] + e(0, 2) * C[0][2]",
        "det = e(0, 0) * C[0][0] + e(0, 1) * C[0][1] - e(0, 2) * C[0][2]",
        "3x3 Jacobian's determinant with a wrong cofactor sign",
    ),
    Bug(
        "robustrack/model/reference.py",
        "out = p.theta0 + p.theta_amp * s, p.theta_amp * p.theta_nu * c, -p.theta_amp * p.theta_nu * p.theta_nu * s",
        "out = p.theta0 + p.theta_amp * s, p.theta_amp * c, -p.theta_amp * p.theta_nu * p.theta_nu * s",
        "orientation reference's rate missing its frequency",
    ),
    Bug(
        "robustrack/loop/metrics.py",
        '"track": _norm(rec["z_ref"][..., POSITION] - rec["z"][..., POSITION]),',
        '"track": _norm(rec["z_ref"] - rec["z"]),',
        "tracking error counts the pose's orientation [rad] as metres",
    ),
    Bug(
        "robustrack/estimation/ukf.py",
        "[d * f - e * e, c * e - b * f, b * e - c * d],",
        "[d * f - e * e, c * e - b * f, b * e + c * d],",
        "3x3 innovation covariance's adjugate with a wrong entry",
    ),
    Bug(
        "robustrack/model/sensors.py",
        "return arm.forward_kinematics(x[..., layout.q], p[..., layout.model_lengths])[..., ORIENTATION]",
        "return arm.forward_kinematics(x[..., layout.q], p[..., layout.model_lengths])[..., 1:2]",
        "orientation sensor measures y instead of theta",
    ),
    Bug(
        "robustrack/model/arm.py",
        "dw = chain.forward_dynamics(q, w, u, beta, lengths)",
        "dw = chain.forward_dynamics(q, w, 0.0 * u, beta, lengths)",
        "the chain's RK4 step ignores the torque",
    ),
    # The one driver loop and the record registry (issue 13 item 5).
    Bug(
        "robustrack/sim/driver.py",
        "if n + ahead < len(starts) and not stop:",
        "if n + ahead < len(starts):",
        "the next chunk launched also after every trial has failed",
    ),
    Bug(
        "robustrack/loop/records.py",
        '"full estimate covariance", "full_cov"),',
        '"full estimate covariance", "filter"),',
        "the full covariance P registered as returned by every filter run",
    ),
    # A repository that stands alone (issue 19 item 6).
    Bug(
        "robustrack/studies/reproduce.py",
        'DEPARTURES = "docs/equations.md#departures-from-the-printed-paper"',
        'DEPARTURES = "docs/equations.md#departures"',
        "the report's link to the departures table names a heading docs/equations.md does not have",
    ),
    # Discoverable names and files given to the wrong command (helper 'discover').
    Bug(
        "robustrack/config/scenario.py",
        'hint = f"; did you mean \'{close}\'?" if close else ""',
        'hint = ""',
        "the closest name dropped from every 'did you mean' hint",
    ),
    Bug(
        "robustrack/config/scenario.py",
        "node = get_args(node)[-1 if get_origin(node) is dict else 0]",
        "node = get_args(node)[0]",
        "the known fields under a mapping read from its key type, not its value type",
    ),
    Bug(
        "robustrack/config/fields.py",
        'lo = f"{side}{_number(v)}"',
        'lo = f"[{_number(v)}"',
        "every lower bound in the schema table shown as inclusive",
    ),
    Bug(
        "robustrack/config/scenario.py",
        'if "axes" in keys or (keys & set(SWEEP_ONLY_KEYS) and not keys & set(Scenario.model_fields)):',
        'if "axes" in keys and (keys & set(SWEEP_ONLY_KEYS) and not keys & set(Scenario.model_fields)):',
        "axes alone no longer make a sweep file (with a scenario section too it is read as neither)",
    ),
    Bug(
        "robustrack/loop/metrics.py",
        "if mean < lo:",
        "if mean <= hi:",
        "every NEES mean up to the band's top called underconfident",
    ),
    Bug(
        "robustrack/cli/synth_gain.py",
        "if len(cells) == 2:",
        "if len(cells) <= 3:",
        "a 3-link gain's 3x3 blocks on one line again",
    ),
    # Studies that resume and time left that is right (issue 19 item 3, problem 6).
    Bug(
        "robustrack/sim/eta.py",
        "if running >= self.workers:",
        "if running > self.workers:",
        "the time left lays out one task more than there are workers",
    ),
    Bug(
        "robustrack/studies/sweep.py",
        "prog.finished.append((i, _collect(",
        "prog.finished.append((0, _collect(",
        "the sweep reports every finished task as its first to the time left",
    ),
    Bug(
        "robustrack/studies/robust.py",
        "values[cached], failure[cached] = book.store.read(index[cached], X[cached])",
        "book.store.read(index[cached], X[cached])",
        "a resumed study does not read back the values its store holds",
    ),
    Bug(
        "robustrack/studies/robust.py",
        "book.record(index[g], X[g], values[g], failure[g],",
        "book.record(g, X[g], values[g], failure[g],",
        "a study writes a batch's points at the batch's own indices, not the study's",
    ),
    # Outputs that never collide or surprise, and the backend choice (issue 19 items 4 and 5).
    Bug(
        "robustrack/io/outnames.py",
        "rel = Path(*parts[inside[-1] + 1 :])",
        "rel = Path(parts[-1])",
        "default names drop the folders below configs/ (configs/robustness/x.yaml and configs/x.yaml collide)",
    ),
    Bug(
        "robustrack/io/outnames.py",
        'return stem.with_name(f"{stem.name}_{name}")',
        "return RESULTS / name",
        "a scenario's gain written to the paper's results/gain.yaml",
    ),
    Bug(
        "robustrack/sim/runner.py",
        "size = log_size_estimate_bytes(scenario) * TYPICAL_COMPRESSION",
        "size = log_size_estimate_bytes(scenario)",
        "the large-log warning compares the uncompressed size with the threshold",
    ),
    Bug(
        "robustrack/studies/reproduce.py",
        "if there and not force:",
        "if there and force:",
        "reproduce replaces an earlier reproduction without --force",
    ),
    Bug(
        "robustrack/cli/run.py",
        'show(f"log: {log_path}" + (f" ({fmt_bytes(size)})" if size is not None else ""))',
        'show(f"log: {log_path}")',
        "the final log line without the size written",
    ),
    Bug(
        "robustrack/sim/backend_costs.py",
        "once = m.jax_load_s if m.jax_load_s is not None else c.jax_load_s",
        "once = m.jax_compile_s if m.jax_compile_s is not None else c.jax_compile_s",
        "auto prices a cached JAX program as a compilation",
    ),
    Bug(
        "robustrack/sim/backend_costs.py",
        "return max(c.jax_step_floor_s, padded_trials(t, devices) * c.jax_trial_step_s)",
        "return max(c.jax_step_floor_s, t * c.jax_trial_step_s)",
        "auto prices JAX's steps for the trials asked, not the padded trials it computes",
    ),
    Bug(
        "robustrack/sim/backend_jax.py",
        'self.program.update(source="compiled" if new else "cache", cache_file=new[0] if new else None)',
        'self.program.update(source="cache" if new else "compiled", cache_file=new[0] if new else None)',
        "a compiled JAX program reported (and recorded) as loaded from the cache",
    ),
    # Cluster engines (issue 19 items 1 and 2; helper "slurm").
    Bug(
        "robustrack/sim/executor.py",
        "            signal.signal(signal.SIGINT, previous)",
        "            pass",
        "importing dask-jobqueue leaves its SIGINT handler in place of robustrack's",
    ),
    Bug(
        "robustrack/cli/sweep.py",
        "        prepare_cluster(cluster)",
        "        pass",
        "dask-jobqueue first imported in the work thread (issue 19's traceback)",
    ),
    Bug(
        "robustrack/sim/executor.py",
        'options["worker_extra_args"] = ["--host", LOOPBACK, "--dashboard-address", f"{LOOPBACK}:0"]',
        'options["worker_extra_args"] = ["--host", LOOPBACK]',
        "the workers' HTTP server listens on every address",
    ),
    Bug(
        "robustrack/studies/sweep.py",
        "        shutil.rmtree(st.path, ignore_errors=True)",
        "        pass",
        "an engine that fails leaves an empty store",
    ),
    Bug(
        "robustrack/sim/executor.py",
        '["squeue", "-h", "-j", ",".join(ids), "-o", "%i %T %r"]',
        '["squeue", "-h", "-j", ",".join(ids), "-o", "%i %T"]',
        "the timeout's line without the jobs' pending reasons",
    ),
    Bug(
        "robustrack/sim/executor.py",
        "                cluster.scale(jobs=jobs)",
        "                pass",
        "a lost worker job is not replaced",
    ),
    # Figures fit for a paper (issue 19, item 8).
    Bug(
        "robustrack/plot/figures.py",
        "fig.savefig(c.partial, format=fmt, dpi=dpi, metadata={key: MARKER})",
        "fig.savefig(c.partial, format=fmt, metadata={key: MARKER})",
        "a figure saved at matplotlib's default dpi (100), not --dpi",
    ),
    Bug("robustrack/plot/figures.py", "clear_legends(fig)", "None", "save_figure leaves legends where they cover data"),
    Bug(
        "robustrack/plot/legends.py",
        "if line.get_visible() and _line_hits(line, box):",
        "if False and line.get_visible() and _line_hits(line, box):",
        "a legend over a line does not count as covering data",
    ),
    Bug(
        "robustrack/plot/labels.py",
        'return CASES.get(name, name.replace("_", " "))',
        "return name",
        "a run's name in a title as its file's code name (both_sensors)",
    ),
    Bug(
        "robustrack/plot/sweep.py",
        'return labels.metric(name, var.attrs.get("units"))',
        "return f\"{name} [{var.attrs.get('units')}]\"",
        "a sweep figure's metric label as its code name (tracking_error_final_m [m])",
    ),
    Bug(
        "robustrack/plot/robust.py",
        'a.set_ylabel(labels.metric(report["metric"]))',
        'a.set_ylabel(report["metric"])',
        "the convergence figure's y axis as the metric's code name, without a unit",
    ),
    Bug(
        "robustrack/plot/figures.py",
        'a.legend(loc="upper left", bbox_to_anchor=(1.03, 1.0), borderaxespad=0.0)',
        'a.legend(loc="best")',
        "the end-effector path's legend inside the path's panel",
    ),
    Bug(
        "robustrack/cli/sweep.py",
        "        except (EngineError, interrupt.Interrupted):",
        "        except EngineError:",
        "Ctrl-C while the sweep waits for its engine leaves an empty store",
    ),
    Bug(
        "robustrack/cli/common.py",
        "        saved, console._width = console._width, max(console.width, TABLE_WIDTH, natural)",
        "        saved, console._width = console._width, max(console.width, TABLE_WIDTH)",
        "a table wider than the console printed at the console's width (its last cells cropped)",
    ),
    Bug(
        "robustrack/sim/executor.py",
        '            dashboard_address=f"127.0.0.1:{8787 if dashboard else 0}",',
        '            dashboard_address="127.0.0.1:8787" if dashboard else None,',
        "the local cluster's HTTP server on Dask's 8787 without --dashboard (None is Dask's default)",
    ),
    # Tests in minutes (issue 20): what the speed-ups changed.
    Bug(
        "robustrack/control/gain.py",
        "        X = (A + Bi @ K) @ S + a * S",
        "        X = (A + Bi @ K) @ S + 0 * a * S",
        "the polytopic certificate's compiled LMI ignores the decay it is re-solved at",
    ),
    Bug(
        "robustrack/plot/legends.py",
        "        if max([_place(leg, renderer) for leg in legends], default=KEPT) < RELAID:",
        "        if max([_place(leg, renderer) for leg in legends], default=KEPT) <= RELAID:",
        "clear_legends calls its layout final after a move that changes it (a legend beside its axes)",
    ),
    Bug(
        "robustrack/plot/legends.py",
        'beside = offset_copy(ax.transAxes, ax.get_figure(), x=gap_points, units="points")',
        "beside = offset_copy(ax.transAxes, ax.get_figure(), x=gap_points)",
        "a legend put beside its axes is gap inches away, not gap points",
    ),
    Bug(
        "robustrack/studies/reproduce.py",
        "        synth, synth_poles = gain.design(base, samples)",
        "        synth, synth_poles = gain.design(base)",
        "reproduce --samples leaves the synthesised gain at 10,000 samples",
    ),
    Bug(
        "robustrack/config/scenario.py",
        '            yield from _leaves(value, f"{path}.")',
        "            yield path, value",
        "an override's nested section replaces the whole section (its other fields back to their defaults)",
    ),
    Bug(
        "robustrack/studies/sweep.py",
        'spec.trials) if spec.seeds == "per_point" else [spec.seed] * len(combos)',
        "spec.trials)",
        "a sweep's 'seeds: common' ignored: every point its own seed",
    ),
    Bug(
        "robustrack/studies/sweep.py",
        '"spec": spec.model_dump(mode="json", exclude={"seeds"} if spec.seeds == "per_point" else None),',
        '"spec": spec.model_dump(mode="json"),',
        "the 'seeds' option in every sweep's fingerprint: stores written before it do not resume",
    ),
    Bug(
        "robustrack/config/uncertainty.py",
        '(("m", "kg"), ("r", "m"), ("I", "kgm2"))',
        '(("m", "kg"), ("I", "kgm2"), ("r", "m"))',
        "an arm's box point takes the inertias for the centres of mass in its base parameters",
    ),
    Bug(
        "robustrack/config/uncertainty.py",
        "return bool(np.all(np.linalg.eigvalsh(M)[..., 0] > 0.0))",
        "return bool(np.all(np.linalg.eigvalsh(M)[..., -1] > 0.0))",
        "the 3-link box check tests the largest eigenvalue of M, not the smallest",
    ),
    Bug(
        "robustrack/config/scenario.py",
        'if name == "orientation" and self.n != 3:',
        'if name == "orientation" and self.n == 3:',
        "orientation noise offered to the 2-link arm's box and refused to the 3-link arm's",
    ),
    Bug(
        "robustrack/config/scenario.py",
        "params = [p.mean(t) for p, t in zip(spec.param_priors, spec.nominal, strict=True)]",
        "params = [p.mean(t) for p, t in zip(spec.param_priors, self.true_params(), strict=True)]",
        "a prior's offset_pct resolved against uncertainty.at's truth, not the nominal arm",
    ),
    Bug(
        "robustrack/config/uncertainty.py",
        'return {n.partition("_")[0]: col[n] for n in noise_names(sc) if n in col}',
        'return {n.rpartition("_")[0]: col[n] for n in noise_names(sc) if n in col}',
        "a box point's sensor noise std keyed by the wrong name: every trial keeps the scenario's",
    ),
    Bug(
        "robustrack/estimation/ekf.py",
        "J_T = (Y[..., 1 : n + 1, :] - Y[..., n + 1 :, :]) / (2.0 * d[..., :, None])",
        "J_T = (Y[..., 1 : n + 1, :] - Y[..., n + 1 :, :]) / d[..., :, None]",
        "the EKF's central differences divided by the step, not twice the step",
    ),
    Bug(
        "robustrack/estimation/ekf.py",
        "return x_pred, symmetrise(matmul(matmul(F, P), xp.matrix_transpose(F)) + Q)",
        "return x_pred, symmetrise(matmul(matmul(F, P), xp.matrix_transpose(F)))",
        "the EKF's time update without the process noise Q",
    ),
    Bug(
        "robustrack/estimation/ekf.py",
        "P_new = matmul(matmul(IKH, P), xp.matrix_transpose(IKH)) + matmul(matmul(K, R), xp.matrix_transpose(K))",
        "P_new = matmul(matmul(IKH, P), xp.matrix_transpose(IKH))",
        "the EKF's Joseph update without its K R K^T term",
    ),
    Bug(
        "robustrack/estimation/estimator.py",
        'x, P, ok = ekf.update(s["x_hat"], s["P"], h, y, self.noise(y, std))',
        'x, P, ok = ekf.update(s["x_hat"], s["P"], h, y, _diag(namespace(y, std), std))',
        "the EKF's measurement noise R set to sigma instead of sigma^2",
    ),
    Bug(
        "robustrack/config/scenario.py",
        "nearest = np.clip(np.sum(ee * u, axis=-1), lo[2], hi[2])",
        "nearest = np.full(len(t), lo[2])",
        "the 3-link reach check tries the ends of L3's range only (its distance is convex in L3)",
    ),
    Bug(
        "robustrack/config/scenario.py",
        'off = [n for n in names if "_std_" in n and not getattr(self.sensors, n.partition("_")[0]).enabled]',
        "off: list[str] = []",
        "a box over the noise of a sensor that is off accepted: an axis that changes nothing",
    ),
    Bug(
        "robustrack/studies/robust.py",
        'if sc.spec().form != "paper":',
        "if sc.n_joints != 2:",
        "a 2-link arm section's worst case certified through the paper's plant section (its default lengths)",
    ),
    # The package by layer, the builders, the registries (issue 21 items 2 and 4).
    Bug(
        "robustrack/config/build.py",
        "out.append(make(float(std), sensor_every(sc, section.rate_hz), lay))",
        "out.append(make(float(std), 1, lay))",
        "every sensor built to measure at every step, whatever its rate",
    ),
    Bug(
        "robustrack/model/arm.py",
        'return TwoLink() if form == "paper" else Chain(n, "position" if n == 2 else "pose")',
        'return Chain(n, "position" if n == 2 else "pose")',
        "the paper's arm run on the generic chain, not its closed forms",
    ),
    Bug(
        "robustrack/config/scenario.py",
        "if data[section][name] == default:",
        "if data[section][name] != default:",
        "controller.kind written at its default: every sweep store of before stops resuming",
    ),
    Bug(
        "robustrack/control/controller.py",
        "return KINDS[kind](K, sin_min, dt, arm)",
        "return KINDS[kind](K, sin_min, dt)",
        "the registry builds every controller on the paper's 2-link arm",
    ),
    Bug(
        "robustrack/estimation/estimator.py",
        'x, S, sig, ok = srukf.predict(s["x_hat"], s["S"], f, noise.root, self.weights)',
        'x, S, sig, ok = srukf.predict(s["x_hat"], s["S"], f, noise.Q, self.weights)',
        "the square-root UKF's time update given Q for its root",
    ),
    Bug(
        "robustrack/cli/study.py",
        'attrs["fingerprint"] = study_store.fingerprint(kind, text, settings)',
        'attrs["fingerprint"] = study_store.fingerprint(kind, text, {})',
        "a study's fingerprint without its settings: a rerun with another budget resumes the old store",
    ),
    Bug(
        "robustrack/sim/system.py",
        "seeds = tuple(m.simulation.seed + k for m in members for k in range(m.simulation.trials))",
        "seeds = tuple(members[0].simulation.seed + k for m in members for k in range(m.simulation.trials))",
        "the composition root gives every member of a batch the first member's noise seeds",
    ),
    Bug(
        "robustrack/config/scenario.py",
        'out = {k: v for k, v in data.items() if k not in ("plant", "prior")}',
        'out = {k: v for k, v in data.items() if k not in ("plant",)}',
        "an arm scenario written back with the paper's prior section it replaces",
    ),
    # robustrack identify (issue 22).
    Bug(
        "robustrack/estimation/bound.py",
        "return symmetrise(matmul(matmul(A, B), xp.matrix_transpose(A)) + KRKt)",
        "return symmetrise(matmul(matmul(A, B), xp.matrix_transpose(A)))",
        "the bound's update without the Joseph form's K R K^T: below the information form's",
    ),
    Bug(
        "robustrack/studies/identify.py",
        "self.B = bound.predict(self.B, F[i], self.Q)",
        "self.B = bound.predict(self.B, F[i], 0.0 * self.Q)",
        "the bound without the process noise: the parameters' random walk left out",
    ),
    Bug(
        "robustrack/estimation/bound.py",
        "return info + matmul(xp.matrix_transpose(G), G / r[..., :, None])",
        "return info + matmul(xp.matrix_transpose(G), G)",
        "the measurements' information without the noise variances",
    ),
    Bug(
        "robustrack/studies/identify.py",
        "fired = {s.name: ~np.isnan(chunk[s.record][..., 0]) for s in p.sensors}",
        "fired = {s.name: np.isfinite(chunk[s.record][..., 0]) | True for s in p.sensors}",
        "the bound measures at every step, whatever the sensor's rate",
    ),
    Bug(
        "robustrack/estimation/bound.py",
        "seen = lam > RANK_TOL * top",
        "seen = lam > -RANK_TOL * top",
        "an unobservable direction counted as seen: joint encoders alone 'learn' L1 and L2",
    ),
    Bug(
        "robustrack/studies/excite.py",
        "return float(np.trace(S))",
        "return float(np.trace(B))",
        "the A criterion on the bound in its own units, not relative: kg m^2 and m weighed apart",
    ),
    Bug(
        "robustrack/model/reference.py",
        "dw = -30.0 * s * s * (1.0 - s) * (1.0 - s) / tau",
        "dw = 30.0 * s * s * (1.0 - s) * (1.0 - s) / tau",
        "the exciting path's window with the wrong sign in its rate: the reference's velocity off in the taper",
    ),
    Bug(
        "robustrack/studies/excite.py",
        "fits = peaks.torque <= limits.torque_Nm and peaks.rate <= limits.rate_rad_s",
        "fits = peaks.rate <= limits.rate_rad_s",
        "excite ignores the torque limit",
    ),
    Bug(
        "robustrack/model/reference.py",
        "ddw = -60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / (tau * tau)",
        "ddw = -60.0 * s * (1.0 - s) * (2.0 * s - 1.0) / (tau * tau)",
        "the exciting path's window with the wrong sign in its acceleration: the reference's acceleration off",
    ),
    Bug(
        "robustrack/studies/calibrate.py",
        "low, high = (mid, high) if _too_little(mid, target) else (low, mid)",
        "low, high = (low, mid) if _too_little(mid, target) else (mid, high)",
        "calibrate bisects away from the crossing: the walk it writes is not the consistent one",
    ),
    Bug(
        "robustrack/cli/identify.py",
        'return sc.with_overrides(filter={"kind": kind})',
        "return sc",
        "identify --filter ignored: every estimator reported as the scenario's",
    ),
    Bug(
        "robustrack/cli/excite.py",
        "sc = overridden(load(scenario), scenario, trials=trials)",
        "sc = load(scenario)",
        "excite --trials ignored: the design scored on the scenario's one trial",
    ),
    Bug(
        "robustrack/studies/calibrate.py",
        "return min(finite, key=lambda p: (not _inside(p, band), abs(p.nees - target)))",
        "return min(finite, key=lambda p: abs(math.log(p.nees / target)))",
        "calibrate keeps the run nearest the target in ratio, outside the skewed band, over one inside it",
    ),
    Bug(
        "robustrack/config/scenario.py",
        "return (r_min <= np.abs(L[:, 0] - L[:, 1])) | (r_max >= L[:, 0] + L[:, 1]), r_min, r_max",
        "return (r_min <= np.abs(L[:, 0] - L[:, 1])), r_min, r_max",
        "a sampled arm too short for the path's outer radius counted as one that can follow it",
    ),
    Bug(
        "robustrack/cli/run.py",
        "for warning in (large_log_warning(sc, log_path), unreachable_note(sc)):",
        "for warning in (large_log_warning(sc, log_path),):",
        "run says nothing of the sampled arms that cannot follow the path: their trials just fail",
    ),
    Bug(
        "robustrack/sim/backend_costs.py",
        "return size + 16 if size % ALIASING == 0 else size",
        "return size",
        "a JAX block of a multiple of 512 trials per device (rows 4 KB apart alias in L1: 30 % slower)",
    ),
    Bug(
        "robustrack/sim/backend_jax.py",
        "nees_sum, good = (sum(np.asarray(p[1][j])[:S_real].sum(axis=-1) for p in parts) for j in (0, 1))",
        "nees_sum, good = (sum(np.asarray(p[1][j])[:S_real, 0] for p in parts) for j in (0, 1))",
        "the batch's NEES per record summed over the first device's trials only: its in-band count wrong",
    ),
    Bug(
        "robustrack/sim/backend_jax.py",
        "real = np.arange(Tp) < T",
        "real = np.arange(Tp) <= T",
        "a JAX padding trial counted in the batch's NEES: no record has every trial's, the in-band fraction lost",
    ),
    Bug(
        "robustrack/sim/backend_jax.py",
        "return write(bufs) if st == 1 else jax.lax.cond(k % st == 0, write, lambda b: b, bufs)",
        "return write(bufs) if st == 1 else jax.lax.cond(k % st == 1, write, lambda b: b, bufs)",
        "JAX at a log's stride keeps the records after its multiples: the log one record late",
    ),
    Bug(
        "robustrack/io/log.py",
        'idx = chunk["k"] if "k" in chunk else np.arange(start, start + chunk["t"].shape[0])',
        'idx = np.arange(start, start + chunk["t"].shape[0])',
        "the log reads a strided chunk as consecutive records: a JAX log keeps every 7th of the 7th records",
    ),
    Bug(
        "robustrack/sim/backend_jax.py",
        "real = slice(i * B, min((i + 1) * B, self.T))",
        "real = slice(0, min(B, self.T))",
        "every JAX block drawn block 0's trials' noise: blocks after the first see other measurements than numpy",
    ),
    Bug(
        "robustrack/sim/backend_jax.py",
        'failed = np.concatenate([np.asarray(c["failure"]) for c in self.last.carries])[: self.T] != 0',
        'failed = np.concatenate([np.asarray(c["failure"]) for c in self.carries])[: self.T] != 0',
        "JAX reads the failures of the chunk in flight, one ahead: the run stops a chunk early, its last failures lost",
    ),
    Bug(
        "robustrack/sim/backend_jax.py",
        "corrupt[j, :n_real] = self.corrupt_at[c0 + j][real]",
        "corrupt[j, :n_real] = self.corrupt_at[c0 + j][:n_real]",
        "every JAX block given block 0's injected faults: a fault in a later block lands on another trial",
    ),
    Bug(
        "robustrack/config/scenario.py",
        "return min(chunk_steps, max(MIN_CHUNK_STEPS, CHUNK_TRIAL_STEPS // max(trials, 1)))",
        "return chunk_steps",
        "numpy's chunks as long for 100,000 trials as for 1000: a chunk's records grow with the trials",
    ),
    Bug(
        "robustrack/config/scenario.py",
        "records = 8 * 3 * per_record * chunk_steps_for(sim.trials) * sim.trials",
        "records = 8 * 3 * per_record * CHUNK_STEPS * sim.trials",
        "the memory estimate counts a full chunk of records per trial for numpy: 100,000 trials refused",
    ),
    Bug(
        "robustrack/config/scenario.py",
        "noise = 8 * 2 * steps * noise_dims * sim.trials  # two chunks of every sensor's noise",
        "noise = 8 * steps * noise_dims * sim.trials  # two chunks of every sensor's noise",
        "JAX's memory estimate counts one chunk of noise, not the two in flight: below the peak at 100,000 trials",
    ),
    Bug(
        "robustrack/sim/backend_jax.py",
        "            self.want_records,\n",
        "",
        "the process's table of JAX programs keyed without whether records leave the devices: a log gets none",
    ),
    Bug(
        "robustrack/core/primitives.py",
        "v = v - xp.sum(below * below[..., :1, :], axis=-1)",
        "v = v + xp.sum(below * below[..., :1, :], axis=-1)",
        "the column-by-column Cholesky adds the earlier columns' products instead of subtracting them",
    ),
    Bug(
        "robustrack/sim/backend_jax.py",
        'jax.config.update("jax_persistent_cache_enable_xla_caches", "none")',
        "pass",
        "JAX's default XLA caches: the cache folder's path in every program's key, a moved cache never hit",
    ),
    Bug(
        "robustrack/loop/metrics.py",
        "lo, hi = 2.0 * special.gammaincinv(dof / 2.0,",
        "lo, hi = 2.0 * special.gammaincinv(dof / 1.0,",
        "the NEES band's chi-square quantiles with the degrees of freedom not halved in the incomplete gamma",
    ),
    Bug(
        "robustrack/sim/backend_jax.py",
        'x["k"] = k0 + i',
        'x["k"] = k0 + i + 1',
        "the JAX step's record number from the loop's counter one ahead of the chunk's first record",
    ),
    Bug(
        "robustrack/control/gain.py",
        "rows = tuple(int(i) for i in active)",
        "rows = ()",
        "the output scaling's compiled LMIs keyed without their active set: a grown set re-solves the first one",
    ),
    Bug(
        "robustrack/sim/backend_jax.py",
        "jax.eval_shape(step, p, trial_b",
        "jax.eval_shape(self.step_once, p, trial_b",
        "the JAX chunk's buffer shapes from a trace of its own: the step traced twice for each program",
    ),
    Bug(
        "robustrack/sim/simulate.py",
        "rng.standard_normal(out=rows[:steps])",
        "rng.standard_normal(out=rows[-steps:])",
        "a chunk shorter than the JAX block's buffer drawn into its last rows, not its first",
    ),
    Bug(
        "robustrack/sim/backend_jax.py",
        "out[closed_loop.noise_key(name)] = self.shard(np.moveaxis(buf, 0, -1))  # (S, dim, B)",
        "out[closed_loop.noise_key(name)] = self.shard(np.reshape(buf, (S, -1, B)))  # (S, dim, B)",
        "the JAX block's noise buffer (B, S, dim) reshaped to (S, dim, B) instead of transposed",
    ),
    Bug(
        "robustrack/core/primitives.py",
        'if _elementwise("weighted_cov", xp) and dev.shape[-1] <= COV_ELEMENTWISE_MAX:',
        'if _elementwise("weighted_cov", xp):',
        "the covariance elementwise at any size where the table asks for it (the 3-link arm's 14 states unrolled)",
    ),
    Bug(
        "robustrack/core/primitives.py",
        'if _elementwise("weighted_cov", xp) and dev.shape[-1] <= COV_ELEMENTWISE_MAX:',
        'if _elementwise("weighted_cov", xp) and dev.shape[-1] < COV_ELEMENTWISE_MAX:',
        "the covariance's elementwise limit exclusive: a covariance of exactly the limit's size a product",
    ),
    Bug(
        "robustrack/sim/system.py",
        "acc.set_truth(self.trial.truth)",
        "pass",
        "a system's metrics made without its trials' truth (no tracking or estimation errors against it)",
    ),
]


#: A row of docs/testing.md's bug table: its number and the first test id in its "caught by" cell.
TABLE_ROW = re.compile(r"^\| (\d+) \|.*\| (test_\w+\.py::\w+(?:\[[^\]]*\])?)[^|]*\|$", re.MULTILINE)


def table_catchers() -> dict[int, str]:
    """Bug number -> the test docs/testing.md says caught it (``tests/test_x.py::test_y[param]``)."""
    text = (ROOT / "docs" / "testing.md").read_text()
    return {int(n): f"tests/{test}" for n, test in TABLE_ROW.findall(text)}


def _pytest(args: list[str], env: dict[str, str]) -> str | None:
    """Run pytest -x with ``args``; the first failing test's id, or None when everything passed."""
    res = subprocess.run(
        [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    failed = re.findall(r"^(?:FAILED|ERROR) (.+?)(?: - .*)?$", res.stdout, flags=re.MULTILINE)
    return failed[0] if failed else None


def run_one(
    bug: Bug, env: dict[str, str], extra: list[str], tests: list[str] | None = None, first: str | None = None
) -> tuple[str, float]:
    """Apply ``bug``, run ``first`` (if given) then pytest -x, restore; return (failing test or 'NOT CAUGHT', s)."""
    path = ROOT / bug.file
    original = path.read_text()
    if original.count(bug.line) != 1:
        return f"line not found exactly once in {bug.file}", 0.0
    t0 = time.perf_counter()
    try:
        path.write_text(original.replace(bug.line, bug.replacement))
        if first is not None and _pytest(["-n", "0", first, *extra], env) is not None:
            return first.removeprefix("tests/"), time.perf_counter() - t0
        # The unit and loop tests first, the end-to-end CLI tests last: the first failure names the closest test
        # (in serial; on every core, -n auto, the first to fail of those running).
        files = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "tests").glob("test_*.py"))
        last = [f for f in files if f.endswith(("test_cli_faults.py", "test_reproduce.py"))]
        caught = _pytest([*(tests or [f for f in files if f not in last] + last), *extra], env)
    finally:
        path.write_text(original)
    stale = " (not the table's test)" if first is not None and caught is not None else ""
    return (caught.removeprefix("tests/") + stale if caught else "NOT CAUGHT"), time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", type=int, nargs="*", help="1-based numbers of the bugs to apply")
    ap.add_argument("--no-jax", action="store_true", help="skip the tests that need JAX, as without the jax extra")
    ap.add_argument("--tests", nargs="*", help="test files to run (default: all, the CLI ones last)")
    ap.add_argument("--table-first", action="store_true", help="try the test docs/testing.md names before the suite")
    args = ap.parse_args()
    catchers = table_catchers() if args.table_first else {}
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    extra = ["-k", "not jax"] if args.no_jax else []
    chosen = [(i, b) for i, b in enumerate(BUGS, 1) if not args.only or i in args.only]
    missed = 0
    print(f"{'#':>2}  {'bug':58s}  {'caught by':70s}  {'s':>5s}")
    for i, bug in chosen:
        caught, seconds = run_one(bug, env, extra, args.tests, catchers.get(i))
        missed += caught == "NOT CAUGHT"
        print(f"{i:2d}  {bug.what:58s}  {caught:70s}  {seconds:5.0f}", flush=True)
    sys.exit(1 if missed else 0)


if __name__ == "__main__":
    main()
