"""Locomotion datasets: brax SAC behaviour policies on our env (tiny, CPU), policy files, the
pure-JAX rebuild, seeded rollouts, D4RL layout, registry, CLI dispatch, and the jax shim."""

from __future__ import annotations

import json
import os

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax.datagen import DatasetNotFoundError, load_dataset, run_datagen
from dstacks_jax.datagen import policy_files as pf
from dstacks_jax.datagen.behaviour import (
    main as behaviour_main,
    preset_config,
    replay_segments,
    select_from_records,
    select_medium_expert,
)
from dstacks_jax.datagen.compat import (
    device_put_replicated,
    device_put_sharded,
    install_jax_device_put_shims,
)
from dstacks_jax.datagen.locomotion import generate_locomotion
from dstacks_jax.datagen.locomotion_settings import (
    LOCOMOTION_KINDS,
    LocomotionGenConfig,
    locomotion_config_dict,
)

EXPERIMENTS = os.path.join(os.path.dirname(os.path.dirname(__file__)), "experiments", "datagen")


# ------------------------------------------------------------------------------------ the shim
def test_jax_shim_functions_and_install():
    devices = jax.local_devices()[:1]
    tree = {"a": jnp.arange(3.0), "b": (jnp.ones((2, 2)), 5)}
    rep = device_put_replicated(tree, devices)
    assert rep["a"].shape == (1, 3) and rep["b"][0].shape == (1, 2, 2) and rep["b"][1].shape == (1,)
    np.testing.assert_array_equal(rep["a"][0], tree["a"])
    assert rep["a"].devices() == set(devices)
    sh = device_put_sharded([{"x": jnp.full((2,), 7.0)}], devices)
    np.testing.assert_array_equal(sh["x"], [[7.0, 7.0]])
    with pytest.raises(ValueError, match="shards.*one per device"):
        device_put_sharded([tree, tree], devices)
    with pytest.raises(ValueError, match="devices"):
        device_put_replicated(tree, [])
    had = {n: hasattr(jax, n) for n in ("device_put_replicated", "device_put_sharded")}
    installed = install_jax_device_put_shims()
    try:
        assert sorted(installed) == sorted(n for n, h in had.items() if not h)
        assert hasattr(jax, "device_put_replicated") and hasattr(jax, "device_put_sharded")
        assert install_jax_device_put_shims() == []  # idempotent, never overwrites
        # brax's own helper goes through the installed name.
        from brax.training import pmap

        out = pmap.bcast_local_devices(jnp.arange(2))
        assert out.shape == (1, 2)
    finally:
        for name in installed:
            delattr(jax, name)


# --------------------------------------------------------------------------- selection rules
def test_medium_expert_selection_and_replay_segments():
    # Closest to a third of the expert (90 -> 30) among the snapshots up to the first reaching it.
    assert select_medium_expert([10.0, 40.0, 30.0, 90.0, 85.0], 1 / 3) == (1, 3)
    assert select_medium_expert([5.0, 29.0, 30.0, 90.0], 1 / 3) == (2, 3)
    assert select_medium_expert([5.0, 29.5, 60.0, 90.0, 30.0], 1 / 3) == (1, 3)
    assert select_medium_expert([50.0, 20.0], 1 / 3) == (0, 0)
    # A standing policy (a third of the score, no forward progress) is not medium: hopper's H200
    # run of 2026-12-13 (snapshots 3, 5, 6 stand; 8 hops at 27.7; 9 is at 86% of the expert).
    scores = [31.8, 21.9, 31.4, 38.1, 27.7, 75.6, 85.6]
    returns = [1013.0, 692.0, 1003.0, 1220.0, 881.0, 2440.0, 2766.0]
    forward = [14.0, 244.0, 4.0, 221.0, 413.0, 1525.0, 1767.0]
    assert select_medium_expert(scores, 1 / 3, forward, returns) == (4, 6)
    # Without the locomotion test, the standing first snapshot would be picked.
    assert select_medium_expert(scores, 1 / 3) == (0, 6)
    # Negative returns never locomote; the expert always qualifies.
    assert select_medium_expert([-9.0, -3.0], 1 / 3, forward=[-5.0, -2.0],
                                returns=[-4.0, -1.0]) == (1, 1)
    with pytest.raises(ValueError, match="forward"):
        select_medium_expert([1.0, 2.0], 1 / 3, forward=[1.0], returns=[1.0])
    with pytest.raises(ValueError, match="returns"):
        select_medium_expert([1.0, 2.0], 1 / 3, forward=[1.0, 2.0], returns=[1.0])
    with pytest.raises(ValueError, match="both"):
        select_medium_expert([1.0, 2.0], 1 / 3, forward=[1.0, 2.0])
    with pytest.raises(ValueError, match="scores"):
        select_medium_expert([], 1 / 3)
    segs = replay_segments([0, 152, 272, 392], medium=2)
    assert segs == [{"snapshot": 0, "env_steps_start": 0, "num_steps": 152},
                    {"snapshot": 1, "env_steps_start": 152, "num_steps": 120}]
    with pytest.raises(ValueError, match="min_replay_size"):
        preset_config("hopper", "tiny", min_replay_size=10_000)
    with pytest.raises(ValueError, match="preset"):
        preset_config("hopper", "huge")


