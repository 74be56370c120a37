"""The one parser of the CLI's list options: counts, lists and ranges, one meaning each, in
every command."""

from __future__ import annotations

import pytest

from fbmpc_gym import cli
from fbmpc_gym.evaluation.studies import StudyConfig
from fbmpc_gym.option_lists import parse_names, parse_numbers, parse_seeds
from fbmpc_gym.training.seeds import parse_seed_range


@pytest.mark.parametrize("text, seeds", [
    ("10", tuple(range(10))), ("1", (0,)), ("0,3,7", (0, 3, 7)), ("0-4", (0, 1, 2, 3, 4)),
    ("0-2,7", (0, 1, 2, 7)), ("3-3", (3,)), (" 1 - 2 ", (1, 2)), ("5, 9", (5, 9)),
])
def test_seed_forms_mean_the_same_in_study_and_train(text, seeds):
    assert parse_seeds("--seeds", text) == seeds
    assert StudyConfig.parse_seeds(text) == seeds
    assert parse_seed_range(text) == seeds


@pytest.mark.parametrize("text, message", [
    ("", r"^--seeds must be a count N \(the seeds 0..N-1\) or comma-separated seeds and "
         r"inclusive ranges like 0,3,7 or 0-4,9 \(ints >= 0\), got ''$"),
    ("1,,2", r"^--seeds has an empty item \(two commas in a row, or one at an end\) in '1,,2'"),
    ("5,", r"^--seeds has an empty item .* in '5,'"),
    (",5", r"^--seeds has an empty item .* in ',5'"),
    ("0", r"^--seeds: a count must be >= 1, got '0' \(the seed 0 alone is the range 0-0\)$"),
    ("-1", r"got '-1' \('-1' is neither a seed nor a range A-B\)$"),
    ("2.5", r"got '2.5' \('2.5' is neither a seed nor a range A-B\)$"),
    ("0-", r"\('0-' is neither a seed nor a range A-B\)$"),
    ("4-0", r"^--seeds: the range '4-0' is empty: its end must be >= its start, got '4-0'$"),
    ("0-2,1", r"^--seeds must not repeat a seed, got 1 twice in '0-2,1'$"),
])
def test_bad_seed_lists_are_named_by_both_parsers(text, message):
    for parse in (StudyConfig.parse_seeds, parse_seed_range):
        with pytest.raises(ValueError, match=message):
            parse(text)


@pytest.mark.parametrize("text, message", [
    ("", r"^--tilts must be comma-separated numbers like 6,4,-2, got ''$"),
    ("1,,2", r"^--tilts has an empty item \(two commas in a row, or one at an end\) in '1,,2'"),
    ("4,", r"^--tilts has an empty item"),
    ("six", r"^--tilts must be comma-separated numbers like 6,4,-2, got 'six' \('six' is not a number\)$"),
    ("4,-4,4", r"^--tilts must not repeat a value, got 4 twice in '4,-4,4'$"),
    ("nan", r"^--tilts must lie in \[-15, 15\] deg, got nan$"),
])
def test_bad_tilt_lists_are_named(text, message):
    with pytest.raises(ValueError, match=message):
        StudyConfig.parse_tilts(text)


def test_numbers_take_neither_counts_nor_ranges():
    assert StudyConfig.parse_tilts("4") == (4.0,)  # one tilt, not a count
    assert StudyConfig.parse_tilts(" 6, -2 ") == (6.0, -2.0)  # -2 is a number, not a range
    with pytest.raises(ValueError, match=r"^--x must be finite numbers, got 'inf' in '1,inf'$"):
        parse_numbers("--x", "1,inf")


def test_names():
    assert parse_names("--controllers", " force, ppo:runs/a-b ") == ("force", "ppo:runs/a-b")
    with pytest.raises(ValueError, match=r"^--controllers has an empty item .* in 'force,,hold'"):
        parse_names("--controllers", "force,,hold")
    with pytest.raises(ValueError, match=r"^--controllers must not repeat a name, got force twice"):
        parse_names("--controllers", "force,hold,force")
    with pytest.raises(ValueError, match=r"^--robots must be one of \('iiwa14', .*\), got 'ur4' in 'panda,ur4'$"):
        StudyConfig.parse_robots("panda,ur4")


@pytest.mark.parametrize("argv, message", [
    (["study", "--tilts", "1,,2"], "fbmpc study: error: --tilts has an empty item"),
    (["study", "--controllers", "hold,"], "fbmpc study: error: --controllers has an empty item"),
    (["study", "--seeds", "0-2,2"], "fbmpc study: error: --seeds must not repeat a seed"),
    (["train", "--seeds", "1,,2"], "fbmpc train: error: --seeds has an empty item"),
    (["train", "--eval-tilts", "0,,4"], "fbmpc train: error: --eval-tilts has an empty item"),
])
def test_cli_list_errors_come_before_anything_is_written(tmp_path, capsys, argv, message):
    out = tmp_path / "out"
    assert cli.main([*argv, "--out", str(out)]) == 2
    assert capsys.readouterr().err.startswith(message)
    assert not out.exists()
