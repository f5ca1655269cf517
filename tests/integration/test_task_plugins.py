"""A task from a package nobody here wrote: docs/own_task.md's cart, installed with pip
into a temporary directory, found by its entry point, trained by two workers over Zenoh."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pigps.driver import evaluate_policy
from pigps.tasks import registry
from proto.settings import ZenohSettings
from services.cli import app
from services.config import resolve_config
from services.learner import Learner
from tests.integration.conftest import train_over_zenoh

DOC = Path(__file__).resolve().parents[2] / "docs" / "own_task.md"


def _doc_block(language: str) -> str:
    blocks = re.findall(rf"```{language}\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) == 1, f"docs/own_task.md must hold one {language} block"
    return blocks[0]


@pytest.fixture(scope="module")
def installed_cart(tmp_path_factory):
    """docs/own_task.md's two files, pip-installed (not copied) into a fresh directory."""
    source = tmp_path_factory.mktemp("cart-task")
    (source / "cart_task.py").write_text(_doc_block("python"))
    (source / "pyproject.toml").write_text(_doc_block("toml"))
    target = tmp_path_factory.mktemp("site")
    pip = [sys.executable, "-m", "pip", "install", "--quiet", "--disable-pip-version-check"]
    # No build isolation: the build backend is the one installed here (no download).
    pip += ["--no-deps", "--no-build-isolation", "--target", str(target), str(source)]
    subprocess.run(pip, check=True, capture_output=True)
    assert (target / "cart_task.py").exists()
    return target


@pytest.fixture
def cart(installed_cart, monkeypatch):
    monkeypatch.syspath_prepend(str(installed_cart))
    registry._load.cache_clear()
    registry.task_plugin.cache_clear()
    yield registry.task_plugin("cart")
    monkeypatch.undo()
    registry._load.cache_clear()
    registry.task_plugin.cache_clear()


def test_an_installed_plugin_is_listed_and_an_unknown_name_lists_it(cart):
    assert cart.name == "cart" and "cart" in registry.known_names()
    listed = CliRunner().invoke(app, ["tasks"])
    assert listed.exit_code == 0, listed.output
    assert re.search(r"^cart +A cart on a rail .* Success: the cart within", listed.output, re.M)
    unknown = CliRunner().invoke(app, ["train", "kart"])
    assert unknown.exit_code != 0
    assert "unknown task 'kart'" in unknown.output and "cart" in unknown.output


def test_without_the_package_the_task_is_unknown():
    registry.task_plugin.cache_clear()
    assert "cart" not in registry.known_names()
    with pytest.raises(ValueError, match=r"unknown task 'cart'.*docs/own_task\.md"):
        registry.task_plugin("cart")


def test_the_plugin_trains_through_two_workers_over_zenoh(cart, tmp_path, endpoint):
    config = resolve_config(None, [], "cart")
    assert config.algorithm.instances_per_iteration == 8  # the plugin's preset
    learner = Learner(config, tmp_path)
    start = {k: v.copy() for k, v in learner.algo.policy.to_arrays().items()}
    stats = train_over_zenoh(
        learner, ZenohSettings(listen=[endpoint]), ZenohSettings(connect=[endpoint])
    )
    assert learner.algo.done and all(s.jobs > 0 for s in stats)
    sim = cart.simulator(config.task_options)
    targets = sim.spec.instances.sample(np.random.default_rng(5), 20)
    _, trained = evaluate_policy(sim, learner.algo.policy, targets)
    learner.algo.policy.load_arrays(start)
    _, untrained = evaluate_policy(sim, learner.algo.policy, targets)
    assert trained.mean() < 0.5 * untrained.mean()
