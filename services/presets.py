"""Per-task defaults of `pigps train TASK`: the task plugin's preset (its config tree)."""

from __future__ import annotations

from pigps.tasks.registry import preset

__all__ = ["preset"]