# ------------------------------------------------------------------- rebuild == brax's policy
def test_rebuilt_policy_matches_brax_inference():
    from brax.training.acme import running_statistics, specs
    from brax.training.agents.sac import networks as sac_networks

    obs_dim, act_dim = 11, 3
    net = sac_networks.make_sac_networks(obs_dim, act_dim, hidden_layer_sizes=(16, 8),
                                         preprocess_observations_fn=running_statistics.normalize)
    params = net.policy_network.init(jax.random.PRNGKey(3))
    norm = running_statistics.init_state(specs.Array((obs_dim,), jnp.dtype("float32")))
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(4), 3)
    norm = norm.replace(mean=jax.random.normal(k1, (obs_dim,)),
                        std=jax.random.uniform(k2, (obs_dim,), minval=0.5, maxval=2.0))
    ours = pf.from_brax_params(norm, params)
    assert ours.hidden_sizes == (16, 8) and ours.act_dim == act_dim
    make_policy = sac_networks.make_inference_fn(net)
    obs = 3.0 * jax.random.normal(k3, (obs_dim,))
    key = jax.random.PRNGKey(9)
    for deterministic in (True, False):
        theirs, _ = make_policy((norm, params), deterministic=deterministic)(obs, key)
        mine = pf.policy_action(ours, obs, key, deterministic)
        np.testing.assert_allclose(mine, theirs, atol=1e-5)
    # Stochastic and deterministic actions differ (the std is not ~0 at initialisation).
    assert not np.allclose(pf.policy_action(ours, obs, key, True),
                           pf.policy_action(ours, obs, key, False), atol=1e-3)


def test_policy_file_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(0)
    p = pf.PolicyParams(kernels=(rng.normal(size=(4, 5)).astype(np.float32),
                                 rng.normal(size=(5, 6)).astype(np.float32)),
                        biases=(np.zeros(5, np.float32), np.ones(6, np.float32)),
                        obs_mean=np.zeros(4, np.float32), obs_std=np.ones(4, np.float32))
    path = str(tmp_path / "p.msgpack")
    pf.save_policy(path, p)
    with open(path, "rb") as fh:
        assert b"pickle" not in fh.read()
    q = pf.load_policy(path)
    for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(q)):
        np.testing.assert_array_equal(a, b)
    bad = pf.to_state_dict(p)
    bad["layers"]["1"]["kernel"] = np.zeros((7, 6), np.float32)
    with pytest.raises(ValueError, match="layer 1"):
        pf.from_state_dict(bad, "x")
    with pytest.raises(FileNotFoundError, match="behaviour"):
        pf.load_info(str(tmp_path))


# ----------------------------------------------------------- end to end: train, save, rollout
@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    """Tiny brax SAC run on our hopper (MuJoCo C physics), through the module's CLI."""
    out = str(tmp_path_factory.mktemp("behaviour") / "hopper")
    assert behaviour_main(["--env", "hopper", "--out", out, "--preset", "tiny"]) == 0
    return out


