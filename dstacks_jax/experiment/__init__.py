"""From an experiment file to a trained, evaluated stack.

    spec         experiment files -> typed frozen configs (parse_experiment, build_stack_config)
    environment  the evaluation env of an experiment (make_experiment_env)
    datasets     the experiment's episodes adapted to its env, normalisers, device windows
    training     train_experiment: train into a work dir (resume guard, resolved config.json)
    evaluation   evaluate_stack: closed-loop scores, eval.json, plots, TensorBoard scalars
    seeds        several training seeds in one program and one rollout, a work dir per seed

Import from the modules; the package itself imports none of them.
"""
