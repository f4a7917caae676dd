"""``railmpc montecarlo`` and ``railmpc sweep``: many runs on the local cores or a Dask cluster."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.markup import escape
from rich.progress import Progress, TaskID
from rich.table import Table

from railmpc.cli.app import ForceOption, Terminated, app, check_out, counting_progress, err, fail, out
from railmpc.scenario import ScenarioError, load_scenario

if TYPE_CHECKING:
    from railmpc.montecarlo import Campaign
    from railmpc.sweep import SweepRun


def _only_new(bar: Progress, task: TaskID, total: int) -> Callable[[int], None]:
    """The bar's ``on_start``: it counts this call's runs only, since runs already done would
    make the rate, and so the time remaining, look far better than they are."""

    def start(skipped: int) -> None:
        bar.update(task, total=total - skipped, info=f"{skipped} already done" if skipped else "")

    return start


def _rate_and_errors(bar: Progress, task: TaskID) -> Callable[[dict[str, object]], None]:
    """The sweep bar's ``on_done``: a step per run, with the runs per minute and the errors."""
    import time

    t_start, finished, errors = time.perf_counter(), 0, 0

    def done(row: dict[str, object]) -> None:
        nonlocal errors, finished
        errors += row.get("status") == "error"
        finished += 1
        rate = 60.0 * finished / max(time.perf_counter() - t_start, 1e-9)
        bar.update(task, advance=1, info=f"{rate:.1f} runs/min" + (f", {errors} errors" if errors else ""))

    return done


def _note_repeated_trips(sweep_file: Path, runs: list[SweepRun], seeds: int) -> None:
    """A note when some of the sweep's points run several seeds of a scenario that draws
    nothing at random (each seed then runs the same trip)."""
    from railmpc.sweep import repeated_points

    points, fixed = repeated_points(runs)
    if fixed:
        which = (
            "no grid point draws anything at random"
            if fixed == points
            else f"{fixed} of its {points} grid points draw nothing at random"
        )
        err.print(
            f"[yellow]note:[/] {escape(str(sweep_file))}: {which} (no noise, model-error spread, solver faults or lost "
            f"readings): the {seeds} seeds of such a point run the same trip",
            highlight=False,
            soft_wrap=True,
        )


def _stopped(target: Path, key: str, why: KeyboardInterrupt) -> typer.Exit:
    """The line of a campaign stopped by an interrupt or a SIGTERM, and the shell's exit
    code for it (128 + the signal's number)."""
    from railmpc.campaigns.dataset import done_ids

    kept = len(done_ids(target, key))
    name, code = ("SIGTERM", 143) if isinstance(why, Terminated) else ("interrupt", 130)
    err.print(
        f"[bold yellow]stopped[/] ({name}): {kept} runs kept in {target / 'results'}; "
        "the same command goes on from there",
        highlight=False,
        soft_wrap=True,
    )
    return typer.Exit(code=code)


