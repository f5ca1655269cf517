"""Variants are chosen on validation poses only, and reported on the test poses."""

import numpy as np
import pytest

from lab.experiments.variants import (
    Variant,
    _evaluate_finals,
    choose,
    parse_variant,
    write_report,
)
from tests.lab.experiments.test_generalization import _pointmass_run


def test_a_variant_is_a_name_and_overrides():
    assert parse_variant("eps1: algorithm.epsilon=1 task_options.demo_spread=0.6") == Variant(
        "eps1", ("algorithm.epsilon=1", "task_options.demo_spread=0.6")
    )
    for bad in ("algorithm.epsilon=1", "preset: algorithm.epsilon=1", "A B: x=1", "a: nothing"):
        with pytest.raises(ValueError):
            parse_variant(bad)


def _result(rates: dict[str, tuple[float, float, float]]) -> dict:
    """Each variant's (validation, test, others) success on two seeds."""
    return {
        "task": "bottle",
        "seeds": [0, 1],
        "common": [],
        "splits": {"validation": [100, 1000], "test": [30, 2017], "others": [100, 4242]},
        "variants": [
            {
                "name": name,
                "overrides": [] if name == "preset" else [f"algorithm.x={name}"],
                "runs": [
                    {"seed": s, "run_dir": f"r/{name}{s}", "wall_s": 300.0}
                    | dict(zip(("validation", "test", "others"), rate, strict=True))
                    for s in (0, 1)
                ],
            }
            for name, rate in rates.items()
        ],
    }


def test_the_choice_reads_the_validation_poses_only_and_the_preset_wins_ties():
    # 'b' is best on both test sets but not on validation: it is not chosen.
    result = _result({"preset": (0.8, 0.8, 0.8), "a": (0.85, 0.5, 0.5), "b": (0.7, 1.0, 1.0)})
    assert choose(result) == "a"
    assert choose(_result({"preset": (0.8, 0.7, 0.7), "a": (0.8, 0.9, 0.9)})) == "preset"


def test_the_report_marks_the_choice_and_gives_the_difference_with_its_error(tmp_path):
    result = _result({"preset": (0.8, 0.7, 0.75), "a": (0.85, 0.6, 0.7)})
    text = write_report(result, tmp_path, "cmd", "v", tmp_path).read_text()
    chosen = next(line for line in text.splitlines() if line.startswith("| **a** (chosen)"))
    assert "| 85.0% |" in chosen and "+5.0 ± 3.8 points" in chosen  # 200 evaluations each
    assert "| 60.0% |" in chosen  # its test success is reported, whatever it is
    assert "Chosen on the validation poses: **a**" in text
    assert (tmp_path / "v.report.json").exists()


def test_every_final_policy_is_evaluated_on_each_split(tmp_path):
    runs = [_pointmass_run(tmp_path / "a", 1), _pointmass_run(tmp_path / "b", 2)]
    from rich.console import Console

    _evaluate_finals(runs, workers=1, console=Console(stderr=True))
    for r in runs:
        assert {"validation", "test", "others"} <= set(r)
        assert r["test"] in {i / 30 for i in range(31)}
        assert all(0.0 <= r[k] <= 1.0 for k in ("validation", "others"))
        assert len(r["test_returns"]) == 30 and r["test_return"] == np.mean(r["test_returns"])
        assert all(x < 0 for x in r["validation_returns"])  # minus the point mass's costs


SPLIT_NAMES = ("validation", "test", "others")


def _by_return(returns: dict[str, tuple[float, float, float]]) -> dict:
    """Each variant's (validation, test, others) mean return on two seeds, chosen by it;
    the success rates say the opposite, and must not count."""
    result = _result({name: (1.0 - r[0] / 100, 0.5, 0.5) for name, r in returns.items()})
    result["choose_by"] = "return"
    for row in result["variants"]:
        for run in row["runs"]:
            for split, value in zip(SPLIT_NAMES, returns[row["name"]], strict=True):
                run[f"{split}_return"] = value
                run[f"{split}_returns"] = [value - 1.0, value + 1.0] * 50
    return result


def test_choosing_by_return_reads_the_validation_returns():
    result = _by_return({"preset": (-10.0, -9.0, -9.0), "a": (-8.0, -12.0, -12.0)})
    assert choose(result) == "a"
    assert choose(_by_return({"preset": (-8.0, 0.0, 0.0), "a": (-8.0, 5.0, 5.0)})) == "preset"


def test_the_return_report_gives_the_difference_in_return(tmp_path):
    result = _by_return({"preset": (-10.0, -9.0, -9.5), "a": (-8.0, -12.0, -11.0)})
    text = write_report(result, tmp_path, "cmd", "v", tmp_path).read_text()
    chosen = next(line for line in text.splitlines() if line.startswith("| **a** (chosen)"))
    # 200 episodes each, every return 1 from its mean: s.e. sqrt(2 / 200) ~ 0.10
    assert "| -8.00 |" in chosen and "+2.00 ± 0.10" in chosen and "| -12.00 |" in chosen
    assert "highest mean validation return" in text


def _timed(rows: dict[str, tuple[float, float]]) -> dict:
    """Each variant's (validation success, wall-clock), chosen by `fastest`."""
    result = _result({name: (v, 0.5, 0.5) for name, (v, _) in rows.items()})
    for row in result["variants"]:
        for run in row["runs"]:
            run["wall_s"] = rows[row["name"]][1]
    return result | {"choose_by": "fastest"}


def test_choosing_the_fastest_takes_no_variant_that_costs_success():
    # 200 evaluations a row: the s.e. of 0.80 against 0.78 is about 0.04.
    result = _timed({"preset": (0.80, 300.0), "slow": (0.95, 200.0), "fast": (0.78, 100.0)})
    assert choose(result) == "fast"  # within noise of the preset, and the quickest
    result = _timed({"preset": (0.80, 300.0), "slow": (0.95, 200.0), "fast": (0.60, 100.0)})
    assert choose(result) == "slow"  # the quickest costs 20 points: not taken
    assert choose(_timed({"preset": (0.8, 100.0), "a": (0.9, 100.0)})) == "preset"  # a tie


def test_the_fastest_report_says_its_rule(tmp_path):
    result = _timed({"preset": (0.80, 300.0), "fast": (0.78, 100.0)})
    text = write_report(result, tmp_path, "cmd", "v", tmp_path).read_text()
    assert "Chosen on the validation poses: **fast**" in text
    assert "shortest mean wall-clock" in text and "-2.0 ± 4.1 points" in text
