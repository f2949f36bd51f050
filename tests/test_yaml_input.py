"""Every user YAML of the project is read by pam_core.yaml_input, which nothing can make expand:
generated anchors and aliases are always refused with the line of the alias, deep nesting and huge
scalars are refused or read within a bound (never a MemoryError or RecursionError), and the
billion-laughs file is refused in well under a second as a pam_offline config, a trajectory set, a
study and a bag's metadata.  Error messages quote a value by a short prefix (pam_core.params.quote):
a 10 MB value is a one-line error of bounded length.  A study's sizes are checked from the counts
before a list is built: ``seeds: 100000000`` is refused fast and in little memory."""
from __future__ import annotations

import ast
import math
import os
import re
import textwrap
import time
import tracemalloc

import pytest
import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

from pam_core import yaml_input
from pam_core.params import ParamSpec, quote
from pam_core.reference.trajectories import TrajectoryError, load_set
from pam_offline.cli import parse_sets
from pam_offline.config import ConfigError, load_config, typed
from pam_study.spec import MAX_POINTS, MAX_SEEDS, StudyError, load_study

from lanes import examples

PROPS = settings(max_examples=examples(500), deadline=None, suppress_health_check=list(HealthCheck))
BIG = settings(max_examples=examples(100), deadline=None, suppress_health_check=list(HealthCheck))
PARSERS = (True, False) if yaml.__with_libyaml__ else (False,)
SRC = os.path.join(os.path.dirname(__file__), "..", "pam_ws", "src")

# the billion-laughs file: 9 levels of 9 aliases, 9**9 strings once expanded
LAUGHS = 'lol0: &lol0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]\n' + "".join(
    f"lol{i}: &lol{i} [{', '.join([f'*lol{i - 1}'] * 9)}]\n" for i in range(1, 10))
MESSAGE_CHARS = 400     # what one refusal may span, a long path included


def one_bounded_line(text: str) -> bool:
    return "\n" not in text and len(text) <= MESSAGE_CHARS


def first_alias_line(text: str) -> int:
    """The line of the first alias, as PyYAML's own parser sees it (independent of the loader)."""
    return next(e.start_mark.line + 1 for e in yaml.parse(text) if isinstance(e, yaml.AliasEvent))


# -- the loader, generated documents -------------------------------------------------------------
scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**30, 10**30), st.floats(allow_nan=False),
                    st.text(max_size=12))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.text(max_size=6), inner, max_size=4)),
                      max_leaves=16)
shared = st.one_of(st.lists(scalars, min_size=1, max_size=3), st.dictionaries(st.text(max_size=6), scalars,
                                                                             min_size=1, max_size=3))


@PROPS
@given(values, shared, st.lists(st.text(max_size=6), min_size=2, max_size=5, unique=True),
       st.booleans(), st.sampled_from(PARSERS))
def test_a_document_holding_an_alias_is_always_refused_at_the_alias_line(other, common, keys, flow, libyaml):
    doc = {"other": other, **{k: common for k in keys}}     # one object at several places: safe_dump aliases it
    text = yaml.safe_dump(doc, default_flow_style=flow)
    assert "*" in text
    with pytest.raises(yaml_input.YamlInputError) as info:
        yaml_input.load(text, "gen.yaml", libyaml=libyaml)
    msg = str(info.value)
    assert msg.startswith(f"gen.yaml: line {first_alias_line(text)}: YAML aliases are refused (anchor ")
    assert one_bounded_line(msg)


@PROPS
@given(st.from_regex(r"[A-Za-z0-9_-]{1,2000}", fullmatch=True), st.integers(0, 6), st.integers(1, 6),
       st.sampled_from(PARSERS))
def test_any_anchor_name_and_alias_position_is_refused_with_its_line_and_a_short_name(name, before, between, libyaml):
    lines = [f"k{i}: {i}" for i in range(before)] + [f"a: &{name} [1, 2, 3]"]
    lines += [f"m{i}: x" for i in range(between - 1)] + [f"b: {{c: *{name}}}"]
    text = "\n".join(lines) + "\n"
    with pytest.raises(yaml_input.YamlInputError) as info:
        yaml_input.load(text, "anchors.yaml", libyaml=libyaml)
    msg = str(info.value)
    assert msg.startswith(f"anchors.yaml: line {before + between + 1}: YAML aliases are refused")
    assert quote(name, 40) in msg and one_bounded_line(msg)


