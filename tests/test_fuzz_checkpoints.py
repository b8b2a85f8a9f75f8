"""Property-based fuzzing of checkpoint loading (see tests/fuzz_support.py).

A checkpoint with any file cut, emptied, deleted, bit-flipped or overwritten, or with a value of
its meta JSON changed (with or without a matching meta checksum), must either load exactly the
saved arrays or raise a `CheckpointError` naming the checkpoint; never another exception, a
crash or a hang.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile

import jax
import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from dstacks_jax.checkpoints import (META_CHECKSUM, CheckpointError, _meta_checksum,
                                     load_checkpoint, save_checkpoint)
from dstacks_jax.data.normalizers import fit_data_normalizers
from dstacks_jax.stack import DecisionStack
from dstacks_jax.testing import synthetic_episodes, tiny_stack_config, tiny_train_config
from dstacks_jax.train import init_train_state
from fuzz_support import fuzz_settings, record, watchdog, write_report


def _leaves(tree) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


@pytest.fixture(scope="module")
def saved():
    """(checkpoint dir, its files, state leaves, normaliser leaves, meta) of a small stack.

    The state is random numbers in the exact structure of the stack's train state (traced with
    eval_shape, nothing compiled), which is all that loading looks at.
    """
    root = tempfile.mkdtemp(prefix="dstacks-fuzz-ckpt-")
    cfg = tiny_stack_config("transformer", "mlp", "mlp")
    normalizers = fit_data_normalizers(synthetic_episodes(), "gaussian", reward_scale=2.0,
                                       returns_scale=10.0)
    stack = DecisionStack(cfg, normalizers)
    train_cfg = tiny_train_config()
    abstract = jax.eval_shape(lambda k: init_train_state(stack, train_cfg, k),
                              jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    state = jax.tree_util.tree_map(
        lambda s: rng.normal(size=s.shape).astype(s.dtype) if np.issubdtype(s.dtype, np.floating)
        else np.zeros(s.shape, s.dtype), abstract)
    directory = os.path.join(root, "original")
    step = save_checkpoint(directory, state, stack, train_cfg)
    files = sorted(os.path.relpath(os.path.join(d, f), directory)
                   for d, _, names in os.walk(directory) for f in names)
    with open(os.path.join(directory, str(step), "meta", "metadata")) as fh:
        meta = json.load(fh)
    yield root, directory, files, _leaves(state), normalizers, meta
    shutil.rmtree(root, ignore_errors=True)
    write_report()


def _case(root: str, original: str) -> str:
    target = os.path.join(root, "case")
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(original, target)
    return target


def _load_or_error(target: str):
    with watchdog():
        try:
            return load_checkpoint(target), None
        except CheckpointError as e:
            assert target in str(e), str(e)
            return None, e


def _assert_intact(loaded, leaves, normalizers) -> None:
    stack, state, _, _ = loaded
    assert all(np.array_equal(a, b) for a, b in zip(_leaves(state), leaves)), \
        "damage went undetected"
    np.testing.assert_array_equal(stack.normalizers.observations.mean,
                                  normalizers.observations.mean)


@fuzz_settings(ci_examples=8, deadline_s=30)
@given(data=st.data())
def test_damaged_checkpoint_files(saved, data):
    root, original, files, leaves, normalizers, _ = saved
    target = _case(root, original)
    rel = data.draw(st.sampled_from(files))
    path = os.path.join(target, rel)
    kind = data.draw(st.sampled_from(["truncate", "empty", "delete", "flip", "block"]))
    with open(path, "rb") as fh:
        b = bytearray(fh.read())
    if kind == "delete":
        os.remove(path)
    else:
        if kind == "truncate" and b:
            b = b[:data.draw(st.integers(0, len(b) - 1))]
        elif kind == "empty":
            b = bytearray()
        elif kind == "flip" and b:
            for _ in range(data.draw(st.integers(1, 8))):
                b[data.draw(st.integers(0, len(b) - 1))] ^= 1 << data.draw(st.integers(0, 7))
        elif kind == "block" and b:
            start = data.draw(st.integers(0, len(b) - 1))
            end = min(len(b), start + data.draw(st.integers(1, 2048)))
            b[start:end] = os.urandom(end - start)
        with open(path, "wb") as fh:
            fh.write(b)
    loaded, error = _load_or_error(target)
    item = rel.split(os.sep)[1] if rel.count(os.sep) > 1 else rel.split(os.sep)[-1]
    if error is not None:
        record("checkpoint-files", f"{item}/{kind}", "CheckpointError")
        return
    _assert_intact(loaded, leaves, normalizers)
    record("checkpoint-files", f"{item}/{kind}", "loaded, identical arrays")


def _paths(value, prefix=()):
    """Every key path of a JSON value (dicts and lists)."""
    out = [prefix] if prefix else []
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _paths(v, prefix + (i,))
    return out


REPLACEMENTS = {"delete": None, "null": None, "text": "x", "huge": 10**30, "negative": -1,
                "zero": 0, "list": [], "object": {}, "float": 0.5, "bool": True}


@fuzz_settings(ci_examples=8, deadline_s=30)
@given(data=st.data())
def test_changed_checkpoint_meta(saved, data):
    root, original, _, leaves, normalizers, meta = saved
    target = _case(root, original)
    path = data.draw(st.sampled_from(_paths(meta)))
    how = data.draw(st.sampled_from(sorted(REPLACEMENTS)))
    resign = data.draw(st.booleans())  # a consistent meta with a wrong value (a writer's bug)
    changed = json.loads(json.dumps(meta))
    parent = changed
    for key in path[:-1]:
        parent = parent[key]
    if how == "delete":
        del parent[path[-1]]
    else:
        parent[path[-1]] = REPLACEMENTS[how]
    if resign and META_CHECKSUM in changed:
        changed[META_CHECKSUM] = _meta_checksum(changed)
    assume(changed != meta)
    step_dir = next(d for d in os.listdir(target) if d.isdigit())
    with open(os.path.join(target, step_dir, "meta", "metadata"), "w") as fh:
        json.dump(changed, fh)
    loaded, error = _load_or_error(target)
    field = ".".join(str(p) for p in path[:2])
    label = f"{'re-signed' if resign else 'unsigned'}/{how}"
    if error is not None:
        record("checkpoint-meta", label, "CheckpointError")
        return
    # Loaded: the change was one loading does not depend on (e.g. train.steps, the library
    # version), or it removed the checksums; the arrays are still the saved ones.
    _assert_intact(loaded, leaves, normalizers)
    record("checkpoint-meta", label, f"loaded, identical arrays ({field})")
