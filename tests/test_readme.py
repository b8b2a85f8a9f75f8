"""The README's commands are the ones CI runs, and its embedding example works."""

import importlib.util
import json
import os
import re

import jax
import pytest

from dstacks_jax.loop import fit
from dstacks_jax.stack import DecisionStack
from dstacks_jax.testing import tiny_dataset, tiny_stack_config, tiny_train_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _readme() -> str:
    with open(os.path.join(ROOT, "README.md")) as f:
        return f.read()


def _tables_module():
    spec = importlib.util.spec_from_file_location(
        "readme_tables", os.path.join(ROOT, "tools", "readme_tables.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", _readme(), re.S)


def _marked_command(name: str) -> str:
    """The one-line bash block right after `<!-- command:NAME -->` in the README."""
    match = re.search(rf"<!-- command:{name} -->\n```bash\n(.*?)```", _readme(), re.S)
    assert match, f"README.md has no <!-- command:{name} --> block"
    lines = match.group(1).strip().splitlines()
    assert len(lines) == 1, f"the {name} command must be one line, got {lines}"
    return lines[0]


def test_ci_runs_the_readme_install_and_test_commands_then_the_slow_tests():
    install, test = _marked_command("install"), _marked_command("test")
    assert install.startswith("pip install") and "-e" in install
    assert test.startswith("python -m pytest") and '-m "not slow"' in test
    with open(os.path.join(ROOT, ".ci", "run")) as f:
        ci = [line.strip() for line in f if not line.lstrip().startswith("#")]
    assert install in ci and test in ci
    slow = test.replace('-m "not slow"', "-m slow")
    (slow_line,) = [line for line in ci if slow in line]
    assert ci.index(test) < ci.index(slow_line), "the slow pass runs after the README's tests"
    assert slow in _readme()  # the README says how to run them


def test_readme_tables_match_their_json():
    """Every marked results table is what tools/readme_tables.py makes from the committed JSON
    (fix: python tools/readme_tables.py)."""
    tables = _tables_module()
    for name in tables.DOCUMENTS:
        path = os.path.join(ROOT, name)
        with open(path) as f:
            text = f.read()
        assert re.search(r"<!-- table:", text), f"{name} has no generated table"
        assert tables.update(text) == text, f"{name}: run python tools/readme_tables.py"


def test_table_generator_reads_both_quickstart_schemas_and_names_bad_files(tmp_path):
    tables = _tables_module()
    rows = [{"seed": 0, "stack": {"mean": 100.0, "stderr": 10.0}, "bc": 60.0},
            {"seed": 1, "stack": {"mean": 80.0, "stderr": 8.0}, "bc": {"mean": 70.0}}]
    simple = {"seeds": rows, "command": "dstacks run --config experiments/quickstart.py",
              "machine": "2-core CPU", "versions": {"jax": "0.0"}}
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "quickstart_cpu.json").write_text(json.dumps(simple))
    table = tables.quickstart(str(tmp_path))
    assert "| 0 | 100.0 +- 10.0 | 60.0 |" in table and "| mean of 2 | 90.0 | 65.0 |" in table
    assert "random" not in table.splitlines()[0] and "jax 0.0" in table
    nested = {"training_seeds": {"seed3": {"stack": {"mean": 1.0, "stderr": 0.5},
                                           "bc": {"score_mean": 2.0, "score_stderr": 0.25},
                                           "random": {"score_mean": 0.0}}}}
    (tmp_path / "results" / "quickstart_cpu.json").write_text(json.dumps(nested))
    assert "| 3 | 1.0 +- 0.5 | 2.0 +- 0.2 | 0.0 |" in tables.quickstart(str(tmp_path))
    (tmp_path / "results" / "quickstart_cpu.json").write_text(json.dumps({"seeds": [{"seed": 0}]}))
    with pytest.raises(tables.TableError, match="quickstart_cpu.json.*'stack'"):
        tables.quickstart(str(tmp_path))
    with pytest.raises(tables.TableError, match="no table named 'nope'"):
        tables.update("<!-- table:nope -->\nx\n<!-- /table:nope -->\n", str(tmp_path))
    stale = "<!-- table:quickstart -->\nold\n<!-- /table:quickstart -->\n"
    path = tmp_path / "doc.md"
    path.write_text(stale)
    assert tables.main(["--check", str(path)]) == 1 and path.read_text() == stale
    assert tables.main([str(path)]) == 0 and path.read_text() == tables.update(stale)