@PROPS
@given(st.integers(1, 3000), st.sampled_from(["flow_list", "flow_map", "block"]), st.sampled_from(PARSERS))
def test_nesting_up_to_the_depth_is_read_and_deeper_is_refused_never_a_recursion_error(depth, style, libyaml):
    if style == "block":
        depth = min(depth, 300)             # its indentation grows as depth squared
    if style == "flow_list":
        text = "[" * depth + "1" + "]" * depth
    elif style == "flow_map":
        text = "{a: " * depth + "1" + "}" * depth
    else:
        text = "".join("  " * i + "a:\n" for i in range(depth)) + "  " * depth + "1\n"
    if depth + 1 <= yaml_input.MAX_DEPTH:                   # the innermost scalar is a level too
        value = yaml_input.load(text, libyaml=libyaml)
        for _ in range(depth):
            value = value[0] if style == "flow_list" else value["a"]
        assert value == 1
    else:
        with pytest.raises(yaml_input.YamlInputError,     # libyaml's own limit (1000 levels) may come first
                           match=r"^YAML: line \d+: (nested deeper than 32 levels|.*exceeded maximum nesting depth)"):
            yaml_input.load(text, libyaml=libyaml)


@BIG
@given(st.sampled_from("x1_ é0"), st.integers(1, 300_000), st.sampled_from(["plain", "single", "double"]),
       st.integers(1000, 400_000), st.sampled_from(PARSERS))
def test_a_huge_scalar_is_read_whole_or_refused_by_its_size_in_one_line(char, n, style, max_chars, libyaml):
    body = "v" + char * n
    text = {"plain": f"key: {body}\n", "single": f"key: '{body}'\n", "double": f'key: "{body}"\n'}[style]
    t0 = time.monotonic()
    try:
        value = yaml_input.load(text, "big.yaml", max_chars=max_chars, libyaml=libyaml)
    except yaml_input.YamlInputError as exc:
        assert one_bounded_line(str(exc))
        assert len(text) > max_chars and "more than" in str(exc)
    else:
        assert len(text) <= max_chars
        assert value["key"] == (body.rstrip() if style == "plain" else body)
    assert time.monotonic() - t0 < 5.0


@BIG
@given(st.integers(1, 250_000), st.sampled_from(PARSERS))
def test_a_document_of_too_many_nodes_is_refused_while_it_is_composed(n, libyaml):
    text = "[" + ", ".join(["0"] * n) + "]"
    if n + 1 <= 1000:
        assert yaml_input.load(text, max_nodes=1000, libyaml=libyaml) == [0] * n
    else:
        with pytest.raises(yaml_input.YamlInputError, match=r"^YAML: line 1: more than 1000 YAML nodes"):
            yaml_input.load(text, max_nodes=1000, libyaml=libyaml)


@PROPS
@given(st.text(max_size=200), st.sampled_from(PARSERS))
def test_arbitrary_text_is_a_value_or_one_bounded_line_naming_the_input(text, libyaml):
    try:
        yaml_input.load(text, "any.yaml", libyaml=libyaml)
    except yaml_input.YamlInputError as exc:
        assert str(exc).startswith("any.yaml:") and one_bounded_line(str(exc))


@pytest.mark.parametrize("libyaml", PARSERS)
def test_the_loader_keeps_reading_1e_3_as_a_float_and_long_digit_runs_in_linear_time(libyaml):
    assert yaml_input.load("a: 1e-3\nb: 2E5\nc: 1.5e+3\nd: 1_0e1\ne: x1e3", libyaml=libyaml) == \
        {"a": 1e-3, "b": 2e5, "c": 1.5e3, "d": 100.0, "e": "x1e3"}
    t0 = time.monotonic()
    with pytest.raises(yaml_input.YamlInputError, match="an integer of 2000000 characters"):
        yaml_input.load("a: " + "1" * 2_000_000, libyaml=libyaml)    # the former float pattern: quadratic here
    assert yaml_input.load("a: " + "1" * 200_000 + "x", libyaml=libyaml)["a"].endswith("1x")
    assert time.monotonic() - t0 < 5.0


@pytest.mark.parametrize("text, needle", [
    ("a: 2001-02-30\n", "line 1: cannot read '2001-02-30' as timestamp"),
    ("a: !!python/object:os.system x\n", "line 1: not valid YAML (could not determine a constructor"),
    ("a: 1\n---\nb: 2\n", "line 2: not valid YAML"),
    ("a: {b: [1, 2\n", "not valid YAML"),
    ("a: *nowhere\n", "line 1: YAML aliases are refused (anchor 'nowhere')"),
    ("a: &x 1\n", None),                                    # an anchor alone expands nothing: read
])
def test_what_the_loader_refuses_names_the_input_and_the_line(text, needle):
    if needle is None:
        assert yaml_input.load(text, "f.yaml") == {"a": 1}
        return
    with pytest.raises(yaml_input.YamlInputError) as info:
        yaml_input.load(text, "f.yaml")
    assert str(info.value).startswith("f.yaml: ") and needle in str(info.value)


