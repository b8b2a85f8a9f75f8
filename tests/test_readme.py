"""The README's commands are the ones CI runs, and its embedding example works."""

import os
import re

import jax

from dstacks_jax.loop import fit
from dstacks_jax.stack import DecisionStack
from dstacks_jax.testing import tiny_dataset, tiny_stack_config, tiny_train_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _readme() -> str:
    with open(os.path.join(ROOT, "README.md")) as f:
        return f.read()


def _blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", _readme(), re.S)


def test_ci_runs_the_readme_install_and_test_commands():
    install, test = _blocks("bash")[0].splitlines()[0], _blocks("bash")[1].strip()
    with open(os.path.join(ROOT, ".ci", "run")) as f:
        ci = f.read()
    assert install == 'pip install -e ".[dev]"'
    assert install in ci
    assert test in ci


def test_readme_embedding_example_runs(tmp_path):
    cfg = tiny_stack_config("transformer", "mlp", "mlp", goal_dim=2, goal_kind="hindsight",
                            goal_obs_dims=(0, 1))
    dataset = tiny_dataset(cfg)
    fit(DecisionStack(cfg, dataset.normalizers), tiny_train_config(steps=2), dataset,
        jax.random.PRNGKey(0), str(tmp_path))
    (example,) = [b for b in _blocks("python") if "stack.act" in b]
    example = example.replace("workdirs/quickstart/checkpoints", str(tmp_path / "checkpoints"))
    namespace = {}
    exec(compile(example, "README.md", "exec"), namespace)
    assert namespace["actions"].shape == (16, cfg.act_dim)
    assert int(namespace["state"].t[0]) == 10


def _documented_dstacks_commands() -> list[str]:
    """Every `dstacks ...` line of the READMEs' bash blocks (continuations joined, comments and
    optional `[...]` parts dropped; loop bodies with shell variables skipped)."""
    commands = []
    for name in ("README.md", "experiments/README.md"):
        with open(os.path.join(ROOT, name)) as f:
            blocks = re.findall(r"```bash\n(.*?)```", f.read(), re.S)
        for block in blocks:
            for line in block.replace("\\\n", " ").splitlines():
                line = re.sub(r"\[[^\]]*\]", "", line.split("#")[0]).strip()
                if line.startswith("dstacks ") and "$" not in line:  # not shell-loop bodies
                    commands.append(line)
    return commands


def test_every_documented_command_has_a_valid_config():
    """Each documented command's experiment file and argument build a config, its overrides name
    real keys, and run / train / evaluate configs pass the experiment parser (the runs
    themselves are the end-to-end tests' job)."""
    from dstacks_jax.experiment.spec import load_experiment_config, parse_experiment

    commands = _documented_dstacks_commands()
    assert len(commands) >= 40
    for command in commands:
        tokens = command.split()
        subcommand = tokens[1]
        assert subcommand in ("run", "train", "evaluate", "datagen"), command
        (spec,) = [tokens[i + 1] for i, t in enumerate(tokens) if t == "--config"]
        config = load_experiment_config(os.path.join(ROOT, spec))
        for token in tokens:
            if token.startswith("--config."):
                key, value = token[len("--config."):].split("=", 1)
                node = config
                *parents, leaf = key.split(".")
                for parent in parents:
                    node = node[parent]
                assert leaf in node, f"{command}: no config key {key}"
        if subcommand != "datagen":
            parse_experiment(config)
        else:
            assert config.generator in ("maze2d", "locomotion"), command
