"""Quickstart: Maze2D-umaze, single goal, small models, a dataset generated on the fly.

    dstacks run --config experiments/quickstart.py
    dstacks run --config experiments/quickstart.py --config.train.steps=500   # shorter

Sized to finish in under 10 minutes on a 2-core CPU on a slow day (data generation,
compilation, 1,500 train steps, 32 evaluation episodes; results/quickstart_cpu.json). The
observation module is the paper's Maze2D choice at a small size: a diffusion model (temporal
U-Net of dim 32, x0-prediction, 20 DDPM steps) planning (x, y, vx, vy) over 128 steps with the
goal inpainted at the plan end. The reward module is an encoder-decoder transformer over 4 past +
the current + 4 planned steps. The action module is an MLP inverse-dynamics model
[o_t, o_t+1, G] -> a_t (the paper's MLP option): with a planner this good at 1,500 steps, it
follows the plan closer than the small action transformer does (the same trained observation
modules scored 104.8 with an MLP action module against 80.5 with a transformer over 3 seeds,
results/maze2d_umaze_action_module_cpu.json). Closed loop: every env step draws a fresh plan
with DDIM over 5 of the 20 noise levels (eta 0: only the initial noise is random). Replanning
from the previous plan instead (re-noised to 4 of the 20 levels: 4 U-Net calls a step, not 5)
left training seed 4's ball stopped in the corner just past the goal in 15 of 32 episodes; a plan
carried from step to step can stay where it got stuck. On evaluation seed 2000 (settings chosen
there; the record reports seed 1000), fresh DDIM-5 plans raised that seed from 80.1 to 134.0
(fresh DDIM-10: 124.7; warm start from 8 or 10 levels: 89.2 / 85.9; temperature 0.1: 81.0).

Goal conditioning. Progressive (the paper's appendix): at env step t the last 1 + floor(0.5 t)
plan positions are inpainted to the goal, so the plan reaches the goal earlier as the episode
goes on (rate 0.5, not 0.1: at 0.1 the goal fills the 128-step plan only after 1,270 env steps;
0.5 raised the 3 seeds' mean from 104.8 to 127.3, and every episode arrived and stayed).
Goal hold (ours, stack.goal_hold_radius): once the ball is within 0.5 of the goal (the sparse
reward's radius), every future plan position is inpainted to the goal at rest (velocities 0,
stack.goal_rest_dims). The data never rests at a goal (D4RL's controller picks a new one on
arrival), so a plan from the goal to the goal is otherwise a detour. The paper's horizon is 180;
128 fits the budget.

Train speed on the 2-core CPU: the observation module's step is about 93% of the fused step
(8.2 GFLOP per step at batch 32; about 180-250 ms against 13 ms for the reward transformer and
1 ms for the MLP), so the step runs at 4-5.5 steps/s depending on the day; the run length, not
the model, is what was cut to fit 10 minutes.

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

    # dim 32: at dim 16 one training seed in three planned through walls (it scored -6.2).
    unet = dict(dim=32, dim_mults=(1, 2, 4), kernel_size=5, conv_impl="auto")
    # x0-prediction trains usable plans in a few thousand steps (Diffuser's Maze2D choice).
    diffusion = dict(num_steps=20, schedule="cosine", predict_epsilon=False, clip_denoised=True,
                     cond_dropout=0.25, use_guidance=False, guidance_weight=1.0, temperature=0.5,
                     sampler="ddim", ddim_steps=5, warm_start_steps=0, step_tables=True,
                     loss_discount=1.0)
    # No dropout: with a few thousand steps it only slows learning (action val MSE 0.176 with
    # dropout 0.1 vs 0.093 without after 2,000 steps).
    transformer = dict(hidden=64, num_heads=2, num_layers=2, num_decoder_layers=2, ffn_dim=128,
                       dropout=0.0, transition_tokens=True)
    mlp = dict(hidden_sizes=(512, 512), activation="relu")  # the paper's 2 x 512 ReLU
    # dict(...) copies: ConfigDict would otherwise alias one shared dict across the modules.
    module = lambda kind: dict(kind=kind, unet=dict(unet), diffusion=dict(diffusion),
                               transformer=dict(transformer), mlp=dict(mlp),
                               compute_dtype="float32")
    config.stack = ml_collections.ConfigDict(dict(
        observation=module("diffusion"), reward=module("transformer"),
        action=module("mlp"),
        use_reward=True, obs_horizon=128, obs_history=0, context_history=4, context_future=4,
        replan_every=1, goal_kind="hindsight", goal_obs_dims=(0, 1), goal_inpaint=True,
        progressive_goal_rate=0.5, goal_rest_dims=(2, 3), goal_hold_radius=0.5))

    # A short run: a high learning rate and an EMA over the last ~100 steps (decay 0.99 every
    # step); a slow EMA (0.995 every 10 steps) would still hold mostly untrained weights.
    optimizer = dict(learning_rate=1e-3, adam_eps=1e-8, grad_clip=0.0, ema_decay=0.99,
                     ema_every=1, ema_start=200, warmup_steps=0, cosine_decay_steps=0,
                     final_lr_fraction=0.1)
    config.train = ml_collections.ConfigDict(dict(
        steps=1500, batch_size=32, observation=dict(optimizer), reward=dict(optimizer),
        action=dict(optimizer), log_every=100, checkpoint_every=1500, steps_per_call=50,
        parallelism="data"))
    config.env = ml_collections.ConfigDict(dict(
        name="maze2d-umaze", pomdp="", multi_goal=False, reward="", action_transform=""))
    config.eval = ml_collections.ConfigDict(dict(
        num_episodes=32, target_return=0.0, max_steps=0, backend="auto", use_ema=True, seed=1000,
        save_trajectories=8))
    return config