def test_no_module_of_the_project_parses_yaml_but_through_the_one_loader():
    calls = []
    for dirpath, dirs, files in os.walk(SRC):
        dirs[:] = [d for d in dirs if d not in ("build", "install", "log", "__pycache__")]
        for f in files:
            if not f.endswith(".py") or f == "yaml_input.py":
                continue
            path = os.path.join(dirpath, f)
            with open(path) as fh:
                tree = ast.parse(fh.read())
            calls += [f"{os.path.relpath(path, SRC)}:{n.lineno}" for n in ast.walk(tree)
                      if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id == "yaml"
                      and n.attr in ("load", "safe_load", "full_load", "unsafe_load", "load_all", "safe_load_all",
                                     "compose", "SafeLoader", "Loader", "CSafeLoader")]
    assert calls == []


# -- the billion laughs in every user file -----------------------------------------------------
def refused_fast(load, error, path):
    t0 = time.monotonic()
    with pytest.raises(error) as info:
        load(path)
    elapsed = time.monotonic() - t0
    msg = str(info.value)
    assert elapsed < 0.5, elapsed
    assert msg.startswith(f"{path}: line ") and "YAML aliases are refused (anchor 'lol0')" in msg, msg
    assert one_bounded_line(msg)


def test_the_billion_laughs_is_refused_at_once_as_a_pam_offline_config(tmp_path):
    path = tmp_path / "config.yaml"
    path.write_text(LAUGHS.replace("lol0:", "controller: {name: barrier}\nlol0:", 1))
    refused_fast(lambda p: load_config(str(p)), TrajectoryError, path)
    path.write_text("controller:\n  name: barrier\n  params:\n" + textwrap.indent(LAUGHS, "    "))
    refused_fast(lambda p: load_config(str(p)), TrajectoryError, path)


def test_the_billion_laughs_is_refused_at_once_as_a_trajectory_set(tmp_path):
    path = tmp_path / "set.yaml"
    path.write_text(LAUGHS + "trajectories: [{type: sinusoids, terms: *lol9}]\n")
    refused_fast(lambda p: load_set(str(p)), TrajectoryError, path)


def test_the_billion_laughs_is_refused_at_once_as_a_study(tmp_path):
    path = tmp_path / "study.yaml"
    path.write_text("grid:\n  controller.c: [1.0]\n" + LAUGHS)
    refused_fast(load_study, StudyError, str(path))


def test_the_billion_laughs_is_refused_at_once_in_a_set_value_and_a_bags_metadata(tmp_path):
    bomb = "c=[" + ", ".join(f"&a{i} [" + ("*a%d, " % (i - 1) * 9 if i else "1, " * 9) + "0]" for i in range(9)) + "]"
    t0 = time.monotonic()
    with pytest.raises(TrajectoryError, match=r"^--set 'c=\[&a0 \[.*\.\.\. \(\d+ characters\): line 1: "
                                              r"YAML aliases are refused"):
        parse_sets([bomb])
    from pam_report.bag import bag_info
    (tmp_path / "metadata.yaml").write_text(LAUGHS)
    with pytest.raises(yaml_input.YamlInputError, match="metadata.yaml: line 2: YAML aliases are refused"):
        bag_info(str(tmp_path))
    assert time.monotonic() - t0 < 0.5


# -- values quoted by a prefix -----------------------------------------------------------------
def test_quote_is_the_repr_of_a_short_value_and_a_bounded_prefix_of_a_long_one():
    assert [quote(v) for v in ("abc", 1.5, True, None, [1, "a"], {"k": 2})] == \
        ["'abc'", "1.5", "True", "None", "[1, 'a']", "{'k': 2}"]
    big = "x" * 10_000_000
    t0 = time.monotonic()
    assert quote(big) == repr("x" * 60) + "... (10000000 characters)"
    assert quote(big, limit=10) == repr("x" * 10) + "... (10000000 characters)"
    assert quote(list(range(10**6))).startswith("[0, 1, 2") and len(quote(list(range(10**6)))) < 120
    assert quote(10**5000) == "<an int of 16610 bits>"
    assert len(quote([[[[big]]]])) < 120 and len(quote({big: big})) < 120
    assert time.monotonic() - t0 < 0.5


