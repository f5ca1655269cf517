"""Reports are rendered from data by templates: every field a template names must be there."""

import json

import jinja2
import pytest

from lab import reports


def test_a_report_is_its_data_rendered_and_the_data_is_saved(tmp_path):
    data = {
        "command": "pigps x",
        "task": "door",
        "samples": 2,
        "test_poses": 30,
        "eval_seed": 2017,
        "seeds": [0],
        "overrides": ["a=1"],
        "figure": "f.png",
        "rows": [
            {
                "train_poses": 5,
                "test_mean": 0.5,
                "test_std": 0.1,
                "train_mean": 1.0,
                "fit_loss": 0.25,
            }
        ],
    }
    page = reports.write_report("imitation.md.j2", data, tmp_path / "docs", "im", tmp_path)
    text = page.read_text()
    assert "| 5 | 2 | 50.0% ± 10.0% | 100.0% | 0.25 |" in text
    assert "Preset overrides: `a=1`." in text
    assert json.loads((tmp_path / "im.report.json").read_text()) == data


def test_a_missing_field_is_an_error_not_an_empty_cell():
    with pytest.raises(jinja2.UndefinedError):
        reports.render("imitation.md.j2", {"command": "pigps x"})
