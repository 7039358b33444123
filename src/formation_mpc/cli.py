"""Command-line interface: `formation-mpc SUBCOMMAND ...`.

Each subcommand is one `_add_<name>` function that declares its parser and one `_cmd_<name>` function that
runs it and returns the exit code. Exit codes: 0 success; 2 bad usage or bad input
(`errors.UsageError`: one line on stderr, no traceback); 1 a failure while running (`errors.RunError` or an
`OSError` such as a full disk: one line), or a bug (its traceback and a request to report it); 130 Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from formation_mpc import __version__
from formation_mpc.errors import UsageError

Handler = Callable[[argparse.Namespace], int]


class _HelpFormatter(argparse.HelpFormatter):
    """Wraps descriptions as usual but keeps an epilog of examples line by line."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        if text.startswith("examples:"):
            return text
        return super()._fill_text(text, width, indent)


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line: `PROG: error: MESSAGE (see PROG --help)`; descriptions
    and the examples of `epilog` keep their line breaks."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def examples(*lines: str) -> str:
    """The epilog of a subcommand's help: its examples, one command per line."""
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)


def _require_extra(module: str, extra: str, what: str) -> None:
    """Raise a one-line UsageError naming the extra to install if module cannot be imported."""
    import importlib.util

    if importlib.util.find_spec(module) is None:
        raise UsageError(f"{what} needs the '{extra}' extra: pip install 'formation-mpc[{extra}]'")


# --- argument types: each raises ArgumentTypeError, which argparse turns into a one-line error -----------


def _number(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return x


def finite_float(text: str) -> float:
    """A finite float."""
    return _number(text)


def positive_float(text: str) -> float:
    """A finite float > 0."""
    x = _number(text)
    if x <= 0.0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return x


def probability(text: str) -> float:
    """A float in [0, 1)."""
    x = _number(text)
    if not 0.0 <= x < 1.0:
        raise argparse.ArgumentTypeError(f"must be a probability in [0, 1), got {text!r}")
    return x


def port(text: str) -> int:
    """A TCP port number in 1..65535."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 1 <= n <= 65535:
        raise argparse.ArgumentTypeError(f"must be a TCP port in 1..65535, got {text!r}")
    return n


def port_list(text: str) -> list[int]:
    """Comma-separated TCP ports (may be empty)."""
    return [port(p.strip()) for p in text.split(",") if p.strip()]


def n_starts(text: str) -> int:
    """An integer in 2..100000 (starts of the heading analysis: each is integrated)."""
    n = count_at_least_2(text)
    if n > 100_000:
        raise argparse.ArgumentTypeError(f"must be at most 100000, got {text!r}")
    return n


def count_at_least_0(text: str) -> int:
    """An integer ≥ 0."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be an integer ≥ 0, got {text!r}")
    return n


def lease_ms(text: str) -> int:
    """A Zenoh link lease in milliseconds, 100..60000."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer number of milliseconds, got {text!r}") from None
    if not 100 <= n <= 60_000:
        raise argparse.ArgumentTypeError(f"must be 100..60000 ms, got {text!r}")
    return n


def count_at_least_2(text: str) -> int:
    """An integer ≥ 2."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if n < 2:
        raise argparse.ArgumentTypeError(f"must be an integer ≥ 2, got {text!r}")
    return n


# --- analyze heading ------------------------------------------------------------------------------------


def _add_analyze(sub: Any) -> None:
    p = sub.add_parser("analyze", help="analyses of the paper's results", description="Analyses of the paper.",
                       epilog=examples("formation-mpc analyze heading --v-fd 0.5 --eps 0.1 --omega-fd 5"))  # fmt: skip
    which = p.add_subparsers(dest="analysis", metavar="ANALYSIS", parser_class=_Parser, required=True)
    hp = which.add_parser(
        "heading",
        help="heading-error analysis of Theorem II.3 (Fig. 2)",
        description="Heading error e = ψ_f − ψ_fd once ε-tracking holds: ė = −(v_fd/ε) sin e − ω_fd (1 − cos e), "
        "V = 1 − cos e. Prints the unstable equilibrium e*, the interval where V̇ ≤ 0 and convergence times.",
        epilog=examples(
            "formation-mpc analyze heading --v-fd 0.5 --eps 0.1 --omega-fd 5             # the paper's Fig. 2, left",
            "formation-mpc analyze heading --v-fd 0.5 --eps 0.1 --omega-fd 100 --out fig2  # right panel, figures",
            "formation-mpc analyze heading --v-fd 0.5 --eps 0.1 --omega-fd 5 --json",
        ),
    )
    hp.add_argument("--v-fd", type=positive_float, required=True, help="desired speed v_fd [m/s], > 0")
    hp.add_argument("--eps", type=positive_float, required=True, help="ε-point distance [m], > 0")
    hp.add_argument("--omega-fd", type=finite_float, required=True, help="desired turn rate ω_fd [rad/s]")
    hp.add_argument("--n-e0", type=n_starts, default=361, help="initial errors on [−π, π], 2..100000 (default 361)")
    hp.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    hp.add_argument("--out", type=Path, help="directory to write the figures and heading.json into")
    _add_figure_format(hp)
    hp.set_defaults(func=_cmd_analyze_heading)


