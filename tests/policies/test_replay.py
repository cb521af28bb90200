"""``evaluate --record`` and ``tacgraph replay``: the loop's estimates again, bit for bit, with
no simulator; a recording written by hand with h5py, as a robot's logs would be, replays."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest
import trimesh

from policies.cli import main
from policies.evaluation.results import EpisodeResult
from policies.replay import replay
from tacgraph_gym.envs.recording import RECORDING_FORMAT, read_recording
from tacgraph_gym.tactile.pad import GelPadConfig

RUN = ["evaluate", "--objects", "wrench", "--policies", "scripted", "--budgets", "2"]
RUN += ["--episodes", "1", "--seed", "5", "--workers", "1", "--tactile"]


def _episodes(path) -> list:
    """A results file's episodes without their timings (:meth:`EpisodeResult.figures`)."""
    data = json.loads(path.read_text())["episodes"]
    return [EpisodeResult.from_json(episode).figures() for episode in data]


@pytest.fixture(scope="module", params=["oracle", "learned"])
def recorded(request, tmp_path_factory):
    """One episode in the loop, recorded, on each tactile source: (folder, its .h5 files)."""
    folder = tmp_path_factory.mktemp(f"record-{request.param}")
    argv = [
        *RUN,
        request.param,
        "--record",
        str(folder / "rec"),
        "--json",
        str(folder / "loop.json"),
    ]
    assert main(argv) == 0
    return folder, sorted((folder / "rec").glob("*.h5"))


def test_a_recording_holds_the_episode(recorded):
    _, files = recorded
    (path,) = files
    recording = read_recording(path)
    assert recording.episode["object"] == "wrench" and recording.episode["seed"] == 5
    assert [step.frame.t for step in recording.steps] == [0, 1, 2]
    assert recording.steps[0].frame.left.rgb.dtype == np.uint8
    assert recording.steps[1].frame.poke is not None and recording.insertion is not None
    assert recording.provenance["version"] and recording.config["objects"] == ["wrench"]
    assert len(recording.steps[-1].estimate.particles) > 1


