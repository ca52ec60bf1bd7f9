"""Demo datasets are untrusted files: no pickle, never written by a reader, sizes checked.

The datasets here are built by the real ``build_dataset`` from small episode files written
in the test (no simulator needed: loading is what is tested).
"""

from __future__ import annotations

import json
import os

import pytest
import torch
from safetensors.torch import save_file
from tensordict import NonTensorData, TensorDict

from vlafail_rl.data.demos import build_dataset, load_dataset

H, OBS, ACT = 10, 6, 4


def _dataset(root, n: int = 3):
    (root / "episodes").mkdir(parents=True)
    g = torch.Generator().manual_seed(0)
    for seed in range(n):
        tensors = {
            "obs": torch.randn(H, OBS, generator=g),
            "action": torch.randn(H, ACT, generator=g),
            "ee_pos": torch.randn(H, 3, generator=g),
            "ee_quat": torch.randn(H, 4, generator=g),
            "success": torch.ones(H, dtype=torch.bool),
        }
        meta = {
            "task": "PickCube",
            "control_mode": "pd_ee_delta_pos",
            "horizon": str(H),
            "obs_mode": "state",
            "image_size": "0",
            "seed": str(seed),
            "length": str(H),
        }
        save_file(tensors, str(root / "episodes" / f"seed_{seed:07d}.safetensors"), meta)
    return build_dataset(root)


def test_pickled_field_in_a_dataset_is_refused_and_runs_nothing(tmp_path):
    path = _dataset(tmp_path / "ds")
    marker = tmp_path / "pwned"
    # A crafted field: TensorDict pickles NonTensorData into data/evil/other.pickle; unpickling
    # it calls os.system, which would create the marker.
    td = TensorDict({}, batch_size=[3])
    td["evil"] = NonTensorData(_Exec(f"touch {marker}"), batch_size=[3])
    td.memmap(tmp_path / "evil")
    os.replace(tmp_path / "evil" / "evil", path / "data" / "evil")
    meta = json.loads((path / "data" / "meta.json").read_text())
    meta["evil"] = {"type": "NonTensorData"}
    (path / "data" / "meta.json").write_text(json.dumps(meta))
    assert (path / "data" / "evil" / "other.pickle").is_file()
    with pytest.raises(ValueError, match="'evil' is not a tensor") as err:
        load_dataset(path)
    assert "meta.json" in str(err.value)
    assert not marker.exists()


class _Exec:
    def __init__(self, cmd: str) -> None:
        self.cmd = cmd

    def __reduce__(self):
        return (os.system, (self.cmd,))


def test_truncated_data_file_is_an_error_naming_it_and_is_left_as_it_was(tmp_path):
    path = _dataset(tmp_path / "ds")
    obs = path / "data" / "obs.memmap"
    os.truncate(obs, 100)
    with pytest.raises(ValueError, match=r"obs\.memmap holds 100 bytes") as err:
        load_dataset(path)
    assert "truncated" in str(err.value)
    assert obs.stat().st_size == 100  # not zero-extended back


def test_reading_a_dataset_never_writes_it(tmp_path):
    path = _dataset(tmp_path / "ds")
    obs = path / "data" / "obs.memmap"
    before = obs.read_bytes()
    data, doc = load_dataset(path)
    assert doc["num_episodes"] == 3 and data["obs"].shape == (3, H, OBS)
    data["obs"].zero_()  # a reader that writes its tensors: copy-on-write, not the file
    del data
    assert obs.read_bytes() == before
    again, _ = load_dataset(path)
    assert torch.count_nonzero(again["obs"]) > 0


def test_dataset_json_errors_name_the_file(tmp_path):
    path = _dataset(tmp_path / "ds")
    (path / "dataset.json").write_text("{ not json")
    with pytest.raises(ValueError, match=r"dataset\.json is not valid JSON"):
        load_dataset(path)
    doc = {
        "format": "vlafail-demos",
        "num_episodes": 3,
        "obs_dim": OBS,
        "action_dim": ACT,
        "horizon": H + 1,
    }
    (path / "dataset.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="obs has shape"):
        load_dataset(path)
    doc["num_episodes"] = "three"
    (path / "dataset.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="num_episodes must be a positive integer, got 'three'"):
        load_dataset(path)


def test_unexpected_or_missing_entries_are_refused(tmp_path):
    path = _dataset(tmp_path / "ds")
    meta = json.loads((path / "data" / "meta.json").read_text())
    del meta["ee_quat"]
    (path / "data" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"missing \['ee_quat'\]"):
        load_dataset(path)


def test_a_dataset_with_nan_features_names_the_file_before_training(tmp_path):
    """The failure prevented: NaN features gave an error naming no file, and `train` ran
    with loss = nan until ManiSkill refused a NaN action."""
    import numpy as np

    path = _dataset(tmp_path / "ds")
    obs = path / "data" / "obs.memmap"
    values = np.memmap(obs, dtype=np.float32, mode="r+")
    values[OBS * H + 2] = np.nan  # episode 1
    values.flush()
    del values
    with pytest.raises(ValueError, match=r"obs\.memmap: 'obs' holds NaN or inf \(episode 1"):
        load_dataset(path)


def test_demo_lengths_outside_the_horizon_are_refused_naming_the_file(tmp_path):
    import numpy as np

    path = _dataset(tmp_path / "ds")
    lengths = path / "data" / "demo_length.memmap"
    meta = json.loads((path / "data" / "meta.json").read_text())
    dtype = meta["demo_length"]["dtype"].replace("torch.", "")
    values = np.memmap(lengths, dtype=dtype, mode="r+")
    values[0] = 1_000_000_000
    values.flush()
    del values
    with pytest.raises(ValueError, match=r"demo_length\.memmap: demo lengths must lie in \[1"):
        load_dataset(path)
