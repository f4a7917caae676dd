"""The ``railmpc`` command: a thin layer over :mod:`railmpc.api`."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from railmpc.api import RunResult, run, write_outputs
from railmpc.metrics import Metrics
from railmpc.plain import json_text
from railmpc.scenario import ScenarioError, builtin_names, load_scenario, scenario_to_toml
from railmpc.scenario.builtins import DEFAULT_SCENARIO
from railmpc.scenario.schema import ScenarioSpec

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Delay-compensating economic MPC for commuter trains.",
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help texts are plain: "[m/s]" and "[default: ...]" are text, not markup
)
err = Console(stderr=True)
out = Console()


def _fail(message: str) -> typer.Exit:
    err.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    return typer.Exit(code=2)


def _check_out(target: Path, writes: tuple[str, ...] = (), force: bool = False, whole: str | None = None) -> None:
    """Refuse an output place that cannot or must not be written, before any work."""
    from railmpc.outputs import OutputError, check_output_place

    try:
        check_output_place(target, writes, force=force, replaces_folder_of=whole)
    except OutputError as e:
        raise _fail(str(e)) from None


def _counting_progress() -> Progress:
    """A progress bar of counted work (runs, cases) with its rate of completion: done/total,
    a free info field, elapsed and remaining time; on stderr, off when it is no terminal."""
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err,
        disable=not err.is_terminal,
    )


def _kpi_table(res: RunResult) -> Table:
    m: Metrics = res.metrics
    ref = res.spec.reference
    table = Table(title=escape(f"{res.spec.name}  ({m.status})"), title_justify="left")
    table.add_column("KPI")
    table.add_column("railmpc", justify="right")
    if ref is not None:
        table.add_column(ref.source, justify="right")
    hi = m.arrival_window_s[1]

    def row(name: str, ours: str, theirs: float | None = None, fmt: str = "{:.2f}") -> None:
        cells = [escape(name), ours]
        if ref is not None:
            cells.append("" if theirs is None else fmt.format(theirs))
        table.add_row(*cells)

    row("final position [m]", f"{m.final_position_m:.3f}", ref.final_position_m if ref else None)
    row(
        "stop error [m]",
        f"{m.stop_error_m:+.3f}",
        (ref.final_position_m - m.target_position_m) if ref and ref.final_position_m else None,
        "{:+.2f}",
    )
    row("trip time [s]", f"{m.trip_time_s:.2f}", ref.trip_time_s if ref else None)
    row(
        f"lateness past {hi:g} s [s]",
        f"{m.lateness_s:.2f}",
        max(0.0, ref.trip_time_s - hi) if ref and ref.trip_time_s else None,
    )
    row("energy at the wheel [J]", f"{m.energy_j:.2f}", ref.energy_j if ref else None)
    if m.energy_j > 1e5:
        row("energy at the pantograph [kWh]", f"{m.energy_kwh:.2f}")
    row("max overspeed [m/s]", f"{m.max_overspeed_mps:.3f}")
    row("traction & braking together [s]", f"{m.both_applied_s:.2f}")
    if m.interlock_cuts:
        row("commands cut by the interlock", str(m.interlock_cuts))
    row("solves (failed)", f"{m.solves} ({m.failed_solves})")
    if m.creeps:
        row("creeps after stopping short", f"{m.creeps} (first stop {m.first_stop_error_m:+.3f} m)")
    row(
        "solve time median / p95 / max [ms]",
        f"{m.solve_time_median_s * 1e3:.1f} / {m.solve_time_p95_s * 1e3:.1f} / {m.solve_time_max_s * 1e3:.1f}",
    )
    row(f"first solve, {m.nodes_first} nodes [ms]", f"{m.solve_time_first_s * 1e3:.1f}")
    row("worst relaxation gap |ρ·v̄ − 1|", f"{m.relaxation_gap_max:.1e}")
    return table


@app.command("run")
def run_cmd(
    scenario: Annotated[str, typer.Argument(help="A scenario TOML file or a built-in name.")] = DEFAULT_SCENARIO,
    out_dir: Annotated[Path | None, typer.Option("--out", help="Output folder [default: railmpc-out/NAME].")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the metrics as JSON on stdout.")] = False,
    no_figures: Annotated[bool, typer.Option("--no-figures", help="Skip the PNG figures.")] = False,
    check: Annotated[
        bool, typer.Option("--check", help="Validate the scenario and build its controller; run and write nothing.")
    ] = False,
    force: Annotated[
        bool, typer.Option("--force", help="Replace files in the output folder that railmpc did not write.")
    ] = False,
) -> None:
    """Run one closed-loop trip; print its KPIs, write metrics, trajectory and figures.

    Exit codes: 0 the train arrived, 1 it did not come to rest in time (results are
    still written), 2 bad input (nothing is written).
    """
    if out_dir is not None and not check:
        _check_out(out_dir)  # the place itself, at once; what it holds once the scenario is known
    try:
        spec = load_scenario(scenario)
    except ScenarioError as e:
        raise _fail(str(e)) from None
    _size_warnings(spec)
    if check:
        from railmpc.journey import section_spec
        from railmpc.planning.sections import scenario_sections
        from railmpc.scenario import build

        sections = scenario_sections(spec)
        if spec.schedule.is_journey:
            for i, sec in enumerate(sections):
                build(section_spec(spec, i, sec, sec.from_m, sec.depart_s))
        else:
            build(spec)
        typer.echo(f"{scenario}: valid ({spec.name}, {len(sections)} section(s))")
        return
    _model_notes(spec)
    target = out_dir if out_dir is not None else Path("railmpc-out") / spec.name
    from railmpc.api import RUN_FILES
    from railmpc.journey import JOURNEY_FILES

    _check_out(target, JOURNEY_FILES if spec.schedule.is_journey else RUN_FILES, force)
    if spec.schedule.is_journey:
        _run_journey(spec, target, as_json, no_figures)
        return
    dest = spec.schedule.destination_m - spec.schedule.origin_m
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        console=err,
        transient=True,
        disable=not err.is_terminal,
    ) as bar:
        task = bar.add_task(spec.name, total=dest, info="")

        def tick(y: object) -> None:
            s, t, v = y.s, y.t, y.v  # type: ignore[attr-defined]
            bar.update(task, completed=s - spec.schedule.origin_m, info=f"t={t:7.1f} s  v={v:5.2f} m/s")

        result = run(spec, on_period=tick)
    paths = write_outputs(result, target, figures=not no_figures)
    m = result.metrics
    if as_json:
        out.print_json(json_text(m.to_dict()))
    else:
        out.print(_kpi_table(result))
        out.print(f"wrote {', '.join(str(p) for p in paths)}", highlight=False, soft_wrap=True)
    if m.failed_solves:
        err.print(f"[yellow]note:[/] {m.failed_solves} of {m.solves} re-solves failed; the last good plan was kept")
    if m.creep_failed:
        err.print(
            f"[bold yellow]warning:[/] the train was left {-m.stop_error_m:.2f} m short of the stop "
            f"and no creep could take it there (after {m.creeps} creeps)",
            highlight=False,
        )
    if m.status != "arrived":
        err.print(
            f"[bold yellow]warning:[/] the train did not come to rest within the time-out "
            f"({result.log.final_t_s:.0f} s): it is at {m.final_position_m:.1f} m of {m.target_position_m:.1f} m",
            highlight=False,
        )
        raise typer.Exit(code=1)


@app.command("montecarlo")
def montecarlo_cmd(
    scenario: Annotated[str, typer.Argument(help="A scenario TOML file or a built-in name.")],
    seeds: Annotated[int, typer.Option("--seeds", min=1, max=100000, help="Number of seeds (runs).")] = 20,
    out_dir: Annotated[
        Path | None, typer.Option("--out", help="Output folder [default: railmpc-out/montecarlo/NAME].")
    ] = None,
    jobs: Annotated[int | None, typer.Option("--jobs", min=1, help="Worker processes [default: the cores].")] = None,
    seed0: Annotated[int, typer.Option("--seed0", min=0, help="The first seed.")] = 0,
    force: Annotated[
        bool, typer.Option("--force", help="Replace files in the output folder that railmpc did not write.")
    ] = False,
) -> None:
    """Run one scenario over many noise seeds in parallel; write runs.csv (a row per run,
    errors included), summary.json (mean, median, p95, max of each metric; the share of
    stops within +-0.3 / 0.5 / 1 m) and stop_errors.png.

    Exit codes: 0 every run finished, 1 some run raised (its row has the error), 2 bad input.
    """
    from railmpc.montecarlo import run_campaign

    if out_dir is not None:
        _check_out(out_dir)
    try:
        spec = load_scenario(scenario)
    except ScenarioError as e:
        raise _fail(str(e)) from None
    if spec.schedule.is_journey:
        raise _fail(f"{scenario}: montecarlo runs single trips; this schedule is a journey of several sections")
    target = out_dir if out_dir is not None else Path("railmpc-out") / "montecarlo" / spec.name
    from railmpc.montecarlo import MONTECARLO_FILES

    _check_out(target, MONTECARLO_FILES, force)
    with _counting_progress() as bar:
        task = bar.add_task(spec.name, total=seeds, info="")
        within = [0, 0]

        def done(row: dict[str, object]) -> None:
            e = row.get("stop_error_m")
            if isinstance(e, float):
                within[0] += abs(e) <= 0.3
                within[1] += 1
            bar.update(task, advance=1, info=f"{within[0]}/{within[1]} within ±0.3 m")

        campaign = run_campaign(spec, seeds, target, jobs=jobs, seed0=seed0, on_done=done)
    stats = campaign.summary["metrics"].get("stop_error_m", {})
    table = Table(title=escape(f"{spec.name}: {seeds} seeds"), title_justify="left")
    for col in ("metric", "mean", "median", "p95", "max"):
        table.add_column(col, justify="left" if col == "metric" else "right")
    for name, st in campaign.summary["metrics"].items():
        table.add_row(escape(name), *(f"{st[k]:.4g}" for k in ("mean", "median", "p95", "max")))
    out.print(table)
    if stats:
        out.print(
            f"stops within ±0.3 m: {stats['within_0.3_m']:.0%}, ±0.5 m: {stats['within_0.5_m']:.0%}, "
            f"±1 m: {stats['within_1.0_m']:.0%}; |stop error| p95 {stats['abs_p95']:.3f} m, "
            f"max {stats['abs_max']:.3f} m",
            highlight=False,
        )
    crept, first = campaign.summary["runs_that_crept"], campaign.summary["metrics"].get("first_stop_error_m", {})
    if crept and first:
        out.print(
            f"{crept} of {seeds} runs crept on after stopping short (first stops within ±0.3 m: "
            f"{first['within_0.3_m']:.0%})",
            highlight=False,
        )
    out.print(f"wrote {target / 'runs.csv'}, {target / 'summary.json'}, {target / 'stop_errors.png'}", highlight=False)
    gave_up = campaign.summary["runs_left_short"]
    if gave_up:
        seeds_short = ", ".join(str(s) for s in gave_up)
        err.print(
            f"[bold yellow]warning:[/] {len(gave_up)} run(s) left short with no creep to take them to the stop "
            f"(seeds {seeds_short})",
            highlight=False,
        )
    errors = campaign.summary["errors"]
    if errors:
        err.print(f"[bold yellow]warning:[/] {len(errors)} run(s) raised; see the error column of runs.csv")
        raise typer.Exit(code=1)


reproduce_app = typer.Typer(
    no_args_is_help=True,
    help="Reproduce a publication's results side by side with ours.",
    add_completion=False,
    rich_markup_mode=None,
)
app.add_typer(reproduce_app, name="reproduce")


@reproduce_app.command("thesis")
def reproduce_thesis_cmd(
    out_dir: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("railmpc-out/thesis"),
    jobs: Annotated[int | None, typer.Option("--jobs", min=1, help="Worker processes [default: the cores].")] = None,
    only: Annotated[
        str | None, typer.Option("--only", help="Comma-separated name patterns, e.g. '*tp1*,*tp2-min-time*'.")
    ] = None,
    seeds: Annotated[
        int, typer.Option("--seeds", min=0, max=10000, help="Also run each disturbed case over N seeds.")
    ] = 0,
    force: Annotated[
        bool,
        typer.Option("--force", help="Replace the output folder even if it is not an earlier reproduction."),
    ] = False,
) -> None:
    """Run every Chapter 8 case of the thesis (and our variants); write table.csv,
    table.md, kpis.json, each case's response and computation-time figures, and one
    self-contained index.html.

    Exit codes: 0 every row ran and meets its figures, 1 some row raised or missed
    them (everything is still written), 2 bad input (nothing is written).
    """
    from railmpc.reproduction import ReproduceError, reproduce, thesis_cases

    try:
        names = thesis_cases(only)
    except ReproduceError as e:
        raise _fail(str(e)) from None
    from railmpc.report.reproduce import REPRODUCE_COMMAND

    _check_out(out_dir, force=force, whole=REPRODUCE_COMMAND)
    with _counting_progress() as bar:
        task = bar.add_task("thesis cases", total=len(names), info="")

        def case_done(row: dict[str, object]) -> None:
            bar.update(task, advance=1, info=str(row.get("name", "")))

        camp: list[object] = [None]

        def campaign(name: str, n: int) -> None:
            camp[0] = bar.add_task(name, total=n, info="")

        def seed_done(row: dict[str, object]) -> None:
            if camp[0] is not None:
                bar.update(camp[0], advance=1)  # type: ignore[arg-type]

        rep = reproduce(out_dir, names, jobs, seeds, case_done, campaign, seed_done, force=force)
    verdicts = rep.verdicts()
    n = len(names)
    title = f"thesis Chapter 8: {n} case{'s' if n != 1 else ''} in {rep.wall_s / 60:.1f} min"
    table = Table(title=title, title_justify="left")
    table.add_column("case", overflow="fold")
    table.add_column("fig.", no_wrap=True)
    for col in ("overshoot [m]", "trip time [s]", "energy [J]"):
        table.add_column(escape(f"{col}\nthesis/ours"), justify="right", no_wrap=True)
    table.add_column("ok", no_wrap=True)
    for c in rep.cases:
        k = rep.kpis[c.name]

        def pair(theirs: float | None, ours: object, fmt: str) -> str:
            a = "—" if theirs is None else fmt.format(theirs)
            b = fmt.format(ours) if isinstance(ours, (int, float)) else "—"
            return f"{a}/{b}"

        final = k.get("final_position_m")
        over = final - c.destination_m if isinstance(final, (int, float)) else None
        verdict = verdicts[c.name][0]
        style = {"FAIL": "[red]FAIL[/]", "pass": "[green]pass[/]"}.get(verdict, verdict)
        table.add_row(
            escape(c.name.removeprefix("thesis-")),
            c.figure or "",
            pair(c.thesis_overshoot_m, over, "{:+.2f}"),
            pair(c.thesis_trip_s, k.get("trip_time_s"), "{:.1f}"),
            pair(c.thesis_energy_j, k.get("energy_j"), "{:.0f}"),
            style if k.get("status") != "error" else "[red]error[/]",
        )
    out.print(table)
    out.print(
        f"wrote {out_dir / 'index.html'}, {out_dir / 'table.md'}, {out_dir / 'table.csv'}, "
        f"{out_dir / 'kpis.json'}, {out_dir / 'figures'}/",
        highlight=False,
        soft_wrap=True,
    )
    failed = [n for n, (v, _) in verdicts.items() if v == "FAIL"]
    errors = [c.name for c in rep.cases if rep.kpis[c.name].get("status") == "error"]
    if errors:
        err.print(f"[bold yellow]warning:[/] {len(errors)} case(s) raised: {', '.join(errors)}", highlight=False)
    if failed:
        err.print(
            f"[bold yellow]warning:[/] {len(failed)} row(s) miss their figures: "
            + "; ".join(f"{n} ({verdicts[n][1]})" for n in failed),
            highlight=False,
        )
    if errors or failed:
        raise typer.Exit(code=1)


def _run_journey(spec: ScenarioSpec, target: Path, as_json: bool, no_figures: bool) -> None:
    """``railmpc run`` on a journey: every section in closed loop, a table of sections."""
    from railmpc.journey import run_journey, write_journey_outputs

    sch = spec.schedule
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err,
        transient=True,
        disable=not err.is_terminal,
    ) as bar:
        n = len(sch.sections())
        task = bar.add_task(spec.name, total=sch.destination_m - sch.origin_m, info="")

        def tick(i: int, y: object) -> None:
            s, v = y.s, y.v  # type: ignore[attr-defined]
            info = f"section {i + 1}/{n}  s={s:8.0f} m  v={v * 3.6:5.1f} km/h"
            bar.update(task, completed=s - sch.origin_m, info=info)

        try:
            result = run_journey(spec, on_period=tick)
        except ScenarioError as e:
            raise _fail(str(e)) from None
    paths = write_journey_outputs(result, target, figures=not no_figures)
    d = result.to_dict()
    if as_json:
        out.print_json(json_text(result.to_json()))
    else:
        table = Table(title=f"{spec.name}: {d['sections_run']} sections")
        cols = ("section", "from [m]", "to [m]", "stop error [m]", "arrival [s]", "window [s]", "overspeed [m/s]",
                "energy [kWh]", "max solve [s]")  # fmt: skip
        for col in cols:
            table.add_column(escape(col), justify="right")
        for s in d["sections"]:
            lo, hi = s["window_s"]
            mark = "" if s["on_time"] else " [bold red]late/early[/]"
            table.add_row(
                str(s["index"] + 1), f"{s['from_m']:.0f}", f"{s['to_m']:.0f}", f"{s['stop_error_m']:+.3f}",
                f"{s['arrival_s']:.1f}{mark}", escape(f"[{lo:.0f}, {hi:.0f}]" if hi is not None else f"[{lo:.0f}, -]"),
                f"{s['max_overspeed_mps']:+.3f}", f"{s['energy_kwh']:.2f}", f"{s['solve_time_max_s']:.2f}",
            )  # fmt: skip
        table.add_row(
            "journey", "", "", f"{d['max_abs_stop_error_m']:.3f} (worst)", f"{d['arrival_s']:.1f}",
            f"{d['arrivals_on_time']}/{d['sections_run']} on time", f"{d['max_overspeed_mps']:+.3f}",
            f"{d['energy_kwh']:.2f}", f"{d['solve_time_max_s']:.2f}",
        )  # fmt: skip
        out.print(table)
        out.print(f"computing time {d['wall_s']:.1f} s; wrote {', '.join(str(p) for p in paths)}", highlight=False)
    if not result.arrived:
        last = result.sections[-1]
        err.print(
            f"[bold yellow]warning:[/] section {last.index + 1} did not come to rest within its time-out: the train is "
            f"at {last.result.metrics.final_position_m:.1f} m of {last.section.to_m:.1f} m; the journey stopped there",
            highlight=False,
        )
        raise typer.Exit(code=1)


def _load(scenario: str, closed_loop: bool = True) -> ScenarioSpec:
    try:
        spec = load_scenario(scenario, closed_loop=closed_loop)
    except ScenarioError as e:
        raise _fail(str(e)) from None
    _model_notes(spec)
    return spec


def _size_warnings(spec: ScenarioSpec) -> None:
    from railmpc.scenario.loader import size_warnings

    for w in size_warnings(spec):
        err.print(f"[bold yellow]warning:[/] {escape(w)}", highlight=False, soft_wrap=True)


def _model_notes(spec: ScenarioSpec) -> None:
    """Say what the scenario describes that the model leaves out."""
    if spec.track.tunnels and spec.train.tunnel_resistance:
        err.print(
            f"[yellow]note:[/] the track has {len(spec.track.tunnels)} tunnels; their extra resistance "
            "(the train's tunnel resistance) is not modelled",
            highlight=False,
        )


@app.command("runtime")
def runtime_cmd(
    scenario: Annotated[str, typer.Argument(help="A scenario TOML file or a built-in name.")],
    out_dir: Annotated[
        Path | None, typer.Option("--out", help="Output folder [default: railmpc-out/NAME/runtime].")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout.")] = False,
    no_figures: Annotated[bool, typer.Option("--no-figures", help="Skip the PNG figure.")] = False,
    force: Annotated[
        bool, typer.Option("--force", help="Replace files in the output folder that railmpc did not write.")
    ] = False,
) -> None:
    """The minimum running time of every section by the max-effort envelope (full traction
    forwards, full braking backwards from every stop and lower limit): no optimiser, the
    calculation of running-time tools such as OSRD and TrainRuns.jl."""
    from railmpc.planning.api import RUNTIME_FILES, min_running_times, write_runtime

    if out_dir is not None:
        _check_out(out_dir)
    spec = _load(scenario, closed_loop=False)
    target = out_dir or Path("railmpc-out") / spec.name / "runtime"
    _check_out(target, RUNTIME_FILES, force)
    try:
        report = min_running_times(spec)
    except ValueError as e:
        raise _fail(f"{scenario}: {e}") from None
    paths = write_runtime(report, target, figures=not no_figures)
    if as_json:
        out.print_json(json_text(report.to_dict()))
        return
    table = Table(title=f"{spec.name}: minimum running time (max-effort envelope)")
    for col in ("section", "from [m]", "to [m]", "min running time [s]", "scheduled [s]", "top speed [km/h]"):
        table.add_column(escape(col), justify="right")
    for i, (sec, env) in enumerate(report.sections, start=1):
        allowed = f"{sec.allowance_s:.1f}" if math.isfinite(sec.allowance_s) else "-"
        table.add_row(
            str(i), f"{sec.from_m:.1f}", f"{sec.to_m:.1f}", f"{env.running_time_s:.1f}", allowed,
            f"{env.v_mps.max() * 3.6:.1f}",
        )  # fmt: skip
    table.add_row("total", "", "", f"{report.total_s:.1f}", "", "")
    out.print(table)
    out.print(f"wrote {', '.join(str(p) for p in paths)}", highlight=False, soft_wrap=True)


@app.command("plan")
def plan_cmd(
    scenario: Annotated[str, typer.Argument(help="A scenario TOML file or a built-in name.")],
    formulation: Annotated[str, typer.Option("--formulation", help="convex (SOCP) or nonconvex (NLP).")] = "convex",
    objective: Annotated[
        str | None,
        typer.Option(
            "--objective", help="min-time, min-energy or mixed [default: min-energy if the scenario's w_e > 0]."
        ),
    ] = None,
    running_time: Annotated[
        float | None,
        typer.Option("--running-time", help="Running time of each section [s] [default: the schedule's]."),
    ] = None,
    energy_weight: Annotated[
        float, typer.Option("--energy-weight", help="mixed: seconds one kWh at the pantograph is worth.")
    ] = 60.0,
    intervals: Annotated[int, typer.Option("--intervals", min=10, max=20000, help="N, intervals per section.")] = 300,
    v_start: Annotated[float, typer.Option("--v-start", min=0.0, help="Speed at the start [m/s].")] = 0.0,
    v_end: Annotated[float, typer.Option("--v-end", min=0.0, help="Speed at the end [m/s].")] = 0.0,
    out_dir: Annotated[
        Path | None, typer.Option("--out", help="Output folder [default: railmpc-out/NAME/plan].")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout.")] = False,
    no_figures: Annotated[bool, typer.Option("--no-figures", help="Skip the PNG figure.")] = False,
    force: Annotated[
        bool, typer.Option("--force", help="Replace files in the output folder that railmpc did not write.")
    ] = False,
) -> None:
    """The optimal open-loop trajectory of every section (no plant, no delays): profile CSV,
    energy (wheel and pantograph), trip time and a figure of the line."""
    from railmpc.planning.api import PLAN_FILES, plan_scenario, write_plan
    from railmpc.planning.planner import Objective, PlanError

    if out_dir is not None:
        _check_out(out_dir)
    spec = _load(scenario, closed_loop=False)
    if formulation not in ("convex", "nonconvex"):
        raise _fail(f"--formulation: {formulation!r} is neither convex nor nonconvex")
    choices = [o.value for o in Objective]
    if objective is not None and objective not in choices:
        raise _fail(f"--objective: {objective!r} is none of {', '.join(choices)}")
    obj = (
        Objective(objective) if objective else (Objective.MIN_ENERGY if spec.controller.w_e > 0 else Objective.MIN_TIME)
    )
    if running_time is not None and running_time <= 0:
        raise _fail(f"--running-time: {running_time:g} s must be positive")
    target = out_dir or Path("railmpc-out") / spec.name / "plan"
    _check_out(target, PLAN_FILES, force)
    try:
        report = plan_scenario(spec, formulation, obj, running_time, energy_weight, intervals, v_start, v_end)
    except PlanError as e:
        raise _fail(f"{scenario}: {e}") from None
    paths = write_plan(report, target, figures=not no_figures)
    late = [p for p in report.sections if p.late_s > 0.05]
    if as_json:
        out.print_json(json_text(report.to_dict()))
    else:
        table = Table(title=f"{spec.name}: {formulation} plan, {obj.value}")
        for col in (
            "section",
            "from [m]",
            "to [m]",
            "time [s]",
            "limit [s]",
            "wheel [MJ]",
            "pantograph [kWh]",
            "solve [s]",
        ):
            table.add_column(escape(col), justify="right")
        for i, p in enumerate(report.sections, start=1):
            lim = p.request.running_time_s
            table.add_row(
                str(i), f"{p.request.from_m:.1f}", f"{p.request.to_m:.1f}", f"{p.trip_time_s:.1f}",
                "-" if lim is None or obj is Objective.MIN_TIME else f"{lim:.1f}", f"{p.energy_j / 1e6:.2f}",
                f"{p.energy_kwh:.2f}", f"{p.build_s + p.solve_s:.2f}",
            )  # fmt: skip
        table.add_row(
            "total",
            "",
            "",
            f"{report.trip_time_s:.1f}",
            "",
            f"{report.energy_j / 1e6:.2f}",
            f"{report.energy_kwh:.2f}",
            "",
        )
        out.print(table)
        out.print(f"wrote {', '.join(str(p) for p in paths)}", highlight=False, soft_wrap=True)
    for p in late:
        err.print(
            f"[bold yellow]warning:[/] section {p.request.from_m:g}-{p.request.to_m:g} m cannot be run in "
            f"{p.request.running_time_s:g} s: the plan is {p.late_s:.1f} s late",
            highlight=False,
        )


@app.command("sweep")
def sweep_cmd(
    sweep_file: Annotated[Path, typer.Argument(help="A sweep file (TOML): base scenario, grid, seeds.")],
    out_dir: Annotated[
        Path | None, typer.Option("--out", help="Output folder [default: railmpc-out/sweep/NAME].")
    ] = None,
    jobs: Annotated[int | None, typer.Option("--jobs", min=1, help="Worker processes [default: the cores].")] = None,
    scheduler: Annotated[
        str | None,
        typer.Option("--scheduler", help="A Dask scheduler address (tcp://host:8786), or local:N for a LocalCluster."),
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Replace files in the output folder that railmpc did not write.")
    ] = False,
) -> None:
    """Run a parameter sweep: every combination of the grid, every seed; one row per run in
    results.parquet, written as runs finish. Running it again skips the runs already done.
    By default on a local process pool; with --scheduler on a Dask distributed cluster."""
    from railmpc.sweep import SWEEP_FILES, check_scheduler, dask_rows, expand, load_sweep, run_sweep

    if not sweep_file.is_file():
        raise _fail(f"{sweep_file}: no such file")
    if out_dir is not None:
        _check_out(out_dir)
    try:
        sweep, base = load_sweep(sweep_file)
        runs = expand(sweep, base, str(sweep_file))
    except ScenarioError as e:
        raise _fail(str(e)) from None
    target = out_dir if out_dir is not None else Path("railmpc-out") / "sweep" / sweep_file.stem
    _check_out(target, SWEEP_FILES, force)
    try:
        engine = None if scheduler is None else dask_rows(check_scheduler(scheduler))
    except ScenarioError as e:
        raise _fail(str(e)) from None
    with _counting_progress() as bar:
        task = bar.add_task(sweep_file.stem, total=len(runs), info="")
        errors = 0

        import time

        t_start, finished = time.perf_counter(), 0

        def done(row: dict[str, object]) -> None:
            nonlocal errors, finished
            errors += row.get("status") == "error"
            finished += 1
            rate = 60.0 * finished / max(time.perf_counter() - t_start, 1e-9)
            bar.update(task, advance=1, info=f"{rate:.1f} runs/min" + (f", {errors} errors" if errors else ""))

        def start(skipped: int) -> None:
            # the bar counts this call's runs only: runs already done would make the rate, and
            # so the time remaining, look far better than it is
            bar.update(task, total=len(runs) - skipped, info=f"{skipped} already done" if skipped else "")

        result = run_sweep(runs, target, jobs, on_done=done, rows_of=engine, on_start=start)
        bar.update(task, completed=result.ran)
    from railmpc.report.sweep import write_summary

    paths = [target / "results.parquet", *write_summary(result.rows, sweep.grid, sweep_file.stem, target)]
    out.print(
        f"{len(runs)} runs ({result.ran} run now, {result.skipped} already done); "
        f"wrote {', '.join(str(p) for p in paths)}",
        highlight=False,
    )
    failed = [r for r in result.rows if r.get("status") == "error"]
    if failed:
        err.print(f"[bold yellow]warning:[/] {len(failed)} runs raised; their errors are in results.parquet")
        raise typer.Exit(code=1)


@app.command("scenarios")
def scenarios_cmd(
    show: Annotated[str | None, typer.Option("--show", help="Print a built-in as a complete TOML file.")] = None,
) -> None:
    """List the built-in scenarios, or print one as TOML."""
    if show is not None:
        if show not in builtin_names():
            raise _fail(f"{show}: not a built-in scenario (run 'railmpc scenarios' to list them)")
        typer.echo(scenario_to_toml(load_scenario(show)), nl=False)
        return
    table = Table(title="built-in scenarios", title_justify="left")
    table.add_column("name")
    table.add_column("description")
    for name in builtin_names():
        table.add_row(escape(name), escape(load_scenario(name).description))
    out.print(table)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
