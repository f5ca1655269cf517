import pytest
from pydantic import ValidationError

from services.config import load_config, parse_override


def test_file_then_overrides(tmp_path):
    toml = tmp_path / "run.toml"
    toml.write_text('run_id = "exp1"\n[algorithm]\nepsilon = 0.3\nn_samples = 12\n')
    cfg = load_config(toml, ["algorithm.n_samples=20", "task_options.fixed_instances=3"])
    assert cfg.run_id == "exp1" and cfg.algorithm.epsilon == 0.3
    assert cfg.algorithm.n_samples == 20 and cfg.task_options == {"fixed_instances": 3}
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
