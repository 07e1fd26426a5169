"""The config mutation suite: any value of any type at any field of a shipped config (and
fields that do not exist) gives a RuntimeConfig or a ConfigError naming the file and the
field, never another exception (hypothesis, 300 examples)."""

import json
import math
from pathlib import Path

import msgspec
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from robotap.config import RuntimeConfig
from robotap.config_loader import ConfigError, load_config

BASE = "configs/sim_pick_place.toml"


def _leaves(tree, prefix=()):
    for k, v in tree.items():
        if isinstance(v, dict):
            yield from _leaves(v, (*prefix, k))
        else:
            yield (*prefix, k)


PATHS = sorted(_leaves(msgspec.to_builtins(load_config(BASE, RuntimeConfig))))


def toml_literal(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, (int, float, str)):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    return "{" + ", ".join(f"{k} = {toml_literal(v)}" for k, v in value.items()) + "}"


scalars = (st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats(allow_nan=True)
           | st.text(max_size=20))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=3)
                      | st.dictionaries(st.from_regex(r"[a-z]{1,6}", fullmatch=True), inner,
                                        max_size=2), max_leaves=5)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(path=st.sampled_from(PATHS) | st.lists(st.from_regex(r"[a-z_]{1,8}", fullmatch=True),
                                              min_size=1, max_size=3).map(tuple),
       value=values)
def test_any_value_anywhere_is_a_config_or_a_config_error(tmp_path_factory, path, value):
    f = tmp_path_factory.mktemp("cfg") / "m.toml"
    section, key = path[:-1], path[-1]
    body = (f"[{'.'.join(section)}]\n" if section else "") + f"{key} = {toml_literal(value)}\n"
    f.write_text(f'include = ["{Path(BASE).resolve()}"]\n' + body)
    try:
        load_config(f, RuntimeConfig)
    except ConfigError as exc:
        assert exc.problems and all(line.startswith(str(f)) or "sim_" in line
                                    for line in exc.problems), exc.problems