def _report_campaign(campaign: Campaign, name: str, seeds: int, target: Path, scenario: str) -> None:
    """The summary table and lines of a finished campaign (``scenario``: as it was given, for
    the command that runs its worst seed again); exit 1 if some run raised."""
    import shlex

    from railmpc.montecarlo import share_text

    stats = campaign.summary["metrics"].get("stop_error_m", {})
    table = Table(title=escape(f"{name}: {seeds} seeds"), title_justify="left")
    for col in ("metric", "mean", "median", "p95", "max"):
        table.add_column(col, justify="left" if col == "metric" else "right")
    for metric, st in campaign.summary["metrics"].items():
        table.add_row(escape(metric), *(f"{st[k]:.4g}" for k in ("mean", "median", "p95", "max")))
    out.print(table)
    if stats:
        lo, hi = stats["within_0.3_m_ci95"]
        out.print(
            f"stops within ±0.3 m: {share_text(stats['within_0.3_m'])} (95 % confidence {lo:.2%} to {hi:.2%}), "
            f"±0.5 m: {share_text(stats['within_0.5_m'])}, "
            f"±1 m: {share_text(stats['within_1.0_m'])}; |stop error| p95 {stats['abs_p95']:.3f} m, "
            f"max {stats['abs_max']:.3f} m",
            highlight=False,
            soft_wrap=True,
        )
    worst = campaign.summary["worst_stops"][:3]
    if worst:
        from railmpc.campaigns.dataset import code_digest

        named = ", ".join(f"seed {w['seed']} {w['stop_error_m']:+.3f} m" for w in worst)
        makers = {c["digest"] for c in campaign.summary.get("code", [])}
        ours = code_digest()
        with_code = (
            "" if makers == {ours} else f" with the code that made it (summary.json: code; this railmpc is {ours})"
        )
        out.print(
            f"worst stops: {named} (railmpc run {escape(shlex.quote(scenario))} --seed {worst[0]['seed']} "
            f"runs the first again{with_code})",
            highlight=False,
            soft_wrap=True,
        )
    crept, first = campaign.summary["runs_that_crept"], campaign.summary["metrics"].get("first_stop_error_m", {})
    if crept and first:
        out.print(
            f"{crept} of {seeds} runs crept on after stopping short (first stops within ±0.3 m: "
            f"{share_text(first['within_0.3_m'])})",
            highlight=False,
        )
    out.print(
        f"wrote {target / 'runs.csv'}, {target / 'summary.json'}, {target / 'stop_errors.png'} "
        f"({campaign.summary['runs']} runs, {campaign.ran} run now)",
        highlight=False,
    )
    code = campaign.summary.get("code", [])
    if len(code) > 1 or (code and code[0]["runs_before"] > 0):
        made = (["code not recorded"] if code[0]["runs_before"] > 0 else []) + [
            f"{c['digest']} after {c['runs_before']} runs" if c["runs_before"] else c["digest"] for c in code
        ]
        err.print(
            f"[bold yellow]note:[/] the runs in {target} were made by more than one railmpc "
            f"(summary.json: code): {', then '.join(made)}",
            highlight=False,
        )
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


