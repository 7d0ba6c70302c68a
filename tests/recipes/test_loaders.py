"""Every loader on truncated, empty and wrong-typed files: a clear error, and no pickle executed."""

from __future__ import annotations

import gzip
import pickle
from pathlib import Path

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")
pytest.importorskip("mujoco")

from recipes.atari.replay import _path, read_checkpoint, write_checkpoint  # noqa: E402
from recipes.mujoco.data import load_hdf5, to_hdf5  # noqa: E402
from recipes.vision.data import image_folder  # noqa: E402


def trajectory(n: int = 5) -> dict[str, np.ndarray]:
    return {"obs": np.zeros((n, 3), np.float32), "next_obs": np.ones((n, 3), np.float32),
            "action": np.zeros((n, 2), np.float32), "reward": np.ones(n, np.float32),
            "terminal": np.arange(n) == n - 1}  # fmt: skip


def test_hdf5_round_trip_then_truncated_empty_and_wrong(tmp_path: Path) -> None:
    good = tmp_path / "good.hdf5"
    to_hdf5(good, [trajectory()])
    assert len(load_hdf5(good)[0]["obs"]) == 5
    with pytest.raises(FileNotFoundError, match="no HDF5 file"):
        load_hdf5(tmp_path / "missing.hdf5")
    truncated = tmp_path / "truncated.hdf5"
    truncated.write_bytes(good.read_bytes()[:200])
    with pytest.raises(ValueError, match="not a readable HDF5 file"):
        load_hdf5(truncated)
    with h5py.File(tmp_path / "keys.hdf5", "w") as f:
        f["observations"] = np.zeros((3, 2))
    with pytest.raises(KeyError, match=r"lacks the D4RL keys \['actions', 'rewards', 'terminals'\]"):
        load_hdf5(tmp_path / "keys.hdf5")
    with h5py.File(tmp_path / "lengths.hdf5", "w") as f:
        f["observations"], f["actions"] = np.zeros((3, 2)), np.zeros((2, 1))
        f["rewards"], f["terminals"] = np.zeros(3), np.zeros(3, bool)
    with pytest.raises(ValueError, match="should have one length"):
        load_hdf5(tmp_path / "lengths.hdf5")
    with h5py.File(tmp_path / "empty.hdf5", "w") as f:
        f["observations"], f["actions"] = np.zeros((0, 2)), np.zeros((0, 1))
        f["rewards"], f["terminals"] = np.zeros(0), np.zeros(0, bool)
    with pytest.raises(ValueError, match="holds no transitions"):
        load_hdf5(tmp_path / "empty.hdf5")
    with h5py.File(tmp_path / "strings.hdf5", "w") as f:
        f["observations"] = np.array([b"a", b"b"])
        f["actions"], f["rewards"], f["terminals"] = np.zeros((2, 1)), np.zeros(2), np.zeros(2, bool)
    with pytest.raises(ValueError, match="not numeric"):
        load_hdf5(tmp_path / "strings.hdf5")


class Boom:
    def __reduce__(self):  # type: ignore[no-untyped-def]
        return (Path.touch, (Path(_MARK),))


_MARK = ""


def test_replay_checkpoint_truncated_empty_and_pickled(tmp_path: Path) -> None:
    global _MARK
    d = str(tmp_path / "replay")
    frames = np.zeros((4, 84, 84), np.uint8)
    write_checkpoint(d, 0, frames, np.zeros(4), np.zeros(4), np.zeros(4))
    assert len(read_checkpoint(d, 0)["observation"]) == 4
    obs = _path(d, "$store$_observation", 0)
    data = Path(obs).read_bytes()
    Path(obs).write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="not a readable gzipped .npy array"):
        read_checkpoint(d, 0)
    write_checkpoint(d, 1, frames[:0], np.zeros(0), np.zeros(0), np.zeros(0))
    with pytest.raises(ValueError, match="holds no frames"):
        read_checkpoint(d, 1)
    # An object array (pickled) in place of the actions: refused, and its pickle never runs.
    write_checkpoint(d, 2, frames, np.zeros(4), np.zeros(4), np.zeros(4))
    _MARK = str(tmp_path / "pickle_ran")
    with gzip.open(_path(d, "$store$_action", 2), "wb") as f:
        np.save(f, np.array([Boom()], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="pickled objects, which are never loaded"):
        read_checkpoint(d, 2)
    assert not Path(_MARK).exists()
    with gzip.open(_path(d, "$store$_action", 2), "wb") as f:
        f.write(pickle.dumps(Boom()))  # a raw pickle, not .npy
    with pytest.raises(ValueError, match="not a readable gzipped .npy array"):
        read_checkpoint(d, 2)
    assert not Path(_MARK).exists()


def test_image_folder_empty_and_missing(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        image_folder(tmp_path / "nothing")
    (tmp_path / "root" / "cat").mkdir(parents=True)
    (tmp_path / "root" / "cat" / "notes.txt").write_text("not an image")
    with pytest.raises(ValueError, match="no images"):
        image_folder(tmp_path / "root")
    with pytest.raises(FileNotFoundError, match=r"class folders \['dog'\] not found"):
        image_folder(tmp_path / "root", classes=["cat", "dog"])


def test_minari_missing_and_truncated_datasets_say_what_to_do(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("minari")
    from recipes.mujoco.data import load_minari, to_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    with pytest.raises(FileNotFoundError, match="minari download iswbc/none/expert-v0"):
        load_minari("iswbc/none/expert-v0")
    t = trajectory(6)
    traj = {"obs": t["obs"], "next_obs": t["next_obs"], "action": t["action"], "reward": t["reward"],
            "terminal": t["terminal"]}  # fmt: skip
    to_minari("iswbc/tiny/expert-v0", [traj], "InvertedPendulum-v5")
    assert len(load_minari("iswbc/tiny/expert-v0")[0]["obs"]) == 6
    (data,) = (tmp_path / "iswbc" / "tiny" / "expert-v0" / "data").glob("*.hdf5")
    data.write_bytes(data.read_bytes()[:200])  # truncated
    with pytest.raises(ValueError, match="cannot read the Minari dataset 'iswbc/tiny/expert-v0'.*write or download it again"):
        load_minari("iswbc/tiny/expert-v0")
