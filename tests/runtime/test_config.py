import textwrap

import pytest

from robotap.config import RuntimeConfig
from robotap.config_loader import ConfigError, load_config


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def problems(path, overrides=()):
    with pytest.raises(ConfigError) as exc:
        load_config(path, RuntimeConfig, list(overrides))
    return exc.value.problems


def test_wrong_type_names_field_path_expected_type_and_file(tmp_path):
    p = write(tmp_path, "a.toml", "[runtime]\nduration_s = 'ten'\n")
    [line] = problems(p)
    assert line == f"{p}: $.runtime.duration_s: Expected `float | null`, got `str`"


def test_unknown_key_is_named(tmp_path):
    p = write(tmp_path, "a.toml", "[runtime]\nduratoin_s = 3\n")
    [line] = problems(p)
    assert line.startswith(f"{p}: $.runtime:") and "unknown field `duratoin_s`" in line


def test_unknown_table_lists_the_known_ones(tmp_path):
    p = write(tmp_path, "a.toml", "[serv]\ngain = 1\n")
    [line] = problems(p)
    assert "$.serv: unknown field" in line and "runtime" in line and "bus" in line


def test_out_of_range_gives_the_range(tmp_path):
    p = write(tmp_path, "a.toml", "[supervisor]\nmax_restarts = -1\n")
    [line] = problems(p)
    assert line == f"{p}: $.supervisor.max_restarts: Expected `int` >= 0"


def test_toml_syntax_error_gives_file_line_and_column(tmp_path):
    p = write(tmp_path, "a.toml", "[runtime]\nduration_s = = 3\n")
    [line] = problems(p)
    assert line.startswith(f"{p}: TOML syntax error:") and "line 2" in line


def test_several_problems_one_line_each(tmp_path):
    p = write(tmp_path, "a.toml", """
        [runtime]
        duration_s = -1
        [supervisor]
        window_s = "x"
        [bus]
        mode = "broker"
    """)
    lines = problems(p)
    assert len(lines) == 3
    assert any("$.runtime.duration_s: Expected `float` > 0" in ln for ln in lines)
    assert any("$.bus.mode" in ln for ln in lines)


def test_includes_merge_and_errors_blame_the_file_that_set_the_value(tmp_path):
    robot = write(tmp_path, "robot.toml", """
        [bus]
        namespace = "franka1"
        listen = ["tcp/127.0.0.1:7447"]
        [supervisor]
        window_s = "bad"
    """)
    task = write(tmp_path, "task.toml", """
        include = ["robot.toml"]
        [runtime]
        duration_s = 3
        [bus]
        listen = ["tcp/127.0.0.1:7500"]
    """)
    [line] = problems(task)
    assert line.startswith(f"{robot}: $.supervisor.window_s")
    cfg = load_config(task, RuntimeConfig, ["supervisor.window_s=10"])
    assert cfg.bus.namespace == "franka1" and cfg.bus.listen == ["tcp/127.0.0.1:7500"]
    assert cfg.runtime.duration_s == 3.0 and cfg.supervisor.window_s == 10.0


def test_set_overrides_parse_toml_values_and_report_their_origin(tmp_path):
    p = write(tmp_path, "a.toml", "")
    cfg = load_config(p, RuntimeConfig, ["runtime.actors=['camera']", "bus.namespace=left"])
    assert cfg.runtime.actors == ["camera"] and cfg.bus.namespace == "left"
    [line] = problems(p, ["runtime.duration_s=fast"])
    assert line.startswith("--set runtime.duration_s=fast: $.runtime.duration_s")
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        load_config(p, RuntimeConfig, ["runtime.duration_s"])


def test_include_cycle_and_missing_file(tmp_path):
    write(tmp_path, "a.toml", "include = 'b.toml'\n")
    write(tmp_path, "b.toml", "include = 'a.toml'\n")
    [line] = problems(tmp_path / "a.toml")
    assert "include cycle" in line
    [line] = problems(write(tmp_path, "c.toml", "include = 'nope.toml'\n"))
    assert "nope.toml: config file not found (included from" in line


def test_non_loopback_listen_is_refused_with_the_fix(tmp_path):
    p = write(tmp_path, "a.toml", "[bus]\nlisten = ['tcp/0.0.0.0:7447']\n")
    [line] = problems(p)
    assert "not a loopback address" in line and "allow_remote" in line


@pytest.mark.parametrize("text,expected", [
    ("[control.limits]\nmax_linear_speed = inf\n", "$.control.limits.max_linear_speed: inf is not a finite"),
    ("[arm.watchdog]\ncommand_timeout_s = nan\n", "$.arm.watchdog.command_timeout_s: nan is not a finite"),
    ("[control.limits]\nmax_linear_speed = 1000.0\n", "Expected `float` <= 2.0"),
    ("[arm.watchdog]\ncommand_timeout_s = 3600.0\n", "Expected `float` <= 2.0"),
])
def test_infinite_or_absurd_limits_and_timeouts_are_refused(tmp_path, text, expected):
    [line] = problems(write(tmp_path, "a.toml", text))
    assert line.startswith(str(tmp_path / "a.toml")) and expected in line, line


def test_files_that_are_not_configs_give_one_line_not_a_traceback(tmp_path):
    binary = tmp_path / "b.toml"
    binary.write_bytes(b"\xff\xfe[runtime]\n")
    assert "not UTF-8" in problems(binary)[0]
    assert "not a regular file" in problems(tmp_path)[0]
    huge = tmp_path / "h.toml"
    huge.write_text("# " + "x" * (1 << 20) + "\n")
    assert "over 1048576 bytes" in problems(huge)[0]
    inc = write(tmp_path, "i.toml", 'include = ["/dev/zero"]\n')
    assert "/dev/zero: not a regular file" in problems(inc)[0]


def test_set_cannot_replace_a_table_or_smuggle_infinity(tmp_path):
    p = write(tmp_path, "a.toml", "[runtime]\nduration_s = 3.0\n")
    assert "is a table" in problems(p, ["runtime=5"])[0]
    assert "not a finite number" in problems(p, ["control.limits.max_linear_speed=inf"])[0]


def test_a_moved_setting_says_where_it_went(tmp_path):
    p = write(tmp_path, "a.toml", "[planning]\nselection = 'paper'\nmax_points = 64\n")
    [line] = problems(p, ["planning.gt_min_visibility=0.5"])[:1]
    assert line == (f"{p}: $.planning.selection: this setting is now `episodes.selection`; "
                    "move it there")
    both = problems(p, ["planning.gt_min_visibility=0.5"])
    assert both[1] == ("--set planning.gt_min_visibility=0.5: $.planning.gt_min_visibility: "
                       "this setting is now `episodes.gt_min_visibility`; move it there")
    assert len(both) == 2  # nothing else is wrong with the file
    ok = load_config(write(tmp_path, "b.toml", "[episodes]\nselection = 'ground_truth'\n"),
                     RuntimeConfig)
    assert ok.episodes.selection == "ground_truth"
