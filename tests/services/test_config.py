import pytest
from pydantic import ValidationError

from services.config import load_config, parse_override, resolve_config


def test_file_then_overrides(tmp_path):
    toml = tmp_path / "run.toml"
    toml.write_text('run_id = "exp1"\n[algorithm]\nepsilon = 0.3\nn_samples = 12\n')
    cfg = load_config(toml, ["algorithm.n_samples=20", "task_options.fixed_instances=3"])
    assert cfg.run_id == "exp1" and cfg.algorithm.epsilon == 0.3
    assert cfg.algorithm.n_samples == 20 and cfg.task_options.fixed_instances == 3
    yml = tmp_path / "run.yaml"
    yml.write_text("algorithm:\n  policy:\n    hidden: [16, 16]\n")
    assert load_config(yml).algorithm.policy.hidden == (16, 16)


def test_unknown_keys_and_bad_values_are_refused(tmp_path):
    with pytest.raises(ValidationError):
        load_config(overrides=["algorithm.epsilom=1"])
    with pytest.raises(ValidationError):
        load_config(overrides=["algorithm.n_samples=1"])
    with pytest.raises(ValidationError):
        load_config(overrides=["run_id=has/slash"])
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_override("algorithm.epsilon")
    bad = tmp_path / "run.ini"
    bad.write_text("x")
    with pytest.raises(ValueError, match="toml"):
        load_config(bad)


def test_effective_config_round_trips(tmp_path):
    from services.config import save_config

    cfg = load_config(overrides=["algorithm.epsilon=0.7"])
    path = save_config(cfg, tmp_path)
    assert load_config(path) == cfg


@pytest.mark.parametrize("task", ["pointmass", "door", "bottle"])
def test_pigps_config_prints_the_preset_described_and_it_loads_back(task, tmp_path):
    from typer.testing import CliRunner

    from pigps.config import AlgorithmConfig, LQRConfig
    from services.cli import app
    from services.presets import preset

    out = CliRunner().invoke(app, ["config", task, "--set", "algorithm.seed=3"])
    assert out.exit_code == 0, out.output
    assert "# KL bound of each PI² step, per time step.\nepsilon = " in out.output
    assert "[algorithm.policy]" in out.output and "[task_options]" in out.output
    assert "[algorithm.lqr]" in out.output  # a section of its own, as policy is
    path = tmp_path / "run.toml"
    path.write_text(out.output)
    expected = load_config(overrides=["algorithm.seed=3"], base=preset(task))
    assert load_config(path) == expected
    described = {
        line.split(" = ")[0].lstrip("# ")
        for line in out.output.splitlines()
        if (" = " in line and not line.startswith("# ")) or line.endswith("(unset)")
    }
    sections = {"policy", "lqr"}
    assert set(AlgorithmConfig.model_fields) - sections <= described  # every one listed
    assert set(LQRConfig.model_fields) <= described


def test_split_jobs_refuse_stale_sampling():
    split = "service.samples_per_job=3"
    assert load_config(overrides=[split]).service.samples_per_job == 3
    with pytest.raises(ValidationError, match="two policy versions"):
        load_config(overrides=[split, "algorithm.stale_sampling=true"])
    assert load_config().service.samples_per_job == "auto"
    stale = load_config(overrides=["algorithm.stale_sampling=true"])
    assert stale.service.samples_per_job == "auto" and not stale.may_split_jobs()
    for wrong in ("0", "many"):
        with pytest.raises(ValidationError, match="samples_per_job"):
            load_config(overrides=[f"service.samples_per_job={wrong}"])


def test_fit_threads_auto_is_two_on_any_host_unless_the_fit_runs_beside_the_rollouts(monkeypatch):
    assert load_config().service.fit_threads == "auto"
    monkeypatch.setattr("os.cpu_count", lambda: 16)
    assert load_config().fit_thread_count() == 2
    assert load_config(overrides=["algorithm.stale_sampling=true"]).fit_thread_count() == 1
    assert load_config(overrides=["service.fit_threads=3"]).fit_thread_count() == 3
    monkeypatch.setattr("os.cpu_count", lambda: 1)
    assert load_config().fit_thread_count() == 2  # the host's cores do not change a run
    for wrong in ("0", "many"):
        with pytest.raises(ValidationError, match="fit_threads"):
            load_config(overrides=[f"service.fit_threads={wrong}"])


