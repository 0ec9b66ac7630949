"""``robustrack synth-gain``: the robust gain K from LMI (15), or a K's certificate, and its pole cloud."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer
from rich import box
from rich.table import Table

from robustrack.cli.common import EXIT_FAILED, check_seed, emit, err_console, fail, fmt_number, guarded, load, show
from robustrack.config.scenario import Scenario
from robustrack.core import interrupt
from robustrack.io import jsonout, outnames
from robustrack.io.outpath import printable


def _gain_table(report: dict[str, Any]) -> Table:
    import numpy as np

    from robustrack.model import control_law as control

    p, paper = report["poles"], report.get("paper")
    has_paper = paper is not None  # the paper's numbers exist for its 2-link arm only
    cert = report["certificate"]
    table = Table(title=f"gain ({report['method']['kind']}): K = [K2 K1 K0]", box=box.SIMPLE_HEAD, pad_edge=False)
    table.add_column("quantity", overflow="fold")
    table.add_column("this K", justify="right", overflow="fold")
    table.add_column("paper" if paper else "paper's K2, K1, K0", justify="right", overflow="fold")
    K = np.asarray(report["K"])
    m = K.shape[0]
    Kp = control.paper_gain(m)
    for b, name in enumerate(("K2", "K1", "K0")):
        blk = K[:, m * b : m * (b + 1)]
        table.add_row(
            f"{name} (one row per line)" if m != 2 else f"{name} (k11 k12 k21 k22)",
            _block_text(blk, "{:.4f}"),
            _block_text(Kp[:, m * b : m * (b + 1)], "{:.4g}"),
        )
    table.add_row(
        "LMI (15) certificate",
        f"{'feasible' if cert['feasible'] else 'NOT feasible'}, margin {fmt_number(cert['margin'])}",
        "feasible" if has_paper else "",
    )
    if "max_certified_decay" in cert:
        table.add_row("max certified decay [1/s]", fmt_number(cert["max_certified_decay"]), "")
    paper = paper or {"slowest": None, "fastest": None, "min_damping": None, "nominal": []}
    table.add_row("slowest pole [1/s]", fmt_number(p["slowest"]), fmt_number(paper["slowest"]))
    table.add_row("fastest pole [1/s]", fmt_number(p["fastest"]), fmt_number(paper["fastest"]))
    table.add_row("min damping [-]", fmt_number(p["min_damping"]), fmt_number(paper["min_damping"]))
    table.add_row("samples stable", f"{100 * p['stable_fraction']:.2f} %", "100 %" if has_paper else "")
    nominal = sorted({round(re, 4) for re, _ in p["nominal"]})
    table.add_row(
        "nominal poles (real parts)",
        ", ".join(f"{v:.4g}" for v in nominal),
        ", ".join(f"{v:.4g}" for v in paper["nominal"]),
    )
    if "poles_random_q1" in report:
        q = report["poles_random_q1"]
        table.add_row(
            "at random q1: slowest / min damping", f"{fmt_number(q['slowest'])} / {fmt_number(q['min_damping'])}", ""
        )
    c = report["cover"]
    table.add_row(
        "cover",
        f"{c['method']}: coverage {c['coverage']:.4f}, sigma_min ratio {c['singular_margin']:.3f}",
        "not stated" if has_paper else "",
    )
    return table


def _block_text(block: Any, fmt: str) -> str:
    """A gain block (m, m) for a table cell: a 2x2 on one line (k11 k12 k21 k22); larger ones one row per line,
    the numbers right-aligned in columns (a 3x3 on one line wraps its rows into each other)."""
    cells = [[fmt.format(v) for v in row] for row in block.tolist()]
    if len(cells) == 2:
        return " ".join(c for row in cells for c in row)
    width = max(len(c) for row in cells for c in row)
    return "\n".join(" ".join(c.rjust(width) for c in row) for row in cells)


def _check_gain_options(
    samples: int,
    seed: int,
    decay: float,
    max_pole: float | None,
    min_damping: float | None,
    objective: str,
    structure: str,
) -> None:
    if objective not in ("min-gain", "feasibility"):
        fail(f"--objective: '{objective}' is not one of min-gain, feasibility")
    if structure not in ("isotropic", "full"):
        fail(f"--structure: '{structure}' is not one of isotropic, full")
    if not 10 <= samples <= 1_000_000:
        fail(f"--samples: {samples} is outside 10 .. 1000000 (10 or more span a hull in 4 dimensions)")
    check_seed(seed)
    if not (math.isfinite(decay) and 0.0 <= decay <= 10.0):
        fail(f"--decay: {decay} must be a number in 0 .. 10 [1/s] (a decay rate: A + B K + decay I stable)")
    if max_pole is not None and not (math.isfinite(max_pole) and 0.0 < max_pole <= 1e4):
        fail(f"--max-pole: {max_pole} must be a number in (0, 10000] [1/s]")
    if max_pole is not None and max_pole <= decay:
        fail(f"--max-pole: {max_pole} must exceed --decay {decay} (no pole can lie in that region)")
    if min_damping is not None and not (math.isfinite(min_damping) and 0.0 < min_damping < 1.0):
        fail(f"--min-damping: {min_damping} must be a damping ratio strictly between 0 and 1")


def _check_out(check: str | None, out: Path | None, scenario: Path | None) -> Path:
    """The gain file to write: --out, else :func:`robustrack.io.outnames.gain_path` (--check never the synthesis's)."""
    from robustrack.io.log import is_gain_file

    if out is not None:
        return out
    default = outnames.gain_path(scenario, check)
    if check is None:
        return default
    if default.is_file() and is_gain_file(default) and "kind: synthesised" in default.read_text(errors="replace"):
        fail(f"{default} holds a synthesised gain; --check does not replace it unless --out names it")
    return default


#: The options whose help does not fit on the line of their parameter.
GainOut = Annotated[
    Path | None,
    typer.Option(
        "--out",
        help="gain file to write (YAML); the pole cloud goes beside it [default: results/gain.yaml; with "
        "--check: results/paper_gain.yaml or results/<FILE>_check.yaml; for a SCENARIO the same names after "
        "'<SCENARIO>_', e.g. results/three_link_gain.yaml for configs/three_link.yaml]",
    ),
]
Decay = Annotated[
    float | None,
    typer.Option(
        help="decay rate alpha: A + B K + alpha I stable, 0 .. 10 [1/s] [default: 0.25; 0.1 for an arm section]"
    ),
]
Polytopic = Annotated[
    bool, typer.Option("--polytopic/--norm-bounded", help="common S over the hull vertices, or LMI (15)'s cover")
]
BoxPct = Annotated[
    float | None,
    typer.Option(
        help="estimates uniform in the true parameters +- this many percent, 0 < PCT < 100 [default: the "
        "prior mean +- prior std]"
    ),
]
AllowUncertified = Annotated[
    bool,
    typer.Option(
        "--allow-uncertified", help="write the gain file even when LMI (15) does not certify K or a sample is unstable"
    ),
]


@dataclass(frozen=True)
class GainArgs:
    """synth-gain's options (the command's parameters of the same names)."""

    scenario: Path | None
    out: Path | None
    samples: int
    seed: int
    decay: float | None
    objective: str
    structure: str
    polytopic: bool
    max_pole: float | None
    min_damping: float | None
    check: str | None
    box_pct: float | None
    allow_uncertified: bool


def synth_gain(
    scenario: Annotated[Path | None, typer.Argument(help="scenario YAML (its priors set the ranges)")] = None,
    out: GainOut = None,
    samples: Annotated[int, typer.Option(help="Monte Carlo samples of the uncertain input matrix, 10 .. 1e6")] = 10_000,
    seed: Annotated[int, typer.Option(help="seed of the samples")] = 0,
    decay: Decay = None,
    objective: Annotated[str, typer.Option(help="min-gain or feasibility")] = "min-gain",
    structure: Annotated[str, typer.Option(help="isotropic (2x2 blocks multiples of I) or full")] = "isotropic",
    polytopic: Polytopic = True,
    max_pole: Annotated[float | None, typer.Option(help="pole-magnitude bound |s| < r [1/s]")] = None,
    min_damping: Annotated[float | None, typer.Option(help="damping-sector bound zeta, 0 < zeta < 1 [-]")] = None,
    check: Annotated[str | None, typer.Option(help="only certify a K: 'paper' or a gain FILE")] = None,
    box_pct: BoxPct = None,
    allow_uncertified: AllowUncertified = False,
    json_out: Annotated[bool, typer.Option("--json", help="print the report as JSON on stdout, nothing else")] = False,
) -> None:
    """Synthesise the robust gain K from LMI (15), or certify one, with the Monte Carlo pole cloud (Fig. 2).

    A gain file is written only for a K that LMI (15) certifies and that
    stabilises every sample (exit 1 otherwise, unless --allow-uncertified).

    Examples:

      robustrack synth-gain                         # default: min-gain, decay 0.25, polytopic

      robustrack synth-gain --check paper           # certify the paper's K -> results/paper_gain.yaml

      robustrack synth-gain --norm-bounded --decay 0.2 --out results/nb.yaml
    """
    args = GainArgs(
        scenario, out, samples, seed, decay, objective, structure, polytopic, max_pole, min_damping, check, box_pct,
        allow_uncertified,
    )  # fmt: skip
    if decay is not None:
        _check_gain_options(samples, seed, decay, max_pole, min_damping, objective, structure)
    if out is not None and out.suffix not in (".yaml", ".yml"):
        fail(f"--out: {printable(out)}: a gain file is YAML; give a name ending in .yaml (the pole cloud goes beside)")
    written: list[Path] = []
    paths: dict[str, Path] = {}
    report = guarded(lambda: _synthesise(args, written, paths), lambda: _interrupted(written, paths))
    _print_gain(report, paths, json_out)
    if interrupt.requested():
        interrupt.hard_exit()


def _synthesise(args: GainArgs, written: list[Path], paths: dict[str, Path]) -> dict[str, Any]:
    """The command's work: check the outputs, design or certify K, write the pole cloud and the gain file
    (appended to ``written`` as each is complete; ``paths`` gets their names first). Runs in the work thread, so
    that everything slow (cvxpy's import, the synthesis) sees a signal at once."""
    from robustrack.control import gain
    from robustrack.io.log import is_gain_file, is_log, write_gain_file, write_pole_cloud
    from robustrack.io.outpath import check as check_path

    sc = load(args.scenario)
    form = sc.spec().form
    decay = args.decay if args.decay is not None else (gain.CHAIN_DECAY if form == "chain" else 0.25)
    _check_gain_options(args.samples, args.seed, decay, args.max_pole, args.min_damping, args.objective, args.structure)
    if args.box_pct is not None and not (math.isfinite(args.box_pct) and 0.0 < args.box_pct < 100.0):
        fail(f"--box-pct: {args.box_pct} must be a percentage strictly between 0 and 100")
    given = _given_gain(args.check, 3 if sc.n_joints == 3 else 2)
    gain_path = paths["out"] = _check_out(args.check, args.out, args.scenario)
    poles_path = paths["poles"] = gain_path.with_name(gain_path.stem + ".poles.h5")
    # Both outputs checked before the synthesis; written (locked partial, rename) only when certified.
    check_path(gain_path, is_gain_file, "gain file")
    check_path(poles_path, is_log, "pole-cloud file")
    report, poles = _design(sc, args, decay, given)
    report["pole_cloud_file"] = poles_path.name
    write_pole_cloud(poles_path, poles, report)
    written.append(poles_path)
    write_gain_file(gain_path, report)
    written.append(gain_path)
    return report


def _given_gain(check: str | None, n_task: int) -> Any:
    """The K that --check names (``paper`` or a gain file), (n_task, 3 n_task); None to synthesise one."""
    import numpy as np

    from robustrack.config.scenario import load_gain_file
    from robustrack.model import control_law as control

    if check is None:
        return None
    if check == "paper":
        return control.paper_gain(n_task)
    try:
        return np.asarray(load_gain_file(Path(check))["K"])
    except ValueError as exc:
        fail(f"--check: {exc}")
        raise  # unreachable


def _design(sc: Scenario, args: GainArgs, decay: float, given: Any) -> tuple[dict[str, Any], Any]:
    """The design (or a given K's certificate) for the scenario's arm, and its pole cloud; exit 1 when the
    cover or the LMI fails, or (without --allow-uncertified) when K is not certified."""
    from robustrack.control import gain

    opts = gain.SynthesisOptions(
        objective=args.objective,  # type: ignore[arg-type]
        decay=decay,
        structure=args.structure,  # type: ignore[arg-type]
        polytopic=args.polytopic,
        max_pole_magnitude=args.max_pole,
        min_damping=args.min_damping,
    )
    n_task = 3 if sc.n_joints == 3 else 2
    if given is not None and given.shape != (n_task, 3 * n_task):  # once the output paths are checked
        fail(f"--check: K is {given.shape[0]}x{given.shape[1]}; this arm needs {n_task}x{3 * n_task}")
    design = gain.design if sc.spec().form == "paper" else gain.design_for_scenario_arm
    try:
        report, poles = design(sc, args.samples, args.seed, opts, given_K=given, box_pct=args.box_pct)
    except gain.CoverError as exc:
        fail(f"uncertainty cover: {exc}", code=EXIT_FAILED)
    except gain.LMIError as exc:
        fail(f"{exc} No gain file was written.", code=EXIT_FAILED)
    if args.check is not None:
        report["method"]["source"] = args.check
    reason = gain.uncertified_reason(report)
    report["certified"], report["uncertified_reason"] = reason is None, reason
    if reason is not None and not args.allow_uncertified:
        fail(f"{reason}; no gain file was written (--allow-uncertified writes it anyway)", code=EXIT_FAILED)
    return report, poles


def _interrupted(written: list[Path], paths: dict[str, Path]) -> str:
    if not written:
        return "interrupted: no gain file written"
    done = ", ".join(map(str, written))
    return f"interrupted: written {done}" + ("" if paths.get("out") in written else "; no gain file")


def _print_gain(report: dict[str, Any], paths: dict[str, Path], json_out: bool) -> None:
    if json_out:
        emit(jsonout.dumps(report, indent=2) + "\n")
    else:
        show(_gain_table(report))
        show(
            f"sampling + synthesis {report['time_s']['sampling_and_synthesis']:.2f} s, total "
            f"{report['time_s']['total']:.2f} s; gain file {paths['out']}; pole cloud {paths['poles']}"
        )
    if not report["certified"]:
        err_console.print(f"warning: {report['uncertified_reason']} (written because of --allow-uncertified)")
