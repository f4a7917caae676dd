"""``railmpc runtime`` and ``railmpc plan``: open-loop work, no plant."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.markup import escape
from rich.table import Table

from railmpc.cli.app import ForceOption, app, check_out, err, fail, load, out
from railmpc.plain import json_text

if TYPE_CHECKING:
    from railmpc.planning.api import PlanReport
    from railmpc.planning.planner import Objective, PlannedSection


JsonOption = Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout.")]
NoFigureOption = Annotated[bool, typer.Option("--no-figures", help="Skip the PNG figure.")]


@app.command("runtime")
def runtime_cmd(
    scenario: Annotated[str, typer.Argument(help="A scenario TOML file or a built-in name.")],
    out_dir: Annotated[
        Path | None, typer.Option("--out", help="Output folder [default: railmpc-out/NAME/runtime].")
    ] = None,
    as_json: JsonOption = False,
    no_figures: NoFigureOption = False,
    force: ForceOption = False,
) -> None:
    """The minimum running time of every section by the max-effort envelope (full traction
    forwards, full braking backwards from every stop and lower limit): no optimiser, the
    calculation of running-time tools such as OSRD and TrainRuns.jl."""
    from railmpc.planning.api import RUNTIME_FILES, min_running_times, write_runtime

    if out_dir is not None:
        check_out(out_dir)
    spec = load(scenario, closed_loop=False)
    target = out_dir or Path("railmpc-out") / spec.name / "runtime"
    check_out(target, RUNTIME_FILES, force)
    try:
        report = min_running_times(spec)
    except ValueError as e:
        raise fail(f"{scenario}: {e}") from None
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
    as_json: JsonOption = False,
    no_figures: NoFigureOption = False,
    force: ForceOption = False,
) -> None:
    """The optimal open-loop trajectory of every section (no plant, no delays): profile CSV,
    energy (wheel and pantograph), trip time and a figure of the line."""
    from railmpc.planning.api import PLAN_FILES, plan_scenario, write_plan
    from railmpc.planning.planner import Objective, PlanError

    if out_dir is not None:
        check_out(out_dir)
    spec = load(scenario, closed_loop=False)
    if formulation not in ("convex", "nonconvex"):
        raise fail(f"--formulation: {formulation!r} is neither convex nor nonconvex")
    choices = [o.value for o in Objective]
    if objective is not None and objective not in choices:
        raise fail(f"--objective: {objective!r} is none of {', '.join(choices)}")
    obj = (
        Objective(objective) if objective else (Objective.MIN_ENERGY if spec.controller.w_e > 0 else Objective.MIN_TIME)
    )
    if running_time is not None and running_time <= 0:
        raise fail(f"--running-time: {running_time:g} s must be positive")
    target = out_dir or Path("railmpc-out") / spec.name / "plan"
    check_out(target, PLAN_FILES, force)
    try:
        report = plan_scenario(spec, formulation, obj, running_time, energy_weight, intervals, v_start, v_end)
    except PlanError as e:
        raise fail(f"{scenario}: {e}") from None
    paths = write_plan(report, target, figures=not no_figures)
    late = [p for p in report.sections if p.late_s > 0.05]
    if as_json:
        out.print_json(json_text(report.to_dict()))
    else:
        table = _plan_table(report, f"{spec.name}: {formulation} plan, {obj.value}", obj)
        out.print(table)
        out.print(f"wrote {', '.join(str(p) for p in paths)}", highlight=False, soft_wrap=True)
    _warn(report, late)


def _warn(report: PlanReport, late: list[PlannedSection]) -> None:
    """The warnings of a plan: sections that cannot be run in their time, outer loops that
    did not settle, replays that did not follow the plan."""
    for p in late:
        err.print(
            f"[bold yellow]warning:[/] section {p.request.from_m:g}-{p.request.to_m:g} m cannot be run in "
            f"{p.request.running_time_s:g} s: the plan is {p.late_s:.1f} s late",
            highlight=False,
        )
    for p in report.sections:
        if not p.converged:
            err.print(
                f"[bold yellow]warning:[/] section {p.request.from_m:g}-{p.request.to_m:g} m: the plan's speeds did "
                f"not settle in {p.solves} solves (the Davis and power tangents); it may be off its optimum",
                highlight=False,
            )
    for i in report.flagged:
        p, r = report.sections[i], report.replays[i]
        arrival = f"arrives at {r.arrival_s:.1f} s" if math.isfinite(r.arrival_s) else "does not arrive"
        if p.request.v_end_mps > 0:
            end = f"passes the end at {r.end_speed_mps:.2f} m/s (the plan: {p.request.v_end_mps:g} m/s)"
        else:
            end = f"comes to rest {r.end_position_m - p.request.to_m:+.2f} m from the stop"
        err.print(
            f"[bold yellow]warning:[/] section {p.request.from_m:g}-{p.request.to_m:g} m: the train driven by the "
            f"plan's forces {arrival} (the plan: {p.trip_time_s:.1f} s) and {end}",
            highlight=False,
        )


def _plan_table(report: PlanReport, title: str, obj: Objective) -> Table:
    """Time, energy and solve time of each planned section, and the totals."""
    from railmpc.planning.planner import Objective

    table = Table(title=title)
    for col in (
        "section",
        "from [m]",
        "to [m]",
        "time [s]",
        "limit [s]",
        "wheel [MJ]",
        "pantograph [kWh]",
        "solve [s]",
        "replayed [s]",
    ):
        table.add_column(escape(col), justify="right")
    for i, p in enumerate(report.sections, start=1):
        lim = p.request.running_time_s
        table.add_row(
            str(i), f"{p.request.from_m:.1f}", f"{p.request.to_m:.1f}", f"{p.trip_time_s:.1f}",
            "-" if lim is None or obj is Objective.MIN_TIME else f"{lim:.1f}", f"{p.energy_j / 1e6:.2f}",
            f"{p.energy_kwh:.2f}", f"{p.build_s + p.solve_s:.2f}", _replayed(report, i - 1),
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
        "",
    )
    return table


def _replayed(report: PlanReport, i: int) -> str:
    """Section ``i``'s replayed arrival, marked when the replay is flagged."""
    if not report.replays:
        return "-"
    r = report.replays[i]
    shown = f"{r.arrival_s:.1f}" if math.isfinite(r.arrival_s) else "no arrival"
    return f"{shown} (flagged)" if r.flagged else shown
