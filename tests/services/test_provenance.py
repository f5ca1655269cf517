import json

from services.learner import Learner
from services.provenance import ENVIRONMENT, PACKAGES
from tests.conftest import small_config


def test_the_learner_records_its_environment_at_every_start(tmp_path):
    Learner(small_config(), tmp_path)
    entries = json.loads((tmp_path / ENVIRONMENT).read_text())
    assert len(entries) == 1
    entry = entries[0]
    assert set(entry["packages"]) == set(PACKAGES)
    assert entry["packages"]["torch"].startswith("2.13.0")
    assert entry["packages"]["mujoco"] is not None and entry["cpu"]
    Learner(small_config(), tmp_path)  # a resume, which may be on another machine
    assert len(json.loads((tmp_path / ENVIRONMENT).read_text())) == 2