@pytest.mark.slow
def test_training_writes_policy_directory(policy_dir):
    from brax.training.acme import running_statistics
    from brax.training.agents.sac import networks as sac_networks

    from dstacks_jax.datagen.behaviour import _initial_policy

    with open(os.path.join(policy_dir, pf.INFO_FILE)) as fh:
        info = json.load(fh)
    cfg = info["train_config"]
    assert info["env_name"] == "hopper" and cfg["hidden_sizes"] == [8, 8]
    steps = [s["env_steps"] for s in info["snapshots"]]
    assert steps[0] == 0 and steps == sorted(steps) and steps[-1] >= cfg["num_timesteps"]
    assert len(steps) == cfg["num_timesteps"] // cfg["snapshot_every"] + 1
    med, exp = info["policies"]["medium"], info["policies"]["expert"]
    scores = [s["eval_score"] for s in info["snapshots"]]
    assert exp["training_eval_score"] == max(scores[1:])
    fwd = [s["eval_forward_reward"] for s in info["snapshots"]]
    assert all(np.isfinite(fwd))
    picked = select_from_records(info["snapshots"], cfg["medium_fraction"])
    assert (med["snapshot"], exp["snapshot"]) == picked
    for entry in (med, exp):
        assert np.isfinite(entry["scores"]["stochastic"]["mean"])
        assert entry["sha256"] == pf.file_sha256(os.path.join(policy_dir, entry["file"]))
    replay = pf.load_snapshots(os.path.join(policy_dir, pf.REPLAY_FILE))
    assert len(replay) == med["snapshot"] == len(info["replay"]["segments"])
    assert info["replay"]["total_steps"] == steps[med["snapshot"]]
    # Snapshot 0 is brax's initial policy, re-derived from the seed: the first trained snapshot
    # is within Adam's step bound of it (<= ~3.2 lr per update), another seed's init is not.
    net = sac_networks.make_sac_networks(11, 3, hidden_layer_sizes=(8, 8),
                                         preprocess_observations_fn=running_statistics.normalize)
    init = replay[0]
    other = _initial_policy(net, cfg["seed"] + 1, 11)
    first = pf.load_policy(os.path.join(policy_dir, med["file"])) if med["snapshot"] == 1 \
        else replay[1]
    updates = (steps[1] - cfg["min_replay_size"]) // cfg["num_envs"] * cfg["grad_updates_per_step"]
    bound = 3.2 * cfg["learning_rate"] * updates
    gap = max(float(np.abs(a - b).max()) for a, b in zip(first.kernels, init.kernels))
    assert 0.0 < gap <= bound
    assert max(float(np.abs(a - b).max()) for a, b in zip(other.kernels, init.kernels)) > 10 * bound
    np.testing.assert_array_equal(init.obs_std, np.ones(11))
    assert not np.allclose(first.obs_std, 1.0)  # the learner's running statistics were stored


def _policy_dir_with_late_medium(source_dir, out_dir):
    """A policy directory as an earlier rule wrote it: five snapshots (scores 0, 10, 29, 80, 90),
    medium recorded at snapshot 3 (80, the first above a third of 90), replay = snapshots 0-2.
    The params are the tiny run's, with shifted biases so that every snapshot differs."""
    from dstacks_jax.datagen.behaviour import replay_segments

    info = pf.load_info(source_dir)
    base = pf.load_policy(os.path.join(source_dir, pf.POLICY_FILES["medium"]))
    params = [base.replace(biases=tuple(b + 0.1 * k for b in base.biases)) for k in range(5)]
    os.makedirs(out_dir)
    pf.save_snapshots(os.path.join(out_dir, pf.REPLAY_FILE), params[:3])
    pf.save_policy(os.path.join(out_dir, "medium.msgpack"), params[3])
    pf.save_policy(os.path.join(out_dir, "expert.msgpack"), params[4])
    scores = [0.0, 10.0, 29.0, 80.0, 90.0]
    steps = [0, 128, 256, 384, 512]
    info["snapshots"] = [{"index": i, "env_steps": steps[i], "eval_return": 10 * x + 1,
                          "eval_forward_reward": 10 * x + 1, "eval_score": x}
                         for i, x in enumerate(scores)]
    for name, index in (("medium", 3), ("expert", 4)):
        path = os.path.join(out_dir, f"{name}.msgpack")
        info["policies"][name].update(snapshot=index, env_steps=steps[index],
                                      sha256=pf.file_sha256(path))
    info["replay"] = {"file": pf.REPLAY_FILE, "segments": replay_segments(steps, 3),
                      "sha256": pf.file_sha256(os.path.join(out_dir, pf.REPLAY_FILE)),
                      "total_steps": 384}
    info["medium_rule"] = "first snapshot >= 1/3 of the expert's score"
    with open(os.path.join(out_dir, pf.INFO_FILE), "w") as fh:
        json.dump(info, fh)
    return params


