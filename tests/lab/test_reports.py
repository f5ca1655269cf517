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


def test_a_page_s_notes_are_appended_where_someone_wrote_them(tmp_path, monkeypatch):
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "with.md").write_text("## What it says\n\nThe reading.\n")
    monkeypatch.setattr(reports, "NOTES", notes)
    data = {"rows": [{"name": "a", "overrides": [], "runs": []}]}
    template = "variants.md.j2"
    with pytest.raises(jinja2.UndefinedError):  # a template still needs all of its data
        reports.write_report(template, data, tmp_path / "docs", "with", tmp_path)
    monkeypatch.setattr(reports, "render", lambda _t, _d: "# Page\n")
    page = reports.write_report(template, data, tmp_path / "docs", "with", tmp_path)
    assert page.read_text() == "# Page\n\n## What it says\n\nThe reading.\n"
    plain = reports.write_report(template, data, tmp_path / "docs", "without", tmp_path)
    assert plain.read_text() == "# Page\n"
