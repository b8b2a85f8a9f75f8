"""Traced planner inputs (one compile for any checkpoint / target / controls), sweeps in one
program, and the embedding API: a live planner and its jax.export artifact."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax import envs
from dstacks_jax.checkpoints import save_checkpoint
from dstacks_jax.envs.evaluate import make_evaluate, make_sweep_evaluate
from dstacks_jax.planner import export_planner, load_exported_params, load_planner
from dstacks_jax.stack import DecisionStack
from dstacks_jax.testing import tiny_dataset, tiny_module, tiny_stack_config, tiny_train_config
from dstacks_jax.train import init_train_state

COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


class CompileCount:
    """XLA compilations while active (jax.monitoring)."""

    def __enter__(self):
        self.count = 0
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def _listen(self, event, duration, **kwargs):
        if event == COMPILE_EVENT:
            self.count += 1

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self._listen)


@pytest.fixture
def no_compilation_cache():
    """The persistent compilation cache (set by other test modules) off, so that every
    compilation runs and is counted."""
    enabled = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    yield
    jax.config.update("jax_enable_compilation_cache", enabled)


def _hopper_stack(**overrides):
    """A tiny return-conditioned stack of hopper's sizes: guided observation diffusion, MLPs."""
    fields = dict(observation="diffusion", reward="mlp", action="mlp", obs_dim=11, act_dim=3)
    cfg = tiny_stack_config(**{**fields, **overrides})
    return DecisionStack(cfg, tiny_dataset(cfg).normalizers)


def _counted(policy, counter):
    """The policy with its init wrapped to count traces (one per trace of the rollout)."""
    def init(*args):
        counter.append(1)
        return policy.init(*args)
    return policy._replace(init=init)


def test_checkpoints_targets_and_guidance_share_one_compile(key, no_compilation_cache):
    stack = _hopper_stack()
    env = envs.make("hopper")
    params = [stack.init_params(jax.random.PRNGKey(i)) for i in (1, 2)]
    traces = []
    evaluate = make_evaluate(_counted(stack.as_param_policy(), traces), env, 2, max_steps=3,
                             backend="cpu")
    # Checkpoint A, then a new checkpoint B, a new target return, a new guidance weight.
    cases = [(0, 0.5, 1.2), (1, 0.5, 1.2), (0, 0.9, 1.2), (0, 0.5, 3.0)]
    inputs = [stack.planner_inputs(params[i], target, stack.controls(guidance_weight=w))
              for i, target, w in cases]
    jax.block_until_ready(inputs)
    with CompileCount() as compiles:
        returns = [evaluate(key, x).returns for x in inputs]
    assert compiles.count == 1 and len(traces) == 1, (compiles.count, traces)
    # The inputs are used, not ignored: every change of checkpoint, target or weight shows.
    assert len({tuple(np.round(r, 6)) for r in returns}) == len(inputs)


def test_traced_controls_equal_the_config_values(key):
    base = _hopper_stack()
    params = base.init_params(key)
    heavy = _hopper_stack()
    heavy = DecisionStack(dataclasses.replace(heavy.config, observation=tiny_module(
        "diffusion", guidance_weight=2.5, temperature=0.8)), base.normalizers)
    obs0 = jnp.linspace(-0.2, 0.2, 11)
    goal = jnp.asarray([0.7])

    def rollout(stack, controls, k):
        state = stack.init_state(params, obs0, goal, k, controls)

        def step(state, i):
            action, state = stack.act(params, state, obs0 + 0.05 * i, goal,
                                      jax.random.fold_in(k, i), 0.1 * i, controls)
            return state, action

        return jax.lax.scan(step, state, jnp.arange(3))[1]

    traced = jax.jit(lambda c, k: rollout(base, c, k))
    from_config = np.asarray(jax.jit(lambda k: rollout(base, None, k))(key))
    defaults = np.asarray(traced(base.controls(), key))
    np.testing.assert_allclose(defaults, from_config, atol=1e-5)
    # Controls (2.5, 0.8) traced through the first stack = the second stack's config values.
    swept = np.asarray(traced(base.controls(guidance_weight=2.5, temperature=0.8), key))
    np.testing.assert_allclose(swept, np.asarray(jax.jit(lambda k: rollout(heavy, None, k))(key)),
                               atol=1e-5)
    assert not np.allclose(swept, defaults, atol=1e-3)
    with pytest.raises(ValueError, match="role 'action' is not a diffusion module"):
        base.controls(guidance_weight=1.0, role="action")
    bad = base.controls().replace(temperature={})
    with pytest.raises(ValueError, match=r"controls.temperature must map .*\['observation'\]"):
        base.act(params, base.init_state(params, obs0, goal, key), obs0, goal, key, 0.0, bad)