def test_end_to_end_vision_training_needs_a_camera_policy_on_feature_points_alone():
    camera = ["task=door", "task_options.observation=vision"]
    e2e = "algorithm.policy.vision_training=end-to-end"
    config = load_config(overrides=[*camera, "task_options.camera_input=features", e2e])
    assert config.end_to_end()
    policy = config.new_policy()
    assert policy.vision is not None and policy.vision_first_image
    assert load_config(overrides=[*camera]).new_policy().vision is None
    for wrong, why in [
        (["task=door"], "observation=vision"),
        ([*camera, "task_options.camera_input=pose"], "camera_input=features"),
        (
            [*camera, "task_options.camera_input=features", "task_options.relative_points=true"],
            "relative_points=false",
        ),
    ]:
        with pytest.raises(ValidationError, match=why):
            load_config(overrides=[*wrong, e2e])


def test_a_presets_camera_runs_settings_apply_to_camera_runs_under_the_users_own():
    camera = "task_options.observation=vision"
    assert resolve_config(task="door").algorithm.policy.steps == 125
    assert resolve_config(overrides=[camera], task="door").algorithm.policy.steps == 250
    mine = resolve_config(overrides=[camera, "algorithm.policy.steps=90"], task="door")
    assert mine.algorithm.policy.steps == 90
    bottle = resolve_config(overrides=[camera], task="bottle").algorithm.policy
    assert bottle.feature_dropout == 0.3 and bottle.steps == 750
    assert bottle.fit_dtype == "auto"  # the state-based bottle's, not pinned for the camera
    assert resolve_config(overrides=[camera], task="bottle").vision.dtype == "auto"
    assert resolve_config(task="bottle").vision.dtype == "float32"  # no camera: untouched
    assert resolve_config(task="bottle").algorithm.policy.feature_dropout == 0.0
    base = {"task": "door", "camera_runs": {"algorithm": {"epsilon": 0.25}}}
    assert load_config(base=base).algorithm.epsilon == 1.0  # a state run: not applied
    assert load_config(overrides=[camera], base=base).algorithm.epsilon == 0.25


def test_the_users_setting_wins_over_camera_runs_in_a_section_the_preset_does_not_name():
    # The presets have no `vision` section of their own; camera_runs sets vision.dtype.
    # The user's section was once merged in by reference, camera_runs then wrote into it,
    # and `--set vision.dtype=float32` on a camera run silently trained in bfloat16.
    camera = "task_options.observation=vision"
    for task in ("door", "bottle"):
        mine = resolve_config(overrides=[camera, "vision.dtype=float32"], task=task)
        assert mine.vision.dtype == "float32"
        both = [camera, "vision.dtype=bfloat16", "vision.epochs=3"]
        assert resolve_config(overrides=both, task=task).vision.dtype == "bfloat16"
    base = {"task": "door", "camera_runs": {"vision": {"dtype": "auto", "epochs": 2}}}
    overrides = [camera, "vision.dtype=float32"]
    config = load_config(overrides=overrides, base=base)
    assert (config.vision.dtype, config.vision.epochs) == ("float32", 2)
    assert load_config(base=base).vision.dtype == "float32"  # a state run: not applied
    assert base["camera_runs"]["vision"] == {"dtype": "auto", "epochs": 2}  # left as it was


def test_the_task_s_own_cost_needs_a_task_that_declares_one():
    task_cost = "algorithm.lqr.cost_model=task"
    config = load_config(overrides=["task=gym:Reacher-v5", task_cost])
    assert config.task_definition().spec.cost is not None
    with pytest.raises(ValidationError, match="declares no cost"):
        load_config(overrides=["task=pointmass", task_cost])
