"""The experiments' progress: rich's bars on a terminal, a line a tenth in a log."""

from __future__ import annotations

from typing import Any

from rich.progress import Progress, TaskID


class ExperimentProgress(Progress):
    """rich's `Progress` on a terminal. In a log (output redirected, `nohup`), where rich
    draws nothing until the end, a line instead each time a task passes another tenth
    of its total, and at its end: "settings on the validation seeds: 40/100 (2:05)"."""

    def __init__(self, *columns: Any, **kwargs: Any):
        super().__init__(*columns, **kwargs)
        self.disable = self.disable or not self.console.is_terminal
        self._tenths: dict[TaskID, int] = {}

    def advance(self, task_id: TaskID, advance: float = 1) -> None:
        super().advance(task_id, advance)
        self._say(task_id)

    def update(self, task_id: TaskID, **kwargs: Any) -> None:
        super().update(task_id, **kwargs)
        self._say(task_id)

    def _say(self, task_id: TaskID) -> None:
        if self.console.is_terminal:
            return
        task = next(t for t in self.tasks if t.id == task_id)
        if not task.total:
            return
        tenth = int(10 * task.completed / task.total)
        if tenth <= self._tenths.get(task_id, 0):
            return
        self._tenths[task_id] = tenth
        minutes, seconds = divmod(int(task.elapsed or 0), 60)
        self.console.print(
            f"{task.description}: {task.completed:g}/{task.total:g} ({minutes}:{seconds:02d})",
            soft_wrap=True,
        )
