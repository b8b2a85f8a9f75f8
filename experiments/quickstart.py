"""Quickstart: Maze2D-umaze, single goal, small models, a dataset generated on the fly.

    dstacks run --config experiments/quickstart.py
    dstacks run --config experiments/quickstart.py --config.train.steps=500   # shorter

Sized to finish in about 10 minutes on a 2-core CPU (data generation, compilation, training,
32 evaluation episodes; results/quickstart_cpu.json). Stack: a diffusion observation module
(small temporal U-Net, x0-prediction, 20 DDPM steps) planning (x, y, vx, vy) over 128 steps with
the goal inpainted at the plan end (progressive goal conditioning: more final positions are set
to the goal as the episode goes on), an MLP reward module and an MLP inverse-dynamics action
module. Closed loop: every env step replans, warm-started from the previous plan re-noised to 4
of the 20 steps (the first plan is sampled in full). The paper's Maze2D stack uses transformer
reward / action modules and a 180-step horizon; those are too slow for this budget on a CPU.

Every module and optimiser gets its own sub-config (copies), so an override such as
--config.train.observation.learning_rate=3e-4 changes that module only.
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict()
    config.seed = 0

    config.data = ml_collections.ConfigDict(dict(
        name="maze2d-umaze", path="", data_dir="", num_steps=100_000, generate=True,
        normalizer="cdf", gamma=0.99, returns_scale=1.0, reward_scale=1.0, val_fraction=0.05,
        split_seed=0))

    unet = dict(dim=16, dim_mults=(1, 2, 4), kernel_size=5)
    # x0-prediction trains usable plans in a few thousand steps (Diffuser's Maze2D choice).
    diffusion = dict(num_steps=20, schedule="cosine", predict_epsilon=False, clip_denoised=True,
                     cond_dropout=0.25, use_guidance=False, guidance_weight=1.0, temperature=0.5,
                     sampler="ddpm", ddim_steps=10, warm_start_steps=4)
    transformer = dict(hidden=64, num_heads=2, num_layers=2, num_decoder_layers=2, ffn_dim=128,
                       dropout=0.1)
    mlp = dict(hidden_sizes=(128, 128), activation="relu")
    # dict(...) copies: ConfigDict would otherwise alias one shared dict across the modules.
    module = lambda kind: dict(kind=kind, unet=dict(unet), diffusion=dict(diffusion),
                               transformer=dict(transformer), mlp=dict(mlp),
                               compute_dtype="float32")
    config.stack = ml_collections.ConfigDict(dict(
        observation=module("diffusion"), reward=module("mlp"), action=module("mlp"),
        use_reward=True, obs_horizon=128, obs_history=0, context_history=1, context_future=1,
        replan_every=1, goal_kind="hindsight", goal_obs_dims=(0, 1), goal_inpaint=True,
        progressive_goal_rate=0.1, goal_rest_dims=()))

    # A short run: a high learning rate and an EMA over the last ~100 steps (decay 0.99 every
    # step); a slow EMA (0.995 every 10 steps) would still hold mostly untrained weights.
    optimizer = dict(learning_rate=1e-3, adam_eps=1e-8, grad_clip=0.0, ema_decay=0.99,
                     ema_every=1, ema_start=200)
    config.train = ml_collections.ConfigDict(dict(
        steps=3500, batch_size=32, observation=dict(optimizer), reward=dict(optimizer),
        action=dict(optimizer), log_every=100, checkpoint_every=3500, steps_per_call=50,
        parallelism="data"))
    config.env = ml_collections.ConfigDict(dict(
        name="maze2d-umaze", pomdp="", multi_goal=False, reward="", action_transform=""))
    config.eval = ml_collections.ConfigDict(dict(
        num_episodes=32, target_return=0.0, max_steps=0, backend="auto", use_ema=True, seed=1000,
        save_trajectories=8))
    return config
