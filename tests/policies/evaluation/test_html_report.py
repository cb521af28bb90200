"""``--html``: one self-contained page, opened in headless Chromium, screenshot checked."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np
import pytest
from PIL import Image

from policies.cli import main
from policies.evaluation.results import EpisodeResult

RUN = ["evaluate", "--objects", "cylinder", "--tactile", "oracle", "--policies", "scripted,random"]
RUN += ["--budgets", "1,2", "--episodes", "2", "--seed", "7", "--workers", "1"]
#: Chromium as the probe of this machine starts it: no sandbox as root, no network of its own.
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--hide-scrollbars",
]  # fmt: skip


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    folder = tmp_path_factory.mktemp("html")
    assert main([*RUN, "--html", str(folder / "r.html"), "--json", str(folder / "r.json")]) == 0
    return folder


def test_the_page_is_self_contained_and_pictures_each_cells_first_grasp(page):
    text = (page / "r.html").read_text()
    sources = re.findall(r'src="([^"]*)"', text)
    assert sources and all(source.startswith("data:image/png;base64,") for source in sources)
    assert not re.search(r"(href|src)=\"(https?:)?//", text) and "<link" not in text
    assert "Table IV" in text and "<table>" in text and "The full config" in text
    episodes = json.loads((page / "r.json").read_text())["episodes"]
    pictured = [e for e in episodes if e["thumbnail_png"]]
    # One per cell (policy × budget), the first grasp (seed 7) only; the rest not pictured.
    assert sorted((e["policy"], e["budget"]) for e in pictured) == [
        ("random", 1), ("random", 2), ("scripted", 1), ("scripted", 2),
    ]  # fmt: skip
    assert {e["seed"] for e in pictured} == {7}
    assert text.count('class="card"') == 4


def test_pictures_leave_the_results_unchanged(page, tmp_path):
    plain = tmp_path / "plain.json"
    assert main([*RUN, "--json", str(plain)]) == 0

    def figures(path):
        episodes = json.loads(path.read_text())["episodes"]
        return [EpisodeResult.from_json(episode).figures() for episode in episodes]

    assert figures(plain) == figures(page / "r.json")


def test_every_episode_can_be_pictured(tmp_path):
    out = tmp_path / "all.html"
    assert main([*RUN, "--html", str(out), "--html-pictures", "all"]) == 0
    # Two policies x two budgets x two grasps, each pictured.
    assert out.read_text().count('class="card"') == 8


def test_report_writes_the_page_from_results_files(page, capsys):
    out = page / "again.html"
    assert main(["report", str(page / "r.json"), "--html", str(out)]) == 0
    assert out.read_text().count('class="card"') == 4


def _chromium(*args: str, tmp_path) -> subprocess.CompletedProcess:
    binary = shutil.which("chromium") or shutil.which("chromium-browser")
    if binary is None:
        pytest.skip("headless Chromium is not installed (.ci/run installs Debian's chromium)")
    profile = ["--user-data-dir=" + str(tmp_path / f"profile{len(list(tmp_path.iterdir()))}")]
    return subprocess.run(
        [binary, *CHROMIUM_FLAGS, *profile, *args], capture_output=True, text=True, timeout=120
    )


def test_the_page_opens_in_headless_chromium_without_errors(page, tmp_path):
    url = (page / "r.html").resolve().as_uri()
    dom = _chromium("--virtual-time-budget=10000", "--dump-dom", url, tmp_path=tmp_path)
    body = re.search(r"<body([^>]*)>", dom.stdout)
    assert body is not None, dom.stderr[-2000:]
    attributes = dict(re.findall(r'data-(\w+)="([^"]*)"', body.group(1)))
    assert attributes.get("ready") == "1" and "error" not in attributes
    assert int(attributes["images"]) >= 8 and attributes["loaded"] == attributes["images"]
    shot = tmp_path / "shot.png"
    _chromium("--window-size=1280,2400", f"--screenshot={shot}", url, tmp_path=tmp_path)
    pixels = np.asarray(Image.open(shot).convert("RGB"), dtype=float)
    assert pixels.shape[:2] == (2400, 1280)
    # Not blank: plots, pictures and text cover a good part of the page, in many colours.
    assert (pixels.min(axis=2) < 200).mean() > 0.05 and pixels.std() > 20
    assert len(np.unique(pixels.reshape(-1, 3)[::97], axis=0)) > 200
