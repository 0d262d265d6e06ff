"""The reference documentation in docs/ against what the code writes.

Every key of real manifests (the build pipeline on tiny synthetic nuScenes and DeepAccident roots, with the
options that add optional keys, and on a release with a skipped frame, as ``onebev-import dataset`` runs it) must
be named in
docs/shards.md, and every key of a checkpoint written by a one-epoch training run in docs/checkpoint.md, as a
dotted path in backquotes (``splits.<split>.shards[].sha256``). The pages' code examples run on those files.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import pytest
import shapely
import torch

from onebev_model.training import train
from onebev_model.training_config import resolve
from stitcher.build import BuildOptions, prepare_build, run_build
from stitcher.classes import DEEPACCIDENT_CAMERAS, NUSCENES_CAMERAS
from stitcher.formats.shards import read_manifest
from stitcher.sources.base import DataSource
from stitcher.sources.deepaccident import DeepAccidentSource
from stitcher.sources.nuscenes import NuScenesSource
from stitcher.sources.nuscenes_objects import ObjectLabels
from stitcher.sources.release import ReleaseSource
from stitcher.stitching.camera_subset import CameraSubset
from stitcher.stitching.geometry import CalibratedGeometry
from stitcher.synth.deepaccident import make_deepaccident
from stitcher.synth.nuscenes import make_nuscenes
from stitcher.synth.release import make_release
from tests.support import write_toy_shards

DOCS = Path(__file__).resolve().parents[1] / "docs"

# Keys chosen by the data (a split, a map location, a layer name): the docs write them as placeholders.
NAMED_CHILDREN = {
    "splits": "<split>",
    "source.map_repairs": "<location>",
    "source.map_repairs.<location>.repaired": "<layer>",
    "source.map_repairs.<location>.dropped": "<layer>",
}
# Checkpoint entries in torch's own formats (state dicts, tensors): documented as a whole, not key by key.
TORCH_OWNED = {"model", "optimizer", "scheduler", "scaler"}


def key_paths(value: Any, prefix: str = "", opaque: frozenset[str] = frozenset()) -> set[str]:
    """Dotted paths of every dict key in a nested value; list items as ``name[]``, ``opaque`` paths not entered."""
    paths: set[str] = set()
    if isinstance(value, dict):
        for key, child in value.items():
            path = f"{prefix}.{NAMED_CHILDREN.get(prefix, key)}" if prefix else str(key)
            paths.add(path)
            if path not in opaque:
                paths |= key_paths(child, path, opaque)
    elif isinstance(value, (list, tuple)):
        for item in value:
            paths |= key_paths(item, f"{prefix}[]", opaque)
    return paths


def undocumented(paths: set[str], page: str) -> list[str]:
    """The paths not written as `path` anywhere in docs/<page>."""
    named = set(re.findall(r"`([^`\n]+)`", (DOCS / page).read_text(encoding="utf-8")))
    return sorted(paths - named)


def python_block(page: str, heading: str) -> str:
    """The first python code block after ``heading`` in docs/<page>."""
    text = (DOCS / page).read_text(encoding="utf-8").split(heading, 1)[1]
    return re.search(r"```python\n(.*?)```", text, re.S)[1]


def build(source: DataSource, out: Path, splits: list[str] | None = None, **options: Any) -> Path:
    """Build ``source`` into ``out`` with one worker, as ``onebev-build`` / ``onebev-import dataset`` do."""
    run_build(prepare_build(source, out, options=BuildOptions(workers=1, **options), splits=splits))
    return out


def plant_invalid_polygon(root: Path) -> None:
    """Add a self-crossing drivable_area polygon to every map, so that the build reports a repair."""
    ring = list(shapely.Polygon([(0, 0), (20, 20), (20, 0), (0, 20)]).exterior.coords)[:-1]
    for path in (root / "maps" / "expansion").glob("*.json"):
        body = json.loads(path.read_text())
        body["node"] += [{"token": f"bowtie-node-{k}", "x": x, "y": y} for k, (x, y) in enumerate(ring)]
        body["polygon"].append({"token": "bowtie-polygon", "holes": [],
                                "exterior_node_tokens": [f"bowtie-node-{k}" for k in range(len(ring))]})
        body["drivable_area"].append({"token": "bowtie-record", "polygon_tokens": ["bowtie-polygon"]})
        path.write_text(json.dumps(body))


@pytest.fixture(scope="module")
def nuscenes_build(tmp_path_factory) -> Path:
    """One frame, every optional nuScenes key: objects, a camera subset, a sphere radius, a map repair."""
    base = tmp_path_factory.mktemp("docs-nuscenes")
    make_nuscenes(base / "root", scenes=1, frames_per_scene=1, image_size=(160, 90))
    plant_invalid_polygon(base / "root")
    front = CameraSubset.parse("CAM_FRONT", NUSCENES_CAMERAS)
    source = NuScenesSource(base / "root", "v1.0-mini", objects=ObjectLabels(min_visibility=2))
    return build(source, base / "out", ["mini_train"], geometry=CalibratedGeometry(math.inf), cameras=front)


@pytest.fixture(scope="module")
def manifests(nuscenes_build, tmp_path_factory) -> list[dict]:
    """The nuScenes build's manifest, a DeepAccident build's and a release import's with a skipped frame."""
    base = tmp_path_factory.mktemp("docs-others")
    make_deepaccident(base / "deepaccident", scenarios_per_split={"train": 1, "val": 0, "test": 0},
                      frames_per_scenario=1, image_size=(64, 36), bev_size=40)
    front = CameraSubset.parse("Camera_Front", DEEPACCIDENT_CAMERAS)
    build(DeepAccidentSource(base / "deepaccident", cameras=front), base / "da-out", ["train"], cameras=front)
    stems = make_release(base / "release", "nuscenes-360", {"train": 2})
    (base / "release" / "bev" / f"{stems['train'][0]}.h5").unlink()
    release = ReleaseSource(base / "release")
    build(release, base / "release-out", geometry=release.geometry, codec=release.codec, quality=release.quality,
          skip_bad=True)
    found = [read_manifest(out) for out in (nuscenes_build, base / "da-out", base / "release-out")]
    assert found[0]["source"]["map_repairs"] and found[2]["skipped"]  # the optional keys are there to check
    return found


