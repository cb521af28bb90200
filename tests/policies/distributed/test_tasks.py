"""Backend.map: the same results on every backend, errors as they are, Ray's absence explained."""

from __future__ import annotations

import sys

import pytest

from policies.cli import main
from policies.distributed.ray_runtime import import_ray
from policies.distributed.tasks import Backend

ITEMS = ["3", "1", "4", "1", "5", "9", "2", "6"]


def _collect(backend: Backend, items=ITEMS) -> dict[int, int]:
    found = {}
    for index, result in backend.map(int, items):
        assert index not in found  # each item once
        found[index] = result
    return found


@pytest.mark.parametrize(
    "backend",
    [Backend("process"), Backend("process", workers=2, order_seed=1)],
    ids=["in-process", "pool-shuffled"],
)
def test_every_item_once_with_its_own_result(backend):
    assert _collect(backend) == {index: int(item) for index, item in enumerate(ITEMS)}


def test_ray_tasks_give_the_same_results_in_any_order(ray_instance):
    expected = {index: int(item) for index, item in enumerate(ITEMS)}
    assert _collect(Backend("ray", workers=1)) == expected
    assert _collect(Backend("ray", workers=2, order_seed=7)) == expected
    assert ray_instance.is_initialized()  # joined the test's instance, and left it running


def test_a_tasks_own_error_reaches_the_caller_as_itself(ray_instance):
    with pytest.raises(ValueError, match="invalid literal"):
        _collect(Backend("ray", workers=2), ["1", "x", "2"])
    with pytest.raises(ValueError, match="invalid literal"):
        _collect(Backend("process"), ["x"])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"name": "dask"}, "unknown backend 'dask'"),
        ({"address": "10.0.0.1:6379"}, "add --backend ray"),
        ({"name": "ray", "address": " "}, "must be a Ray address"),
        ({"workers": 0}, "workers"),
        ({"retries": -1}, "retries"),
    ],
)
def test_bad_backends_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Backend(**kwargs)


def test_without_ray_the_backend_says_how_to_install_it(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    with pytest.raises(RuntimeError, match=r'pip install -e "\.\[ray\]"'):
        import_ray()
    argv = ["evaluate", "--objects", "cylinder", "--backend", "ray", "--json", str(tmp_path / "a")]
    assert main(argv) == 2
    assert 'pip install -e ".[ray]"' in capsys.readouterr().err
    assert not (tmp_path / "a.partial.jsonl").exists()  # refused before any work


def test_an_unreachable_cluster_is_named_before_any_work(capsys, tmp_path):
    argv = ["evaluate", "--objects", "cylinder", "--backend", "ray", "--address", "127.0.0.1:9"]
    assert main([*argv, "--json", str(tmp_path / "a.json")]) == 2
    assert "cannot reach the Ray cluster at 127.0.0.1:9" in capsys.readouterr().err
    assert not (tmp_path / "a.json.partial.jsonl").exists()
