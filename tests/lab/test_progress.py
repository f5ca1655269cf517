"""The experiments' progress in a log: a line each tenth, none on a terminal's bar."""

import io

from rich.console import Console

from lab.progress import ExperimentProgress


def test_in_a_log_a_task_says_each_tenth_of_its_total_once():
    out = io.StringIO()
    with ExperimentProgress(console=Console(file=out, force_terminal=False)) as progress:
        runs = progress.add_task("runs", total=20)
        images = progress.add_task("images", total=1000)
        for _ in range(20):
            progress.advance(runs)
        progress.update(images, completed=340)  # a jump says where it landed, once
        progress.update(images, completed=350)
    lines = out.getvalue().splitlines()
    assert [line.split(" (")[0] for line in lines] == [
        *(f"runs: {n}/20" for n in range(2, 21, 2)),
        "images: 340/1000",
    ]


def test_on_a_terminal_it_is_rich_s_bar():
    out = io.StringIO()
    console = Console(file=out, force_terminal=True, width=80)
    with ExperimentProgress(console=console) as progress:
        runs = progress.add_task("runs", total=4)
        for _ in range(4):
            progress.advance(runs)
    assert not progress.disable and "runs: " not in out.getvalue()
