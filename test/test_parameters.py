"""Parameters: the schema, ROS 2 parameter files read without ROS, --set, scenarios."""

from __future__ import annotations

import textwrap

import pytest

from liapq_ros.core.errors import ParameterError
from liapq_ros.core.parameters import (COORDINATOR, LEARNER, SPECS, WORLD, ParameterSection, collect_overrides,
                                       load_parameter_file, node_pattern_matches, parse_parameter_sections,
                                       parse_set_option, resolve_node_parameters, robot_index_of)
from liapq_ros.core.scenario import scenario_from_files


def write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


# --------------------------------------------------------------------------------------
# Node name patterns (rcl: * is one token, ** any number of tokens)
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("pattern, node, expected", [
    ("/**", "/world", True),
    ("/**", "/robot_0/learner", True),
    ("/**", "/coordinator", True),
    ("/robot_0/learner", "/robot_0/learner", True),
    ("/robot_0/learner", "/robot_1/learner", False),
    ("/robot_0/learner", "/learner", False),
    ("/*/learner", "/robot_0/learner", True),
    ("/*/learner", "/robot_7/learner", True),
    ("/*/learner", "/learner", False),
    ("/*/learner", "/a/b/learner", False),
    ("/*/learner", "/world", False),
    ("/**/learner", "/robot_0/learner", True),
    ("/**/learner", "/learner", True),
    ("/**/learner", "/a/b/learner", True),
    ("/**/learner", "/world", False),
    ("/**/learner", "/robot_0/learner_x", False),
    ("/*", "/world", True),
    ("/*", "/robot_0/learner", False),
    ("learner", "/learner", True),          # no leading slash: the node in the root namespace
    ("learner", "/robot_0/learner", False),
    ("world", "/world", True),
    ("/world", "/coordinator", False),
])
def test_node_pattern_matches(pattern, node, expected):
    assert node_pattern_matches(pattern, node) is expected


def test_sections_without_a_leading_slash_are_normalized(tmp_path):
    path = write(tmp_path, "p.yaml", """\
        learner:
          ros__parameters:
            memory: 3
        robot_1:
          learner:
            ros__parameters:
              memory: 4
        """)
    sections = load_parameter_file(path)
    assert [s.pattern for s in sections] == ["/learner", "/robot_1/learner"]
    assert collect_overrides(sections, "/robot_0/learner") == {}
    assert collect_overrides(sections, "/robot_1/learner") == {"memory": 4}
    assert collect_overrides(sections, "/learner") == {"memory": 3}


# --------------------------------------------------------------------------------------
# Precedence: later sections and later files win; --set after every file
# --------------------------------------------------------------------------------------
def test_later_sections_win():
    sections = [ParameterSection("/**", {"memory": 3, "seed": 1}, "a"),
                ParameterSection("/robot_0/learner", {"memory": 7}, "a"),
                ParameterSection("/**", {"seed": 2}, "a")]
    # the later /** value of seed wins; the /robot_0/learner section comes after /** and wins
    assert collect_overrides(sections, "/robot_0/learner") == {"memory": 7, "seed": 2}
    assert collect_overrides(sections, "/robot_1/learner") == {"memory": 3, "seed": 2}
    # a later value for the same key and name wins
    sections.append(ParameterSection("/robot_0/learner", {"memory": 9}, "b"))
    assert collect_overrides(sections, "/robot_0/learner")["memory"] == 9
    # extra (--set) values come last and win over every section
    assert collect_overrides(sections, "/robot_0/learner", [("memory", 11)])["memory"] == 11
    assert collect_overrides(sections, "/world", [("seed", 5)]) == {"memory": 3, "seed": 5}


def test_later_sections_win_in_key_order_as_in_rcl():
    # rcl merges sections by node-name key (later values win) and applies the matching keys
    # in the order each key first appeared: a /** that repeats later does not override an
    # earlier-introduced /robot_0/learner key.
    sections = [ParameterSection("/**", {"memory": 3}, "a"),
                ParameterSection("/robot_0/learner", {"memory": 7}, "a"),
                ParameterSection("/**", {"memory": 9}, "b")]
    assert collect_overrides(sections, "/robot_0/learner")["memory"] == 7
    assert collect_overrides(sections, "/robot_1/learner")["memory"] == 9


