"""`semapp export` read back by independent readers.

nav2 map_server files are decoded with PyYAML and Pillow following nav2's
own rules (nav2_map_server/src/map_io.cpp, reimplemented below), ROS 1 bags
with the `rosbags` package. A grid with an asymmetric blob checks
orientation (the image's top row is the map's highest y), and every value
is compared exactly.

Run: SEMAPP=target/debug/semapp python -m pytest tests/ros
"""

import math
import os
import re
import shlex
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image
from rosbags.rosbag1 import Reader
from rosbags.typesys import Stores, get_typestore

ROOT = Path(__file__).resolve().parents[2]
SEMAPP = str(Path(os.environ.get("SEMAPP", ROOT / "target" / "debug" / "semapp")).resolve())
RES = 0.4
ORIGIN = (1.5, -2.0, 0.3)


def semapp(*args, cwd=None):
    if not Path(SEMAPP).exists():
        pytest.fail(f"{SEMAPP} not found: build it (cargo build -p semapp) or set SEMAPP")
    out = subprocess.run([SEMAPP, *map(str, args)], capture_output=True, text=True, cwd=cwd)
    assert out.returncode == 0, out.stderr
    return out


@pytest.fixture()
def blob(tmp_path):
    """10 x 7 cells: a strong blob near the top-left, a weak one bottom-right."""
    h, w = 7, 10
    rows, cols = np.mgrid[0:h, 0:w]
    g = 4.0 * np.exp(-((rows - 1) ** 2 + (cols - 2) ** 2) / 2.0)
    g += 1.0 * np.exp(-((rows - 5) ** 2 + (cols - 8) ** 2) / 1.5)
    g[g < 0.05] = 0.0
    g = (g / g.sum()).astype(np.float32)
    path = tmp_path / "blob.npy"
    np.save(path, g)
    return path, g


def graded(g, max_value=98):
    """The documented value of a prior cell (Rust's f64::round: half away from zero)."""
    x = max_value * np.minimum(1.0, g.astype(np.float64) / g.max())
    return np.floor(x + 0.5).astype(np.int64)


def nav2_load(yaml_path):
    """nav2 map_io's loadMapYaml + loadMapFromFile: (info, data bottom-up as [H, W])."""
    doc = yaml.safe_load(Path(yaml_path).read_text())
    image = Path(yaml_path).parent / doc["image"]
    img = Image.open(image)
    assert img.mode in ("L", "LA", "RGB", "RGBA"), img.mode
    rgb = np.asarray(img.convert("RGB"), dtype=np.float64)
    alpha = np.asarray(img.convert("RGBA"))[..., 3]
    shade = rgb.mean(axis=2) / 255.0
    occ = shade if doc["negate"] else 1.0 - shade
    mode = doc.get("mode", "trinary")
    free, occupied = doc["free_thresh"], doc["occupied_thresh"]
    if mode == "raw":
        v = np.round(shade * 255)
        cells = np.where((v >= 0) & (v <= 100), v, -1)
    elif mode == "scale":
        cells = np.rint((occ - free) / (occupied - free) * 100.0)
        cells = np.where(occ > occupied, 100, np.where(occ < free, 0, cells))
        cells = np.where(alpha != 255, -1, cells)
    else:
        cells = np.where(occ > occupied, 100, np.where(occ < free, 0, -1))
    # msg.data[width * (height - y - 1) + x] = cell: image row y is map row height-1-y.
    return doc, cells[::-1].astype(np.int64)


def world_of_cell(doc, row_from_bottom, col):
    x0, y0, _ = doc["origin"]
    r = doc["resolution"]
    return x0 + (col + 0.5) * r, y0 + (row_from_bottom + 0.5) * r


@pytest.mark.parametrize("mode", ["raw", "scale"])
def test_map_server_values_orientation_and_resolution(tmp_path, blob, mode):
    path, g = blob
    out = tmp_path / "out"
    semapp("export", "--format", "map-server", "--mode", mode, "--grid", path,
           "--resolution", RES, "--origin", ",".join(map(str, ORIGIN)), "--out", out)
    doc, cells = nav2_load(out / "blob.yaml")
    assert doc["mode"] == mode
    assert doc["resolution"] == pytest.approx(RES)
    assert doc["origin"] == pytest.approx(list(ORIGIN))
    want = graded(g)
    assert cells.shape == g.shape
    np.testing.assert_array_equal(cells[::-1], want)
    # The strong blob (grid row 1 of 7, top) lies near the highest y of the map.
    r, c = np.unravel_index(np.argmax(cells), cells.shape)
    assert (r, c) == (7 - 1 - 1, 2)
    x, y = world_of_cell(doc, r, c)
    assert y == pytest.approx(ORIGIN[1] + 5.5 * RES)
    assert x == pytest.approx(ORIGIN[0] + 2.5 * RES)
    assert cells.max() == 98 and cells.min() == 0