@app.command("montecarlo")
def montecarlo_cmd(
    scenario: Annotated[str, typer.Argument(help="A scenario TOML file or a built-in name.")],
    seeds: Annotated[int, typer.Option("--seeds", min=1, max=100000, help="Number of seeds (runs).")] = 20,
    out_dir: Annotated[
        Path | None, typer.Option("--out", help="Output folder [default: railmpc-out/montecarlo/NAME].")
    ] = None,
    jobs: Annotated[int | None, typer.Option("--jobs", min=1, help="Worker processes [default: the cores].")] = None,
    seed0: Annotated[int, typer.Option("--seed0", min=0, help="The first seed.")] = 0,
    scheduler: Annotated[
        str | None,
        typer.Option("--scheduler", help="A Dask scheduler address (tcp://host:8786), or local:N for a LocalCluster."),
    ] = None,
    force: ForceOption = False,
) -> None:
    """Run one scenario over many noise seeds in parallel (on the local cores, or on a Dask
    cluster); write runs.csv (a row per run, errors included), summary.json (mean, median,
    p95, max of each metric; the share of stops within +-0.3 / 0.5 / 1 m, the first with
    its 95 % confidence interval) and stop_errors.png. Finished runs are kept in
    results/ as they finish: the same command again (after a kill, or with more seeds)
    makes only the seeds not yet there.

    Exit codes: 0 every run finished, 1 some run raised (its row has the error), 2 bad input,
    130 interrupted, 143 stopped by SIGTERM (both keep every run finished until then).
    """
    from railmpc.montecarlo import run_campaign
    from railmpc.sweep import check_scheduler

    if out_dir is not None:
        check_out(out_dir)
    try:
        if scheduler is not None:
            check_scheduler(scheduler)
    except ScenarioError as e:
        raise fail(str(e)) from None
    try:
        spec = load_scenario(scenario)
    except ScenarioError as e:
        raise fail(str(e)) from None
    if spec.schedule.is_journey:
        raise fail(f"{scenario}: montecarlo runs single trips; this schedule is a journey of several sections")
    if not spec.simulation.random_sources:
        raise fail(
            f"{scenario}: simulation draws nothing at random (no sensor or process noise, model-error spread, "
            "solver faults or lost readings), so every seed would run the same trip"
        )
    target = out_dir if out_dir is not None else Path("railmpc-out") / "montecarlo" / spec.name
    from railmpc.campaigns.dataset import CampaignMismatch
    from railmpc.montecarlo import MONTECARLO_FILES

    check_out(target, MONTECARLO_FILES, force)
    with counting_progress() as bar:
        task = bar.add_task(spec.name, total=seeds, info="")
        within = [0, 0]

        def done(row: dict[str, object]) -> None:
            e = row.get("stop_error_m")
            if isinstance(e, float):
                within[0] += abs(e) <= 0.3
                within[1] += 1
            bar.update(task, advance=1, info=f"{within[0]}/{within[1]} within ±0.3 m")

        try:
            campaign = run_campaign(
                spec, seeds, target, jobs=jobs, seed0=seed0, on_done=done, on_start=_only_new(bar, task, seeds),
                replace=force, scheduler=scheduler,
            )  # fmt: skip
        except CampaignMismatch as e:
            raise fail(f"--out {e}") from None
        except KeyboardInterrupt as e:
            bar.stop()
            raise _stopped(target, "seed", e) from None
    _report_campaign(campaign, spec.name, seeds, target, scenario)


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
    seeds: Annotated[
        int | None, typer.Option("--seeds", min=1, max=100000, help="Seeds per combination [default: the file's].")
    ] = None,
    force: ForceOption = False,
) -> None:
    """Run a parameter sweep: every combination of the grid, every seed; one row per run in
    the dataset results/, written as runs finish. Running it again skips the runs already done
    (more seeds into the same folder add runs). By default on a local process pool; with
    --scheduler on a Dask distributed cluster.

    Exit codes: 0 every run finished, 1 some run raised (its row has the error), 2 bad input,
    130 interrupted, 143 stopped by SIGTERM (both keep every run finished until then).
    """
    from railmpc.campaigns.dataset import CampaignMismatch
    from railmpc.sweep import SWEEP_FILES, check_scheduler, dask_rows, expand, load_sweep, run_sweep

    if not sweep_file.is_file():
        raise fail(f"{sweep_file}: no such file")
    if out_dir is not None:
        check_out(out_dir)
    try:
        sweep, base = load_sweep(sweep_file)
        if seeds is not None:
            sweep = sweep.model_copy(update={"seeds": seeds})
        runs = expand(sweep, base, str(sweep_file))
    except ScenarioError as e:
        raise fail(str(e)) from None
    _note_repeated_trips(sweep_file, runs, sweep.seeds)
    target = out_dir if out_dir is not None else Path("railmpc-out") / "sweep" / sweep_file.stem
    check_out(target, SWEEP_FILES, force)
    try:
        engine = None if scheduler is None else dask_rows(check_scheduler(scheduler))
    except ScenarioError as e:
        raise fail(str(e)) from None
    with counting_progress() as bar:
        task = bar.add_task(sweep_file.stem, total=len(runs), info="")
        try:
            result = run_sweep(
                runs, target, jobs, on_done=_rate_and_errors(bar, task), rows_of=engine,
                on_start=_only_new(bar, task, len(runs)), replace=force,
            )  # fmt: skip
        except CampaignMismatch as e:
            raise fail(f"--out {e}") from None
        except KeyboardInterrupt as e:
            bar.stop()
            raise _stopped(target, "run_id", e) from None
        bar.update(task, completed=result.ran)
    from railmpc.campaigns.columns import Columns
    from railmpc.report.sweep import write_summary

    cols = Columns.of(result.table())
    paths = [target / "results", *write_summary(cols, sweep.grid, sweep_file.stem, target)]
    out.print(
        f"{len(runs)} runs ({result.ran} run now, {result.skipped} already done); "
        f"wrote {', '.join(str(p) for p in paths)}",
        highlight=False,
    )
    failed = int((cols.text("status") == "error").sum())
    if failed:
        err.print(f"[bold yellow]warning:[/] {failed} runs raised; their errors are in {target / 'results'}")
        raise typer.Exit(code=1)