@pytest.fixture(scope="module")
def checkpoint_path(tmp_path_factory) -> Path:
    """``last.pt`` of one epoch of ``tiny`` on two toy frames."""
    base = tmp_path_factory.mktemp("docs-run")
    toy = write_toy_shards(base / "toy", {"mini_train": 2})
    train(toy, base / "run", resolve("tiny", {"input_size": "32x256", "epochs": "1", "num_workers": "0",
                                              "eval_every": "0"}), device="cpu")
    return base / "run" / "last.pt"


def test_every_manifest_key_is_documented(manifests) -> None:
    paths = set().union(*(key_paths(manifest) for manifest in manifests))
    assert not undocumented(paths, "shards.md"), "manifest keys missing from docs/shards.md"


def test_every_checkpoint_key_is_documented(checkpoint_path) -> None:
    checkpoint = torch.load(checkpoint_path, map_location="cpu", weights_only=True)
    assert not undocumented(key_paths(checkpoint, opaque=frozenset(TORCH_OWNED)), "checkpoint.md"), \
        "checkpoint keys missing from docs/checkpoint.md"


def test_the_h5py_example_reads_a_frame(nuscenes_build, capsys) -> None:
    code = python_block("shards.md", "## Reading a frame with plain h5py")
    assert 'out, split = "nuscenes360", "val"' in code
    exec(code.replace('"nuscenes360", "val"', f'{str(nuscenes_build)!r}, "mini_train"'), {})
    assert "(600, 9600, 3) (8, 200, 200)" in capsys.readouterr().out


def test_the_checkpoint_example_rebuilds_the_network(checkpoint_path, capsys) -> None:
    code = python_block("checkpoint.md", "# The checkpoint format")
    assert '"runs/n360/best.pt"' in code
    namespace: dict[str, Any] = {}
    exec(code.replace('"runs/n360/best.pt"', repr(str(checkpoint_path))), namespace)
    assert not namespace["model"].training and "nuscenes-360" in capsys.readouterr().out


UNSHIPPED = re.compile(r"DESIGN\.md|STYLE\.md|shared folder|(?<![\w/.-])(shared|spec)/")
"""The project's own notes (design contracts, measured specs): not shipped, so nothing may point at them."""


def test_docs_refer_to_nothing_outside_the_repository() -> None:
    root = DOCS.parent
    for page in [root / "README.md", root / "CHANGELOG.md", *DOCS.glob("*.md")]:
        text = page.read_text(encoding="utf-8")
        assert not UNSHIPPED.search(text), page
        for target in re.findall(r"\]\(([^)#]+)", text):
            if not target.startswith(("http://", "https://")):
                assert (page.parent / target).exists(), f"{page}: broken link {target}"


def test_code_comments_refer_to_nothing_outside_the_repository() -> None:
    """Docstrings and comments point at docs/, which a user's clone has."""
    root = DOCS.parent
    for package in ("stitcher", "onebev_model", "cli", "bench", "tests"):
        for path in (root / package).rglob("*.py"):
            if path != Path(__file__).resolve():
                assert not UNSHIPPED.search(path.read_text(encoding="utf-8")), path


def test_every_test_the_docs_cite_exists() -> None:
    """A cited ``tests/<path>.py::test_name`` (the measured facts' evidence) names a file and a test that exist."""
    root = DOCS.parent
    pages = [root / "README.md", *DOCS.glob("*.md"), *(root / "tests" / "data").glob("*/README.md")]
    cited = {match for page in pages
             for match in re.findall(r"(tests/[\w/]+\.py)(?:::(\w+))?", page.read_text(encoding="utf-8"))}
    assert cited
    for path, test in cited:
        assert (root / path).is_file(), path
        assert not test or re.search(rf"^def {test}\(", (root / path).read_text(encoding="utf-8"), re.M), (path, test)
