"""check_finite: non-finite parameters stop training too, and the message carries the loss."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from dstacks_jax.data.normalizers import fit_data_normalizers
from dstacks_jax.stack import DecisionStack
from dstacks_jax.testing import synthetic_episodes, tiny_stack_config, tiny_train_config
from dstacks_jax.train import NonFiniteError, TrainingError, check_finite, init_train_state


@pytest.fixture(scope="module")
def state():
    """A concrete train state of a small stack (zeros in the exact structure; nothing compiled)."""
    stack = DecisionStack(tiny_stack_config("transformer", "mlp", "mlp"),
                          fit_data_normalizers(synthetic_episodes(), "gaussian"))
    cfg = tiny_train_config()
    abstract = jax.eval_shape(lambda k: init_train_state(stack, cfg, k), jax.random.PRNGKey(0))
    state = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), abstract)
    modules = {r: m.replace(first_nonfinite_step=np.int32(-1)) for r, m in state.modules.items()}
    return state.replace(step=np.int32(7), modules=modules)


def _with_nan_param(state, role: str, field: str):
    module = state.modules[role]
    tree = getattr(module, field)
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    bad = leaves[-1].copy()
    bad.reshape(-1)[0] = np.inf
    tree = jax.tree_util.tree_unflatten(treedef, leaves[:-1] + [bad])
    return state.replace(modules={**state.modules, role: module.replace(**{field: tree})})


def test_finite_state_passes(state):
    check_finite(state, {r: {"loss": 0.5} for r in state.modules})


@pytest.mark.parametrize("field, words", [("params", "non-finite parameters"),
                                          ("ema_params", "non-finite EMA parameters")])
def test_non_finite_parameters_stop_training(state, field, words):
    bad = _with_nan_param(state, "reward", field)
    metrics = {r: {"loss": 0.25} for r in state.modules}
    with pytest.raises(NonFiniteError, match=rf"module 'reward' has {words} after 7 steps "
                                             r"\(latest loss, after 7 steps: 0.25\)"):
        check_finite(bad, metrics)


def test_non_finite_update_message_names_module_step_and_loss(state):
    module = state.modules["observation"].replace(first_nonfinite_step=np.int32(5))
    bad = state.replace(modules={**state.modules, "observation": module})
    with pytest.raises(NonFiniteError, match=r"module 'observation' produced a non-finite loss "
                                             r"or gradient at step 5 \(latest loss, after 7 "
                                             r"steps: nan\)"):
        check_finite(bad, {r: {"loss": float("nan")} for r in state.modules})
    assert issubclass(NonFiniteError, TrainingError)
