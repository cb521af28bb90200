"""Model files are loaded without running code from them (``policies.model_file``)."""

from __future__ import annotations

import base64
import json
import os
import pickle
import zipfile

import numpy as np
import pytest

from policies.model_file import (
    UnsafeModelError,
    load_model,
    load_replay_buffer,
    save_replay_buffer,
)
from policies.scripted import make_policy

SHIPPED = "policies/checkpoints/ppo_wrench.zip"


class _Payload:
    """Unpickling this runs ``touch MARKER``: what a crafted model file would do."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def rewritten_copy(tmp_path, edit, name="crafted.zip"):
    """The shipped model with its ``data`` entry passed through ``edit`` (a dict in place)."""
    target = tmp_path / name
    with zipfile.ZipFile(SHIPPED) as source, zipfile.ZipFile(target, "w") as out:
        for item in source.infolist():
            content = source.read(item)
            if item.filename == "data":
                data = json.loads(content)
                edit(data)
                content = json.dumps(data).encode()
            out.writestr(item, content)
    return target


def crafted_copy(tmp_path, keys=None, extra_key=None):
    """The shipped model with its pickled entries (or ``keys``) replaced by the payload."""
    marker = tmp_path / "pwned"
    payload = base64.b64encode(pickle.dumps(_Payload(marker))).decode()

    def plant(data):
        for key, entry in data.items():
            if isinstance(entry, dict) and ":serialized:" in entry:
                if keys is None or key in keys:
                    entry[":serialized:"] = payload
        if extra_key is not None:
            data[extra_key] = {":type:": "<class 'object'>", ":serialized:": payload}

    return rewritten_copy(tmp_path, plant), marker


def test_the_payload_would_run_if_unpickled(tmp_path):
    """The check below is meaningful: plain SB3 loading of the same file runs the command."""
    from stable_baselines3.common.save_util import json_to_data

    path, marker = crafted_copy(tmp_path, keys={"observation_space"})
    with zipfile.ZipFile(path) as archive:
        json_to_data(archive.read("data").decode())
    assert marker.exists()


def test_a_crafted_model_runs_nothing_and_still_acts(tmp_path):
    path, marker = crafted_copy(tmp_path)
    policy = make_policy(f"ppo:{path}")
    assert not marker.exists()
    shipped = make_policy(f"ppo:{SHIPPED}")
    for ours, theirs in zip(
        policy._model.policy.state_dict().values(),
        shipped._model.policy.state_dict().values(),
        strict=True,
    ):
        assert np.array_equal(ours.numpy(), theirs.numpy())  # the weights are the file's


def test_an_unknown_pickled_entry_is_refused_before_loading(tmp_path):
    path, marker = crafted_copy(tmp_path, keys=set(), extra_key="surprise")
    with pytest.raises(UnsafeModelError, match="pickled 'surprise' entry"):
        make_policy(f"ppo:{path}")
    assert not marker.exists()


@pytest.mark.parametrize("damage", ["truncate", "not_a_zip", "no_policy"])
def test_broken_files_are_named_clearly(tmp_path, damage):
    path = tmp_path / "model.zip"
    if damage == "truncate":
        path.write_bytes(open(SHIPPED, "rb").read()[:5000])
    elif damage == "not_a_zip":
        path.write_text("hello")
    else:
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr("data", "{}")
    with pytest.raises(UnsafeModelError, match=str(path)):
        make_policy(f"ppo:{path}")


def test_a_model_for_other_spaces_is_refused():
    from gymnasium import spaces

    from tacgraph_gym.envs.observation import float_observation_space

    box = spaces.Dict({"x": spaces.Box(-1.0, 1.0, (2,), np.float32)})
    with pytest.raises(ValueError, match="different observation space"):
        load_model("ppo", SHIPPED, box, (spaces.Box(-1.0, 1.0, (5,), np.float32),))
    with pytest.raises(ValueError, match="action spaces"):
        load_model("ppo", SHIPPED, float_observation_space(3), (spaces.Discrete(8),))


def test_the_replay_buffer_round_trips_as_plain_arrays(tmp_path):
    from gymnasium import spaces
    from stable_baselines3.common.buffers import DictReplayBuffer

    observation = spaces.Dict({"a": spaces.Box(-1, 1, (3,), np.float32)})
    action = spaces.Box(-1, 1, (2,), np.float32)
    rng = np.random.default_rng(0)
    buffer = DictReplayBuffer(16, observation, action, device="cpu")
    for _ in range(5):
        obs = {"a": rng.uniform(-1, 1, (1, 3)).astype(np.float32)}
        buffer.add(obs, obs, rng.uniform(-1, 1, (1, 2)), np.ones(1), np.zeros(1), [{}])
    path = save_replay_buffer(buffer, tmp_path / "buffer.npz")
    fresh = DictReplayBuffer(16, observation, action, device="cpu")
    load_replay_buffer(fresh, path)
    assert fresh.pos == 5 and not fresh.full
    assert np.array_equal(fresh.observations["a"], buffer.observations["a"])
    assert np.array_equal(fresh.actions, buffer.actions)
    smaller = DictReplayBuffer(8, observation, action, device="cpu")
    with pytest.raises(ValueError, match="same run"):
        load_replay_buffer(smaller, path)


def test_a_model_of_another_algorithm_is_named():
    with pytest.raises(ValueError, match="saved by another algorithm than SAC.*ppo:"):
        make_policy(f"sac:{SHIPPED}")


def test_an_env_name_in_the_file_is_never_made(tmp_path):
    """SB3 would gym.make a plain "env" string, importing the module it names."""
    marker = tmp_path / "imported"
    (tmp_path / "pwned_module.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    target = rewritten_copy(
        tmp_path, lambda data: data.update(env="pwned_module:Nothing-v0"), "with_env.zip"
    )
    import sys

    sys.path.insert(0, str(tmp_path))
    try:
        make_policy(f"ppo:{target}")
    finally:
        sys.path.remove(str(tmp_path))
    assert not marker.exists()
