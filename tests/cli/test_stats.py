"""``onebev-stats``: class ratios against an independent count on hand-made shards and raw DeepAccident
images, its JSON schema and tables, its plot, and clear errors for bad input (the library's own laws:
tests/stitcher/reports/test_stats.py)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from click.testing import CliRunner, Result

from cli.stats import main as stats_main
from stitcher.classes import CARLA_TAGS, NUSCENES_CLASSES
from stitcher.errors import DataError
from stitcher.formats.shards import shard_relpath
from stitcher.reports.preview import ratio_chart_size_px
from stitcher.reports.stats import raw_deepaccident_stats
from tests.support import DATASET, HAND_MADE_STATS, write_shard_set


def independent_ratios(frames: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The paper's definitions, frame by frame and class by class."""
    per_class = [[int(np.sum(f[c] != 0)) for f in frames] for c in range(len(NUSCENES_CLASSES))]
    total = sum(sum(p) for p in per_class)
    pixel = np.array([sum(p) / total for p in per_class])
    presence = np.array([sum(n >= 2 for n in p) / len(frames) for p in per_class])
    return pixel, presence


@pytest.fixture(scope="module")
def shard_set(tmp_path_factory) -> Path:
    return write_shard_set(tmp_path_factory.mktemp("shards"), HAND_MADE_STATS)


def run(*args: object) -> Result:
    return CliRunner().invoke(stats_main, [str(a) for a in args])


def test_json_ratios_equal_an_independent_count(shard_set):
    result = run(shard_set, "--json")
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert set(doc) >= {"classes", "pixel_ratio", "presence_ratio", "splits"}
    assert doc["classes"] == list(NUSCENES_CLASSES)
    assert list(doc["pixel_ratio"]) == list(doc["presence_ratio"]) == list(NUSCENES_CLASSES)
    assert doc["splits"] == {"train": {"frames": 3, "scenes": 1}, "val": {"frames": 2, "scenes": 1}}
    pixel, presence = independent_ratios(HAND_MADE_STATS["train"] + HAND_MADE_STATS["val"])
    np.testing.assert_allclose([doc["pixel_ratio"][c] for c in NUSCENES_CLASSES], pixel, rtol=1e-12)
    np.testing.assert_allclose([doc["presence_ratio"][c] for c in NUSCENES_CLASSES], presence, rtol=1e-12)


def test_split_option_counts_only_that_split(shard_set):
    doc = json.loads(run(shard_set, "--split", "val", "--json").stdout)
    pixel, presence = independent_ratios(HAND_MADE_STATS["val"])
    assert doc["splits"] == {"val": {"frames": 2, "scenes": 1}}
    np.testing.assert_allclose(list(doc["pixel_ratio"].values()), pixel, rtol=1e-12)
    np.testing.assert_allclose(list(doc["presence_ratio"].values()), presence, rtol=1e-12)


def test_tables_show_percentages_and_the_dataset_table(shard_set):
    result = run(shard_set)
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    pixel, presence = independent_ratios(HAND_MADE_STATS["train"] + HAND_MADE_STATS["val"])
    for c, name in enumerate(NUSCENES_CLASSES):
        row = next(line.split() for line in lines if line.startswith(name + " "))
        assert float(row[1]) == pytest.approx(100 * pixel[c], abs=1e-3)
        assert float(row[2]) == pytest.approx(100 * presence[c], abs=1e-2)
    table = {tuple(line.split()[:2]): line.split()[2:] for line in lines if line.startswith(DATASET + " ")}
    assert table[(DATASET, "train")] == ["1", "3", "6"]
    assert table[(DATASET, "val")] == ["1", "2", "6"]
    assert table[(DATASET, "total")] == ["2", "5", "6"]


def test_plot_is_a_png_of_the_documented_size(shard_set, tmp_path):
    plot = tmp_path / "ratios.png"
    result = run(shard_set, "--plot", plot, "--json")
    assert result.exit_code == 0, result.output
    json.loads(result.stdout)  # the plot notice goes to stderr, stdout stays pure JSON
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = cv2.imread(str(plot))
    assert image.shape[:2] == ratio_chart_size_px(len(NUSCENES_CLASSES))[::-1]
    assert not list(tmp_path.glob("*.tmp*"))


def one_line_error(result, *needles: str) -> None:
    assert result.exit_code != 0
    message = result.output.strip()
    assert message.startswith("Error: ") and "\n" not in message and "Traceback" not in message
    for needle in needles:
        assert needle in message


def test_truncated_shard_is_a_clear_error(tmp_path):
    out = write_shard_set(tmp_path / "set", HAND_MADE_STATS)
    shard = out / shard_relpath("train", 1)
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    one_line_error(run(out), str(shard))


def test_foreign_hdf5_is_a_clear_error(tmp_path):
    out = write_shard_set(tmp_path / "set", HAND_MADE_STATS)
    shard = out / shard_relpath("val", 0)
    shard.unlink()
    with h5py.File(shard, "w") as f:
        f["images"] = np.zeros((2, 3), np.uint8)
    one_line_error(run(out), str(shard), "not a onebev shard")


