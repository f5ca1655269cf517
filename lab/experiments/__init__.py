"""Commands that reproduce the paper's experiments and write their figures into docs/."""


def code_list(items: list[str]) -> str:
    """Markdown for a list of config overrides: `a`, `b`."""
    return ", ".join(f"`{item}`" for item in items)