def test_later_files_win_and_set_wins_over_files(tmp_path):
    first = write(tmp_path, "a.yaml", """\
        /**:
          ros__parameters:
            width: 4
            height: 3
            starts: [0, 0, 3, 0]
            goals: [3, 2, 0, 2]
            memory: 6
            sample_size: 2
        /robot_1/learner:
          ros__parameters:
            exploration: 0.25
        """)
    second = write(tmp_path, "b.yaml", """\
        /**:
          ros__parameters:
            memory: 5
        /robot_0/learner:
          ros__parameters:
            exploration: 0.3
        /robot_1/learner:
          ros__parameters:
            exploration: 0.35
        """)
    scenario = scenario_from_files([first, second])
    assert scenario.run.game.width == 4
    assert scenario.learners[0]["memory"] == 5 and scenario.learners[1]["memory"] == 5
    assert scenario.learners[0]["exploration"] == 0.3
    assert scenario.learners[1]["exploration"] == 0.35
    assert scenario.run.learners[0].memory == 5
    assert scenario.run.learners[1].exploration == 0.35
    # the other order: a.yaml's values come later and win
    scenario = scenario_from_files([second, first])
    assert scenario.learners[0]["memory"] == 6 and scenario.learners[1]["memory"] == 6
    assert scenario.learners[0]["exploration"] == 0.3
    assert scenario.learners[1]["exploration"] == 0.25
    # --set applies after every file, to every node
    scenario = scenario_from_files([first, second], [("memory", 9), ("seed", 4)])
    assert [values["memory"] for values in scenario.learners] == [9, 9]
    assert scenario.run.world_seed == 4 and scenario.run.learners[1].seed == 4
    scenario = scenario_from_files([first, second], [("exploration", 0.5)])
    assert [values["exploration"] for values in scenario.learners] == [0.5, 0.5]


def test_defaults_fill_what_the_files_leave_out(tmp_path):
    path = write(tmp_path, "only_seed.yaml", """\
        /**:
          ros__parameters:
            seed: 3
        """)
    scenario = scenario_from_files([path])
    game = scenario.run.game
    assert (game.width, game.height) == (SPECS["width"].default, SPECS["height"].default)
    assert scenario.world["seed"] == 3
    assert scenario.coordinator["algorithm"] == "liapq"


def test_robot_index_must_match_the_namespace(tmp_path):
    path = write(tmp_path, "bad.yaml", """\
        /robot_1/learner:
          ros__parameters:
            robot_index: 0
        """)
    with pytest.raises(ParameterError) as info:
        scenario_from_files([path])
    assert info.value.parameter == "robot_index"


def test_every_node_must_learn_the_same_game(tmp_path):
    path = write(tmp_path, "bad.yaml", """\
        /robot_0/learner:
          ros__parameters:
            discount: 0.5
        """)
    with pytest.raises(ParameterError) as info:
        scenario_from_files([path])
    assert info.value.parameter == "discount"


@pytest.mark.parametrize("text", ["", "# only a comment\n", "{}\n", "/**: {}\n", "/**:\n  ros__parameters: {}\n",
                                  "/world:\n  ros__parameters: {}\n/coordinator:\n  ros__parameters: {}\n"])
def test_a_file_that_sets_no_parameter_is_refused(tmp_path, text):
    # rcl reads these as "nothing": a node given only such a file would run on the schema's
    # built-in defaults (8 x 8, seed 0), not a scenario, without a word.
    path = write(tmp_path, "empty.yaml", text)
    with pytest.raises(ParameterError) as info:
        load_parameter_file(path)
    assert info.value.parameter == f"params file {path}"
    assert "sets no parameter" in str(info.value)


def test_a_section_without_a_value_is_refused_as_rcl_does(tmp_path):
    path = write(tmp_path, "e.yaml", "/world:\n  ros__parameters:\n")
    with pytest.raises(ParameterError) as info:
        load_parameter_file(path)
    assert "'/world: ros__parameters:' has no value" in str(info.value)


def test_empty_sections_beside_values_are_kept(tmp_path):
    path = write(tmp_path, "e.yaml", "/world:\n  ros__parameters: {}\n/**:\n  ros__parameters:\n    seed: 3\n")
    assert load_parameter_file(path) == [ParameterSection("/world", {}, str(path)),
                                         ParameterSection("/**", {"seed": 3}, str(path))]


# --------------------------------------------------------------------------------------
# --set NAME=VALUE
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("text, expected", [
    ("memory=3", ("memory", 3)),
    ("learning_rate=0.25", ("learning_rate", 0.25)),
    ("starts=[0, 0, 1, 1]", ("starts", [0, 0, 1, 1])),
    ("algorithm=apq", ("algorithm", "apq")),
    (" memory = 4", ("memory", 4)),
    ("output_dir=", ("output_dir", "")),
    ("flag=true", ("flag", True)),
    ("expr=a=b", ("expr", "a=b")),
])
def test_parse_set_option(text, expected):
    name, value = parse_set_option(text)
    assert (name, value) == expected
    assert type(value) is type(expected[1])


@pytest.mark.parametrize("text", ["memory", "=3"])
def test_parse_set_option_refuses_malformed(text):
    with pytest.raises(ParameterError) as info:
        parse_set_option(text)
    assert info.value.parameter == "--set"


def test_parse_set_option_refuses_bad_yaml():
    with pytest.raises(ParameterError) as info:
        parse_set_option("starts=[0, 1")
    assert info.value.parameter == "starts"


# --------------------------------------------------------------------------------------
# Types and ranges
# --------------------------------------------------------------------------------------
def test_int_given_for_a_double_is_accepted_as_float():
    value = SPECS["learning_rate_decay"].coerce(20)
    assert value == 20.0 and type(value) is float
    assert type(SPECS["success_probability"].coerce(1)) is float
    values = resolve_node_parameters(LEARNER, {"exploration": 0, "learning_rate": 1})
    assert values["exploration"] == 0.0 and type(values["exploration"]) is float
    assert type(values["learning_rate"]) is float


