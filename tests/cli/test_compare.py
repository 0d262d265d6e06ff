"""``onebev-compare`` on two builds of one synthetic nuScenes root, and on a build against its own release.

The release is written here from the build's shards in the authors' layout (panoramas named by
timestamp), so the two sets share no frame id and must be paired by timestamp.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import pytest
from click.testing import CliRunner

from cli.build import main as build_main
from cli.compare import main
from cli.import_ import main as import_main
from stitcher.formats.shards import ShardReader, manifest_shards, read_manifest
from stitcher.sources.release import LAYOUTS
from stitcher.synth.nuscenes import make_nuscenes
from stitcher.synth.release import make_release, write_release_labels
from tests.support import assert_fails_naming


def build(root: Path, out: Path, *extra: str) -> Path:
    result = CliRunner().invoke(build_main, ["nuscenes", "--root", str(root), "--version", "v1.0-trainval",
                                             "--out", str(out), "--workers", "1", *extra], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def builds(tmp_path_factory) -> tuple[Path, Path]:
    """(paper build, calibrated build of only the first frame of each split) of one synthetic root."""
    base = tmp_path_factory.mktemp("compare")
    make_nuscenes(base / "root", version="v1.0-trainval", scenes=2, frames_per_scene=2, image_size=(320, 180))
    return (build(base / "root", base / "paper", "--geometry", "paper"),
            build(base / "root", base / "calibrated", "--geometry", "calibrated", "--limit", "1"))


def compare(*args: str):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def test_two_geometries_give_a_table_json_and_plot(builds, tmp_path):
    paper, calibrated = builds
    report, plot = tmp_path / "compare.json", tmp_path / "psnr.png"
    result = compare(paper, calibrated, "--json", report, "--plot", plot)
    assert result.exit_code == 0, result.output
    assert "PSNR median" in result.output and "label IoU" in result.output and "worst frames" in result.output
    content = json.loads(report.read_text())
    assert content["paired_by"] == "timestamp" and set(content["splits"]) == {"train", "val"}
    for split in content["splits"].values():
        assert (split["frames_a"], split["frames_b"], split["paired"]) == (2, 1, 1)
        assert len(split["only_in_a"]) == 1 and split["only_in_b"] == []
        psnr = split["psnr_db"]["median"]
        assert psnr is not None and 5 < psnr < 60  # the geometries differ, the pictures are alike
        # Labels do not depend on the stitching geometry.
        assert all(iou in (None, 1.0) for iou in split["label_iou"].values())
    picture = cv2.imread(str(plot))
    assert picture is not None and picture.shape[0] > 200 and picture.shape[1] > 600


def release_of(out: Path, root: Path) -> Path:
    """The shard set ``out`` rewritten in the authors' release layout (panoramas named by timestamp)."""
    layout = LAYOUTS["nuscenes-360"]
    manifest = read_manifest(out)
    for split in manifest["splits"]:
        infos = []
        for path in manifest_shards(manifest, out, split):
            with ShardReader(path) as shard:
                for i in range(len(shard)):
                    stem = str(shard.timestamp(i))
                    (root / split).mkdir(parents=True, exist_ok=True)
                    (root / split / f"{stem}.jpg").write_bytes(shard.pano_bytes(i))
                    write_release_labels(root / "bev" / f"{stem}.h5", shard.bev(i).astype("int64"))
                    infos.append({"img_path": f"{split}/{stem}.jpg", "frame_name": stem, "bev_path": f"bev/{stem}.h5"})
        info = {"data_list": infos, "metainfo": {"map_classes": list(layout.classes)}}
        (root / layout.info_name(split)).write_bytes(pickle.dumps(info, protocol=2))
    return root


def test_a_build_and_its_release_pair_by_timestamp_and_agree(builds, tmp_path):
    paper, _ = builds
    imported = tmp_path / "imported"
    result = CliRunner().invoke(import_main, ["dataset", "--root", str(release_of(paper, tmp_path / "release")),
                                              "--out", str(imported), "--workers", "1"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    report = tmp_path / "compare.json"
    result = compare(paper, imported, "--split", "val", "--json", report)
    assert result.exit_code == 0, result.output
    split = json.loads(report.read_text())["splits"]["val"]
    assert split["paired"] == split["frames_a"] == split["frames_b"] == 2
    assert split["psnr_db"]["identical"] == 2 and split["psnr_db"]["median"] is None
    assert [f["a"] for f in split["frames"]] != [f["b"] for f in split["frames"]]  # tokens against timestamps
    assert all(iou in (None, 1.0) for iou in split["label_iou"].values())
    assert "identical" in result.output


def test_sets_of_other_datasets_or_unknown_splits_are_refused(builds, tmp_path):
    paper, calibrated = builds
    make_release(tmp_path / "release", "deepaccident-360", {"val": 1})
    other = tmp_path / "deepaccident"
    result = CliRunner().invoke(import_main, ["dataset", "--root", str(tmp_path / "release"), "--out", str(other),
                                              "--workers", "1"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    assert_fails_naming(compare(paper, other), "only one dataset can be compared")
    assert_fails_naming(compare(paper, calibrated, "--split", "mini_val"), "--split mini_val")
    assert_fails_naming(compare(paper, tmp_path), "manifest")
