"""Commands that reproduce the paper's experiments and write their figures into docs/."""
