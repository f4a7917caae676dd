"""Which closed-loop runs the default test suite makes more than once.

    python benchmarks/suite_repeats.py [pytest arguments]

Runs the default suite (``python -m pytest`` with the arguments given) with this file
loaded as a pytest plugin in every worker. The plugin wraps ``scenario.build.build`` (the
scenario's hash: its validated JSON) and ``closed_loop.simulate`` (the CPU time of the
run), as the tests and the runners reach them once it is loaded, and each worker appends
one line per run to a file in a temporary folder. The report: the runs seen, their CPU
time, and each scenario run more than once, with the tests that ran it and the CPU time
the repeats took (a test that runs a seed twice to check it gives the same trip is one of
them, by design). Runs in the worker processes of a campaign's local pool are not seen.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

OUT_ENV = "RAILMPC_SUITE_REPEATS_DIR"


def _install(out_dir: Path) -> None:
    """Wrap ``build`` and ``simulate`` where the tests and the runners import them from."""
    import railmpc.api as api
    import railmpc.closed_loop as closed_loop
    import railmpc.scenario as scenario

    build_module = sys.modules["railmpc.scenario.build"]
    real_build, real_simulate = build_module.build, closed_loop.simulate
    current: dict[str, str | None] = {"hash": None}

    def build(spec: Any, *args: Any, **kwargs: Any) -> Any:
        current["hash"] = hashlib.sha1(spec.model_dump_json().encode()).hexdigest()[:12]
        return real_build(spec, *args, **kwargs)

    def simulate(*args: Any, **kwargs: Any) -> Any:
        t0 = time.process_time()
        try:
            return real_simulate(*args, **kwargs)
        finally:
            row = {
                "test": os.environ.get("PYTEST_CURRENT_TEST", "?").split(" ")[0],
                "scenario": current["hash"],
                "cpu_s": time.process_time() - t0,
            }
            with (out_dir / f"runs-{os.getpid()}.jsonl").open("a") as fh:
                fh.write(json.dumps(row) + "\n")
            current["hash"] = None

    build_module.build = scenario.build = api.build = build  # type: ignore[attr-defined]
    closed_loop.simulate = api.simulate = simulate  # type: ignore[attr-defined]


if os.environ.get(OUT_ENV):  # loaded as the suite's plugin
    _install(Path(os.environ[OUT_ENV]))


def _repeat_cpu_s(runs: list[dict[str, Any]]) -> float:
    """The CPU time of a scenario's repeats: every run of it but the longest."""
    cpu = [r["cpu_s"] for r in runs]
    return sum(cpu) - max(cpu)


def report(out_dir: Path) -> None:
    rows = [json.loads(line) for f in sorted(out_dir.glob("runs-*.jsonl")) for line in f.open()]
    by: dict[str | None, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by[r["scenario"]].append(r)
    print(f"closed-loop runs seen: {len(rows)}, {sum(r['cpu_s'] for r in rows):.1f} s of CPU")
    repeated = sorted(
        ((_repeat_cpu_s(rs), h, rs) for h, rs in by.items() if h is not None and len(rs) > 1), key=lambda x: -x[0]
    )
    for extra, h, rs in repeated:
        tests = ", ".join(f"{r['test'].split('::', 1)[-1]} ({r['cpu_s']:.1f} s)" for r in rs)
        print(f"  {h}: {len(rs)} runs, repeats {extra:.1f} s: {tests}")
    print(f"CPU in repeats: {sum(extra for extra, _, _ in repeated):.1f} s")


def main() -> None:
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory(prefix="railmpc-suite-repeats-") as tmp:
        env = dict(os.environ)
        env[OUT_ENV] = tmp
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(Path(__file__).parent), env.get("PYTHONPATH")]))
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "suite_repeats", "-p", "no:cacheprovider", *sys.argv[1:]]
        done = subprocess.run(cmd, cwd=root, env=env, check=False)
        report(Path(tmp))
        sys.exit(done.returncode)


if __name__ == "__main__":
    main()
