"""Two versions of railmpc timed side by side: the convex and nonconvex re-solve medians.

    python benchmarks/side_by_side.py OLD_CHECKOUT NEW_CHECKOUT [--rounds 3]

Runs each checkout's own ``benchmarks/convex_resolve.py`` and
``benchmarks/nonconvex_resolve.py`` (with ``PYTHONPATH`` at its ``src``), alternating old
and new for ``--rounds`` rounds, so that both see the same machine load; prints each
round's medians and the ratio new / old of their medians. The convex figure is the
re-solve median over the min-time trip of Test Problem 1 (N = 401); the nonconvex one the
warm re-solve median over a closed-loop run of Test Problem 2 (minimum energy, short
delays).
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

CONVEX = re.compile(r"^\| min time \(w_e = 0\) \| ([0-9.]+) \|", re.M)
NONCONVEX = re.compile(r"^\| warm, all re-solves \| ([0-9.]+) \|", re.M)


def _median_ms(checkout: Path, script: str, pattern: re.Pattern[str]) -> float:
    env = {**os.environ, "PYTHONPATH": str(checkout / "src"), "MPLBACKEND": "Agg"}
    out = subprocess.run(
        [sys.executable, str(checkout / "benchmarks" / script)],
        cwd=checkout,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    match = pattern.search(out)
    if match is None:
        raise SystemExit(f"{checkout}/benchmarks/{script}: no median in its output:\n{out}")
    return float(match.group(1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    times: dict[tuple[str, str], list[float]] = {}
    for r in range(args.rounds):
        for script, pattern, label in (
            ("convex_resolve.py", CONVEX, "convex"),
            ("nonconvex_resolve.py", NONCONVEX, "nonconvex"),
        ):
            for name, checkout in (("old", args.old), ("new", args.new)):
                ms = _median_ms(checkout.resolve(), script, pattern)
                times.setdefault((label, name), []).append(ms)
                print(f"round {r + 1}: {label} {name} median {ms:.1f} ms", flush=True)
    print("\n| re-solve | old median [ms] | new median [ms] | new / old |")
    print("|---|---|---|---|")
    for label in ("convex", "nonconvex"):
        old, new = statistics.median(times[(label, "old")]), statistics.median(times[(label, "new")])
        print(f"| {label} | {old:.1f} | {new:.1f} | {new / old:.2f} |")


if __name__ == "__main__":
    main()