def test_shard_shorter_than_its_manifest_entry_is_an_error(tmp_path):
    out = write_shard_set(tmp_path / "set", HAND_MADE_STATS)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["splits"]["val"]["shards"][0]["frames"] = 3
    manifest["splits"]["val"]["frames"] = 3
    (out / "manifest.json").write_text(json.dumps(manifest))
    one_line_error(run(out), shard_relpath("val", 0), "holds 2 frames", "lists 3")


def test_missing_manifest_and_unknown_split_are_errors(shard_set, tmp_path):
    one_line_error(run(tmp_path), "manifest.json")
    one_line_error(run(shard_set, "--split", "mini_val"), "mini_val", "train, val")


# ---- raw DeepAccident ------------------------------------------------------------------------------

SCENARIO_TYPE, SCENARIO = "type1_subtype1_accident", "Town03_type001_subtype0001_scenario00024"


def write_raw_tree(root: Path, images: list[np.ndarray]) -> Path:
    """A DeepAccident root with one train scenario whose ego vehicle has these BEV images (and the
    label files that make them frames)."""
    folder, labels = (root / SCENARIO_TYPE / "ego_vehicle" / name / SCENARIO for name in ("BEV_instance_camera", "label"))
    folder.mkdir(parents=True)
    labels.mkdir(parents=True)
    for k, image in enumerate(images, start=1):
        np.savez_compressed(folder / f"{SCENARIO}_{k:03d}.npz", data=image)
        (labels / f"{SCENARIO}_{k:03d}.txt").write_text("0.0 0.0\n")
    (root / "train.txt").write_text(f"{SCENARIO_TYPE} {SCENARIO}\n")
    return folder


def raw_image(tags: np.ndarray, channels: int = 3) -> np.ndarray:
    """A (H, W, channels) BEV_instance_camera image: tag in channel 2, noise as instance ids."""
    image = np.random.default_rng(int(tags.sum())).integers(0, 256, (*tags.shape, channels), dtype=np.uint8)
    image[:, :, 2] = tags
    return image


def raw_tags() -> list[np.ndarray]:
    first = np.full((30, 30), 7, np.uint8)  # road
    first[:5] = 1  # building
    first[10, :2] = 12  # traffic_sign: exactly 2 pixels, present
    first[20, 3] = 13  # sky: exactly 1 pixel, not present
    second = np.full((30, 30), 9, np.uint8)  # vegetation
    second[0, :22] = np.arange(22)  # one pixel of every tag but terrain
    return [first, second]


def test_raw_deepaccident_ratios_over_all_23_tags(tmp_path):
    tags = raw_tags()
    write_raw_tree(tmp_path, [raw_image(tags[0]), raw_image(tags[1], channels=4)])
    result = run("--raw", "deepaccident", tmp_path, "--split", "train", "--json")
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["classes"] == list(CARLA_TAGS)
    assert doc["splits"] == {"train": {"frames": 2, "scenes": 1}}
    per_tag = np.array([[int(np.sum(t == tag)) for t in tags] for tag in range(len(CARLA_TAGS))])
    pixel = per_tag.sum(axis=1) / per_tag.sum()
    presence = (per_tag >= 2).mean(axis=1)
    np.testing.assert_allclose([doc["pixel_ratio"][t] for t in CARLA_TAGS], pixel, rtol=1e-12)
    np.testing.assert_allclose([doc["presence_ratio"][t] for t in CARLA_TAGS], presence, rtol=1e-12)
    assert doc["presence_ratio"]["traffic_sign"] == 0.5 and doc["presence_ratio"]["sky"] == 0
    assert doc["pixel_ratio"]["terrain"] == 0
    in_two_processes = run("--raw", "deepaccident", tmp_path, "--split", "train", "--json", "--workers", "2")
    assert json.loads(in_two_processes.stdout) == doc


def test_raw_plot_has_one_bar_pair_per_tag(tmp_path):
    write_raw_tree(tmp_path / "root", [raw_image(t) for t in raw_tags()])
    plot = tmp_path / "raw.png"
    assert run("--raw", "deepaccident", tmp_path / "root", "--split", "train", "--plot", plot).exit_code == 0
    assert cv2.imread(str(plot)).shape[:2] == ratio_chart_size_px(len(CARLA_TAGS))[::-1]


def test_raw_errors_name_the_file(tmp_path):
    folder = write_raw_tree(tmp_path, [raw_image(t) for t in raw_tags()])
    one_line_error(run("--raw", "deepaccident", tmp_path), str(tmp_path / "val.txt"))  # all = train + val
    bad = raw_tags()[0]
    bad[0, 0] = 25  # a tag of CARLA >= 0.9.14's numbering
    np.savez(folder / f"{SCENARIO}_003.npz", data=raw_image(bad))
    (folder.parents[1] / "label" / SCENARIO / f"{SCENARIO}_003.txt").write_text("0.0 0.0\n")
    with pytest.raises(DataError, match=r"_003\.npz.*\[25\]"):
        raw_deepaccident_stats(tmp_path, "train")
    npz = folder / f"{SCENARIO}_003.npz"
    for broken in (npz.read_bytes()[:300], b"not a zip file"):  # a truncated zip, then no zip at all
        npz.write_bytes(broken)
        one_line_error(run("--raw", "deepaccident", tmp_path, "--split", "train"), npz.name)
