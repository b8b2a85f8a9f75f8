"""Quickstart: Maze2D-umaze, single goal, small models, a dataset generated on the fly.

    dstacks run --config experiments/quickstart.py
    dstacks run --config experiments/quickstart.py --config.train.steps=500   # shorter

Sized to finish in under 10 minutes on a 2-core CPU (data generation, compilation, training,
32 evaluation episodes; results/quickstart_cpu.json). Stack, as the paper's Maze2D stack: a
diffusion observation module (temporal U-Net of dim 32, x0-prediction, 20 DDPM steps) planning
(x, y, vx, vy) over 128 steps with the goal inpainted at the plan end, and encoder-decoder
transformer reward and action modules over 4 past + the current + 4 planned steps (the action
transformer's tokens also carry o_{j+1} - o_j). Closed loop: every env step replans,
warm-started from the previous plan re-noised to 4 of the 20 steps.

Goal hold (ours, stack.goal_hold_radius): once the ball is within 0.5 of the goal (the sparse
reward's radius), every future plan position is inpainted to the goal at rest (velocities 0,
stack.goal_rest_dims). The data never rests at a goal (D4RL's controller picks a new one on
arrival), so a plan from the goal to the goal is otherwise a detour (the paper's appendix); its
progressive conditioning (more goal positions as time goes on) did not remove the detour here,
goal hold did (results/quickstart_cpu.json). The paper's horizon is 180; 128 fits the budget.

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

    # dim 32: at dim 16 one training seed in three planned through walls (seed 1 scored -6.2,
    # mean of seeds 0-2 55.1); at dim 32 seeds 0 / 1 / 2 score 101.5 / 85.8 / 129.8
    # (results/quickstart_cpu.json), at 8 instead of 15 train steps/s.
    unet = dict(dim=32, dim_mults=(1, 2, 4), kernel_size=5, conv_impl="auto")
    # x0-prediction trains usable plans in a few thousand steps (Diffuser's Maze2D choice).
    diffusion = dict(num_steps=20, schedule="cosine", predict_epsilon=False, clip_denoised=True,
                     cond_dropout=0.25, use_guidance=False, guidance_weight=1.0, temperature=0.5,
                     sampler="ddpm", ddim_steps=10, warm_start_steps=4, step_tables=True,
                     loss_discount=1.0)
    # No dropout: with a few thousand steps it only slows learning (action val MSE 0.176 with
    # dropout 0.1 vs 0.093 without after 2,000 steps).
    transformer = dict(hidden=64, num_heads=2, num_layers=2, num_decoder_layers=2, ffn_dim=128,
                       dropout=0.0, transition_tokens=True)
    mlp = dict(hidden_sizes=(128, 128), activation="relu")
    # dict(...) copies: ConfigDict would otherwise alias one shared dict across the modules.
    module = lambda kind: dict(kind=kind, unet=dict(unet), diffusion=dict(diffusion),
                               transformer=dict(transformer), mlp=dict(mlp),
                               compute_dtype="float32")
    config.stack = ml_collections.ConfigDict(dict(
        observation=module("diffusion"), reward=module("transformer"),
        action=module("transformer"),
        use_reward=True, obs_horizon=128, obs_history=0, context_history=4, context_future=4,
        replan_every=1, goal_kind="hindsight", goal_obs_dims=(0, 1), goal_inpaint=True,
        progressive_goal_rate=0.1, goal_rest_dims=(2, 3), goal_hold_radius=0.5))

    # A short run: a high learning rate and an EMA over the last ~100 steps (decay 0.99 every
    # step); a slow EMA (0.995 every 10 steps) would still hold mostly untrained weights.
    optimizer = dict(learning_rate=1e-3, adam_eps=1e-8, grad_clip=0.0, ema_decay=0.99,
                     ema_every=1, ema_start=200, warmup_steps=0, cosine_decay_steps=0,
                     final_lr_fraction=0.1)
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
