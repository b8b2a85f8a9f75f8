"""The `dstacks` command: `dstacks <run|train|evaluate|datagen> --config FILE [--config.x=y ...]`.

Thin on purpose: parse flags (absl + ml_collections config_flags, config locked so unknown keys
fail), call one library function, turn user errors into a message and exit code 2.
"""

from __future__ import annotations

import ast
import os
import shutil
import sys

from absl import app, flags, logging
from ml_collections import config_flags

from dstacks_jax.checkpoints import CheckpointError
from dstacks_jax.configs import ConfigError
from dstacks_jax.data.episodes import DatasetError

COMMANDS = {
    "run": "generate/find the data, train, evaluate on many seeds, write results",
    "train": "train the three modules of an experiment (resumes in --workdir)",
    "evaluate": "evaluate the latest checkpoint in --workdir",
    "datagen": "generate an offline dataset (experiments/datagen/<name>.py)",
}
USER_ERRORS = (ConfigError, DatasetError, CheckpointError, FileNotFoundError)
USAGE_EXIT = 2

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", None, "experiment file (a get_config() module)",
                                lock_config=True)
flags.DEFINE_string("workdir", None, "work directory (default: workdirs/<config file name>)")
flags.DEFINE_bool("overwrite", False, "delete the work directory first instead of resuming")
flags.DEFINE_bool("progress", True, "progress bars on stderr for data generation, training and "
                  "evaluation (--noprogress or --progress=false: off)")
for _role in ("observation", "reward", "action"):
    flags.DEFINE_string(f"{_role}_checkpoint", None,
                        f"evaluate: take the {_role} module from this checkpoint directory")


def _usage() -> str:
    lines = ["usage: dstacks <command> --config FILE [--config.KEY=VALUE ...] [--workdir DIR]",
             "commands:"]
    lines += [f"  {name:8s} {text}" for name, text in COMMANDS.items()]
    return "\n".join(lines)


def _fail(message: str) -> None:
    print(f"dstacks: error: {message}", file=sys.stderr)
    sys.exit(USAGE_EXIT)


def _parse_flags(argv: list[str]) -> list[str]:
    try:
        return FLAGS(argv)
    except (flags.Error, KeyError, AttributeError, TypeError, ValueError) as e:
        _fail(f"{_flag_error_text(e)}\n{_usage()}")


def _flag_error_text(error: Exception) -> str:
    """config_flags reports an unknown key as the repr of a KeyError: unquote it."""
    text = str(error)
    if len(text) > 1 and text[0] == text[-1] == "'":
        try:
            text = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            pass
    return text.replace("\n", " ")


def _workdir(command: str) -> str:
    if FLAGS.workdir:
        return os.path.expanduser(FLAGS.workdir)
    name = os.path.splitext(os.path.basename(FLAGS["config"].config_filename))[0]
    return os.path.join("workdirs", name.split(":")[0])


_LAST_TRAINED: list = []  # (stack, state) of the last _train(), for `run`


def _train() -> str:
    from dstacks_jax.experiment.training import train_experiment

    workdir = _workdir("train")
    if FLAGS.overwrite and os.path.isdir(workdir):
        shutil.rmtree(workdir)

    def on_log(record: dict) -> None:
        losses = " ".join(f"{k.split('/')[1]}={v:.4f}" for k, v in record.items()
                          if k.startswith("train/") and k.endswith("/loss"))
        print(f"step {record['step']}: {losses} ({record['steps_per_second']:.1f} steps/s)",
              flush=True)

    # With progress on, the bar carries the losses; a line per log step would break its redraws.
    stack, state = train_experiment(FLAGS.config, workdir,
                                    on_log=None if FLAGS.progress else on_log,
                                    show_progress=FLAGS.progress)
    print(f"trained to step {int(state.step)}; checkpoints in {os.path.join(workdir, 'checkpoints')}")
    _LAST_TRAINED[:] = [stack, state]
    return workdir


def _evaluate_workdir(workdir: str, stack=None, params=None, step=None) -> None:
    from dstacks_jax.checkpoints import load_checkpoint, stack_params
    from dstacks_jax.experiment.evaluation import evaluate_stack
    from dstacks_jax.experiment.spec import parse_experiment

    experiment, _ = parse_experiment(FLAGS.config)
    if stack is None:
        stack, state, _, meta = load_checkpoint(os.path.join(workdir, "checkpoints"))
        params, step = stack_params(state, experiment.eval.use_ema), meta["step"]
    report = evaluate_stack(stack, params, experiment, workdir, step, progress=FLAGS.progress)
    print(f"{report['env']}: normalised score {report['score_mean']:.1f} "
          f"+- {report['score_stderr']:.1f} over {report['num_episodes']} episodes "
          f"({report['wall_time_s']:.0f} s, {report['backend']} physics); "
          f"{os.path.join(workdir, 'eval.json')}")


def _run_all() -> None:
    from dstacks_jax.checkpoints import stack_params
    from dstacks_jax.experiment.spec import parse_experiment

    workdir = _train()
    experiment, _ = parse_experiment(FLAGS.config)
    stack, state = _LAST_TRAINED
    _evaluate_workdir(workdir, stack, stack_params(state, experiment.eval.use_ema),
                      int(state.step))


def _evaluate() -> None:
    from dstacks_jax.checkpoints import load_stack_from_modules
    from dstacks_jax.experiment.spec import parse_experiment

    roles = ("observation", "reward", "action")
    module_dirs = {r: FLAGS[f"{r}_checkpoint"].value for r in roles
                   if FLAGS[f"{r}_checkpoint"].value}
    if not module_dirs:
        _evaluate_workdir(_workdir("evaluate"))
        return
    experiment, _ = parse_experiment(FLAGS.config)
    stack, params = load_stack_from_modules(module_dirs, use_ema=experiment.eval.use_ema)
    _evaluate_workdir(_workdir("evaluate"), stack, params)


def _datagen() -> None:
    from dstacks_jax.datagen import run_datagen
    from dstacks_jax.monitoring.progress import Progress

    with Progress(0, "datagen", enabled=FLAGS.progress) as bar:
        path = run_datagen(FLAGS.config, progress=bar)
    print(f"wrote {path}")


RUNNERS = {"run": _run_all, "train": _train, "evaluate": _evaluate, "datagen": _datagen}


def _run(argv: list[str], command: str) -> None:
    if len(argv) > 1:
        _fail(f"unexpected arguments {argv[1:]}\n{_usage()}")
    if FLAGS.config is None:
        _fail(f"--config is required\n{_usage()}")
    if not FLAGS["verbosity"].present:  # orbax logs every save at INFO
        logging.set_verbosity(logging.WARNING)
    try:
        RUNNERS[command]()
    except USER_ERRORS as e:
        _fail(str(e))


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv if argv is None else argv)
    if len(argv) < 2 or argv[1] not in COMMANDS:
        print(_usage(), file=sys.stderr)
        sys.exit(USAGE_EXIT if len(argv) >= 2 and argv[1] not in ("-h", "--help") else 0)
    command = argv.pop(1)
    app.run(lambda remaining: _run(remaining, command), argv=argv, flags_parser=_parse_flags)


if __name__ == "__main__":
    main()