def test_speed_filter_mask_and_its_filter_info(tmp_path):
    speed = np.array([[0.0, 0.5, 1.33], [2.5, 0.001, 0.0]], dtype=np.float32)
    path = tmp_path / "walk_speed.npy"
    np.save(path, speed)
    out = tmp_path / "out"
    semapp("export", "--format", "speed-filter", "--grid", path, "--resolution", RES,
           "--speed-step", 0.05, "--out", out)
    doc, cells = nav2_load(out / "walk_speed.yaml")
    np.testing.assert_array_equal(cells[::-1], [[0, 10, 27], [50, 1, 0]])
    params = yaml.safe_load((out / "walk_speed_params.yaml").read_text())
    info = params["costmap_filter_info_server"]["ros__parameters"]
    assert info["type"] == 2
    assert info["base"] == 0.0 and info["multiplier"] == pytest.approx(0.05)
    assert info["mask_topic"] == params["filter_mask_server"]["ros__parameters"]["topic_name"]
    assert params["filter_mask_server"]["ros__parameters"]["yaml_filename"] == "walk_speed.yaml"
    # nav2's speed filter: limit = base + multiplier * value, value 0 = no limit.
    limits = info["base"] + info["multiplier"] * cells[::-1]
    assert limits[0, 2] == pytest.approx(1.35)


def test_lanes_filter_is_cheapest_where_people_walk(tmp_path, blob):
    path, g = blob
    out = tmp_path / "out"
    semapp("export", "--format", "lanes-filter", "--grid", path, "--resolution", RES,
           "--out", out, "--name", "lanes")
    doc, cells = nav2_load(out / "lanes.yaml")
    np.testing.assert_array_equal(cells[::-1], 98 - graded(g))
    params = yaml.safe_load((out / "lanes_params.yaml").read_text())
    assert params["costmap_filter_info_server"]["ros__parameters"]["type"] == 0


def test_rosbag_holds_latched_occupancy_grids(tmp_path, blob):
    path, g = blob
    speed = np.full(g.shape, 1.2, dtype=np.float32)
    speed_path = tmp_path / "blob_speed.npy"
    np.save(speed_path, speed)
    out = tmp_path / "out"
    semapp("export", "--format", "rosbag", "--grid", path, "--grid", speed_path,
           "--resolution", RES, "--origin", ",".join(map(str, ORIGIN)), "--out", out,
           "--name", "priors")
    store = get_typestore(Stores.ROS1_NOETIC)
    with Reader(out / "priors.bag") as reader:
        topics = {c.topic: c for c in reader.connections}
        assert set(topics) == {"/semapp/blob", "/semapp/blob_speed"}
        for c in reader.connections:
            assert c.msgtype == "nav_msgs/msg/OccupancyGrid"
            assert c.ext.latching == 1
        msgs = {c.topic: store.deserialize_ros1(raw, c.msgtype)
                for c, _, raw in reader.messages()}
    m = msgs["/semapp/blob"]
    assert m.header.frame_id == "map"
    assert (m.info.width, m.info.height) == (g.shape[1], g.shape[0])
    assert m.info.resolution == pytest.approx(RES)
    p, q = m.info.origin.position, m.info.origin.orientation
    assert (p.x, p.y, p.z) == pytest.approx((ORIGIN[0], ORIGIN[1], 0.0))
    assert (q.z, q.w) == pytest.approx((math.sin(ORIGIN[2] / 2), math.cos(ORIGIN[2] / 2)))
    data = np.asarray(m.data, dtype=np.int64).reshape(m.info.height, m.info.width)
    np.testing.assert_array_equal(data[::-1], graded(g))
    assert np.argmax(data) // m.info.width == 5
    speed_data = np.asarray(msgs["/semapp/blob_speed"].data)
    assert (speed_data == 98).all()


def test_readme_ros_example_runs(tmp_path):
    """The README's "Use it from ROS" commands, run as written (ROS itself aside)."""
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"<!-- ros-example:begin -->\s*```sh\n(.*?)```", readme, re.S)
    assert block, "README has no ros-example block"
    commands = [l.split("#")[0].strip() for l in block.group(1).splitlines()]
    commands = [c for c in commands if c.startswith("semapp ")]
    assert len(commands) >= 2
    for c in commands:
        semapp(*shlex.split(c)[1:], cwd=tmp_path)
    doc, cells = nav2_load(tmp_path / "ros" / "tiny_courtyard_occupancy.yaml")
    assert cells.max() == 98
    with Reader(tmp_path / "ros" / "tiny_courtyard.bag") as reader:
        assert {c.topic for c in reader.connections} >= {"/semapp/tiny_courtyard_occupancy"}