def _cmd_analyze_heading(args: argparse.Namespace) -> int:
    from formation_mpc.analysis import analyze_heading

    if args.out is not None:
        from formation_mpc.inputs import check_output_dir

        check_output_dir(args.out)
    result = analyze_heading(args.v_fd, args.eps, args.omega_fd, n_e0=args.n_e0)
    summary = result.to_dict()
    if args.out is not None:
        from formation_mpc.viz import save_figure
        from formation_mpc.viz.heading import convergence_figure, lyapunov_figure

        out: Path = args.out
        files = [
            save_figure(lyapunov_figure(result), out / f"heading_lyapunov.{args.format}", dpi=args.dpi),
            save_figure(convergence_figure(result), out / f"heading_convergence.{args.format}", dpi=args.dpi),
        ]
        summary["figures"] = [str(f) for f in files]
        (out / "heading.json").write_text(json.dumps(summary, indent=1) + "\n")
        summary["json"] = str(out / "heading.json")
    if args.json:
        print(json.dumps(summary))
        return 0
    lo, hi = result.vdot_nonpositive_interval
    nlo, nhi = result.vdot_nonpositive_interval_numeric
    times = result.convergence_time_s
    finite = times[~(times == math.inf)]
    print(
        f"heading error e = psi_f - psi_fd with v_fd = {result.v_fd:g} m/s, eps = {result.eps:g} m, "
        f"omega_fd = {result.omega_fd:g} rad/s"
    )
    print(f"stable equilibrium    e  = 0 (rate v_fd/eps = {result.rate:g} 1/s)")
    print(f"unstable equilibrium  e* = {result.unstable_equilibrium:.9f} rad")
    left, right = ("[", ")") if result.omega_fd > 0 else ("(", "]") if result.omega_fd < 0 else ("[", "]")
    print(f"Vdot <= 0 on {left}{lo:.9f}, {hi:.9f}{right} rad (the end at +-pi is where V is largest, Vdot = 0)")
    print(f"  numerically from a grid of Vdot: [{nlo:.9f}, {nhi:.9f}] rad")
    print(
        f"convergence to {result.fraction:g} of V(e_0) from {times.size} starts on [-pi, pi]: {finite.size} converged"
    )
    print(f"  in at most {finite.max():.4f} s, median {float(sorted(finite)[finite.size // 2]):.4f} s")
    if finite.size < times.size:
        print(f"  {times.size - finite.size} start(s) at e* never converge")
    print(f"  integrated vs closed form: max |difference| {result.closed_form_max_abs_diff:.2e} s")
    if args.out is not None:
        print("wrote " + ", ".join([*summary["figures"], summary["json"]]))
    return 0


# --- demo -----------------------------------------------------------------------------------------------


def _add_demo(sub: Any) -> None:
    p = sub.add_parser(
        "demo",
        help="the paper's experiment end to end: four trials, figures, table (what `make demo` runs)",
        description="The four trials of the paper's Sec. IV-B (line and GT, 'leader only' and 'all ones') with "
        "their Fig. 3/4 figures and table, as `reproduce` writes them, plus Sec. II (Fig. 2 and a tracking example) "
        "in DIR/section2.",
        epilog=examples(
            "formation-mpc demo                       # into a new results/demo-<date>-<time>/",
            "formation-mpc demo --duration 5 --out results/quick",
        ),
    )
    p.add_argument("--out", type=Path, default=None, help="output directory (default results/demo-<date>-<time>)")
    p.add_argument("--duration", type=positive_float, default=None, help="cut every trial to this many seconds")
    _add_force(p)
    _add_figure_format(p)
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    from formation_mpc.demo import run_demo
    from formation_mpc.io import default_out_dir

    run_demo(args.out if args.out is not None else default_out_dir("demo"), duration=args.duration, force=args.force,
             fmt=args.format, dpi=args.dpi)  # fmt: skip
    return 0