@pytest.mark.slow
def test_reselect_applies_the_current_rule_without_retraining(policy_dir, tmp_path):
    from dstacks_jax.datagen.behaviour import MEDIUM_RULE

    out = str(tmp_path / "hopper")
    params = _policy_dir_with_late_medium(policy_dir, out)
    assert behaviour_main(["--reselect", out]) == 0
    info = pf.load_info(out)
    medium = info["policies"]["medium"]
    assert medium["snapshot"] == 2 and medium["env_steps"] == 256  # 29: closest to 30
    assert info["policies"]["expert"]["snapshot"] == 4
    assert info["medium_rule"] == MEDIUM_RULE.format(f=info["train_config"]["medium_fraction"])
    stored = pf.load_policy(os.path.join(out, "medium.msgpack"))
    for a, b in zip(stored.biases, params[2].biases):
        np.testing.assert_array_equal(a, b)
    assert medium["sha256"] == pf.file_sha256(os.path.join(out, "medium.msgpack"))
    assert np.isfinite(medium["scores"]["stochastic"]["mean"])
    replay = pf.load_snapshots(os.path.join(out, pf.REPLAY_FILE))
    assert len(replay) == 2 and info["replay"]["total_steps"] == 256
    assert info["replay"]["sha256"] == pf.file_sha256(os.path.join(out, pf.REPLAY_FILE))
    assert info["reselected"]["previous"]["medium"]["snapshot"] == 3
    # Applying it again changes nothing.
    assert behaviour_main(["--reselect", out]) == 0
    assert pf.load_info(out)["policies"]["medium"] == medium

    # A rule picking a snapshot that was not kept, and a corrupt replay file, are refused.
    later = str(tmp_path / "later")
    _policy_dir_with_late_medium(policy_dir, later)
    info = pf.load_info(later)
    for snap, x in zip(info["snapshots"], [0.0, 10.0, 20.0, 25.0, 90.0]):
        snap.update(eval_score=x, eval_return=10 * x + 1, eval_forward_reward=10 * x + 1)
    info["snapshots"].insert(4, {"index": 4, "env_steps": 448, "eval_return": 291.0,
                                 "eval_forward_reward": 291.0, "eval_score": 29.0})
    info["snapshots"][5]["index"] = 5
    info["policies"]["expert"]["snapshot"] = 5
    with open(os.path.join(later, pf.INFO_FILE), "w") as fh:
        json.dump(info, fh)
    with pytest.raises(ValueError, match="retrain"):
        behaviour_main(["--reselect", later])
    corrupt = str(tmp_path / "corrupt")
    _policy_dir_with_late_medium(policy_dir, corrupt)
    with open(os.path.join(corrupt, pf.REPLAY_FILE), "ab") as fh:
        fh.write(b"x")
    with pytest.raises(ValueError, match="sha256"):
        behaviour_main(["--reselect", corrupt])


def _cfg(policy_dir, kind, **kw):
    base = dict(env_name="hopper", kind=kind, num_envs=3, chunk_steps=40, policy_dir=policy_dir,
                max_episode_steps=40)
    base.update(kw)
    return LocomotionGenConfig(**base)