@pytest.mark.parametrize("tactile", ["recorded", "learned"])
def test_replay_gives_the_loops_estimates_bit_for_bit_without_pybullet(recorded, tactile):
    folder, files = recorded
    if tactile == "learned" and _episodes(folder / "loop.json")[0]["tactile"] != "learned":
        pytest.skip("the learned models remake the learned source's inputs only")
    out = folder / f"replay-{tactile}.json"
    code = (
        "import sys; from policies.cli import main; code = main(sys.argv[1:]); "
        "assert 'pybullet' not in sys.modules, 'pybullet was imported'; sys.exit(code)"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, "replay", *map(str, files), "--tactile", tactile,
         "--json", str(out)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert _episodes(out) == _episodes(folder / "loop.json")


def test_the_learned_models_on_the_recorded_pads_give_the_loops_inputs(recorded):
    folder, files = recorded
    loop = _episodes(folder / "loop.json")
    if loop[0]["tactile"] != "learned":
        pytest.skip("the learned models remake the learned source's inputs only")
    result = replay(files, ["tacgraph"], tactile="learned")
    assert [episode.figures() for episode in result.episodes] == loop


def test_another_estimator_replays_with_its_insertion_unknown(recorded, capsys):
    _, files = recorded
    result = replay(files, ["icp"])
    (episode,) = result.episodes
    assert episode.estimator == "icp" and episode.inserted is None
    assert np.isfinite(episode.final_add_mm) and len(episode.steps) == 3


def _box_points(extents, faces_x, count, rng):
    """Points on the ±x faces of a box centred at the origin (a pad's contact patch)."""
    points = rng.uniform(-0.5, 0.5, (count, 3)) * extents
    points[:, 0] = np.where(rng.uniform(size=count) < 0.5, -1, 1) * extents[0] / 2
    return points[np.isin(np.sign(points[:, 0]), faces_x)]


def test_a_recording_written_by_hand_with_h5py_replays(tmp_path):
    """A robot user's file: their meshes, pad images, tracked markers, their own observations."""
    rng = np.random.default_rng(0)
    extents = np.array([0.02, 0.02, 0.06])
    peg = trimesh.creation.box(extents=extents)
    plate = trimesh.creation.box(extents=(0.3, 0.3, 0.02))
    plate.apply_translation((0.0, 0.0, -0.01))
    gripper_T_rest = np.eye(4)
    world_T_gripper = np.eye(4)
    world_T_gripper[:3, 3] = (0.0, 0.0, 0.1)
    path = tmp_path / "robot.h5"
    markers = int(np.prod(GelPadConfig().marker_grid))  # the grid the models read
    with h5py.File(path, "w") as file:
        file.attrs["format"] = RECORDING_FORMAT
        file.attrs["episode"] = json.dumps({
            "object": "my_peg", "estimator": "tacgraph", "regime": "tactile",
            "tactile": "learned", "policy": "teleop", "seed": 0, "budget": 0,
            "clearance_mm": 3.0,
        })  # fmt: skip
        for name, mesh in (("object", peg), ("environment", plate)):
            file[f"scene/{name}/vertices"] = mesh.vertices
            file[f"scene/{name}/faces"] = mesh.faces
        step = file.create_group("steps/000")
        step.attrs.update({"t": 0, "travel_m": 0.0, "gripper_gap_m": 0.02})
        step["world_T_gripper"] = world_T_gripper
        for side in ("left", "right"):
            pad = step.create_group(f"pads/{side}")
            pad["rgb"] = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
            pad["marker_rest_px"] = rng.uniform(0, 160, (markers, 2))
            pad["marker_shift_px"] = np.zeros((markers, 2))
            pad["gripper_T_pad"] = np.eye(4)
        truth = step.create_group("truth")
        truth["gripper_T_object_rest"] = gripper_T_rest
        truth["world_T_object"] = world_T_gripper @ gripper_T_rest
        truth["in_hand_T"] = np.eye(4)
        truth["grasp_wrench"] = np.zeros(6)
        seen = step.create_group("observation")
        seen["world_T_gripper"] = world_T_gripper
        seen["points_gripper"] = _box_points(extents, (-1, 1), 600, rng)
        seen["in_hand_T"] = np.eye(4)
        seen["grasp_wrench"] = np.zeros(6)
        seen.attrs.update({"in_contact": False, "gripper_gap_m": 0.02})
    result = replay([path], ["tacgraph"])
    (episode,) = result.episodes
    assert episode.object == "my_peg" and episode.policy == "teleop"
    assert episode.inserted is None and len(episode.steps) == 1
    assert np.isfinite(episode.steps[0].add_mm)


def test_bad_replays_are_named_before_any_work(recorded, tmp_path, capsys):
    _, files = recorded
    assert main(["replay", str(files[0]), str(files[0])]) == 2
    assert "given twice" in capsys.readouterr().err
    assert main(["replay", str(files[0]), "--estimators", ""]) == 2
    assert "at least one estimator" in capsys.readouterr().err
    broken = tmp_path / "broken.h5"
    with h5py.File(files[0], "r") as source, h5py.File(broken, "w") as copy:
        for key, value in source.attrs.items():
            copy.attrs[key] = value
        copy.attrs["episode"] = json.dumps({"object": "wrench"})
    assert main(["replay", str(broken)]) == 2
    assert "lacks estimator, regime" in capsys.readouterr().err


def test_a_file_that_is_not_a_recording_is_named(tmp_path, capsys):
    bad = tmp_path / "x.h5"
    bad.write_text("not hdf5")
    assert main(["replay", str(bad)]) == 2
    assert "x.h5 is not a readable recording" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "none.h5")]) == 2
    assert "no recording" in capsys.readouterr().err


def test_the_env_records_each_finished_episode_for_replay(tmp_path):
    import gymnasium as gym

    import tacgraph_gym  # noqa: F401  (registers the envs)
    from estimation.tacgraph.config import TacGraphConfig

    kwargs = {"object": "wrench", "tactile": "oracle", "max_pokes": 1,
              "estimator_kwargs": {"config": TacGraphConfig(particles=2)}}  # fmt: skip
    with gym.make("TacGraph/PegInsertionDiscrete-v0", record_dir=str(tmp_path), **kwargs) as env:
        for seed in (0, 1):
            env.reset(seed=seed)
            env.step(0)
    files = sorted(tmp_path.glob("*.h5"))
    assert len(files) == 2
    recording = read_recording(files[0])
    assert recording.episode["policy"] == "env" and len(recording.steps) == 2
    (episode, _) = replay(files, ["tacgraph"]).episodes
    assert np.isfinite(episode.final_add_mm)
    with pytest.raises(ValueError, match="record_dir"):
        gym.make("TacGraph/PegInsertionDiscrete-v0", record_dir=str(files[0]), **kwargs)


