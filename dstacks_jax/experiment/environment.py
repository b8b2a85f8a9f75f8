"""The evaluation environment of an experiment (env section, else the dataset's env)."""

from __future__ import annotations

from dstacks_jax.configs import ConfigError, ExperimentConfig


def env_name_for(experiment: ExperimentConfig) -> str:
    """experiment.env.name, else the env of the dataset name ('hopper-medium' -> 'hopper')."""
    from dstacks_jax.envs import ENV_NAMES

    if experiment.env.name:
        return experiment.env.name
    name = experiment.data.name
    for env_name in sorted(ENV_NAMES, key=len, reverse=True):
        if name == env_name or name.startswith(env_name + "-"):
            return env_name
    raise ConfigError(f"cannot tell the evaluation env from data.name={name!r}; set env.name")


def make_experiment_env(experiment: ExperimentConfig):
    from dstacks_jax import envs

    env_cfg = experiment.env
    options = {}
    if env_cfg.pomdp:
        options["pomdp"] = env_cfg.pomdp
    if env_cfg.action_transform:
        options["action_transform"] = env_cfg.action_transform
    if env_cfg.reward:
        options["reward"] = env_cfg.reward
    if env_cfg.multi_goal:
        options["multi_goal"] = True
    return envs.make(env_name_for(experiment), **options)


def find_wrapper(env, attribute: str):
    """The first env in the wrapper chain with `attribute` (None if there is none)."""
    while env is not None:
        if hasattr(type(env), attribute) or attribute in vars(env):
            return env
        env = getattr(env, "env", None)
    return None