@pytest.mark.parametrize("spec, value", [
    (ParamSpec("c", 5.0, "gain", low=0.0), "x" * 10_000_000),
    (ParamSpec("c", 5.0, "gain", low=0.0), ["1"] * 1_000_000),
    (ParamSpec("c", 5.0, "gain", low=0.0), 10**400),
    (ParamSpec("flag", True, "switch"), "y" * 10_000_000),
    (ParamSpec("mode", "a", "choice", choices=("a", "b")), "z" * 10_000_000),
])
def test_a_parameter_check_refuses_a_huge_value_in_one_bounded_line(spec, value):
    with pytest.raises(ValueError) as info:
        spec.check(value)
    assert one_bounded_line(str(info.value)) and str(info.value).startswith(f"{spec.name}=")


def test_typed_refuses_an_integer_beyond_the_floats_as_not_finite():
    for where, default in (("trial.T", 1.0), ("seed", 1)):
        with pytest.raises(ConfigError, match=rf"^{where}=10{{59}}\.\.\. \(401 digits\): must be finite$"):
            typed(where, 10**400, default)


@pytest.mark.parametrize("section, scalar", [
    ("trial:\n  T: ", "x"), ("controller:\n  name: ", "y"), ("plant:\n  units: ", "z"),
    ("disturbance:\n  use_rand: ", "q"), ("trial:\n  T: ", "1"), ("? nonsense_", "k"),
])
def test_a_10_mb_scalar_in_a_config_is_a_one_line_error_of_bounded_length(tmp_path, section, scalar):
    path = tmp_path / "c.yaml"
    path.write_text(section + scalar * 10_000_000 + ("\n: 1\n" if section.startswith("?") else "\n"))
    t0 = time.monotonic()
    with pytest.raises((ConfigError, TrajectoryError)) as info:
        load_config(str(path))
    assert time.monotonic() - t0 < 5.0
    msg = str(info.value)
    assert one_bounded_line(msg) and re.search(r"\b100000\d\d characters", msg), msg[:500]


@pytest.mark.parametrize("text", ["controller: {params: {rbf_m: 1%s}}\n", "controller: {params: {c: 1%s}}\n",
                                  "trials: 1%s\n", "seed: 1%s\n", "trial: {T: 1%s}\n"])
def test_an_integer_beyond_the_floats_in_a_config_is_a_one_line_refusal(tmp_path, text):
    path = tmp_path / "c.yaml"
    path.write_text(text % ("0" * 400))
    with pytest.raises(ConfigError) as info:
        load_config(str(path))
    assert one_bounded_line(str(info.value)) and "1000000000" in str(info.value), str(info.value)


# -- study sizes from the counts ---------------------------------------------------------------
STUDY = "base: {trial: {T: 1.0, rate_hz: 100.0, t_delta: 0.5}}\ncontrollers: [barrier, pid]\ntrials: 2\n"


@pytest.mark.parametrize("extra, needle", [
    ("seeds: 100000000\n", f"seeds: 100000000 seeds, over the limit of {MAX_SEEDS}"),
    ("seeds: {start: 5, count: 100000000}\n", f"seeds: 100000000 seeds, over the limit of {MAX_SEEDS}"),
    ("seeds: 1%s\n" % ("0" * 400), "seeds: 1000"),
    ("seeds: 1000000\nbudget: {max_trials: 1000}\n",
     "2 controllers x 1 points x 1000000 seeds x 2 trials = 4000000 trials exceeds budget max_trials = 1000"),
    ("seeds: 1000000\nbudget: {max_hours: 0.1}\n", "over budget max_hours = 0.1"),
    ("grid: {" + ", ".join(f"plant.{k}: [{', '.join(['1.0'] * 100)}]" for k in ("r", "l0", "J", "u_o", "b_v")) + "}\n",
     f"10000000000 points (grid combinations or random samples), over the limit of {MAX_POINTS}"),
    ("random: {samples: 1000000000, ranges: {controller.c: [1.0, 2.0]}}\n",
     f"1000000000 points (grid combinations or random samples), over the limit of {MAX_POINTS}"),
    ("seeds: 1000000\nchunk: 1\n", "units of work, over the limit of 200000 (raise chunk)"),
    ("trials: 100000000\n", "trials: 100000000 per run, over the limit of 1000000"),
])
def test_a_study_too_big_is_refused_from_its_counts_before_any_list_is_built(tmp_path, extra, needle):
    path = tmp_path / "study.yaml"
    path.write_text(STUDY.replace("trials: 2\n", "") + extra if extra.startswith("trials") else STUDY + extra)
    tracemalloc.start()
    t0 = time.monotonic()
    try:
        with pytest.raises(StudyError) as info:
            load_study(str(path))
        elapsed = time.monotonic() - t0
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert needle in str(info.value) and one_bounded_line(str(info.value)), str(info.value)
    assert elapsed < 2.0 and peak < 20 * 2**20, (elapsed, peak)     # a list of 10**6 seeds alone: 36 MB


