"""Reports as data plus a template: the numbers go to a JSON file beside the runs, the
prose lives in `lab/templates/NAME.md.j2` (Jinja2) and is rendered from that data."""

from __future__ import annotations

import json
from pathlib import Path

from jinja2 import Environment, PackageLoader, StrictUndefined


def _pct(value: float, digits: int = 1) -> str:
    """0.933 -> '93.3%'."""
    return f"{value:.{digits}%}"


def _code_list(items: list[str]) -> str:
    """Markdown for a list of config overrides: `a`, `b`."""
    return ", ".join(f"`{item}`" for item in items)


def _fmt(value: float, spec: str) -> str:
    """Python's format spec as a filter: {{ x|fmt('.2f') }}."""
    return format(value, spec)


def _header(columns: list[str]) -> str:
    """The head of a Markdown table."""
    return "| " + " | ".join(columns) + " |\n" + "|---" * len(columns) + "|"


_env = Environment(
    loader=PackageLoader("lab", "templates"),
    undefined=StrictUndefined,  # a field the data lacks is an error, not an empty cell
    keep_trailing_newline=True,
    trim_blocks=True,
    lstrip_blocks=True,
    autoescape=False,  # Markdown, not HTML
)
_env.filters.update(pct=_pct, fmt=_fmt, code_list=_code_list, header=_header)


def render(template: str, data: dict) -> str:
    """The report `template` (a file name under lab/templates) filled with `data`."""
    return _env.get_template(template).render(**data)


NOTES = Path(__file__).parent / "notes"


def write_report(template: str, data: dict, docs: Path, name: str, data_dir: Path) -> Path:
    """Save `data` as DATA_DIR/NAME.report.json and the rendered page as DOCS/NAME.md.

    A page's reading of its numbers, where someone wrote one, is `lab/notes/NAME.md`: it
    is appended as written (it quotes the numbers of the run it was written for, which a
    rerun on the same machine repeats)."""
    data_dir.mkdir(parents=True, exist_ok=True)
    (data_dir / f"{name}.report.json").write_text(json.dumps(data, indent=1))
    docs.mkdir(parents=True, exist_ok=True)
    report = docs / f"{name}.md"
    page = render(template, data)
    notes = NOTES / f"{name}.md"
    if notes.exists():
        page = page.rstrip("\n") + "\n\n" + notes.read_text()
    report.write_text(page)
    return report
