import json
import subprocess

from services.learner import Learner
from services.provenance import ENVIRONMENT, PACKAGES, source_state
from tests.conftest import small_config


def test_the_learner_records_its_environment_at_every_start(tmp_path):
    Learner(small_config(), tmp_path)
    entries = json.loads((tmp_path / ENVIRONMENT).read_text())
    assert len(entries) == 1
    entry = entries[0]
    assert set(entry["packages"]) == set(PACKAGES)
    assert entry["packages"]["torch"].startswith("2.13.0")
    assert entry["packages"]["mujoco"] is not None and entry["cpu"]
    assert isinstance(entry["native_bfloat16"], bool)  # what "auto" number formats chose
    Learner(small_config(), tmp_path)  # a resume, which may be on another machine
    assert len(json.loads((tmp_path / ENVIRONMENT).read_text())) == 2


def _git(cwd, *args):
    subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True)


def test_the_source_state_names_the_commit_and_any_uncommitted_change(tmp_path):
    pkg = tmp_path / "services"
    pkg.mkdir()
    (pkg / "provenance.py").write_text("one\n")
    (pkg / "other.py").write_text("two\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    commit, changes = source_state(pkg, "provenance.py")
    assert commit is not None and len(commit) == 40 and changes == []
    (pkg / "other.py").write_text("changed\n")
    (pkg / "untracked.py").write_text("new\n")  # not part of the source that ran
    assert source_state(pkg, "provenance.py") == (commit, ["services/other.py"])
    # A copy that this checkout does not track records nothing of the checkout.
    assert source_state(pkg, "untracked.py") == (None, None)


def test_the_processor_and_the_blas_kernel_are_recorded(tmp_path):
    """Runs differ in their last bits between processors (BLAS picks its kernel per CPU):
    the record says which processor and which kernel a run computed with."""
    from services.provenance import environment, processor

    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(
        "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\nmodel\t\t: 2\n"
        "model name\t: AMD EPYC 9B45\n\nprocessor\t: 1\nmodel name\t: other\n"
    )
    cpu = processor(cpuinfo)
    assert (cpu["model"], cpu["family"], cpu["model_number"]) == ("AMD EPYC 9B45", "26", "2")
    assert cpu["cores"] >= 1
    assert processor(tmp_path / "missing")["cores"] >= 1  # not Linux: what platform knows
    entry = environment()
    assert entry["processor"]["cores"] >= 1
    pools = entry["thread_pools"]
    assert any(pool["internal_api"] for pool in pools)  # numpy's BLAS at least
    for pool in pools:
        if pool["internal_api"] == "openblas":  # the Linux wheels': the kernel it chose
            assert pool["architecture"]