def test_sweeps_run_in_one_program_and_match_single_runs(key, no_compilation_cache):
    stack = _hopper_stack()
    env = envs.make("hopper")
    params = stack.init_params(key)
    kw = dict(max_steps=3, backend="cpu")
    single = make_evaluate(stack.as_param_policy(), env, 2, **kw)
    targets = jnp.asarray([0.3, 0.9])
    inputs = stack.planner_inputs(params, targets)
    axes = inputs.replace(params=None, normalizers=None, target_return=0, controls=None)
    sweep = make_sweep_evaluate(stack.as_param_policy(), env, 2, axes, **kw)
    with CompileCount() as compiles:
        results = sweep(key, inputs)
    assert compiles.count == 1 and len(results) == 2
    for target, result in zip(targets, results):
        alone = single(key, stack.planner_inputs(params, target))
        np.testing.assert_allclose(result.returns, alone.returns, rtol=1e-4, atol=1e-4)
        np.testing.assert_array_equal(result.lengths, alone.lengths)
    # A guidance sweep: the observation module's weight batched, the rest shared.
    weights = jnp.asarray([0.5, 1.5, 4.0])
    controls = stack.controls().replace(guidance_weight={"observation": weights})
    inputs = stack.planner_inputs(params, 0.8, controls)
    axes = inputs.replace(params=None, normalizers=None, target_return=None,
                          controls=controls.replace(guidance_weight=0, temperature=None))
    results = make_sweep_evaluate(stack.as_param_policy(), env, 2, axes, **kw)(key, inputs)
    alone = single(key, stack.planner_inputs(params, 0.8, stack.controls(guidance_weight=4.0)))
    np.testing.assert_allclose(results[2].returns, alone.returns, rtol=1e-4, atol=1e-4)
    both = axes.replace(target_return=0)
    with pytest.raises(ValueError, match="same leading sweep size"):
        make_sweep_evaluate(stack.as_param_policy(), env, 2, both, **kw)(
            key, inputs.replace(target_return=jnp.zeros(2)))


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """A work dir holding a checkpoint of a tiny hopper-sized stack (untrained weights)."""
    stack = _hopper_stack()
    train_cfg = tiny_train_config()
    state = init_train_state(stack, train_cfg, jax.random.PRNGKey(3))
    path = tmp_path_factory.mktemp("planner_workdir")
    save_checkpoint(str(path / "checkpoints"), state, stack, train_cfg)
    with open(path / "config.json", "w") as f:
        json.dump({"eval": {"target_return": 0.8}}, f)
    return str(path)


def test_loaded_planner_embeds_in_user_code(workdir, key):
    planner = load_planner(workdir)
    assert planner.target_return == 0.8
    env = envs.make("hopper").with_physics("cpu")
    batch = 3

    @jax.jit
    def episode(params, key):
        """A user's rollout: the planner vmapped over envs inside their own scan."""
        reset_key, init_key, step_key = jax.random.split(key, 3)
        states = jax.vmap(env.reset)(jax.random.split(reset_key, batch))
        goal = jnp.full((batch, 1), planner.target_return)
        pstate = jax.vmap(planner.init, in_axes=(None, 0, 0, 0))(
            params, states.obs, goal, jax.random.split(init_key, batch))

        def step(carry, t):
            states, pstate = carry
            keys = jax.random.split(jax.random.fold_in(step_key, t), batch)
            actions, pstate = jax.vmap(planner.act, in_axes=(None, 0, 0, 0, 0, 0))(
                params, pstate, states.obs, goal, keys, states.reward)
            states = jax.vmap(env.step)(states, actions)
            return (states, pstate), (actions, states.reward)

        return jax.lax.scan(step, (states, pstate), jnp.arange(4))[1]

    actions, rewards = episode(planner.params, key)
    assert actions.shape == (4, batch, 3) and rewards.shape == (4, batch)
    assert np.all(np.isfinite(np.asarray(actions))) and np.all(np.isfinite(np.asarray(rewards)))
    assert not np.allclose(np.asarray(actions[:, 0]), np.asarray(actions[:, 1]))