@pytest.mark.slow
def test_rollouts_seeded_and_d4rl_flags(policy_dir):
    a = generate_locomotion(_cfg(policy_dir, "medium", num_steps=240))
    b = generate_locomotion(_cfg(policy_dir, "medium", num_steps=240))
    c = generate_locomotion(_cfg(policy_dir, "medium", num_steps=240, seed=1))
    for field in ("observations", "actions", "rewards", "terminals", "timeouts"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.array_equal(a.observations, c.observations)
    assert a.num_steps == 240 and a.obs_dim == 11 and a.act_dim == 3
    assert np.all(np.abs(a.actions) < 1.0)
    # D4RL flags: time limit -> timeout at exactly 40 steps (it wins over termination); a
    # terminal episode is shorter; a stream's cut tail (80 rows per stream) is a timeout.
    r = generate_locomotion(_cfg(policy_dir, "random", num_steps=240))
    assert r.terminals.sum() > 0 and r.timeouts.sum() > 0
    assert not np.any(r.terminals & r.timeouts)
    ends = r.episode_starts + r.episode_lengths - 1
    stream_end = (ends + 1) % 80 == 0
    assert np.all(r.episode_lengths <= 40)
    assert np.all(r.episode_lengths[r.terminals[ends]] < 40)
    assert np.all((r.episode_lengths == 40) | stream_end | r.terminals[ends])
    # A terminal is the env's health check failing: hopper's torso height/angle leave bounds.
    from dstacks_jax.envs import make

    env = make("hopper", physics="cpu")
    i = int(np.flatnonzero(r.terminals)[0])
    start = int(r.episode_starts[np.searchsorted(ends, i)])
    s = env.reset(jax.random.PRNGKey(0))
    s = env.reset_to(jnp.concatenate([jnp.zeros(1), jnp.asarray(r.observations[start, :5])]),
                     jnp.asarray(r.observations[start, 5:]))
    for t in range(start, i + 1):
        s = env.step(s, jnp.asarray(r.actions[t]))
        assert (float(s.done) > 0) == (t == i)
    # medium-expert is medium followed by expert, each of half the size, same seed.
    me = generate_locomotion(_cfg(policy_dir, "medium-expert", num_steps=480))
    ex = generate_locomotion(_cfg(policy_dir, "expert", num_steps=240))
    np.testing.assert_array_equal(me.observations, np.concatenate([a.observations,
                                                                   ex.observations]))
    np.testing.assert_array_equal(me.timeouts, np.concatenate([a.timeouts, ex.timeouts]))
    # medium-replay: as many steps as the learner collected until medium.
    with open(os.path.join(policy_dir, pf.INFO_FILE)) as fh:
        info = json.load(fh)
    mr = generate_locomotion(_cfg(policy_dir, "medium-replay"))
    assert mr.num_steps == info["replay"]["total_steps"]
    assert [s["num_steps"] for s in mr.metadata["behaviour_policy"]["segments"]] == \
        [s["num_steps"] for s in info["replay"]["segments"]]


@pytest.mark.slow
def test_cli_dispatch_hdf5_layout_and_registry(policy_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("DSTACKS_DATA", str(tmp_path))
    with pytest.raises(DatasetNotFoundError,
                       match=r"dstacks datagen --config experiments/datagen/hopper\.py:medium`"):
        load_dataset("hopper-medium")
    config = locomotion_config_dict("hopper", "medium", num_steps=120, num_envs=2,
                                    policy_dir=policy_dir)
    seen = []
    path = run_datagen(config, progress=lambda done, total: seen.append((done, total)))
    assert path == str(tmp_path / "hopper-medium-120steps.hdf5")
    assert seen[-1] == (120, 120)
    with h5py.File(path, "r") as f:
        assert f["observations"].shape == (120, 11) and f["actions"].shape == (120, 3)
        for key in ("rewards", "terminals", "timeouts"):
            assert f[key].shape == (120,)
        assert f["terminals"].dtype == bool and f["timeouts"].dtype == bool
    episodes = load_dataset("hopper-medium", num_steps=120)
    meta = episodes.metadata
    assert meta["generator_config"]["kind"] == "medium" and meta["seed"] == 0
    assert np.isfinite(meta["behaviour_policy"]["normalized_score"])
    assert meta["library_versions"]["brax"] != "absent"
    again = generate_locomotion(config)
    np.testing.assert_array_equal(again.observations, episodes.observations)


def test_experiment_files_and_config_errors():
    from dstacks_jax.experiment.spec import load_experiment_module

    for env in ("hopper", "walker2d", "halfcheetah"):
        module = load_experiment_module(os.path.join(EXPERIMENTS, f"{env}.py"))
        for kind in LOCOMOTION_KINDS:
            cfg = module.get_config(kind)
            assert cfg.generator == "locomotion"
            assert LocomotionGenConfig.from_mapping(cfg).dataset_name == f"{env}-{kind}"
        with pytest.raises(ValueError, match="kind"):
            module.get_config("medium-random")
    with pytest.raises(ValueError, match="physics"):
        LocomotionGenConfig(physics="gpu")
    with pytest.raises(ValueError, match="num_steps.*even"):
        LocomotionGenConfig(kind="medium-expert", num_steps=3)
    with pytest.raises(ValueError, match="bogus"):
        LocomotionGenConfig.from_mapping({"bogus": 1})
    with pytest.raises(FileNotFoundError, match="behaviour"):
        generate_locomotion(LocomotionGenConfig(kind="expert", policy_dir="/nonexistent/x",
                                                num_steps=10))


def test_dataset_summary_counts_episodes_returns_and_flags(tmp_path):
    import json

    from dstacks_jax.data.episodes import Episodes
    from dstacks_jax.data.hdf5 import write_d4rl_hdf5
    from dstacks_jax.datagen import summary

    # Two episodes: 3 steps ending in a terminal (return 6), 2 steps cut by the time limit (3).
    rewards = np.asarray([1.0, 2.0, 3.0, 1.0, 2.0], np.float32)
    terminals = np.asarray([0, 0, 1, 0, 0], bool)
    timeouts = np.asarray([0, 0, 0, 0, 1], bool)
    episodes = Episodes.from_flat(np.zeros((5, 11), np.float32), np.zeros((5, 3), np.float32),
                                  rewards, terminals, timeouts, metadata={"env_name": "hopper"})
    path = str(tmp_path / "hopper-test.hdf5")
    write_d4rl_hdf5(path, episodes)
    result = summary.summarize_dataset(path)
    assert (result["steps"], result["episodes"], result["terminals"], result["timeouts"]) == (
        5, 2, 1, 1)
    assert result["episode_return"]["max"] == 6.0 and result["episode_return"]["min"] == 3.0
    assert result["terminal_episode_fraction"] == 0.5
    assert len(result["sha256"]) == 64
    assert summary.main([path, "--out", str(tmp_path / "out")]) == 0
    written = json.loads((tmp_path / "out" / "hopper-test.json").read_text())
    assert written["episode_normalized_score"]["count"] == 2
    # A Minari folder summarises too (it has no single file to hash).
    from dstacks_jax.data.hdf5 import write_minari
    write_minari(tmp_path / "minari", episodes, metadata={})
    folder = summary.summarize_dataset(str(tmp_path / "minari"), env_name="hopper")
    assert (folder["steps"], folder["episodes"], folder["sha256"]) == (5, 2, None)


def test_a_generated_file_does_not_depend_on_where_the_checkout_lies(tmp_path, monkeypatch):
    """The same generation from the committed policies in two checkouts writes the same bytes:
    the file records the policy folder by its place in the project, not by absolute path."""
    import hashlib
    import shutil

    from dstacks_jax.data.hdf5 import write_d4rl_hdf5
    from dstacks_jax.datagen import locomotion_settings

    cfg = LocomotionGenConfig(env_name="hopper", kind="medium", num_steps=40, num_envs=2,
                              chunk_steps=20, max_episode_steps=20)
    here = generate_locomotion(cfg)
    other_checkout = tmp_path / "elsewhere"
    shutil.copytree(locomotion_settings.default_policy_dir("hopper"),
                    other_checkout / "results" / "behaviour" / "hopper")
    monkeypatch.setattr(locomotion_settings, "repo_root", lambda: str(other_checkout))
    monkeypatch.setattr("dstacks_jax.datagen.locomotion.repo_root", lambda: str(other_checkout),
                        raising=False)
    assert cfg.resolved_policy_dir.startswith(str(other_checkout))
    there = generate_locomotion(cfg)
    assert here.metadata["policy_dir"] == there.metadata["policy_dir"] == os.path.join(
        "results", "behaviour", "hopper")
    digests = []
    for name, episodes in (("here", here), ("there", there)):
        path = tmp_path / f"{name}.hdf5"
        write_d4rl_hdf5(path, episodes)
        digests.append(hashlib.sha256(path.read_bytes()).hexdigest())
    assert digests[0] == digests[1]