def test_a_pads_streamed_images_survive_the_recording(recorded, tmp_path):
    import dataclasses

    from tacgraph_gym.envs.recording import write_recording

    _, files = recorded
    recording = read_recording(files[0])
    step = recording.steps[1]
    stream = (step.frame.left.rgb // 2, step.frame.left.rgb // 3)
    left = dataclasses.replace(step.frame.left, stream_rgb=stream)
    frame = dataclasses.replace(step.frame, left=left)
    steps = [*recording.steps[:1], dataclasses.replace(step, frame=frame), *recording.steps[2:]]
    path = write_recording(tmp_path / "streamed.h5", dataclasses.replace(recording, steps=steps))
    again = read_recording(path).steps[1].frame
    assert len(again.left.stream_rgb) == 2 and again.right.stream_rgb == ()
    for a, b in zip(again.left.stream_rgb, stream, strict=True):
        assert np.array_equal(a, b)


def test_a_run_on_drawn_sensors_with_tracked_markers_replays_bit_for_bit(tmp_path):
    """The replay's learned source is the run's: the grasp's own sensor pair, its markers
    tracked from the recorded images and their streams, no simulator."""
    folder = tmp_path / "rec"
    argv = [*RUN, "learned", "--marker-field", "tracked", "--sensor-band", "0,1",
            "--record", str(folder), "--json", str(tmp_path / "loop.json")]  # fmt: skip
    assert main(argv) == 0
    files = sorted(folder.glob("*.h5"))
    recording = read_recording(files[0])
    assert recording.steps[1].frame.left.stream_rgb  # the streams were kept
    left, right = recording.rest_rgb  # and the two drawn sensors' own rest images
    assert left.shape == (120, 160, 3) and not np.array_equal(left, right)
    code = (
        "import sys; from policies.cli import main; code = main(sys.argv[1:]); "
        "assert 'pybullet' not in sys.modules, 'pybullet was imported'; sys.exit(code)"
    )
    out = tmp_path / "replay.json"
    done = subprocess.run(
        [sys.executable, "-c", code, "replay", *map(str, files), "--tactile", "learned",
         "--json", str(out)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert _episodes(out) == _episodes(tmp_path / "loop.json")
    config = json.loads(out.read_text())["config"]
    assert config["sensor_band"] == [0.0, 1.0] and config["marker_field"] == "tracked"
    # The same recordings on their recorded marker fields: the override is the result's.
    renderer = tmp_path / "renderer.json"
    argv = ["replay", *map(str, files), "--tactile", "learned", "--marker-field", "renderer",
            "--json", str(renderer)]  # fmt: skip
    assert main(argv) == 0
    data = json.loads(renderer.read_text())
    assert data["config"]["marker_field"] == "renderer" and data["config"]["sensor_band"]
    assert abs(data["episodes"][0]["final_add_mm"] - _episodes(out)[0]["final_add_mm"]) < 2.0


def test_replay_can_track_the_markers_from_the_recorded_images(recorded, tmp_path, capsys):
    """A log whose marker fields are not to be trusted: the learned models read fields
    tracked from its images instead, and the result says so."""
    folder, files = recorded
    if _episodes(folder / "loop.json")[0]["tactile"] != "learned":
        pytest.skip("the learned source's runs only")
    out = tmp_path / "tracked.json"
    argv = ["replay", *map(str, files), "--tactile", "learned", "--marker-field", "tracked",
            "--json", str(out)]  # fmt: skip
    with pytest.warns(UserWarning, match="without the pads' streamed frames"):
        assert main(argv) == 0  # these recordings have no streams: one frame a poke
    data = json.loads(out.read_text())
    assert data["config"]["marker_field"] == "tracked"
    (episode,) = data["episodes"]
    assert np.isfinite(episode["final_add_mm"])
    assert main([*argv[:-4], "--tactile", "recorded", "--marker-field", "tracked"]) == 2
    assert "use it with --tactile learned" in capsys.readouterr().err