_EXPORTED_RUNNER = textwrap.dedent("""
    import json, sys
    sys.modules["dstacks_jax"] = None  # importing it would fail: the artifact must not need it
    sys.path = [p for p in sys.path if p and p != {repo!r}]
    import jax, numpy as np
    from jax import export

    directory = sys.argv[1]
    meta = json.load(open(directory + "/planner.json"))
    init = export.deserialize(bytearray(open(directory + "/init.jaxexport", "rb").read()))
    act = export.deserialize(bytearray(open(directory + "/act.jaxexport", "rb").read()))
    npz = np.load(directory + "/params.npz", allow_pickle=False)
    params = [npz[p["npz_key"]] for p in meta["params"]]
    controls = [np.asarray(c["default"], c["dtype"]) for c in meta["controls"]]
    inputs = np.load(directory + "/inputs.npz")
    state = init.call(params, inputs["obs"][0], inputs["goal"], inputs["keys"][0], controls)
    actions = []
    for t in range(1, len(inputs["obs"])):
        action, state = act.call(params, state, inputs["obs"][t], inputs["goal"],
                                 inputs["keys"][t], inputs["rewards"][t], controls)
        actions.append(np.asarray(action))
    np.save(directory + "/actions.npy", np.stack(actions))
    print("exported planner ran")
""")


@pytest.mark.slow
def test_exported_planner_runs_without_the_package(workdir, tmp_path, key):
    planner = load_planner(workdir)
    out = tmp_path / "exported"
    batch, steps = 2, 3
    meta = export_planner(planner, str(out), batch_size=batch)
    assert meta["batch_size"] == batch and meta["obs_dim"] == 11
    assert [c["name"] for c in meta["controls"]] == [".guidance_weight['observation']",
                                                     ".temperature['observation']"]
    rng = np.random.default_rng(0)
    obs = rng.normal(0, 0.2, (steps + 1, batch, 11)).astype(np.float32)
    goal = np.full((batch, 1), 0.8, np.float32)
    keys = np.asarray(jax.vmap(lambda k: jax.random.split(k, batch))(
        jax.random.split(key, steps + 1)))
    rewards = rng.normal(0, 1, (steps + 1, batch)).astype(np.float32)
    np.savez(out / "inputs.npz", obs=obs, goal=goal, keys=keys, rewards=rewards)
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "XLA_FLAGS")}
    result = subprocess.run([sys.executable, "-I", "-c", _EXPORTED_RUNNER.format(repo=repo),
                             str(out)], capture_output=True, text=True, env=env, cwd=str(tmp_path),
                            timeout=300)
    assert result.returncode == 0 and "exported planner ran" in result.stdout, result.stderr[-3000:]
    exported = np.load(out / "actions.npy")
    # The live planner on the same inputs and keys.
    init = jax.jit(jax.vmap(planner.init, in_axes=(None, 0, 0, 0)))
    act = jax.jit(jax.vmap(planner.act, in_axes=(None, 0, 0, 0, 0, 0)))
    state = init(planner.params, obs[0], goal, keys[0])
    for t in range(1, steps + 1):
        action, state = act(planner.params, state, obs[t], goal, keys[t], rewards[t])
        np.testing.assert_allclose(exported[t - 1], np.asarray(action), atol=1e-4)
    params, controls = load_exported_params(str(out))
    assert len(params) == len(jax.tree.leaves(planner.params)) and len(controls) == 2


