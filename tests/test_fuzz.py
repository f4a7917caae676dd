"""Property-based (hypothesis): scenarios mutated at random (a value set to NaN, an
infinity, a negative, zero, a wrong type, a key deleted or an unknown key added, one to
three at a time, on a thesis, a nonconvex and a TTOBench journey scenario) are either
refused with a one-line ScenarioError naming the source, or accepted and then build
without an error. 400 examples, derandomised: the same ones every run."""

from __future__ import annotations

import copy
import math
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from railmpc.scenario import ScenarioError, load_scenario, scenario_from_dict

BASES = [
    load_scenario(n).model_dump(mode="json", exclude_none=True)
    for n in ("thesis-tp1-min-time-2.8", "thesis-tp2-min-energy-short", "beijing-yizhuang-journey")
]

BAD_VALUES = st.one_of(
    st.just(math.nan),
    st.just(math.inf),
    st.just(-math.inf),
    st.just(-1.0),
    st.just(0.0),
    st.just(0),
    st.just(-1e9),
    st.just(1e300),
    st.just("x"),
    st.just(""),
    st.just(None),
    st.just([]),
    st.just({}),
    st.just(True),
    st.integers(-10, 10),
    st.floats(allow_nan=True, allow_infinity=True),
    st.lists(st.floats(-10, 10), max_size=3),
)


def _paths(d: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = []
    if isinstance(d, dict):
        for k, v in d.items():
            out.append((*prefix, k))
            out += _paths(v, (*prefix, k))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out.append((*prefix, i))
            out += _paths(v, (*prefix, i))
    return out


@settings(max_examples=400, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_mutated_scenarios_fail_cleanly(data: st.DataObject) -> None:
    base = copy.deepcopy(data.draw(st.sampled_from(BASES)))
    _mutate(base, data)
    try:
        spec = scenario_from_dict(base, "fuzz.toml")
    except ScenarioError as e:
        msg = str(e)
        assert msg.startswith("fuzz.toml") or "ttobench" in msg.lower() or ".json" in msg, msg
        assert "\n" not in msg, msg
        return
    from railmpc.scenario import build

    build(spec)  # an accepted scenario builds (no error left to the run)


def _mutate(base: dict[str, Any], data: st.DataObject) -> None:
    """One to three random mutations of ``base``, in place."""
    paths = _paths(base)
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(paths))
        node = base
        try:
            for k in path[:-1]:
                node = node[k]
            action = data.draw(st.sampled_from(["set", "delete", "extra"]))
            if action == "set":
                node[path[-1]] = data.draw(BAD_VALUES)
            elif action == "delete" and isinstance(node, dict):
                del node[path[-1]]
            elif isinstance(node, dict):
                node["unknown_" + str(path[-1])] = 1
        except (KeyError, IndexError, TypeError):
            continue


CLI_BASES = [
    load_scenario(n).model_dump(mode="json", exclude_none=True) for n in ("thesis-tp1-min-time-2.8", "short-2km-convex")
]


def _drop_none(x: Any) -> Any:
    """TOML has no null: a None deletes its key (or list item)."""
    if isinstance(x, dict):
        return {k: _drop_none(v) for k, v in x.items() if v is not None}
    if isinstance(x, list):
        return [_drop_none(v) for v in x if v is not None]
    return x


@settings(
    max_examples=150,
    deadline=None,
    derandomize=True,  # the same examples every run
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(st.data())
def test_mutated_scenario_files_through_the_cli(tmp_path_factory: Any, data: st.DataObject) -> None:
    """The same mutations, written as a TOML file and given to ``railmpc run FILE --out DIR
    --check``: a refused file exits 2 with one line on stderr that names it, no traceback;
    an accepted one exits 0; neither leaves DIR behind."""
    import tomli_w
    from typer.testing import CliRunner

    from railmpc.cli import app

    base = copy.deepcopy(data.draw(st.sampled_from(CLI_BASES)))
    _mutate(base, data)
    folder = tmp_path_factory.mktemp("fuzz")
    path = folder / "fuzz.toml"
    path.write_text(tomli_w.dumps(_drop_none(base)), encoding="utf-8")
    out = folder / "out"
    res = CliRunner().invoke(app, ["run", str(path), "--out", str(out), "--check"])
    assert not out.exists()
    assert "Traceback" not in res.output, res.output
    if res.exit_code == 2:
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and str(path) in lines[0], res.stderr
    else:
        assert res.exit_code == 0, (res.exit_code, res.output, repr(res.exception))
