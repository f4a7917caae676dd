"""``railmpc run`` (one trip or a journey) and ``railmpc scenarios``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.progress import (
    BarColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from railmpc.api import RunResult, run, write_outputs
from railmpc.cli.app import ForceOption, app, check_out, err, fail, model_notes, out, size_warnings
from railmpc.metrics import Metrics
from railmpc.plain import json_text
from railmpc.plant import Measurement
from railmpc.scenario import ScenarioError, builtin_names, load_scenario, scenario_to_toml
from railmpc.scenario.builtins import DEFAULT_SCENARIO
from railmpc.scenario.schema import ScenarioSpec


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
    if m.auxiliary_kwh > 0:
        row("of which auxiliaries [kWh]", f"{m.auxiliary_kwh:.2f}")
    row("max overspeed [m/s]", f"{m.max_overspeed_mps:.3f}")
    row("traction & braking together [s]", f"{m.both_applied_s:.2f}")
    row("traction <-> braking reversals", str(m.force_reversals))
    if m.interlock_cuts:
        row("commands cut by the interlock", str(m.interlock_cuts))
    if m.deadline_misses:
        row("re-solves past their deadline", f"{m.deadline_misses} (up to {m.max_overrun_s:.3f} s over)")
    row("solves (failed)", f"{m.solves} ({m.failed_solves})")
    if m.inaccurate_solves:
        row("of them solved to reduced accuracy", str(m.inaccurate_solves))
    if m.braking_holds:
        row("re-plans holding the final braking", str(m.braking_holds))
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
    seed: Annotated[
        int | None,
        typer.Option(
            "--seed",
            min=0,
            help="The noise seed (simulation.seed): the run a montecarlo campaign made for it, "
            "with its trajectory and figures [default: the scenario's].",
        ),
    ] = None,
    force: ForceOption = False,
) -> None:
    """Run one closed-loop trip; print its KPIs, write metrics, trajectory and figures.

    Exit codes: 0 the train arrived, 1 it did not come to rest in time (results are
    still written), 2 bad input (nothing is written).
    """
    if out_dir is not None and not check:
        check_out(out_dir)  # the place itself, at once; what it holds once the scenario is known
    try:
        spec = load_scenario(scenario)
    except ScenarioError as e:
        raise fail(str(e)) from None
    name = spec.name
    if seed is not None:
        from railmpc.montecarlo import seeded

        if not spec.simulation.random_sources:
            err.print(
                f"[yellow]note:[/] {escape(spec.name)} draws nothing at random: --seed {seed} runs the trip "
                "every other seed runs",
                highlight=False,
                soft_wrap=True,
            )
        name, spec = f"{spec.name}-seed{seed}", seeded(spec, seed)
    size_warnings(spec)
    try:
        _passing_notes(spec)
    except ScenarioError as e:  # (a section that is bad input: the same line as its run)
        raise fail(str(e)) from None
    if check:
        _check_builds(scenario, spec)
        return
    model_notes(spec)
    target = out_dir if out_dir is not None else Path("railmpc-out") / name
    from railmpc.api import RUN_FILES
    from railmpc.journey import JOURNEY_FILES

    check_out(target, JOURNEY_FILES if spec.schedule.is_journey else RUN_FILES, force)
    if spec.schedule.is_journey:
        _run_journey(spec, target, as_json, no_figures)
        return
    result = _run_with_progress(spec)
    paths = write_outputs(result, target, figures=not no_figures)
    m = result.metrics
    if as_json:
        out.print_json(json_text(m.to_dict()))
    else:
        out.print(_kpi_table(result))
        out.print(f"wrote {', '.join(str(p) for p in paths)}", highlight=False, soft_wrap=True)
    _warn_of(result)


def _passing_notes(spec: ScenarioSpec) -> None:
    """Say which passing windows cannot be kept together with their arrival (the plans drop
    their earliest times: :func:`railmpc.scenario.build.passing_conflicts`)."""
    from railmpc.journey import section_spec
    from railmpc.planning.sections import scenario_sections
    from railmpc.scenario.build import passing_conflicts

    sections = scenario_sections(spec)
    timed = [p for sec in sections for p in sec.passing] + list(spec.schedule.passing_points)
    if not any(p.earliest_s is not None for p in timed):
        return  # (nothing to check: no section is built twice)
    for i, sec in enumerate(sections):
        sub = section_spec(spec, i, sec, sec.from_m, sec.depart_s) if spec.schedule.is_journey else spec
        for at_m, arrive_s in passing_conflicts(sub).items():
            err.print(
                f"[yellow]note:[/] the passing point at {at_m:g} m cannot keep its earliest time together with the "
                f"arrival at {sec.to_m:g} m: passing then, the train arrives at {sec.depart_s + arrive_s:.1f} s at "
                f"the earliest, after its window ends ({sec.arrive_max_s:g} s); the plans pass it early",
                highlight=False,
                soft_wrap=True,
            )


def _check_builds(scenario: str, spec: ScenarioSpec) -> None:
    """``--check``: build the controller of every section; say the scenario is valid."""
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


def _run_with_progress(spec: ScenarioSpec) -> RunResult:
    """The trip, with a progress bar of the distance run (on a terminal)."""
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

        def tick(y: Measurement) -> None:
            bar.update(task, completed=y.s - spec.schedule.origin_m, info=f"t={y.t:7.1f} s  v={y.v:5.2f} m/s")

        return run(spec, on_period=tick)


def _warn_of(result: RunResult) -> None:
    """Failed re-solves, a train left short, a time-out (exit 1)."""
    m = result.metrics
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
            raise fail(str(e)) from None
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
    missed = [p for p in d["timing_points"] if not p["ok"]]
    if missed:
        where = "; ".join(f"{p['position_m']:g} m at {p['time_s']:.1f} s, window {p['window_s']}" for p in missed[:3])
        more = f" and {len(missed) - 3} more" if len(missed) > 3 else ""
        err.print(
            f"[bold yellow]warning:[/] {len(missed)} of {len(d['timing_points'])} timing points missed: {where}{more}",
            highlight=False,
            soft_wrap=True,
        )
    if not result.arrived:
        last = result.sections[-1]
        err.print(
            f"[bold yellow]warning:[/] section {last.index + 1} did not come to rest within its time-out: the train is "
            f"at {last.result.metrics.final_position_m:.1f} m of {last.section.to_m:.1f} m; the journey stopped there",
            highlight=False,
        )
        raise typer.Exit(code=1)


@app.command("scenarios")
def scenarios_cmd(
    show: Annotated[str | None, typer.Option("--show", help="Print a built-in as a complete TOML file.")] = None,
) -> None:
    """List the built-in scenarios, or print one as TOML."""
    if show is not None:
        if show not in builtin_names():
            raise fail(f"{show}: not a built-in scenario (run 'railmpc scenarios' to list them)")
        typer.echo(scenario_to_toml(load_scenario(show)), nl=False)
        return
    table = Table(title="built-in scenarios", title_justify="left")
    table.add_column("name")
    table.add_column("description")
    for name in builtin_names():
        table.add_row(escape(name), escape(load_scenario(name).description))
    out.print(table)