def test_readme_embedding_example_runs(tmp_path):
    cfg = tiny_stack_config("transformer", "mlp", "mlp", goal_dim=2, goal_kind="hindsight",
                            goal_obs_dims=(0, 1))
    dataset = tiny_dataset(cfg)
    fit(DecisionStack(cfg, dataset.normalizers), tiny_train_config(steps=2), dataset,
        jax.random.PRNGKey(0), str(tmp_path))
    (example,) = [b for b in _blocks("python") if "load_planner(" in b]
    example = example.replace('"workdirs/quickstart"', repr(str(tmp_path / "checkpoints")))
    namespace = {}
    exec(compile(example, "README.md", "exec"), namespace)
    assert namespace["actions"].shape == (16, cfg.act_dim)
    assert int(namespace["state"].t[0]) == 10


def _documented_dstacks_commands() -> list[str]:
    """Every `dstacks ...` line of the READMEs' and docs' bash blocks (continuations joined,
    comments and optional `[...]` parts dropped; loop bodies with shell variables skipped)."""
    commands = []
    names = ["README.md", "experiments/README.md", "benchmarks/README.md"]
    names += [os.path.join("docs", n) for n in sorted(os.listdir(os.path.join(ROOT, "docs")))]
    for name in names:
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
    from dstacks_jax.baselines.runner import is_baseline_config, parse_baseline
    from dstacks_jax.experiment.spec import load_experiment_config, parse_experiment

    commands = _documented_dstacks_commands()
    assert len(commands) >= 40
    for command in commands:
        tokens = command.split()
        subcommand = tokens[1]
        assert subcommand in ("run", "train", "evaluate", "datagen", "sweep", "export",
                              "report"), command
        if subcommand == "report":  # run directories, no experiment file
            assert "--out" in command, command
            continue
        if subcommand == "export":  # no experiment file: the checkpoint describes the stack
            assert "--workdir" in command and "--out" in command, command
            continue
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
        if subcommand != "datagen" and is_baseline_config(config):
            parse_baseline(config)
        elif subcommand != "datagen":
            parse_experiment(config)
        else:
            assert config.generator in ("maze2d", "locomotion"), command


def test_every_documented_python_module_and_script_exists():
    """`python -m MODULE` lines name importable modules, `python FILE` / `bash FILE` lines files of
    this repository (README.md, benchmarks/README.md, experiments/README.md, docs/)."""
    import importlib.util
    import sys

    names = ["README.md", "benchmarks/README.md", "experiments/README.md"]
    names += [os.path.join("docs", n) for n in sorted(os.listdir(os.path.join(ROOT, "docs")))]
    modules, files = set(), set()
    for name in names:
        with open(os.path.join(ROOT, name)) as f:
            text = f.read()
        for block in re.findall(r"```bash\n(.*?)```", text, re.S):
            for line in block.replace("\\\n", " ").splitlines():
                line = line.split("#")[0]
                modules.update(re.findall(r"python -m ([\w.]+)", line))
                files.update(re.findall(r"(?:python|bash) ((?:[\w.-]+/)+[\w.-]+\.(?:py|sh))", line))
    assert {"dstacks_jax.baselines.compare", "benchmarks.sampler"} <= modules
    sys.path.insert(0, ROOT)
    try:
        for module in sorted(modules - {"pytest"}):
            assert importlib.util.find_spec(module) is not None, f"no module {module}"
    finally:
        sys.path.remove(ROOT)
    for path in sorted(files):
        assert os.path.isfile(os.path.join(ROOT, path)), f"no file {path}"


def test_the_slow_pass_has_tests():
    """CI's second pass (`-m slow`) fails on an empty selection (pytest exits 5): keep it filled."""
    marked = 0
    for name in os.listdir(os.path.join(ROOT, "tests")):
        if name.startswith("test_") and name.endswith(".py"):
            with open(os.path.join(ROOT, "tests", name)) as f:
                marked += f.read().count("pytest.mark.slow")
    assert marked >= 5