def _add_force(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true", help="write into an output folder that already holds files")


def _add_figure_format(p: argparse.ArgumentParser) -> None:
    p.add_argument("--format", choices=["png", "pdf", "svg"], default="png", help="figure file format (default png)")
    p.add_argument("--dpi", type=count_at_least_1, default=150, help="resolution of PNG figures (default 150)")


# --- warmup ---------------------------------------------------------------------------------------------


def _add_warmup(sub: Any) -> None:
    p = sub.add_parser(
        "warmup",
        help="compile the numerical kernels now (else the first run does, once)",
        description="numba compiles the kernels the first time they run (about 10 s of CPU time) and caches them; this "
        "does it up front and says how long it took.",
        epilog=examples("formation-mpc warmup"),
    )
    p.set_defaults(func=_cmd_warmup)


def _cmd_warmup(args: argparse.Namespace) -> int:
    from formation_mpc.warmup import compile_kernels, missing_kernels

    missing = missing_kernels(threaded=True)
    if not missing:
        print("the kernels are compiled already (loaded from numba's cache)")
        return 0
    print(f"compiling {len(missing)} numerical kernels ...", flush=True)
    from formation_mpc.progress import ticking

    with ticking("compiling"):
        seconds = compile_kernels(threaded=True)
    print(f"compiled in {seconds:.0f} s; later runs load them from numba's cache")
    return 0


# --- scenarios and run ----------------------------------------------------------------------------------


def _add_overrides(p: argparse.ArgumentParser) -> None:
    """The `--set KEY=VALUE` option every subcommand that loads a scenario takes (into args.overrides)."""
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario value, e.g. --set mpc.weights.goal=1 (repeatable)")  # fmt: skip


def _add_scenarios(sub: Any) -> None:
    p = sub.add_parser(
        "scenarios",
        help="list the built-in scenarios",
        description="List the built-in scenarios.",
        epilog=examples("formation-mpc scenarios", "formation-mpc scenarios --show paper-line > my.yaml  # a template"),
    )
    p.add_argument("--show", metavar="NAME", help="print one built-in scenario's YAML")
    p.add_argument("--json-schema", action="store_true",
                   help="print the JSON Schema of scenario files (editor completion and checking)")  # fmt: skip
    p.set_defaults(func=_cmd_scenarios)


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from formation_mpc.scenario import builtin_names, builtin_text, load_scenario

    if args.show:
        print(builtin_text(args.show), end="")
        return 0
    if args.json_schema:
        from formation_mpc.scenario.reference import json_schema_text

        print(json_schema_text(), end="")
        return 0
    for name in builtin_names():
        scn = load_scenario(name)
        head = f"{name:14s} {scn.n_agents:5d} agents  "
        lines = textwrap.wrap(scn.description, width=100 - len(head)) or [""]
        print(head + lines[0])
        for more in lines[1:]:
            print(" " * len(head) + more)
    return 0


def _add_run(sub: Any) -> None:
    p = sub.add_parser(
        "run",
        help="simulate a scenario (the team runs Algorithm 1)",
        description="Simulate a built-in scenario or a YAML file; writes run.npz, run.json and summary.json. "
        "Flags override the scenario only when given.",
        epilog=examples(
            "formation-mpc run paper-line                           # into a new results/paper-line-<date>-<time>/",
            "formation-mpc run paper-line --out results/line --set world.duration=20",
            "formation-mpc scenarios --show paper-line > my.yaml && formation-mpc run my.yaml --seed 3",
            "formation-mpc run paper-gt --set mpc.weights.goal=1 --set graph.drop_probability=0.2",
            "formation-mpc run paper-line --optimizer centralized   # the SciPy team optimum, for comparison",
        ),
    )
    p.add_argument("scenario", metavar="SCENARIO_OR_FILE", help="a built-in name (see `scenarios`) or a .yaml path")
    _add_overrides(p)
    p.add_argument("--out", type=Path, default=None, help="output directory (default results/<name>-<date>-<time>)")
    _add_force(p)
    p.add_argument("--seed", type=int, default=None, help="seed (default: the scenario's)")
    p.add_argument("--optimizer", choices=["pi", "centralized"], default=None,
                   help="distributed (the scenario's step rule) or the SciPy centralized reference (default: the "
                        "scenario's)")  # fmt: skip
    p.add_argument("--log-every", type=count_at_least_1, default=None,
                   help="record every k-th plant step (default: the scenario's world.log_every)")  # fmt: skip
    p.add_argument("--check-optimality", action="store_true",
                   help="compare every switch with the centralized optimum of its cycle problem "
                   "(summary: optimality_gap_*; slower)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    _add_backend(p)
    p.set_defaults(func=_cmd_run)


def _add_backend(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=["numba", "numpy"], default=None,
                   help="the controller's kernels: compiled numba (default where installed) or NumPy "
                   "(needs no numba; same results to 1e-9, slower)")  # fmt: skip


def _select_backend(args: argparse.Namespace) -> None:
    if getattr(args, "backend", None) is not None:
        from formation_mpc import backend

        backend.set_backend(args.backend)


def count_at_least_1(text: str) -> int:
    """An integer ≥ 1."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be an integer ≥ 1, got {text!r}")
    return n


def _cmd_run(args: argparse.Namespace) -> int:
    from formation_mpc.runner import run_scenario

    _select_backend(args)
    overrides = list(args.overrides) + ([f"seed={args.seed}"] if args.seed is not None else [])
    summary, out = run_scenario(args.scenario, overrides, args.out, optimizer=args.optimizer,
                                log_every=args.log_every, force=args.force, command=_command_line(),
                                check_optimality=args.check_optimality)  # fmt: skip
    _warn_violations(summary)
    if args.json:
        print(json.dumps(summary))
        return 0
    th = summary["max_disagreement_theta"]
    lead = summary["max_disagreement_leader"]
    print(f"simulated {summary['simulated_time_s']:.1f} s in {summary['cycles']} cycles, {summary['ended']}")
    print(f"control loop {summary['wall_time_s']:.1f} s wall ({summary['real_time_factor'] or 0:.2f}x real time); "
          f"post-processing {summary['post_time_s']:.1f} s")  # fmt: skip
    print(f"final waypoint reached: {'yes' if summary['final_waypoint_reached'] else 'NO'} "
          f"({summary['waypoints_reached']} waypoints)")  # fmt: skip
    clear = summary["min_obstacle_clearance_m"]
    print(f"closest obstacle clearance: {'no obstacles' if clear is None else f'{clear:.3f} m'}; closest agent pair "
          f"{summary['closest_pair']} at {summary['min_agent_separation_m']:.3f} m")  # fmt: skip
    print("max disagreement at switch: theta " + ", ".join(f"{x:.2e}" for x in th))
    print(f"  leader position {lead[0]:.2e} m, heading {lead[1]:.2e} rad")
    print(f"formation error (robust): mean {summary['formation_mean_distance_m']:.4f} m, "
          f"max {summary['formation_max_distance_m']:.4f} m")  # fmt: skip
    if summary.get("optimality_gap_median") is not None:
        print(f"optimality gap at switch: median {summary['optimality_gap_median']:.1e}, max "
              f"{summary['optimality_gap_max']:.1e}; {summary['optimality_gap_within_1pct']:.0%} of the cycles within "
              "1 % of the team optimum")  # fmt: skip
    print(f"wrote {out / 'run.npz'}, {out / 'run.json'}, {out / 'summary.json'}")
    return 0


def _warn_violations(summary: dict[str, Any], prog: str = "formation-mpc run") -> None:
    """One line on stderr when the run had near-collisions or left world.bounds (`io.violation_warning`)."""
    from formation_mpc.io import violation_warning

    line = violation_warning(summary)
    if line is not None:
        print(f"{prog}: {line}", file=sys.stderr)


_ARGV: list[str] = []


def _command_line() -> list[str]:
    """The command line of this invocation, as recorded in run.json."""
    return ["formation-mpc", *_ARGV]


def _add_robotarium(sub: Any) -> None:
    p = sub.add_parser(
        "robotarium",
        help="run a scenario on the Robotarium's API, or export it as a Robotarium experiment",
        description="Run a scenario's controller against the Robotarium simulator's API (a built-in test double "
        "of it: start-up drive onto the start poses, 0.033 s steps, collision, boundary and wheel-speed checks) and "
        "write the run files of `run`; or, with --export, write a Robotarium experiment (main.py, scenario.yaml and "
        "the package modules it imports; it needs numpy, scipy and PyYAML, not numba).",
        epilog=examples(
            "formation-mpc robotarium robotarium-line --out results/rob   # run against the test double",
            "formation-mpc robotarium robotarium-line --export experiment # main.py etc. to submit",
        ),
    )
    p.add_argument("scenario", metavar="SCENARIO_OR_FILE", help="a built-in name (see `scenarios`) or a .yaml path")
    _add_overrides(p)
    p.add_argument("--out", type=Path, default=None, help="output directory of the run (default "
                   "results/<name>-<date>-<time>; not written with --export alone)")  # fmt: skip
    p.add_argument("--export", type=Path, default=None, metavar="DIR", help="write the experiment into DIR")
    _add_force(p)
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    _add_backend(p)
    p.set_defaults(func=_cmd_robotarium)


def _cmd_robotarium(args: argparse.Namespace) -> int:
    from formation_mpc import robotarium
    from formation_mpc.scenario import load_scenario

    _select_backend(args)
    scn = load_scenario(args.scenario, args.overrides)
    if args.export is not None:
        files = robotarium.export_experiment(scn, args.export, force=args.force)
        print(f"wrote {files[0]} and {len(files) - 1} files it needs into {args.export}")
        if args.out is None:
            return 0
    summary, out, errors = robotarium.run_command(scn, args.out, force=args.force, command=_command_line())
    _warn_violations(summary, "formation-mpc robotarium")
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"robotarium: {summary['robotarium_startup_steps']} start-up steps, then {summary['cycles']} cycles "
          f"({summary['simulated_time_s']:.1f} s); final waypoint reached: "
          f"{'yes' if summary['final_waypoint_reached'] else 'NO'}")  # fmt: skip
    print(f"violations (steps): collisions {errors['collision']}, boundary {errors['boundary']}, "
          f"actuator limits {errors['actuator']}; closest pair {summary['min_agent_separation_m']:.3f} m")  # fmt: skip
    p99 = summary["robotarium_step_time_s"]["p99"]
    if p99 is not None:
        print(f"controller step time p99 {1e3 * p99:.1f} ms (a Robotarium step is 33 ms)")
    print(f"wrote {out / 'run.npz'}, {out / 'run.json'}, {out / 'summary.json'}")
    return 0 if not (errors["collision"] or errors["boundary"]) else 1


# --- reproduce, plot, animate ---------------------------------------------------------------------------


def _add_reproduce(sub: Any) -> None:
    p = sub.add_parser(
        "reproduce",
        help="run the paper's four trials (Sec. IV-B) and write Fig. 3/4 and results.csv",
        description="Line and GT formations, each with 'leader only' rho = (0,0,0,1) and 'all ones' rho = (1,1,1,1): "
        "per formation the Fig. 4 row and a Fig. 3-style picture; results.csv, results.json and README.md in DIR.",
        epilog=examples(
            "formation-mpc reproduce                      # into a new results/reproduce-<date>-<time>/",
            "formation-mpc reproduce --out results/paper --duration 10   # a quick check",
            "formation-mpc reproduce --sensitivity --jobs 2   # the headline claim near the built-in settings",
            "formation-mpc reproduce --sensitivity --vary mpc.horizon=3.2,4.8 --out results/horizon",
        ),
    )
    p.add_argument("--out", type=Path, default=None, help="output directory (default results/reproduce-<date>-<time>; "
                   "with --sensitivity results/sensitivity, so that a rerun resumes)")  # fmt: skip
    _add_force(p)
    p.add_argument("--duration", type=positive_float, default=None,
                   help="cut every run to this many seconds (a quick check; default: the scenarios' own)")  # fmt: skip
    _add_figure_format(p)
    p.add_argument("--sensitivity", action="store_true",
                   help="instead: test the headline claim (all ones beats leader only on max and mean error, "
                   "both reach the last waypoint) over one-at-a-time variations of the settings; writes "
                   "sensitivity.csv")  # fmt: skip
    p.add_argument("--vary", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="with --sensitivity: vary these instead of the built-in neighbourhood "
                   "(repeatable)")  # fmt: skip
    p.add_argument("--jobs", type=count_at_least_1, default=1, help="with --sensitivity: parallel processes")
    p.set_defaults(func=_cmd_reproduce)


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from formation_mpc.io import default_out_dir
    from formation_mpc.reproduce import reproduce

    if args.sensitivity:
        return _cmd_sensitivity(args)
    if args.vary:
        raise UsageError("--vary goes with --sensitivity")
    reproduce(args.out if args.out is not None else default_out_dir("reproduce"), duration=args.duration,
              force=args.force, fmt=args.format, dpi=args.dpi)  # fmt: skip
    return 0


def _cmd_sensitivity(args: argparse.Namespace) -> int:
    from formation_mpc.sensitivity import NEIGHBOURHOOD, sensitivity
    from formation_mpc.sweep import parse_grid

    neighbourhood = parse_grid(args.vary) if args.vary else NEIGHBOURHOOD
    out = args.out if args.out is not None else Path("results/sensitivity")
    try:
        sensitivity(out, neighbourhood, jobs=args.jobs, duration=args.duration, force=args.force,
                    report=lambda line: print(line, flush=True))  # fmt: skip
    except KeyboardInterrupt:
        return 130
    return 0


def _add_plot(sub: Any) -> None:
    p = sub.add_parser(
        "plot",
        help="redraw a run's figures from its files",
        description="Environment, two snapshots (1/3 and 2/3 of the run) and a Fig. 3-style picture of a run "
        "directory (written by `run`), into RUN_DIR/figures/.",
        epilog=examples(
            "formation-mpc plot results/line", "formation-mpc plot results/line --format pdf --out paper-figures"
        ),
    )
    p.add_argument("run_dir", metavar="RUN_DIR", type=Path, help="a directory with run.npz and run.json")
    p.add_argument("--out", type=Path, default=None, help="figure directory (default RUN_DIR/figures)")
    _add_figure_format(p)
    p.set_defaults(func=_cmd_plot)


def _cmd_plot(args: argparse.Namespace) -> int:
    from formation_mpc.runlog import is_partial
    from formation_mpc.viz.paper import plot_run

    files = plot_run(args.run_dir, args.out, fmt=args.format, dpi=args.dpi)
    print("wrote " + ", ".join(str(f) for f in files) + (" (of a partial run)" if is_partial(args.run_dir) else ""))
    return 0


def _add_animate(sub: Any) -> None:
    p = sub.add_parser(
        "animate",
        help="render a run as a GIF or MP4 (headless)",
        description="Agents, obstacles, waypoints, the leader estimate and the range graph's links per frame.",
        epilog=examples(
            "formation-mpc animate results/line                 # results/line/run.gif",
            "formation-mpc animate results/line --mp4 --fps 30  # needs imageio-ffmpeg",
        ),
    )
    p.add_argument("run_dir", metavar="RUN_DIR", type=Path, help="a directory with run.npz and run.json")
    fmt = p.add_mutually_exclusive_group()
    fmt.add_argument("--gif", dest="fmt", action="store_const", const="gif", help="GIF through Pillow (default)")
    fmt.add_argument("--mp4", dest="fmt", action="store_const", const="mp4", help="MP4 (needs imageio-ffmpeg)")
    p.add_argument("--out", type=Path, default=None, help="output file (default RUN_DIR/run.gif or run.mp4)")
    p.add_argument("--fps", type=count_at_least_1, default=20, help="frames per second (default 20)")
    p.add_argument("--max-frames", type=count_at_least_1, default=300, help="at most this many frames (default 300)")
    p.add_argument("--dpi", type=count_at_least_1, default=100, help="resolution of the frames (default 100)")
    p.set_defaults(func=_cmd_animate, fmt="gif")


def _cmd_animate(args: argparse.Namespace) -> int:
    from formation_mpc.viz.animate import animate_run

    out = args.out if args.out is not None else args.run_dir / f"run.{args.fmt}"
    path, n = animate_run(args.run_dir, out, fmt=args.fmt, fps=args.fps, max_frames=args.max_frames, dpi=args.dpi)
    from formation_mpc.runlog import is_partial

    partial = ", of a partial run" if is_partial(args.run_dir) else ""
    print(f"wrote {path} ({n} frames at {args.fps} fps{partial})")
    return 0


# --- export ---------------------------------------------------------------------------------------------


def _add_export(sub: Any) -> None:
    p = sub.add_parser(
        "export",
        help="write a run as MCAP (ROS 2 messages, for Foxglove and ros2 bag), CSV or Parquet",
        description="MCAP: per robot its pose, cmd_vel, desired point, leader estimate and θ as ROS 2 messages, the "
        "obstacles and waypoints as markers (frame 'world', simulated time). CSV and Parquet: tidy tables steps "
        "(time × robot), cycles (cycle × robot: θ and leader estimate) and team (per cycle). MCAP and Parquet need "
        "the 'export' extra (pip install 'formation-mpc[export]').",
        epilog=examples(
            "formation-mpc export results/line --format mcap               # results/line/run.mcap",
            "formation-mpc export results/line --format csv --out line-csv  # steps.csv, cycles.csv, team.csv",
            "formation-mpc export results/line --format parquet",
        ),
    )
    p.add_argument("run_dir", metavar="RUN_DIR", type=Path, help="a directory with run.npz and run.json")
    p.add_argument("--format", choices=["mcap", "csv", "parquet"], required=True, help="what to write")
    p.add_argument("--out", type=Path, default=None,
                   help="output file (mcap) or folder (csv, parquet); default RUN_DIR/run.mcap, RUN_DIR/csv, "
                   "RUN_DIR/parquet")  # fmt: skip
    _add_force(p)
    p.set_defaults(func=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    from formation_mpc.export import export_run
    from formation_mpc.runlog import is_partial

    files = export_run(args.run_dir, args.format, args.out, force=args.force)
    print("wrote " + ", ".join(str(f) for f in files) + (" (of a partial run)" if is_partial(args.run_dir) else ""))
    return 0


# --- entry point ----------------------------------------------------------------------------------------

#: Subcommands in the order `--help` lists them.
SUBCOMMANDS: list[Callable[[Any], None]] = [
    _add_scenarios,
    _add_run,
    _add_robotarium,
    _add_demo,
    _add_reproduce,
    _add_plot,
    _add_animate,
    _add_export,
    _add_analyze,
    _add_warmup,
]


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser of `formation-mpc`."""
    parser = _Parser(
        prog="formation-mpc",
        description="Distributed virtual-leader moving formation control with behavior-based MPC (Droge): simulate "
        "a team, reproduce the paper's experiment, draw and export runs, run one process per robot. "
        "`formation-mpc COMMAND --help` shows each command's options and examples.",
        epilog=examples(
            "formation-mpc scenarios                          # the built-in scenarios",
            "formation-mpc run paper-line --out results/line  # simulate one",
            "formation-mpc plot results/line                  # its figures",
            "formation-mpc demo                               # the paper's four trials, figures and table",
        ),
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser, required=True)
    for add in SUBCOMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `formation-mpc` console script; returns the exit code."""
    parser = build_parser()
    _ARGV[:] = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as stop:  # argparse exits on --help, --version and usage errors
        return stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 2)
    handler: Handler = args.func
    return _run_handler(handler, args)


def _run_handler(handler: Handler, args: argparse.Namespace) -> int:
    """Runs a subcommand: a usage error is one line and exit 2, a run or I/O failure one line and exit 1, any
    other exception (a bug) its traceback, a request for a report and exit 1."""
    from formation_mpc.errors import REPORT_REQUEST, FormationMPCError, UsageError

    prog = f"formation-mpc {args.command}"
    try:
        return handler(args)
    except UsageError as err:  # bad input found past argparse: one line, no traceback
        print(f"{prog}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except (FormationMPCError, OSError) as err:  # the environment stopped the run (a port, a disk, a peer)
        print(f"{prog}: error: {_one_line(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except MemoryError:  # the limits refuse what is known to be too big before it starts; this is the rest
        print(f"{prog}: error: out of memory: the run needs more than this machine has", file=sys.stderr)
        return 1
    except Exception:
        import traceback

        traceback.print_exc()
        print(f"{prog}: internal error: {REPORT_REQUEST}", file=sys.stderr)
        return 1


def _one_line(err: BaseException, limit: int = 400) -> str:
    """An error's message on one line, at most `limit` characters (an OSError names its file)."""
    if isinstance(err, OSError) and err.strerror and err.filename is not None:
        text = f"{err.filename}: {err.strerror}"
    else:
        text = str(err) or type(err).__name__
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --- distributed runtime --------------------------------------------------------------------------------


def pose_triple(text: str) -> tuple[float, float, float]:
    """Three finite floats 'x,y,psi'."""
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected x,y,psi (three numbers), got {text!r}")
    x, y, psi = (_number(v) for v in parts)
    return x, y, psi


def _add_peer(p: argparse.ArgumentParser, peers: str) -> None:
    """The flags every Zenoh peer process takes (node, record): the team key and its endpoints."""
    p.add_argument("--key-file", type=Path, default=None, help="team key file (else FMPC_TEAM_KEY)")
    p.add_argument("--listen-port", type=port, default=None, help="TCP port on 127.0.0.1 to listen on")
    p.add_argument("--connect-ports", type=port_list, default=[], help=f"comma-separated loopback ports of {peers}")
    _add_endpoints(p, peers)


def _add_endpoints(p: argparse.ArgumentParser, peers: str) -> None:
    """Zenoh endpoints beyond loopback (several hosts) and the session's mode or config file."""
    p.add_argument("--listen", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/192.168.1.10:7448 (or --listen-port)")  # fmt: skip
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help=f"Zenoh endpoint of {peers} or a router to dial, e.g. tcp/192.168.1.11:7448 "
                   "(repeatable or comma-separated)")  # fmt: skip
    p.add_argument("--zenoh-mode", choices=["peer", "client", "router"], default=None,
                   help="Zenoh session mode (default peer; client: everything through the router dialled)")  # fmt: skip
    p.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                   help="Zenoh JSON5 config file as the session's base (the flags above override it)")  # fmt: skip


def _add_node(sub: Any) -> None:
    p = sub.add_parser(  # no help=: internal, not listed in `formation-mpc --help`
        "node",
        description="One robot: its simulated unicycle, its Algorithm 1 state, a Zenoh transport on loopback. "
        "Prints READY when its peers are alive; the start time comes from --start-at, the scenario's world.start_time "
        "or a 'START EPOCH' stdin line. `formation-mpc launch` starts one per robot.",
        epilog=examples(
            "formation-mpc node --scenario paper-line --id 0 --key-file team.key --listen-port 7447 "
            "--connect-ports 7448,7449 --start-at 1767225600"
        ),
    )
    p.add_argument("--scenario", required=True, help="a built-in name or a .yaml path")
    p.add_argument("--id", type=count_at_least_0, required=True, help="this robot's agent id (0..N-1)")
    p.add_argument("--transport", choices=["zenoh", "inproc"], default="zenoh")
    _add_overrides(p)
    _add_peer(p, "the other peers")
    p.add_argument("--lockstep", action="store_true", help="lock-step mode (simulated time, full waits)")
    p.add_argument("--start-at", default=None,
                   help="epoch seconds of cycle 0, or 'stdin' (default: world.start_time, else stdin)")  # fmt: skip
    p.add_argument("--drop", type=probability, default=0.0, help="drop probability of received messages, in [0, 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the injected drops")
    p.add_argument("--pose-every", type=count_at_least_1, default=None, help="POSE every k plant steps")
    p.add_argument(
        "--rounds-per-step",
        type=count_at_least_1,
        default=None,
        metavar="K",
        help="spread the rounds over the control steps, K per step (the controller's rounds_per_step)",
    )
    p.add_argument("--wait", type=positive_float, default=60.0, help="bound of every wait [s] (default 60)")
    p.add_argument("--lease-ms", type=lease_ms, default=500, help="Zenoh link lease [ms], 100..60000 (default 500)")
    p.add_argument("--rejoin", action="store_true", help="join a running team (adopt a neighbour's values)")
    p.add_argument("--rejoin-cycle", type=int, default=None, metavar="C",
                   help="with --lockstep --rejoin: the cycle of the scenario's faults it rejoins at")  # fmt: skip
    p.add_argument("--initial-pose", type=pose_triple, default=None, metavar="X,Y,PSI",
                   help="start the simulated robot here [m, m, rad] instead of the scenario's start pose")  # fmt: skip
    p.add_argument("--log", type=Path, default=None, help="JSON-lines event log file")
    _add_ros2(p, one_robot=True)
    p.set_defaults(func=_cmd_node)


def _add_ros2(p: argparse.ArgumentParser, one_robot: bool) -> None:
    """The ROS 2 interface of a node (rmw_zenoh's wire format; see `formation_mpc.runtime.ros2`)."""
    g = p.add_argument_group("ROS 2 robot (rmw_zenoh, Jazzy type hashes)")
    g.add_argument(
        "--ros2",
        action="store_true",
        help="drive a ROS 2 robot: pose from odom, commands on cmd_vel, status on formation/status",
    )
    g.add_argument("--ros-domain", type=int, default=None,
                   help="ROS_DOMAIN_ID (default: the environment's ROS_DOMAIN_ID, else 0)")  # fmt: skip
    if one_robot:
        g.add_argument("--namespace", default=None, help="the robot's ROS 2 namespace (default /robot_<id>)")
        g.add_argument("--ros-origin", type=pose_triple, default=(0.0, 0.0, 0.0), metavar="X,Y,PSI",
                       help="pose of the robot's odometry frame in the world frame (default 0,0,0)")  # fmt: skip
    g.add_argument("--ros-pose-type", choices=["odometry", "pose-stamped"], default="odometry",
                   help="nav_msgs/msg/Odometry (default) or geometry_msgs/msg/PoseStamped")  # fmt: skip
    g.add_argument("--ros-pose-topic", default="odom", help="pose topic, relative to the namespace (default odom)")
    g.add_argument("--ros-connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint of the ROS 2 side (default tcp/localhost:7447, the router)")  # fmt: skip
    g.add_argument("--ros-listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint the ROS 2 session listens on (default tcp/127.0.0.1:0)")  # fmt: skip
    g.add_argument("--ros-zenoh-config", type=Path, default=None, metavar="FILE",
                   help="Zenoh config file of the ROS 2 session (e.g. rmw_zenoh's session config)")  # fmt: skip


def _cmd_node(args: argparse.Namespace) -> int:
    if args.transport == "zenoh":
        _require_extra("zenoh", "runtime", "node --transport zenoh")
    if getattr(args, "ros2", False):
        _require_extra("rosbags", "runtime", "node --ros2")
    from formation_mpc.runtime.launch import node_main

    return node_main(args)


def _add_record(sub: Any) -> None:
    p = sub.add_parser(  # no help=: internal, not listed in `formation-mpc --help`
        "record",
        description="A passive Zenoh peer on loopback that hears every node, hosts the goal broadcaster and writes "
        "run.npz, run.json and summary.json into --out. Prints READY; reads 'START EPOCH', then records until a "
        "'STOP' line on stdin. `formation-mpc launch` starts it.",
        epilog=examples(
            "formation-mpc record --scenario paper-line --out results/rec --key-file team.key "
            "--listen-port 7450 --connect-ports 7447,7448"
        ),
    )
    p.add_argument("--scenario", required=True, help="a built-in name or a .yaml path")
    _add_overrides(p)
    p.add_argument("--out", type=Path, required=True, help="output directory of the run files")
    _add_peer(p, "the nodes")
    p.add_argument("--lockstep", action="store_true", help="the nodes run in lock-step mode")
    p.add_argument("--meta", default="", help="JSON object added to run.json (how the run was launched)")
    p.add_argument("--wait", type=positive_float, default=120.0, help="bound of the wait for START [s]")
    p.add_argument("--timeout", type=positive_float, default=3600.0, help="record at most this long [s]")
    p.set_defaults(func=_cmd_record)


def _cmd_record(args: argparse.Namespace) -> int:
    from formation_mpc.runtime.launch import record_main

    _require_extra("zenoh", "runtime", "record")
    return record_main(args)


def _add_launch(sub: Any) -> None:
    p = sub.add_parser(
        "launch",
        help="run a scenario with one node per robot plus a recorder; writes the same files as `run`",
        description="zenoh: one node process per robot on loopback (multicast off) plus a recorder process "
        "(`formation-mpc record`, which hosts the goal broadcaster); inproc: nodes and recorder as threads of this "
        "process. A team key is generated per run. Ctrl-C stops every process started. The Zenoh transport needs "
        "the 'runtime' extra (pip install 'formation-mpc[runtime]').",
        epilog=examples(
            "formation-mpc launch paper-line --duration 20          # 7 node processes in real time",
            "formation-mpc launch paper-line --lockstep --out results/lockstep   # equals `run` exactly",
            "formation-mpc launch paper-line --transport inproc --drop 0.1",
        ),
    )
    p.add_argument("scenario", metavar="SCENARIO_OR_FILE")
    p.add_argument("--transport", choices=["zenoh", "inproc"], default="zenoh")
    _add_overrides(p)
    p.add_argument("--out", type=Path, default=None,
                   help="output directory (default results/<name>-launch-<date>-<time>)")  # fmt: skip
    _add_force(p)
    p.add_argument("--duration", type=positive_float, default=None, help="cut the run to this many seconds")
    p.add_argument("--lockstep", action="store_true", help="lock-step mode (reproduces `run` exactly)")
    p.add_argument("--drop", type=probability, default=0.0, help="drop probability of received messages, in [0, 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the injected drops")
    p.add_argument("--rounds-per-step", type=count_at_least_1, default=None, metavar="K",
                   help="every node spreads the rounds over the control steps, K per step")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--listen-host", default="127.0.0.1", metavar="ADDR",
                   help="IPv4 address of this computer every process listens on (default 127.0.0.1)")  # fmt: skip
    _add_endpoints(p, "peers on other computers")
    _add_ros2(p, one_robot=False)
    p.set_defaults(func=_cmd_launch)


