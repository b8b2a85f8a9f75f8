"""Quickstart: Maze2D-umaze, single goal, small models, a dataset generated on the fly.

    dstacks run --config experiments/quickstart.py
    dstacks run --config experiments/quickstart.py --config.train.steps=200   # shorter

Stack (the paper's Maze2D choice): diffusion observation module planning (x, y, vx, vy) with the
goal inpainted at the plan end (progressive goal conditioning), transformer reward and action
modules over a context of 8 past + 8 planned steps. Sizes are cut down to run on a 2-core CPU.
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict()
    config.seed = 0

    config.data = ml_collections.ConfigDict(dict(
        name="maze2d-umaze", path="", data_dir="", num_steps=100_000, generate=True,
        normalizer="cdf", gamma=0.99, returns_scale=1.0, reward_scale=1.0, val_fraction=0.05,
        split_seed=0))

    unet = dict(dim=32, dim_mults=(1, 2, 4), kernel_size=5)
    diffusion = dict(num_steps=20, schedule="cosine", predict_epsilon=True, clip_denoised=True,
                     cond_dropout=0.25, use_guidance=False, guidance_weight=1.0, temperature=0.5,
                     sampler="ddpm", ddim_steps=10, warm_start_steps=0)
    transformer = dict(hidden=64, num_heads=2, num_layers=2, num_decoder_layers=2, ffn_dim=128,
                       dropout=0.1)
    mlp = dict(hidden_sizes=(128, 128), activation="relu")
    module = lambda kind: dict(kind=kind, unet=unet, diffusion=diffusion,
                               transformer=transformer, mlp=mlp, compute_dtype="float32")
    config.stack = ml_collections.ConfigDict(dict(
        observation=module("diffusion"), reward=module("transformer"),
        action=module("transformer"), use_reward=True, obs_horizon=128, obs_history=0,
        context_history=8, context_future=8, replan_every=1, goal_kind="hindsight",
        goal_obs_dims=(0, 1), goal_inpaint=True, progressive_goal_rate=0.05))

    optimizer = dict(learning_rate=2e-4, adam_eps=1e-8, grad_clip=0.0, ema_decay=0.995,
                     ema_every=10, ema_start=200)
    config.train = ml_collections.ConfigDict(dict(
        steps=2000, batch_size=32, observation=optimizer, reward=optimizer, action=optimizer,
        log_every=100, checkpoint_every=1000, steps_per_call=50, parallelism="data"))
    config.env = ml_collections.ConfigDict(dict(
        name="maze2d-umaze", pomdp="", multi_goal=False, reward="", action_transform=""))
    config.eval = ml_collections.ConfigDict(dict(
        num_episodes=32, target_return=0.0, max_steps=0, backend="auto", use_ema=True, seed=1000,
        save_trajectories=8))
    return config
