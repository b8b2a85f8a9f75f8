"""Property-based fuzzing of the D4RL and Minari readers (see tests/fuzz_support.py).

Every damaged or malformed input must end in a `DatasetError` that names the file (and, for a
malformed field, the field), or, where the damage leaves the data intact (a flipped bit in
unused bytes), in exactly the original data. Never another exception, a crash or a hang.

Inputs: files our writers made (checksummed: any damage must be detected) and files as h5py
writes them by default (like D4RL's own, without checksums: a flipped bit may then change a
number, but the result must still be a valid dataset), cut at random lengths, with random bits
flipped or blocks overwritten; and files built field by field with one field made wrong: missing,
another dtype (text, complex, compound), another rank or length, a group instead of an array,
non-finite values, a declared size of 10^12 rows, broken metadata.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile

import h5py
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dstacks_jax.data import DatasetError, Episodes, read_d4rl_hdf5, read_minari
from dstacks_jax.data.hdf5 import write_d4rl_hdf5, write_minari
from fuzz_support import fuzz_settings, record, watchdog, write_report

N_STEPS = 24
HUGE_ROWS = 10**12


def _episodes(goals: bool) -> Episodes:
    rng = np.random.default_rng(0)
    terminals = np.zeros(N_STEPS, bool)
    terminals[7] = True
    timeouts = np.zeros(N_STEPS, bool)
    timeouts[15] = True
    return Episodes.from_flat(
        rng.normal(size=(N_STEPS, 3)), rng.uniform(-1, 1, (N_STEPS, 2)), rng.normal(size=N_STEPS),
        terminals, timeouts, goals=rng.normal(size=(N_STEPS, 2)) if goals else None,
        metadata={"env": "maze2d-umaze", "nested": {"a": [1, 2]}, "n": 3})


def _same(a: Episodes, b: Episodes) -> bool:
    keys = ("observations", "actions", "rewards", "terminals", "timeouts", "episode_starts",
            "episode_lengths")
    same = all(np.array_equal(getattr(a, k), getattr(b, k)) for k in keys)
    goals = (a.goals is None and b.goals is None) or (
        a.goals is not None and b.goals is not None and np.array_equal(a.goals, b.goals))
    return same and goals


def _valid(e: Episodes) -> bool:
    return (e.num_steps > 0 and e.obs_dim > 0 and e.act_dim > 0
            and all(np.isfinite(getattr(e, k)).all() for k in ("observations", "actions",
                                                              "rewards"))
            and int(e.episode_lengths.sum()) == e.num_steps)


@pytest.fixture(scope="module")
def workspace():
    root = tempfile.mkdtemp(prefix="dstacks-fuzz-")
    yield root
    shutil.rmtree(root, ignore_errors=True)
    write_report()


@pytest.fixture(scope="module")
def originals(workspace):
    """{name: (file bytes, Episodes read back)} of the base files the byte mutations start from."""
    out = {}
    for goals in (False, True):
        episodes = _episodes(goals)
        ours = os.path.join(workspace, f"ours-{goals}.hdf5")
        write_d4rl_hdf5(ours, episodes)
        legacy = os.path.join(workspace, f"legacy-{goals}.hdf5")
        with h5py.File(legacy, "w") as f:  # h5py's defaults: no checksums, contiguous arrays
            for key in ("observations", "actions", "rewards", "terminals", "timeouts"):
                f.create_dataset(key, data=getattr(episodes, key))
            if goals:
                f.create_dataset("infos/goal", data=episodes.goals)
            f.attrs["env"] = "maze2d-umaze"
        for name, path in ((f"ours-{goals}", ours), (f"legacy-{goals}", legacy)):
            with open(path, "rb") as fh:
                out[name] = (fh.read(), read_d4rl_hdf5(path))
    return out


def _damage(data: bytes, draw) -> tuple[bytes, str]:
    """One random byte-level damage of `data`: a cut, bit flips, or an overwritten block."""
    kind = draw(st.sampled_from(["truncate", "flip", "block"]))
    b = bytearray(data)
    if kind == "truncate":
        return bytes(b[:draw(st.integers(0, len(b) - 1))]), kind
    if kind == "flip":
        for _ in range(draw(st.integers(1, 16))):
            pos = draw(st.integers(0, len(b) - 1))
            b[pos] ^= 1 << draw(st.integers(0, 7))
        return bytes(b), kind
    start = draw(st.integers(0, len(b) - 1))
    size = draw(st.integers(1, 4096))
    fill = draw(st.sampled_from([b"\x00", b"\xff", b"random"]))
    end = min(len(b), start + size)
    b[start:end] = (os.urandom(end - start) if fill == b"random" else fill * (end - start))
    return bytes(b), f"block-{fill.decode(errors='replace')}"


@fuzz_settings(ci_examples=40)
@given(data=st.data())
def test_damaged_d4rl_files(originals, workspace, data):
    name = data.draw(st.sampled_from(sorted(originals)))
    raw, original = originals[name]
    damaged, kind = _damage(raw, data.draw)
    path = os.path.join(workspace, "damaged.hdf5")
    with open(path, "wb") as fh:
        fh.write(damaged)
    with watchdog():
        try:
            result = read_d4rl_hdf5(path)
        except DatasetError as e:
            assert path in str(e)
            record("d4rl-bytes", f"{name.split('-')[0]}/{kind}", "DatasetError")
            return
    if name.startswith("ours"):  # checksummed: what reads back must be the original
        assert _same(result, original), "damage went undetected"
        record("d4rl-bytes", f"ours/{kind}", "read, identical data")
    else:
        assert _valid(result)
        record("d4rl-bytes", f"legacy/{kind}",
               "read, identical data" if _same(result, original) else "read, valid data")


# ------------------------------------------------------------------------ field-level mutations
D4RL_FIELDS = ("observations", "actions", "rewards", "terminals", "timeouts", "infos/goal")
FATAL = ("missing", "text", "complex", "compound", "scalar", "rank3", "longer", "shorter",
         "empty", "group", "nan", "inf", "overflow", "huge", "unwritten", "zero_width")
BENIGN = ("float64", "int", "column")


def _mutated_array(kind: str, base: np.ndarray):
    n = base.shape[0]
    if kind == "text":
        return np.array([b"x"] * n)
    if kind == "complex":
        return base.astype(np.complex64) + 1j
    if kind == "compound":
        return np.zeros(n, dtype=[("a", "f4"), ("b", "i4")])
    if kind == "scalar":
        return np.float32(1.0)
    if kind == "rank3":
        return np.zeros((n, 2, 2), np.float32)
    if kind == "longer":
        return np.concatenate([base, base[:3]])
    if kind == "shorter":
        return base[:-5]
    if kind == "empty":
        return base[:0]
    if kind in ("nan", "inf", "overflow"):
        out = base.astype(np.float64)
        out[n // 2] = {"nan": np.nan, "inf": -np.inf, "overflow": 1e300}[kind]
        return out
    if kind == "zero_width":
        return np.zeros((n, 0), np.float32)
    if kind == "float64":
        return base.astype(np.float64)
    if kind == "int":
        return base.astype(np.int32)
    if kind == "column":
        return base.reshape(n, -1)
    raise AssertionError(kind)


def _write_field(group: h5py.Group, key: str, kind: str, base: np.ndarray) -> None:
    if kind == "missing":
        return
    if kind == "group":
        group.create_group(key)
    elif kind == "huge":  # declared, chunked, one chunk written: a tiny file
        node = group.create_dataset(key, shape=(HUGE_ROWS,) + base.shape[1:], dtype=base.dtype,
                                    chunks=(len(base),) + base.shape[1:])
        node[:len(base)] = base
    elif kind == "unwritten":  # declared and never written
        group.create_dataset(key, shape=base.shape, dtype=base.dtype)
    else:
        group.create_dataset(key, data=_mutated_array(kind, base))


@fuzz_settings(ci_examples=40)
@given(field=st.sampled_from(D4RL_FIELDS), kind=st.sampled_from(FATAL + BENIGN))
def test_malformed_d4rl_fields(workspace, field, kind):
    base = _episodes(goals=True)
    flat = {"observations": base.observations, "actions": base.actions,
            "rewards": base.rewards, "terminals": base.terminals, "timeouts": base.timeouts,
            "infos/goal": base.goals}
    path = os.path.join(workspace, "fields.hdf5")
    with h5py.File(path, "w") as f:
        for key, value in flat.items():
            if key == field:
                _write_field(f, key, kind, value)
            else:
                f.create_dataset(key, data=value)
    # Missing timeouts / goals are allowed (old D4RL files, datasets without goals); so are
    # a terminal or timeout flag stored as numbers, or per-step scalars stored as [N, 1].
    optional = field in ("timeouts", "infos/goal") and kind == "missing"
    flags_as_numbers = field in ("terminals", "timeouts") and kind in ("nan", "inf",
                                                                        "overflow")
    with watchdog():
        try:
            result = read_d4rl_hdf5(path)
        except DatasetError as e:
            message = str(e)
            assert path in message
            assert not (kind in BENIGN or optional), f"{field}/{kind} refused: {message}"
            names = [field, "goals"] if field == "infos/goal" else [field]
            if kind in ("longer", "shorter", "empty", "huge") and field != "observations":
                names.append("observations")  # the length check may name the reference field
            assert any(f"'{n}'" in message for n in names), message
            record("d4rl-fields", kind, "DatasetError")
            return
    assert kind in BENIGN or optional or flags_as_numbers, f"{field}/{kind} was accepted"
    assert _valid(result)
    record("d4rl-fields", kind, "read (allowed)")


@fuzz_settings(ci_examples=8)
@given(field=st.sampled_from(D4RL_FIELDS[:5]))
def test_d4rl_all_fields_huge_refused_without_reading(workspace, field):
    """Every field declaring 10^12 rows (consistent lengths): refused from the declarations."""
    base = _episodes(goals=False)
    path = os.path.join(workspace, "huge.hdf5")
    with h5py.File(path, "w") as f:
        for key in D4RL_FIELDS[:5]:
            _write_field(f, key, "huge", getattr(base, key))
    with watchdog(), pytest.raises(DatasetError, match="GiB of memory"):
        read_d4rl_hdf5(path)
    record("d4rl-huge-all", field, "DatasetError")


ATTR_DAMAGE = ("json_list_not_json", "json_list_not_list", "listed_value_not_json",
               "listed_value_bytes")


@fuzz_settings(ci_examples=8)
@given(kind=st.sampled_from(ATTR_DAMAGE))
def test_malformed_d4rl_attributes(workspace, kind):
    path = os.path.join(workspace, "attrs.hdf5")
    write_d4rl_hdf5(path, _episodes(goals=False))
    with h5py.File(path, "a") as f:
        if kind == "json_list_not_json":
            f.attrs["_json_attrs"] = "[nested"
        elif kind == "json_list_not_list":
            f.attrs["_json_attrs"] = "42"
        elif kind == "listed_value_not_json":
            f.attrs["nested"] = "{not json"
        else:
            f.attrs["nested"] = np.bytes_(b"\xff\xfe")
    with watchdog(), pytest.raises(DatasetError) as info:
        read_d4rl_hdf5(path)
    assert path in str(info.value) and "attrs" in str(info.value)
    record("d4rl-attrs", kind, "DatasetError")


# ----------------------------------------------------------------------------------------- Minari
@pytest.fixture(scope="module")
def minari_original(workspace):
    folder = os.path.join(workspace, "minari-original")
    episodes = _episodes(goals=True)
    write_minari(folder, episodes, {"dataset_id": "fuzz/test-v0"})
    return folder, read_minari(folder)


def _copy(folder: str, workspace: str) -> str:
    target = os.path.join(workspace, "minari-case")
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(folder, target)
    return target


@fuzz_settings(ci_examples=30)
@given(data=st.data())
def test_damaged_minari_folders(minari_original, workspace, data):
    folder, original = minari_original
    target = _copy(folder, workspace)
    which = data.draw(st.sampled_from(["main_data.hdf5", "metadata.json"]))
    path = os.path.join(target, "data", "main_data.hdf5") if which == "main_data.hdf5" else \
        os.path.join(target, "metadata.json")
    with open(path, "rb") as fh:
        damaged, kind = _damage(fh.read(), data.draw)
    with open(path, "wb") as fh:
        fh.write(damaged)
    with watchdog():
        try:
            result = read_minari(target)
        except DatasetError as e:
            assert path in str(e), str(e)
            record("minari-bytes", f"{which}/{kind}", "DatasetError")
            return
    # The data file is checksummed; metadata.json is free text: a change there that stays
    # valid JSON with the right totals changes the metadata only.
    assert _same(result, original), "damage went undetected"
    record("minari-bytes", f"{which}/{kind}", "read, identical data")


MINARI_FIELDS = ("actions", "rewards", "terminations", "truncations", "observations/observation",
                 "observations/desired_goal")
MINARI_FATAL = ("missing", "text", "complex", "compound", "scalar", "longer", "shorter", "group",
                "nan", "huge", "unwritten", "zero_width")
META_DAMAGE = ("list", "number", "total_episodes_huge", "total_steps_huge", "total_episodes_text",
               "total_steps_off_by_one", "not_utf8")


@fuzz_settings(ci_examples=30)
@given(episode=st.integers(0, 2), field=st.sampled_from(MINARI_FIELDS),
       kind=st.sampled_from(MINARI_FATAL + ("float64", "int")))
def test_malformed_minari_fields(minari_original, workspace, episode, field, kind):
    folder, _ = minari_original
    target = _copy(folder, workspace)
    path = os.path.join(target, "data", "main_data.hdf5")
    with h5py.File(path, "a") as f:
        group = f[f"episode_{episode}"]
        base = group[field][()]
        del group[field]
        _write_field(group, field, kind, base)
    # (A desired_goal missing from one episode only is an error: goals in some episodes only.)
    flags_as_numbers = field in ("terminations", "truncations") and kind == "nan"
    # Observations may hold T+1 or T rows: "shorter" (5 fewer) and "longer" (3 more) fit neither.
    with watchdog():
        try:
            result = read_minari(target)
        except DatasetError as e:
            message = str(e)
            assert path in message
            assert kind not in ("float64", "int"), message
            # Per-episode checks name episode_i/field; those on the packed arrays the field.
            assert f"episode_{episode}/" in message or any(
                f"'{n}'" in message for n in ("observations", "actions", "goals")), message
            record("minari-fields", kind, "DatasetError")
            return
    assert kind in ("float64", "int") or flags_as_numbers, f"{field}/{kind} was accepted"
    assert _valid(result)
    record("minari-fields", kind, "read (allowed)")


@fuzz_settings(ci_examples=14)
@given(kind=st.sampled_from(META_DAMAGE + ("episode_is_array", "bad_episode_name")))
def test_malformed_minari_metadata_and_groups(minari_original, workspace, kind):
    folder, original = minari_original
    target = _copy(folder, workspace)
    meta_path = os.path.join(target, "metadata.json")
    data_path = os.path.join(target, "data", "main_data.hdf5")
    with open(meta_path) as fh:
        meta = json.load(fh)
    named = meta_path
    if kind == "list":
        text = json.dumps([meta])
    elif kind == "number":
        text = "1e999"
    elif kind.endswith("_huge"):
        meta[kind[:-len("_huge")]] = HUGE_ROWS
        text = json.dumps(meta)
    elif kind == "total_episodes_text":
        meta["total_episodes"] = "three"
        text = json.dumps(meta)
    elif kind == "total_steps_off_by_one":
        meta["total_steps"] += 1
        text = json.dumps(meta)
    elif kind == "not_utf8":
        text = None
        with open(meta_path, "wb") as fh:
            fh.write(b'{"dataset_id": "\xff\xfe"}')
    else:
        text, named = json.dumps(meta), data_path
        with h5py.File(data_path, "a") as f:
            if kind == "episode_is_array":
                del f["episode_1"]
                f.create_dataset("episode_1", data=np.zeros(3))
            else:
                f.move("episode_2", "episode_two")
    if text is not None:
        with open(meta_path, "w") as fh:
            fh.write(text)
    with watchdog(), pytest.raises(DatasetError) as info:
        read_minari(target)
    assert named in str(info.value), str(info.value)
    record("minari-meta", kind, "DatasetError")
