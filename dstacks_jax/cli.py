"""The `dstacks` command: `dstacks <run|train|evaluate|datagen|sweep> --config FILE [--config.x=y ...]`
and `dstacks export --workdir DIR --out DIR`, `dstacks report DIR... --out DIR`.

Thin on purpose: parse flags (absl + ml_collections config_flags, config locked so unknown keys
fail), read them once into `Options`, call the command's function from `COMMANDS` (one library
call each), turn user errors into a message and an exit code. A command with its own argument
parser (`report`, which takes directories, not an experiment) gets the raw arguments instead.

Exit codes: 0 success; 2 a user error (bad flags or config, a missing, malformed or corrupt
dataset or checkpoint, a run that cannot resume); 3 training stopped because a module's loss,
gradient or parameters became NaN or infinite (the checkpoints written before are kept).

--seeds 0,1,2 (run / train / evaluate): the seeds train in ONE program and evaluate in ONE
rollout, each in WORKDIR/seed_<s>/ (the stack: dstacks_jax/experiment/seeds.py; a baseline:
dstacks_jax/baselines/seeds.py).
"""

from __future__ import annotations

import ast
import dataclasses
import os
import shutil
import sys
import types
from typing import Any, Callable, Mapping

from absl import app, flags, logging
from ml_collections import config_flags

from dstacks_jax.checkpoints import CheckpointError
from dstacks_jax.configs import ConfigError
from dstacks_jax.data.episodes import DatasetError
from dstacks_jax.train import NonFiniteError, TrainingError

USER_ERRORS = (ConfigError, DatasetError, CheckpointError, FileNotFoundError, TrainingError)
USAGE_EXIT = 2
NON_FINITE_EXIT = 3
MODULE_ROLES = ("observation", "reward", "action")


def _define_flags() -> None:
    """Registers the command's flags with absl's flag registry (once, on import)."""
    config_flags.DEFINE_config_file("config", None, "experiment file (a get_config() module)",
                                    lock_config=True)
    flags.DEFINE_string("workdir", None, "work directory (default: workdirs/<config file name>)")
    flags.DEFINE_bool("overwrite", False, "delete the work directory first instead of resuming")
    flags.DEFINE_bool("progress", True, "progress bars on stderr for data generation, training "
                      "and evaluation (--noprogress or --progress=false: off)")
    for role in MODULE_ROLES:
        flags.DEFINE_string(f"{role}_checkpoint", None,
                            f"evaluate: take the {role} module from this checkpoint directory")
    flags.DEFINE_string("seeds", None, "run / train / evaluate several training seeds in one "
                        "program, e.g. 0,1,2 (the experiment's seed is replaced by each); seed s "
                        "works in WORKDIR/seed_<s>/")
    flags.DEFINE_enum("sweep", None, ["target_return", "guidance_weight"],
                      "sweep: what to sweep (guidance_weight: the observation module's, at "
                      "eval.target_return)")
    flags.DEFINE_string("values", None, "sweep: comma-separated values, e.g. 0.5,0.7,0.9")
    flags.DEFINE_string("out", None, "export: the directory to write the artifacts into")
    flags.DEFINE_integer("batch_size", 1, "export: number of environments the exported planner "
                         "steps at once")
    flags.DEFINE_string("platforms", "", "export: comma-separated jax.export platforms, e.g. "
                        "cpu,cuda ('' = the current backend)")


_define_flags()


@dataclasses.dataclass(frozen=True)
class Options:
    """The parsed command line, as every command receives it.

    Attributes:
      config: the experiment ConfigDict of --config (locked: unknown keys fail).
      workdir: --workdir, else workdirs/<config file name>.
      overwrite: delete the work directory before training instead of resuming.
      progress: progress bars on stderr.
      module_checkpoints: role -> checkpoint directory of the --<role>_checkpoint flags given.
      sweep, values: sweep: what to sweep and the comma-separated values (None if not given).
      out, batch_size, platforms: export: output directory, environments per call, platforms.
      seeds: the training seeds of --seeds, or None (one run of the experiment's seed).
    """

    config: Any
    workdir: str
    overwrite: bool
    progress: bool
    module_checkpoints: Mapping[str, str]
    sweep: str | None = None
    values: str | None = None
    out: str | None = None
    batch_size: int = 1
    platforms: tuple[str, ...] = ()
    seeds: tuple[int, ...] | None = None