@pytest.mark.parametrize("name, value", [
    ("memory", True), ("seed", False), ("width", True), ("max_trials", True),
    ("memory", 2.0), ("memory", "3"), ("success_probability", True), ("success_probability", "0.5"),
    ("starts", [0, True, 1, 1]), ("starts", "0 0 1 1"), ("starts", [0.0, 0, 1, 1]),
    ("algorithm", 3), ("discount", float("inf")), ("discount", float("nan")),
])
def test_wrong_types_are_refused(name, value):
    with pytest.raises(ParameterError) as info:
        SPECS[name].coerce(value)
    assert info.value.parameter == name
    assert str(info.value).startswith(name + ": must be")


def test_unknown_name_is_refused_naming_it():
    with pytest.raises(ParameterError) as info:
        resolve_node_parameters(WORLD, {"widht": 3})
    assert info.value.parameter == "widht"
    assert "widht" in str(info.value)


def test_names_of_other_nodes_are_ignored():
    values = resolve_node_parameters(WORLD, {"memory": 3, "max_trials": 4})
    assert "memory" not in values and "max_trials" not in values
    values = resolve_node_parameters(COORDINATOR, {"max_trials": 4})
    assert values["max_trials"] == 4


@pytest.mark.parametrize("name, value, allowed", [
    ("success_probability", 1.5, "(0, 1]"),
    ("success_probability", 0.0, "(0, 1]"),
    ("discount", 1.0, "(0, 1)"),
    ("discount", 0.0, "(0, 1)"),
    ("memory", 0, "[1, 100000]"),
    ("width", 65, "[1, 64]"),
    ("smoothing", 1.0, "(0, 1)"),
    ("delta", 0.0, "(0, 1]"),
    ("exploration", 1.01, "[0, 1]"),
    ("step_reward", 0.1, "<= 0"),
    ("max_trials", -1, "[0, "),
    ("epsilon", 0.0, "(0, 10]"),
])
def test_out_of_range_is_refused_naming_the_allowed_range(name, value, allowed):
    with pytest.raises(ParameterError) as info:
        SPECS[name].coerce(value)
    assert info.value.parameter == name
    assert allowed in str(info.value)


@pytest.mark.parametrize("name, value", [
    ("success_probability", 1.0), ("exploration", 0.0), ("exploration", 1.0), ("delta", 1.0),
    ("memory", 1), ("width", 64), ("step_reward", 0.0), ("max_trials", 0),
])
def test_range_boundaries_that_are_allowed(name, value):
    assert SPECS[name].coerce(value) == value


def test_choices_are_refused_naming_the_choices():
    with pytest.raises(ParameterError) as info:
        SPECS["algorithm"].coerce("sarsa")
    assert info.value.parameter == "algorithm"
    assert "iapq" in str(info.value) and "liapq" in str(info.value) and "apq" in str(info.value)


def test_defaults_are_valid_values():
    for spec in SPECS.values():
        assert spec.coerce(spec.default) == spec.default


# --------------------------------------------------------------------------------------
# robot_index and the files' error messages
# --------------------------------------------------------------------------------------
def test_robot_index_from_namespace():
    assert robot_index_of({"robot_index": -1}, "/robot_3") == 3
    assert robot_index_of({"robot_index": -1}, "robot_12") == 12
    assert robot_index_of({"robot_index": -1}, "/robot_0/") == 0
    assert robot_index_of({"robot_index": 2}, "/robot_5") == 2
    for namespace in ("/", "/robots_1", "/robot_x", "/a/robot_1"):
        with pytest.raises(ParameterError) as info:
            robot_index_of({"robot_index": -1}, namespace)
        assert info.value.parameter == "robot_index"


def test_missing_file_names_the_file(tmp_path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ParameterError) as info:
        load_parameter_file(missing)
    assert str(missing) in info.value.parameter


def test_malformed_yaml_names_the_file_and_line(tmp_path):
    path = write(tmp_path, "bad.yaml", "/**:\n  ros__parameters:\n    starts: [0, 0\n")
    with pytest.raises(ParameterError) as info:
        load_parameter_file(path)
    assert str(path) in info.value.parameter
    assert "line" in str(info.value)


@pytest.mark.parametrize("data", [
    [1, 2],
    {"/**": 3},
    {"/**": {"ros__parameters": [1]}},
    {"/**": {"ros__parameters": {}, "other": 1}},
    {3: {"ros__parameters": {}}},
])
def test_malformed_structure_names_the_file(data):
    with pytest.raises(ParameterError) as info:
        parse_parameter_sections(data, "f.yaml")
    assert info.value.parameter == "params file f.yaml"


def test_nested_parameter_names_are_flattened():
    sections = parse_parameter_sections({"/world": {"ros__parameters": {"a": {"b": 1}}}}, "f")
    assert sections[0].values == {"a.b": 1}
