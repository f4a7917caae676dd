"""``railmpc reproduce thesis``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from railmpc.cli.app import app, check_out, counting_progress, err, fail, out
from railmpc.report.reproduce import Reproduction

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
        raise fail(str(e)) from None
    from railmpc.report.reproduce import REPRODUCE_COMMAND

    check_out(out_dir, force=force, whole=REPRODUCE_COMMAND)
    with counting_progress() as bar:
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
    out.print(_summary(rep, verdicts))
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


def _summary(rep: Reproduction, verdicts: dict[str, tuple[str, str]]) -> Table:
    """The terminal's table: overshoot, trip time and energy, thesis beside ours, per case."""
    n = len(rep.cases)
    title = f"thesis Chapter 8: {n} case{'s' if n != 1 else ''} in {rep.wall_s / 60:.1f} min"
    table = Table(title=title, title_justify="left")
    table.add_column("case", overflow="fold")
    table.add_column("fig.", no_wrap=True)
    for col in ("overshoot [m]", "trip time [s]", "energy [J]"):
        table.add_column(escape(f"{col}\nthesis/ours"), justify="right", no_wrap=True)
    table.add_column("ok", no_wrap=True)

    def pair(theirs: float | None, ours: object, fmt: str) -> str:
        a = "—" if theirs is None else fmt.format(theirs)
        b = fmt.format(ours) if isinstance(ours, (int, float)) else "—"
        return f"{a}/{b}"

    for c in rep.cases:
        k = rep.kpis[c.name]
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
    return table