def _launch_flags(args: argparse.Namespace) -> tuple[list[str], Any]:
    """The Zenoh flags every process of a launch gets, and node i's ROS 2 flags (namespace /robot_i)."""
    zenoh_args = [a for e in args.connect for a in ("--connect", e)]
    if args.zenoh_mode:
        zenoh_args += ["--zenoh-mode", args.zenoh_mode]
    if args.zenoh_config:
        zenoh_args += ["--zenoh-config", str(args.zenoh_config)]
    if args.listen is not None:
        raise UsageError("launch starts several processes: give --listen-host ADDR, not --listen ENDPOINT")
    if not args.ros2:
        return zenoh_args, None
    if args.lockstep:
        raise UsageError("--ros2 drives real robots in wall-clock time: drop --lockstep")
    ros = ["--ros2", "--ros-pose-type", args.ros_pose_type, "--ros-pose-topic", args.ros_pose_topic]
    if args.ros_domain is not None:
        ros += ["--ros-domain", str(args.ros_domain)]
    ros += [a for e in args.ros_connect for a in ("--ros-connect", e)]
    ros += [a for e in args.ros_listen for a in ("--ros-listen", e)]
    if args.ros_zenoh_config:
        ros += ["--ros-zenoh-config", str(args.ros_zenoh_config)]
    return zenoh_args, lambda i: [*ros, "--namespace", f"/robot_{i}"]


