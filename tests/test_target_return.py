"""The test-time target return taken from the data: a quantile of the returns the episodes start
with, resolved for the stack's evaluation and for Decision Diffuser, recorded where it is used."""

import dataclasses
import json
import os
import types

import numpy as np
import pytest

from dstacks_jax import paper_recipes
from dstacks_jax import planner as planner_lib
from dstacks_jax.baselines import decision_diffuser as dd
from dstacks_jax.baselines.method import MethodData
from dstacks_jax.configs import ConfigError, DataConfig, EvalConfig, ExperimentConfig, UnetConfig
from dstacks_jax.data.episodes import Episodes
from dstacks_jax.data.hdf5 import write_d4rl_hdf5
from dstacks_jax.data.normalizers import fit_data_normalizers
from dstacks_jax.data.windows import start_return
from dstacks_jax.experiment.evaluation import with_resolved_target
from dstacks_jax.experiment.spec import parse_experiment
from dstacks_jax.testing import synthetic_episodes


def _two_episodes(terminal_second: bool = False) -> Episodes:
    """Episode A: rewards 1, 1, 1 (a time-out); episode B: 4, 0 (a time-out, or a fall)."""
    rewards = np.array([1.0, 1.0, 1.0, 4.0, 0.0], np.float32)
    terminals = np.array([0, 0, 0, 0, terminal_second], bool)
    timeouts = np.array([0, 0, 1, 0, not terminal_second], bool)
    obs = np.arange(10, dtype=np.float32).reshape(5, 2)
    return Episodes.from_flat(obs, np.zeros((5, 1), np.float32), rewards, terminals, timeouts,
                              source="two")


def test_start_return_is_a_quantile_of_the_discounted_returns_from_first_steps():
    gamma = 0.5
    # A starts with 1 + 0.5 + 0.25 = 1.75, B with 4 + 0 = 4; steps inside episodes do not count.
    assert start_return(_two_episodes(), gamma, 2.0) == pytest.approx(4.0 / 2.0)
    assert start_return(_two_episodes(), gamma, 2.0, quantile=0.0) == pytest.approx(1.75 / 2.0)
    halfway = (1.75 + 0.5 * (4.0 - 1.75)) / 2.0
    assert start_return(_two_episodes(), gamma, 2.0, quantile=0.5) == pytest.approx(halfway)
    # B ending in a fall: the penalty at its terminal step is discounted once (4 - 0.5 * 10).
    fallen = start_return(_two_episodes(terminal_second=True), gamma, 2.0,
                          termination_penalty=-10.0)
    assert fallen == pytest.approx(1.75 / 2.0)  # A is now the best start
    with pytest.raises(ValueError, match="returns_scale"):
        start_return(_two_episodes(), gamma, 0.0)
    with pytest.raises(ValueError, match="quantile"):
        start_return(_two_episodes(), gamma, 1.0, quantile=1.5)


def _stack(goal_kind: str):
    return types.SimpleNamespace(config=types.SimpleNamespace(goal_kind=goal_kind))


def test_evaluation_resolves_the_target_from_the_experiments_data(tmp_path):
    episodes = synthetic_episodes(num_episodes=5, length=30, obs_dim=3, act_dim=2)
    path = str(tmp_path / "toy.hdf5")
    write_d4rl_hdf5(path, episodes)
    data = DataConfig(path=path, gamma=0.97, returns_scale=7.0)
    experiment = ExperimentConfig(data=data, eval=EvalConfig(target_return_from_data=True,
                                                             target_return_quantile=0.75))
    resolved = with_resolved_target(experiment, _stack("return"))
    expected = start_return(episodes, 0.97, 7.0, 0.75)
    assert resolved.eval.target_return == pytest.approx(expected)
    assert expected != 0.0 and expected < start_return(episodes, 0.97, 7.0)
    assert resolved.eval.num_episodes == experiment.eval.num_episodes
    # Episodes the caller has loaded already are used as they are, without reading the file.
    os.remove(path)
    given = with_resolved_target(experiment, _stack("return"), episodes)
    assert given.eval.target_return == pytest.approx(expected)
    # Goal-reaching stacks and explicit targets are left alone.
    assert with_resolved_target(experiment, _stack("hindsight")) is experiment
    explicit = dataclasses.replace(experiment, eval=EvalConfig(target_return=0.3))
    assert with_resolved_target(explicit, _stack("return")) is explicit


def test_a_target_and_the_data_rule_together_are_a_config_error():
    with pytest.raises(ConfigError, match="target_return_from_data"):
        parse_experiment({"eval": {"target_return": 0.5, "target_return_from_data": True}})
    with pytest.raises(ConfigError, match="target_return_quantile"):
        parse_experiment({"eval": {"target_return_from_data": True,
                                   "target_return_quantile": 90.0}})
    experiment, _ = parse_experiment({"eval": {"target_return": 0.5}})
    assert experiment.eval.target_return == 0.5