def test_sweep_inputs_name_what_is_wrong(key):
    from dstacks_jax.configs import ConfigError
    from dstacks_jax.sweeps import sweep_inputs

    stack = _hopper_stack()
    params = jax.eval_shape(stack.init_params, key)
    inputs, axes = sweep_inputs(stack, params, "guidance_weight", [1.0, 2.0], 0.8)
    assert inputs.controls.guidance_weight["observation"].shape == (2,)
    assert axes.controls.guidance_weight == {"observation": 0} and axes.target_return is None
    with pytest.raises(ConfigError, match="--sweep must be one of"):
        sweep_inputs(stack, params, "temperature_x", [1.0])
    unguided = DecisionStack(dataclasses.replace(
        stack.config, observation=tiny_module("diffusion", use_guidance=False)), stack.normalizers)
    with pytest.raises(ConfigError, match="use_guidance=False"):
        sweep_inputs(unguided, params, "guidance_weight", [1.0], 0.8)
    goal_stack = DecisionStack(tiny_stack_config("diffusion", "mlp", "mlp", goal_dim=2,
                                                 goal_kind="hindsight", goal_obs_dims=(0, 1)),
                               stack.normalizers)
    with pytest.raises(ConfigError, match="needs a return-conditioned stack"):
        sweep_inputs(goal_stack, params, "target_return", [0.5])


_SWEEP_EXPERIMENT = textwrap.dedent("""
    import ml_collections

    def get_config():
        return ml_collections.ConfigDict(dict(
            seed=0, data=dict(name="hopper-medium"), stack=dict(), train=dict(),
            env=dict(name="hopper"),
            eval=dict(num_episodes=2, max_steps=3, target_return=0.8, backend="cpu")))
""")


@pytest.mark.slow
def test_sweep_command_writes_numbers_and_plot(workdir, tmp_path):
    experiment = tmp_path / "sweep_experiment.py"
    experiment.write_text(_SWEEP_EXPERIMENT)
    result = _cli("sweep", f"--config={experiment}", f"--workdir={workdir}",
                  "--sweep=guidance_weight", "--values=0.5,3.0")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "guidance_weight=3: normalised score" in result.stdout
    with open(os.path.join(workdir, "sweep_guidance_weight.json")) as f:
        saved = json.load(f)
    assert [row["value"] for row in saved["values"]] == [0.5, 3.0]
    assert saved["target_return"] == 0.8 and saved["num_episodes"] == 2
    assert all(len(row["scores"]) == 2 and np.isfinite(row["score_mean"])
               for row in saved["values"])
    assert saved["values"][0]["returns"] != saved["values"][1]["returns"]
    assert os.path.getsize(os.path.join(workdir, "sweep_guidance_weight.png")) > 1000
    bad = _cli("sweep", f"--config={experiment}", f"--workdir={workdir}",
               "--sweep=target_return", "--values=0.5,high")
    assert bad.returncode == 2 and "--values must be comma-separated numbers" in bad.stderr


def _cli(*args):
    env = {**os.environ, "XLA_FLAGS": "--xla_backend_optimization_level=0"}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return subprocess.run([sys.executable, "-m", "dstacks_jax.cli", *args], capture_output=True,
                          text=True, env=env, timeout=900, cwd=root)


@pytest.mark.slow
def test_export_command_writes_the_artifacts(workdir, tmp_path):
    out = tmp_path / "exported"
    result = _cli("export", f"--workdir={workdir}", f"--out={out}", "--batch_size=2")
    assert result.returncode == 0, result.stderr[-3000:]
    assert sorted(os.listdir(out)) == ["act.jaxexport", "init.jaxexport", "params.npz",
                                       "planner.json"]
    with open(out / "planner.json") as f:
        assert json.load(f)["batch_size"] == 2
    missing = _cli("export", f"--workdir={tmp_path / 'nothing'}", f"--out={out}")
    assert missing.returncode == 2 and "neither a work dir" in missing.stderr


@pytest.mark.slow
def test_planner_compile_benchmark_records_one_compile(tmp_path, no_compilation_cache):
    from absl import flags

    from benchmarks import planner_compile

    out = tmp_path / "planner_compile.json"
    flags.FLAGS.unparse_flags()
    flags.FLAGS(["benchmark", "--preset=tiny", "--diffusion_steps=3", "--bench_sampler=ddim2",
                 "--bench_modes=traced", "--bench_steps=2", f"--out={out}"])
    try:
        planner_compile.main([])
    finally:
        flags.FLAGS.unparse_flags()
    rows = json.loads(out.read_text())["rows"]
    assert [(r["checkpoint"], r["target_return"]) for r in rows] == list(planner_compile.CASES)
    assert [r["compiles"] for r in rows] == [1, 0, 0]
    assert all(r["first_call_s"] > 0 and r["repeat_s"] > 0 for r in rows)