def _cmd_launch(args: argparse.Namespace) -> int:
    if args.transport == "zenoh":
        _require_extra("zenoh", "runtime", "launch --transport zenoh")
    from formation_mpc.io import check_out_dir, default_out_dir
    from formation_mpc.scenario import check_run_plan, load_scenario

    cut = [f"world.duration={args.duration}"] if args.duration else []
    scn = load_scenario(args.scenario, [*args.overrides, *cut])
    check_run_plan(scn)  # before anything is compiled or started
    if args.out is None:
        args.out = default_out_dir(f"{scn.name}-launch")
    check_out_dir(args.out, args.force)
    import signal

    from formation_mpc.progress import LaunchStatus, ticking
    from formation_mpc.runtime.launch import launch_zenoh, run_inproc
    from formation_mpc.warmup import ensure_compiled

    status = LaunchStatus(math.ceil(scn.world.duration / scn.mpc.delta_execute - 1e-9))

    def _term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, _term)  # a terminated launcher stops its processes, as on Ctrl-C
    try:
        zenoh_args, node_args = _launch_flags(args)
        if args.transport == "inproc" and (zenoh_args or node_args or args.listen_host != "127.0.0.1"):
            raise UsageError("--transport inproc has no Zenoh endpoints or ROS 2 interface: use --transport zenoh")
        ensure_compiled()
        if args.transport == "inproc":
            with ticking(f"{scn.n_agents} nodes in-process"):
                res = run_inproc(args.scenario, args.overrides, args.out, duration=args.duration,
                                 lockstep=args.lockstep, drop_p=args.drop, seed=args.seed,
                                 rounds_per_step=args.rounds_per_step)  # fmt: skip
        else:
            try:
                res = launch_zenoh(args.scenario, args.overrides, args.out, duration=args.duration,
                                   lockstep=args.lockstep, drop_p=args.drop, seed=args.seed, during=status,
                                   host=args.listen_host, zenoh_args=zenoh_args, node_args=node_args,
                                   rounds_per_step=args.rounds_per_step)  # fmt: skip
            finally:
                status.close()
    except KeyboardInterrupt:
        from formation_mpc.io import is_run_dir

        kept = f"; partial run in {args.out}" if is_run_dir(args.out) else ""
        print(f"formation-mpc launch: interrupted; every process it started was stopped{kept}", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    s = res.summary
    sec = res.security
    if sec.get("rejected"):
        print(f"formation-mpc launch: warning: the team's transports rejected {sec['rejected']} messages that failed "
              f"authentication or the rate limit (flood seconds: {sec['floods']}, at most "
              f"{sec['peak_rejected_per_s']:.0f}/s); see run.json and the node logs", file=sys.stderr)  # fmt: skip
    for i, code in sorted(res.dead.items()):  # one line per robot whose node died
        heard = res.last_heard[i] if i < len(res.last_heard) else None
        print(f"formation-mpc launch: robot {i} died (node exit code {code}), last heard at "
              f"{'-' if heard is None else f't = {heard:.2f} s'}; its poses are left out of the formation error",
              file=sys.stderr)  # fmt: skip
    _warn_violations(s, "formation-mpc launch")
    if args.transport == "zenoh" and not args.lockstep:
        from formation_mpc.runtime.launch import realtime_report, realtime_warning

        late = realtime_warning(realtime_report(res.events, scn.mpc.delta_execute), scn.mpc.delta_execute)
        if late is not None:
            print(f"formation-mpc launch: {late}", file=sys.stderr)
    if args.json:
        print(json.dumps(s))
        return 1 if res.dead else 0
    print(
        f"{s['cycles']} cycles, {s['simulated_time_s']:.1f} s; final waypoint reached: "
        f"{'yes' if s['final_waypoint_reached'] else 'NO'}; formation error mean {s['formation_mean_distance_m']:.4f} m"
    )
    print(f"wrote {res.out / 'run.npz'}, {res.out / 'run.json'}, {res.out / 'summary.json'}"
          f"{' (a partial run)' if s.get('partial') else ''}")  # fmt: skip
    return 1 if res.dead else 0


SUBCOMMANDS += [_add_node, _add_record, _add_launch]


# --- parameter sweeps -----------------------------------------------------------------------------------


def _add_sweep(sub: Any) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a scenario over a grid of settings (every combination, in parallel) into one table",
        description="Every combination of the --grid values (times --seeds) as its own run folder "
        "DIR/runs/<index>-<key=value...>/ (the files of `run`), run in parallel local processes or on a Dask "
        "cluster; DIR/sweep.csv has one row per run (the varied values, the seed, the numbers of summary.json) "
        "and DIR/sweep.png the formation error against each varied value. Rerun the same command to resume an "
        "interrupted sweep: finished runs are kept.",
        epilog=examples(
            "formation-mpc sweep paper-line --grid mpc.horizon=3.2,4,4.8 --seeds 3 --jobs 2 --out results/horizon",
            "formation-mpc sweep paper-gt --grid graph.range=1.8,2.5 --grid optimizer.step=0.04,0.06 --out results/gt",
            "formation-mpc sweep paper-line --grid agents.initial_noise=[0,0.1],[0.05,0.1] --seeds 5 --out results/n",
            "formation-mpc sweep paper-line --grid mpc.horizon=3.2,4 --scheduler tcp://10.0.0.5:8786 --out /mnt/nfs/h",
        ),
    )
    p.add_argument("scenario", metavar="SCENARIO_OR_FILE", help="a built-in name (see `scenarios`) or a .yaml path")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...", required=True,
                   help="a scenario key as --set takes it and its values, e.g. --grid mpc.horizon=3.2,4,4.8 "
                   "(repeatable: every combination runs; commas inside [...] stay in the value)")  # fmt: skip
    _add_overrides(p)
    p.add_argument("--seeds", type=count_at_least_1, default=None,
                   help="run every combination with seeds 0..N-1 (default: the scenario's seed)")  # fmt: skip
    p.add_argument("--jobs", type=count_at_least_1, default=1, help="parallel local processes (default 1)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run on the workers of this Dask distributed scheduler (they must see --out; "
                   "needs the 'cluster' extra)")  # fmt: skip
    p.add_argument("--optimizer", choices=["pi", "centralized"], default=None, help="as for `run`")
    p.add_argument("--out", type=Path, required=True, help="the sweep's directory")
    p.add_argument("--force", action="store_true", help="discard a different sweep found in --out")
    p.set_defaults(func=_cmd_sweep)


def _cmd_sweep(args: argparse.Namespace) -> int:
    from formation_mpc.sweep import main_report, parse_grid, run_sweep

    grid = parse_grid(args.grid)
    try:
        result = run_sweep(args.scenario, grid, seeds=args.seeds, jobs=args.jobs, out=args.out,
                           scheduler=args.scheduler, overrides=args.overrides, optimizer=args.optimizer,
                           force=args.force, report=lambda line: print(line, flush=True))  # fmt: skip
    except KeyboardInterrupt:
        return 130
    print("\n".join(main_report(result)))
    return 0 if not result.failed else 1


SUBCOMMANDS.append(_add_sweep)

if __name__ == "__main__":  # `python -m formation_mpc.cli`, how `launch` starts its node processes
    sys.exit(main())
