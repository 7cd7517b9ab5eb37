"""The `semapp` Python package against the `semapp` command line.

The built-in example scene (`semapp example`) is imported, scored, turned
into ground truth and predicted both ways; the numbers must agree exactly.

Run: SEMAPP=target/debug/semapp python -m pytest python/tests
(with the package installed, or its extension beside python/semapp).
"""

import json
import os
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

import semapp

ROOT = Path(__file__).resolve().parents[2]
SEMAPP = str(Path(os.environ.get("SEMAPP", ROOT / "target" / "debug" / "semapp")).resolve())
EXAMPLE_M_PER_PX = 0.1


def cli(*args, cwd=None):
    out = subprocess.run([SEMAPP, *map(str, args)], capture_output=True, text=True, cwd=cwd)
    assert out.returncode == 0, out.stderr
    return out.stdout


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    d = tmp_path_factory.mktemp("example")
    cli("example", "--out", d)
    return d


def test_scene_arrays_and_uniform_score_match_the_cli(example):
    scene = semapp.read_scene(example / "dataset" / "tiny-courtyard")
    assert (scene.name, scene.width, scene.height) == ("tiny-courtyard", 100, 75)
    assert scene.semantics.shape == (len(scene.classes), 75, 100)
    assert scene.semantics.dtype == np.float32
    assert scene.occupancy.sum() == pytest.approx(1.0, abs=1e-5)
    # The arrays are the files' contents.
    np.testing.assert_array_equal(scene.occupancy, np.load(example / "dataset/tiny-courtyard/occupancy.npy"))
    got = semapp.score(scene.occupancy, semapp.uniform(scene), scene.cell_m)
    want = json.loads(cli("score", example / "dataset", "--scene", "tiny-courtyard", "--uniform", "--json"))
    for k in ["kl", "reverse_kl", "paper_emd", "spatial_emd_m"]:
        assert got[k] == pytest.approx(want[k], rel=1e-12), k
    assert semapp.kl(scene.occupancy, semapp.uniform(scene)) == pytest.approx(got["kl"], rel=1e-12)
    assert semapp.kl(scene.occupancy, scene.occupancy) == pytest.approx(0.0, abs=1e-9)
    # Any float dtype and layout is accepted.
    assert semapp.kl(scene.occupancy.astype(np.float64).T.copy().T, semapp.uniform(scene)) == pytest.approx(
        got["kl"], rel=1e-6)


def test_import_and_ground_truth_reproduce_the_cli_dataset(example):
    inp = example / "input"
    scene = semapp.import_map(inp / "tiny_colors.png", EXAMPLE_M_PER_PX, "again",
                              classes=str(inp / "labelmap.txt"), shades=inp / "tiny_shades.png",
                              tracks=inp / "tracks.csv")
    stored = semapp.read_scene(example / "dataset" / "tiny-courtyard")
    np.testing.assert_array_equal(scene.semantics, stored.semantics)
    np.testing.assert_array_equal(scene.occupancy, stored.occupancy)
    tracks = np.loadtxt(inp / "tracks.csv", delimiter=",", skiprows=1)
    gt = semapp.ground_truth(tracks, scene.width, scene.height, scene.cell_m)
    assert gt["track_count"] == 40
    for k in ["occupancy", "dwell", "stops", "speed"]:
        np.testing.assert_array_equal(gt[k], getattr(stored, k), err_msg=k)
    # Written back, it is a dataset scene the CLI reads.
    scene.write(example / "more")
    assert "again" in cli("inspect", example / "more")
    with pytest.raises(semapp.SemappError, match="again"):
        scene.write(example / "more")


def test_predictions_equal_the_cli_and_accept_numpy_semantics(example, tmp_path):
    data = example / "dataset"
    run = tmp_path / "run"
    cli("train", "--data", data, "--model", "semapp2", "--val", "0", "--epochs", "1",
        "--crops-per-scene", "2", "--crop-size", "32", "--patch", "8", "--val-crops", "1", "--out", run)
    cli("predict", "--run", run, "--data", data, "--scene", "tiny-courtyard", "--tta", "--out", tmp_path / "pred")
    want = np.load(tmp_path / "pred" / "tiny-courtyard_occupancy.npy")
    p = semapp.Predictor(run, tta=True)
    assert p.targets == ["occupancy"]
    scene = semapp.read_scene(data / "tiny-courtyard")
    got = p.predict(scene)["occupancy"]
    np.testing.assert_array_equal(got, want)
    bare = semapp.scene_from_arrays(scene.semantics, scene.cell_m)
    np.testing.assert_array_equal(p.predict(bare)["occupancy"], want)
    with pytest.raises(semapp.SemappError, match="channels"):
        semapp.scene_from_arrays(scene.semantics[:5], scene.cell_m)


def test_baselines_and_errors(example):
    scene = semapp.read_scene(example / "dataset" / "tiny-courtyard")
    plain, routes = semapp.log_linear([scene], scene), semapp.log_linear([scene], scene, routes=True)
    for q in [semapp.class_prior([scene], scene), plain, routes]:
        assert q.shape == (75, 100) and q.sum() == pytest.approx(1.0, abs=1e-4)
    assert np.abs(routes - plain).max() > 0, "the route feature changes the fit"
    with pytest.raises(semapp.SemappError, match="3 x 2 cells"):
        semapp.kl(np.ones((2, 3)), np.ones((3, 3)))
    with pytest.raises(semapp.SemappError, match="scene.toml"):
        semapp.read_scene(example / "nowhere")
    with pytest.raises(semapp.SemappError, match="euclidean"):
        semapp.spatial_emd(scene.occupancy, scene.occupancy, 0.4, ground="chebyshev")
    with pytest.raises(semapp.SemappError, match="target"):
        semapp.class_prior([scene], scene, target="crowds")


def test_readme_python_example_runs(example, tmp_path):
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"<!-- python-example:begin -->\s*```python\n(.*?)```", readme, re.S)
    assert block, "README has no python-example block"
    os.symlink(example, tmp_path / "ex")
    cwd = os.getcwd()
    try:
        os.chdir(tmp_path)
        exec(compile(block.group(1), "README.md", "exec"), {})
    finally:
        os.chdir(cwd)