def test_a_study_within_its_counts_still_builds_its_seeds_and_points(tmp_path):
    path = tmp_path / "study.yaml"
    path.write_text(STUDY + "seeds: {start: 3, count: 5}\nbudget: {max_trials: 120}\n"
                    "grid: {controller.c: [2.0, 5.0], disturbance.a_rand: [0.1, 0.2, 0.3]}\n")
    study = load_study(str(path))
    assert study.seeds == [3, 4, 5, 6, 7] and len(study.points) == 6 and study.total_trials == 120
    assert study.points[1] == {"controller.c": 2.0, "disturbance.a_rand": 0.2}
    path.write_text(STUDY + "seeds: [9, 4]\nrandom: {samples: 3, seed: 7, ranges: {controller.c: [1.0, 2.0]}}\n")
    study = load_study(str(path))
    assert study.seeds == [9, 4] and len(study.points) == 3
    assert all(1.0 <= p["controller.c"] <= 2.0 and math.isfinite(p["controller.c"]) for p in study.points)


@pytest.mark.parametrize("extra, needle", [
    ("seeds: {count: 3, start: " + "7" * 5000 + "}\n", "an integer of 5000 characters"),
    ("seeds: {count: 3, start: -1}\n", "seeds: start must be an integer >= 0, got -1"),
    ("seeds: " + "q" * 10_000_000 + "\n", "(10000000 characters)"),
    ("spread_seed: " + "s" * 10_000_000 + "\n", "spread_seed must be an integer >= 0"),
    ("grid:\n  ? " + "p" * 10_000_000 + "\n  : [1]\n", "(10000000 characters) must be section.key"),
    ("budget: {max_trials: lots}\n", "budget: max_trials must be a number > 0, got 'lots'"),
    ("best: [max_e1]\n", "best: a mapping"),
    ("random: {samples: 2, ranges: {controller.c: [0, 1%s]}}\n" % ("0" * 400), "must be [low, high], got [0, 1000"),
    ("grid: {simulation.start_pose_rad: [1%s]}\n" % ("0" * 400), "point 0 {'simulation.start_pose_rad': 1000"),
    ("budget: {trials_per_second: 1%s, max_hours: 1}\n" % ("0" * 400), "budget: trials_per_second must be"),
])
def test_a_study_value_that_is_not_what_it_should_be_is_one_bounded_line(tmp_path, extra, needle):
    path = tmp_path / "study.yaml"
    path.write_text(STUDY + extra)
    with pytest.raises(StudyError) as info:
        load_study(str(path))
    assert needle in str(info.value) and one_bounded_line(str(info.value)), str(info.value)[:500]


def test_param_set_values_are_typed_as_ros2_param_set_does_and_an_alias_is_refused():
    from rcl_interfaces.msg import ParameterType
    from pam_tools.ros2 import parameter_value
    from pam_tools.tool import UsageError

    assert parameter_value("true").bool_value is True
    assert parameter_value("3").integer_value == 3
    assert parameter_value("1e-3").double_value == 0.001
    assert list(parameter_value("[1.0, 2.5]").double_array_value) == [1.0, 2.5]
    assert parameter_value("[1, 2.5]").type == ParameterType.PARAMETER_STRING   # not homogeneous
    assert parameter_value("[1, 2").string_value == "[1, 2"                      # not YAML: the text
    with pytest.raises(UsageError, match="aliases are refused"):
        parameter_value("[&a [1, 2], *a, *a]")


def test_a_message_value_in_an_error_is_quoted_as_a_short_prefix():
    from pam_tools.introspection import fill_message, import_message_type

    huge = "x" * 1_000_000
    with pytest.raises(ValueError) as info:
        fill_message(import_message_type("std_msgs/msg/Float64"), {"data": huge})
    assert len(str(info.value)) < 300 and "1000000 characters" in str(info.value)
    with pytest.raises(ValueError) as info:
        fill_message(import_message_type("std_msgs/msg/Int32"), {"data": {"k": huge}})
    assert len(str(info.value)) < 300