def _dd_data() -> MethodData:
    episodes = synthetic_episodes(num_episodes=4, length=12, obs_dim=11, act_dim=3)
    normalizers = fit_data_normalizers(episodes, "cdf", num_quantiles=16)
    return MethodData(episodes, None, normalizers, "hopper-medium", "return", 0.99, 10.0, 1.0)


def test_decision_diffuser_conditions_on_the_datas_best_start_return():
    tiny = dict(horizon=4, unet=UnetConfig(dim=8, dim_mults=(1, 2), kernel_size=3),
                diffusion=dataclasses.replace(dd.DecisionDiffuserConfig().diffusion,
                                              num_steps=2), normalizer="")
    data = _dd_data()
    parts = dd.build_decision_diffuser(dd.DecisionDiffuserConfig(**tiny), data)
    quantile = paper_recipes.TARGET_START_QUANTILE  # the stack's rule
    expected = start_return(data.train, 0.99, 10.0, quantile, termination_penalty=-100.0)
    assert parts.derived == {"target_return": pytest.approx(expected),
                             "target_return_from_data": True,
                             "target_return_quantile": quantile}
    release = dd.DecisionDiffuserConfig(**tiny, target_return=0.9,
                                        target_return_from_data=False)
    assert dd.build_decision_diffuser(release, data).derived["target_return"] == 0.9
    with pytest.raises(ConfigError, match="target_return_from_data"):
        dd.build_decision_diffuser(dd.DecisionDiffuserConfig(**tiny, target_return=0.9), data)


def test_a_loaded_planner_takes_the_target_its_evaluation_used(tmp_path):
    def write(name, content):
        with open(tmp_path / name, "w") as f:
            json.dump(content, f)

    write("config.json", {"eval": {"target_return": 0.0, "target_return_from_data": True}})
    assert planner_lib._target_return(str(tmp_path)) is None  # not resolved yet: no target
    write("eval.json", {"target_return": 0.46, "score_mean": 1.0})
    assert planner_lib._target_return(str(tmp_path)) == 0.46
    (tmp_path / "eval.json").unlink()
    write("config.json", {"eval": {"target_return": 0.8}})
    assert planner_lib._target_return(str(tmp_path)) == 0.8


def test_a_decision_diffuser_run_is_evaluated_at_another_target_but_not_retrained(tmp_path):
    """The target is an evaluation setting of DD: a work dir trained with the release's 0.9
    takes the data's target; a changed trained setting still fails."""
    from dstacks_jax.baselines.runner import trained_settings, write_resolved_config

    def resolved(**method_config):
        return {"method": "dd", "train": {"steps": 10}, "env": {}, "eval": {},
                "method_config": {"horizon": 32, **method_config}}

    workdir = str(tmp_path / "dd")
    write_resolved_config(workdir, resolved(target_return=0.9))
    write_resolved_config(workdir, resolved(target_return=0.0, target_return_from_data=True,
                                            target_return_quantile=0.9))
    with open(tmp_path / "dd" / "config.json") as f:
        assert json.load(f)["method_config"]["target_return_from_data"] is True
    with pytest.raises(ConfigError, match="different configuration.*method_config"):
        write_resolved_config(workdir, resolved(horizon=16, target_return=0.0))
    assert trained_settings("dd", {"horizon": 32, "target_return": 0.9}) == {"horizon": 32}
    assert trained_settings("bc", {"target_return": 0.9}) == {"target_return": 0.9}


def test_the_choice_record_averages_sweeps_and_names_the_data_quantiles(tmp_path):
    import os
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "tools"))
    import target_return_record

    episodes = synthetic_episodes(num_episodes=5, length=30, obs_dim=3, act_dim=2)
    data = str(tmp_path / "toy.hdf5")
    write_d4rl_hdf5(data, episodes)
    runs = []
    for seed, scores in enumerate(([10.0, 20.0], [30.0, 0.0])):
        run = tmp_path / f"seed_{seed}"
        run.mkdir()
        rows = [{"value": v, "score_mean": s, "score_stderr": 1.0, "lengths": [5]}
                for v, s in zip((0.3, 0.4), scores)]
        with open(run / "sweep_target_return.json", "w") as f:
            json.dump({"num_episodes": 1, "wall_time_s": 1.0, "device": "cpu",
                       "backend": "cpu", "values": rows}, f)
        runs.append(str(run))
    record = target_return_record.build_record(runs, data, 7.0, 0.97, "the command")
    assert [row["score_mean"] for row in record["values"]] == [20.0, 10.0]
    assert record["start_return_quantiles"]["0.9"] == pytest.approx(
        start_return(episodes, 0.97, 7.0, 0.9))
    assert record["checkpoints"] == ["seed_0", "seed_1"] and record["command"] == "the command"
    with open(tmp_path / "seed_1" / "sweep_target_return.json", "w") as f:
        json.dump({"num_episodes": 1, "wall_time_s": 1.0, "values": [
            {"value": 0.5, "score_mean": 1.0, "score_stderr": 0.0}]}, f)
    with pytest.raises(ValueError, match="different target values"):
        target_return_record.build_record(runs, data, 7.0, 0.97, "")