@dataclasses.dataclass(frozen=True)
class Command:
    """One `dstacks <name>` command: its line in the usage text and the function it runs:
    `run(options)` after the shared flags are parsed, or, for a command with its own argument
    parser, `main(arguments) -> exit code` on the raw arguments after the command name."""

    summary: str
    run: Callable[[Options], None] | None = None
    needs_config: bool = True  # False: everything comes from the checkpoint (export)
    main: Callable[[list[str]], int] | None = None


def _usage() -> str:
    lines = ["usage: dstacks <command> --config FILE [--config.KEY=VALUE ...] [--workdir DIR]",
             "commands:"]
    lines += [f"  {name:8s} {command.summary}" for name, command in COMMANDS.items()]
    return "\n".join(lines)


def _fail(message: str) -> None:
    print(f"dstacks: error: {message}", file=sys.stderr)
    sys.exit(USAGE_EXIT)


def _abort(message: str, code: int) -> None:
    """Prints the error and ends the process at once, without interpreter shutdown.

    A checkpoint restore that failed on one array leaves the storage library's other reads in
    flight; when they finish they call back into orbax's closed event loop, and each prints a
    traceback ("Event loop is closed") after our message. Nothing else needs shutdown on this
    path (checkpoint saves and metric files are complete when an error propagates here).
    """
    print(f"dstacks: error: {message}", file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _parse_flags(argv: list[str]) -> list[str]:
    try:
        return flags.FLAGS(argv)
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


def _read_options(flag_values: flags.FlagValues) -> Options:
    """The Options of parsed flags (--config must be set)."""
    if flag_values.workdir:
        workdir = os.path.expanduser(flag_values.workdir)
    elif flag_values.config is None:
        workdir = ""
    else:
        name = os.path.splitext(os.path.basename(flag_values["config"].config_filename))[0]
        workdir = os.path.join("workdirs", name.split(":")[0])
    checkpoints = {role: flag_values[f"{role}_checkpoint"].value for role in MODULE_ROLES
                   if flag_values[f"{role}_checkpoint"].value}
    platforms = tuple(p.strip() for p in flag_values.platforms.split(",") if p.strip())
    seeds = None
    if flag_values.seeds is not None:
        from dstacks_jax.experiment.seeds import parse_seeds

        seeds = tuple(parse_seeds(flag_values.seeds))
    return Options(config=flag_values.config, workdir=workdir, overwrite=flag_values.overwrite,
                   progress=flag_values.progress,
                   module_checkpoints=types.MappingProxyType(checkpoints),
                   sweep=flag_values.sweep, values=flag_values.values,
                   out=flag_values.out and os.path.expanduser(flag_values.out),
                   batch_size=flag_values.batch_size, platforms=platforms, seeds=seeds)


def _train(options: Options) -> tuple:
    """Trains the experiment in options.workdir; (stack, train state) at the last step."""
    from dstacks_jax.experiment.training import train_experiment

    workdir = options.workdir
    if options.overwrite and os.path.isdir(workdir):
        shutil.rmtree(workdir)

    def on_log(record: dict) -> None:
        losses = " ".join(f"{k.split('/')[1]}={v:.4f}" for k, v in record.items()
                          if k.startswith("train/") and k.endswith("/loss"))
        seed = f"seed {record['seed']} " if "seed" in record else ""
        print(f"{seed}step {record['step']}: {losses} ({record['steps_per_second']:.1f} steps/s)",
              flush=True)

    if options.seeds is not None:
        from dstacks_jax.experiment.seeds import train_experiment_seeds

        stack, state, workdirs = train_experiment_seeds(
            options.config, workdir, options.seeds,
            on_log=None if options.progress else (lambda seed, r: on_log({**r, "seed": seed})),
            show_progress=options.progress)
        print(f"trained seeds {list(options.seeds)} to step {int(state.step[0])} in one "
              f"program; work directories {', '.join(workdirs)}")
        return stack, state

    # With progress on, the bar carries the losses; a line per log step would break its redraws.
    stack, state = train_experiment(options.config, workdir,
                                    on_log=None if options.progress else on_log,
                                    show_progress=options.progress)
    checkpoints = os.path.join(workdir, "checkpoints")
    print(f"trained to step {int(state.step)}; checkpoints in {checkpoints}")
    return stack, state


def _evaluate_workdir(options: Options, stack=None, params=None, step=None,
                      module_checkpoints: dict | None = None) -> None:
    """Evaluates `stack` (default: the latest checkpoint in the work dir) and prints the score.
    A stack assembled from `module_checkpoints` ({role: checkpoint dir}) leaves its record in
    the work dir: config.json, the assembled stack's resolved config as a trained run writes
    it, and the module checkpoints (relative to the work dir) in eval.json."""
    from dstacks_jax.checkpoints import load_checkpoint, stack_params
    from dstacks_jax.experiment.evaluation import evaluate_stack
    from dstacks_jax.experiment.spec import parse_experiment
    from dstacks_jax.experiment.training import write_resolved_config

    workdir = options.workdir
    experiment, stack_fields = parse_experiment(options.config)
    if stack is None:
        stack, state, _, meta = load_checkpoint(os.path.join(workdir, "checkpoints"))
        params, step = stack_params(state, experiment.eval.use_ema), meta["step"]
    stack = _with_planner_settings(stack, stack_fields)
    if module_checkpoints is not None:
        write_resolved_config(workdir, experiment, stack.config)
    report = evaluate_stack(stack, params, experiment, workdir, step, progress=options.progress,
                            module_checkpoints=module_checkpoints)
    print(f"{report['env']}: normalised score {report['score_mean']:.1f} "
          f"+- {report['score_stderr']:.1f} over {report['num_episodes']} episodes "
          f"({report['wall_time_s']:.0f} s, {report['backend']} physics); "
          f"{os.path.join(workdir, 'eval.json')}")


def _evaluate_seeds(options: Options, stack=None, params=None, step=None) -> None:
    """Evaluates the seed group of --seeds in one rollout (default: each seed's latest
    checkpoint, which must be at one step) and prints each seed's score."""
    from dstacks_jax.checkpoints import load_checkpoint, stack_params
    from dstacks_jax.configs import to_dict
    from dstacks_jax.experiment.seeds import evaluate_stack_seeds, seed_workdirs
    from dstacks_jax.experiment.spec import parse_experiment
    from dstacks_jax.train import stack_seed_states

    experiment, stack_fields = parse_experiment(options.config)
    workdirs = seed_workdirs(options.workdir, options.seeds)
    if stack is None:
        loaded = [load_checkpoint(os.path.join(w, "checkpoints")) for w in workdirs]
        steps = [meta["step"] for _, _, _, meta in loaded]
        configs = [to_dict(s.config) for s, _, _, _ in loaded]
        if len(set(steps)) > 1 or any(c != configs[0] for c in configs):
            raise ConfigError(f"--seeds {list(options.seeds)}: the seeds' latest checkpoints "
                              f"differ (steps {steps}, or their stacks); evaluate them apart")
        stack, step = loaded[0][0], steps[0]
        params = stack_params(stack_seed_states([state for _, state, _, _ in loaded]),
                              experiment.eval.use_ema)
    stack = _with_planner_settings(stack, stack_fields)
    reports = evaluate_stack_seeds(stack, params, experiment, options.seeds, workdirs, step)
    for report, workdir in zip(reports, workdirs):
        print(f"{report['env']} seed {report['seed']}: normalised score "
              f"{report['score_mean']:.1f} +- {report['score_stderr']:.1f} over "
              f"{report['num_episodes']} episodes; {os.path.join(workdir, 'eval.json')}")
    print(f"{len(reports)} seeds in one rollout: {reports[0]['wall_time_s']:.0f} s, "
          f"{reports[0]['backend']} physics")


def _with_planner_settings(stack, stack_fields: dict):
    """The stack to evaluate: the checkpoint's, with the config's planner settings (goal schedule,
    observation sampler); says on stderr what changed and which other settings of the config the
    checkpoint overrides."""
    from dstacks_jax.experiment.evaluation import with_planner_settings

    stack, changed, ignored = with_planner_settings(stack, stack_fields)
    for line in changed:
        print(f"evaluate: planner setting from the config: {line}", file=sys.stderr)
    for line in ignored:
        print(f"evaluate: the checkpoint's {line} is used: only planner settings can change "
              f"after training", file=sys.stderr)
    return stack


def _is_baseline(options: Options) -> bool:
    """A baseline experiment file (experiments/baselines.py) names a `method`."""
    from dstacks_jax.baselines.runner import is_baseline_config

    return is_baseline_config(options.config)


def _baseline(options: Options, *, train: bool, evaluate: bool) -> None:
    """Trains (resuming) and / or evaluates one baseline method run in the work dir, or with
    --seeds a seed group in one program (dstacks_jax/baselines/seeds.py)."""
    from dstacks_jax.baselines.runner import evaluate_baseline_workdir, run_baseline

    workdir = options.workdir
    if train and options.overwrite and os.path.isdir(workdir):
        shutil.rmtree(workdir)

    def on_log(record: dict, seed: int | None = None) -> None:
        losses = " ".join(f"{'/'.join(k.split('/')[1:])}={v:.4f}" for k, v in record.items()
                          if k.startswith("train/") and k.endswith("/loss"))
        prefix = "" if seed is None else f"seed {seed} "
        print(f"{prefix}step {record['step']}: {losses} "
              f"({record['steps_per_second']:.1f} steps/s)", flush=True)

    if options.seeds is not None:
        _baseline_seeds(options, train, evaluate,
                        None if options.progress else (lambda seed, r: on_log(r, seed)))
        return
    report = None
    if train:
        out = run_baseline(options.config, workdir, evaluate=evaluate,
                           on_log=None if options.progress else on_log,
                           show_progress=options.progress)
        print(f"trained to step {out['step']}; checkpoints in "
              f"{os.path.join(workdir, 'checkpoints')}")
        report = out["eval"]
    elif evaluate:
        report = evaluate_baseline_workdir(options.config, workdir)
    if report is not None:
        _print_baseline_report(report, workdir)


def _print_baseline_report(report: dict, workdir: str) -> None:
    print(f"{report['method']} on {report['dataset'] or report['env']}: normalised score "
          f"{report['score_mean']:.1f} +- {report['score_stderr']:.1f} over "
          f"{report['num_episodes']} episodes ({report['wall_time_s']:.0f} s, "
          f"{report['backend']} physics); {os.path.join(workdir, 'eval.json')}")


def _baseline_seeds(options: Options, train: bool, evaluate: bool,
                    on_log: Callable[[int, dict], None] | None) -> None:
    """A baseline's seed group: trained in one vmapped program, evaluated in one rollout."""
    from dstacks_jax.baselines.seeds import run_baseline_seeds

    out = run_baseline_seeds(options.config, options.workdir, options.seeds, train=train,
                             evaluate=evaluate, on_log=on_log,
                             show_progress=options.progress)
    if train:
        print(f"trained seeds {list(options.seeds)} to step {out['step']} in one program; "
              f"work directories {', '.join(out['workdirs'])}")
    for report, directory in zip(out["evals"] or [], out["workdirs"]):
        _print_baseline_report(report, directory)


def _run_command(options: Options) -> None:
    from dstacks_jax.checkpoints import stack_params
    from dstacks_jax.experiment.spec import parse_experiment

    if _is_baseline(options):
        _baseline(options, train=True, evaluate=True)
        return
    stack, state = _train(options)
    experiment, _ = parse_experiment(options.config)
    params = stack_params(state, experiment.eval.use_ema)
    if options.seeds is not None:
        _evaluate_seeds(options, stack, params, int(state.step[0]))
        return
    _evaluate_workdir(options, stack, params, int(state.step))


def _train_command(options: Options) -> None:
    if _is_baseline(options):
        _baseline(options, train=True, evaluate=False)
        return
    _train(options)


def _evaluate_command(options: Options) -> None:
    from dstacks_jax.checkpoints import load_stack_from_modules
    from dstacks_jax.experiment.spec import parse_experiment

    if _is_baseline(options):
        if options.module_checkpoints:
            raise ConfigError("--<role>_checkpoint flags combine stack modules; a baseline "
                              "run evaluates its own checkpoint")
        _baseline(options, train=False, evaluate=True)
        return
    if options.seeds is not None:
        if options.module_checkpoints:
            raise ConfigError("--seeds evaluates each seed's own checkpoint; it cannot be "
                              "combined with --<role>_checkpoint")
        _evaluate_seeds(options)
        return
    if not options.module_checkpoints:
        _evaluate_workdir(options)
        return
    experiment, _ = parse_experiment(options.config)
    sources = dict(options.module_checkpoints)
    stack, params = load_stack_from_modules(sources, use_ema=experiment.eval.use_ema)
    # Recorded relative to the work dir: a table's cells move with their sources.
    _evaluate_workdir(options, stack, params, module_checkpoints={
        role: os.path.relpath(d, options.workdir) for role, d in sources.items()})


def _datagen_command(options: Options) -> None:
    from dstacks_jax.datagen import run_datagen
    from dstacks_jax.monitoring.progress import Progress

    with Progress(0, "datagen", enabled=options.progress) as bar:
        path = run_datagen(options.config, progress=bar)
    print(f"wrote {path}")


def _report_main(arguments: list[str]) -> int:
    from dstacks_jax import report

    return report.main(arguments, prog="dstacks report")


def _sweep_command(options: Options) -> None:
    from dstacks_jax.experiment.spec import parse_experiment
    from dstacks_jax.sweeps import parse_values, sweep_workdir

    if options.sweep is None or options.values is None:
        _fail("sweep needs --sweep (target_return or guidance_weight) and --values, e.g. "
              "--sweep=target_return --values=0.5,0.7,0.9")
    experiment, _ = parse_experiment(options.config)
    report = sweep_workdir(experiment, options.workdir, options.sweep,
                           parse_values(options.values))
    for row in report["values"]:
        print(f"{options.sweep}={row['value']:g}: normalised score {row['score_mean']:.1f} "
              f"+- {row['score_stderr']:.1f}")
    stem = os.path.join(options.workdir, f"sweep_{options.sweep}")
    print(f"{report['num_episodes']} episodes per value in one program "
          f"({report['wall_time_s']:.0f} s); {stem}.json, {stem}.png")


def _export_command(options: Options) -> None:
    from dstacks_jax.planner import export_planner, load_planner

    if not options.workdir or not options.out:
        _fail("export needs --workdir (a trained work dir or checkpoint dir) and --out")
    if options.batch_size < 1:
        _fail(f"--batch_size must be >= 1, got {options.batch_size}")
    planner = load_planner(options.workdir)
    meta = export_planner(planner, options.out, batch_size=options.batch_size,
                          platforms=options.platforms or None)
    print(f"wrote the planner for {meta['batch_size']} environment(s) on "
          f"{','.join(meta['platforms'])} to {options.out} (init.jaxexport, act.jaxexport, "
          f"params.npz, planner.json)")


# The commands, in usage order. A new command is one entry: a summary and a function of Options.
COMMANDS: Mapping[str, Command] = types.MappingProxyType({
    "run": Command("generate/find the data, train, evaluate on many seeds, write results "
                   "(a stack, or a baseline of experiments/baselines.py)", _run_command),
    "train": Command("train the three modules of an experiment, or a baseline (resumes in "
                     "--workdir)", _train_command),
    "evaluate": Command("evaluate the latest checkpoint in --workdir", _evaluate_command),
    "datagen": Command("generate an offline dataset (experiments/datagen/<name>.py)",
                       _datagen_command),
    "sweep": Command("evaluate the latest checkpoint over --values of --sweep (target_return "
                     "or guidance_weight) in one batched rollout; writes sweep_<name>.json/.png",
                     _sweep_command),
    "export": Command("write --workdir's planner as jax.export artifacts to --out (runs with "
                      "JAX alone; no --config; docs/planner.md)", _export_command,
                      needs_config=False),
    "report": Command("tables (markdown, JSON) and bar plots of run directories, mean +- s.e. "
                      "across seeds: dstacks report DIR... --out DIR", main=_report_main),
})


def _dispatch(argv: list[str], command: str) -> None:
    if len(argv) > 1:
        _fail(f"unexpected arguments {argv[1:]}\n{_usage()}")
    if flags.FLAGS.config is None and COMMANDS[command].needs_config:
        _fail(f"--config is required\n{_usage()}")
    if not flags.FLAGS["verbosity"].present:  # orbax logs every save at INFO
        logging.set_verbosity(logging.WARNING)
    try:
        options = _read_options(flags.FLAGS)
        COMMANDS[command].run(options)
    except NonFiniteError as e:
        _abort(str(e), NON_FINITE_EXIT)
    except USER_ERRORS as e:
        _abort(str(e), USAGE_EXIT)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv if argv is None else argv)
    if len(argv) < 2 or argv[1] not in COMMANDS:
        print(_usage(), file=sys.stderr)
        sys.exit(USAGE_EXIT if len(argv) >= 2 and argv[1] not in ("-h", "--help") else 0)
    command = argv.pop(1)
    if COMMANDS[command].main is not None:
        sys.exit(COMMANDS[command].main(argv[1:]))
    app.run(lambda remaining: _dispatch(remaining, command), argv=argv, flags_parser=_parse_flags)


if __name__ == "__main__":
    main()
