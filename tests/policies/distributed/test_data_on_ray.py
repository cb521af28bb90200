"""``tacgraph make-tactile-data --backend ray``: the local run's files, byte for byte."""

from __future__ import annotations

from policies.cli import main


def _files(folder) -> dict[str, bytes]:
    return {path.name: path.read_bytes() for path in sorted(folder.iterdir())}


def test_shards_made_as_ray_tasks_are_the_local_ones_byte_for_byte(ray_instance, tmp_path):
    flags = ["make-tactile-data", "--objects", "cylinder", "--samples", "6", "--shard-size", "3"]
    flags += ["--pokes-per-grasp", "1", "--deltas-per-grasp", "1", "--quiet"]
    assert main([*flags, "--out", str(tmp_path / "local")]) == 0
    assert main([*flags, "--out", str(tmp_path / "ray"), "--backend", "ray", "--workers", "2"]) == 0
    local, remote = _files(tmp_path / "local"), _files(tmp_path / "ray")
    assert list(local) == ["manifest.json", "shard_00000.npz", "shard_00001.npz"]
    assert remote == local
    # Resumed: a lost shard is made again, the same bytes.
    (tmp_path / "ray" / "shard_00001.npz").unlink()
    assert main([*flags, "--out", str(tmp_path / "ray"), "--backend", "ray"]) == 0
    assert _files(tmp_path / "ray") == local
