"""Builders and checks shared by several test modules (no test module imports another).

Toy shard sets (the real shard format), hand-made nuScenes-360 shard sets, random selective-scan inputs,
an independent box rasteriser for nuScenes objects, the one-line CLI failure check, the bounds within
which our stitch reproduces the authors' panorama of the genuine frame (scene-0061), and a lookup table's
stitch written plainly (:func:`reference_stitch`) that the library's kernels must equal bit for bit; a
small real build of synthetic nuScenes data, the damage a bad disk or copy does to shard files, small
tmpfs file systems to fill up or make read-only, and the OneBEV authors' mmengine checkpoints built from our
networks.

Reference bounds, measured (OpenCV 4.11, paper geometry): lossless (in memory or ``--codec png``) 53.0 dB
PSNR with 738 of 5,760,000 pixels off by more than 5 grey levels in some channel; the default JPEG q95 path
46.6 dB with 15,126 such pixels. The bounds sit just below, so a regression of a fraction of a dB fails.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import subprocess
import sys
import types
from collections import OrderedDict
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch
from nuscenes.utils.data_classes import Box
from pyquaternion import Quaternion

from onebev_model import OneBEV, build_model
from stitcher.build import BuildOptions, prepare_build, run_build
from stitcher.classes import NUSCENES_CLASSES
from stitcher.formats.shards import (ShardWriter, make_manifest, manifest_shards, read_manifest, shard_relpath,
                                     write_manifest)
from stitcher.sources.nuscenes import NuScenesSource
from stitcher.stitching.lut import LookupTable
from stitcher.stitching.panorama import column_azimuth
from stitcher.stitching.remap import SUBPIXEL, WEIGHT_ONE
from stitcher.synth.nuscenes import make_nuscenes
from stitcher.synth.procedural_shards import write_procedural_shards


def assert_fails_naming(result, culprit: str, out: Path | None = None) -> None:
    """A CLI run failed with one ``Error:`` line naming ``culprit`` and left no half-written output in ``out``."""
    assert result.exit_code != 0
    message = [line for line in result.output.splitlines() if line.startswith("Error:")]
    assert len(message) == 1 and culprit in message[0], result.output
    if out is not None:
        assert not (out / "manifest.json").exists()
        assert [p for p in out.rglob("*.h5*") if p.suffix != ".h5"] == []


# codec -> (minimum PSNR in dB, most pixels with a channel off by more than 5 grey levels)
BOUNDS = {"png": (52.0, 1_000), "jpeg": (46.0, 18_000)}


def assert_reproduces_reference(ours: np.ndarray, reference: np.ndarray, codec: str) -> None:
    """``ours`` (H, W, 3) matches the authors' panorama within the bounds measured for ``codec``."""
    min_psnr, max_off = BOUNDS[codec]
    assert ours.shape == reference.shape == (600, 9600, 3)
    error = np.abs(ours.astype(np.int16) - reference.astype(np.int16))
    psnr = 10 * np.log10(255.0**2 / max(np.mean(error.astype(np.float64) ** 2), 1e-12))
    off = int((error > 5).any(axis=2).sum())
    assert psnr >= min_psnr and off <= max_off, f"{codec}: {psnr:.2f} dB, {off} pixels off by more than 5"


# Toy shard sets: every class a quadrant of the BEV and the matching quarter of the panorama.
BEV = 200


def bev_azimuth(size: int = BEV) -> np.ndarray:
    """Azimuth in radians [0, 2 pi) of every BEV cell centre, clockwise from forward ([i, j] = [x, y])."""
    centre = (size - 1) / 2
    x, y = np.meshgrid(np.arange(size) - centre, np.arange(size) - centre, indexing="ij")
    return np.mod(np.arctan2(x, y), 2 * np.pi)


def toy_frame(rng: np.random.Generator, pano_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """One (H, W, 3) BGR panorama and its (6, 200, 200) uint8 label."""
    height, width = pano_size
    cell_quadrant = (bev_azimuth() // (np.pi / 2)).astype(int)
    column_quadrant = (np.mod(column_azimuth(np.arange(width), width), 2 * np.pi) // (np.pi / 2)).astype(int)
    pano = np.full((height, width, 3), 60, dtype=np.uint8)
    bev = np.zeros((len(NUSCENES_CLASSES), BEV, BEV), dtype=np.uint8)
    band = height // len(NUSCENES_CLASSES)
    for c in range(len(NUSCENES_CLASSES)):
        if rng.random() < 0.6:
            quadrant = int(rng.integers(4))
            bev[c] = cell_quadrant == quadrant
            pano[c * band:(c + 1) * band, column_quadrant == quadrant] = (40 * c, 255, 200)
    return pano, bev


def write_toy_shards(out_dir: Path, frames: dict[str, int], pano_size: tuple[int, int] = (48, 768),
                     shard_size: int = 4, seed: int = 0) -> Path:
    """Write a complete shard folder (shards + manifest) of toy frames; returns ``out_dir``."""
    return write_procedural_shards(out_dir, frames, dataset="nuscenes-360", classes=NUSCENES_CLASSES,
                                   pano_size=pano_size, bev_size=(BEV, BEV), shard_frames=shard_size, seed=seed,
                                   frame=lambda rng: toy_frame(rng, pano_size))


# Hand-made nuScenes-360 shard sets.
DATASET = "nuscenes-360"
PANO = cv2.imencode(".jpg", np.full((8, 128, 3), 90, np.uint8))[1].tobytes()


def write_shard_set(out: Path, frames: dict[str, list[np.ndarray]], *, shard_frames: int = 2,
                    pano: bytes = PANO) -> Path:
    """A nuScenes-360 shard set of the given (6, S, S) labels per split (one scene each), written by the
    real shard writer, ``shard_frames`` frames per shard."""
    splits = {}
    for split, labels in frames.items():
        shards = []
        for index, start in enumerate(range(0, len(labels), shard_frames)):
            rel = shard_relpath(split, index)
            part = labels[start:start + shard_frames]
            with ShardWriter(out / rel, dataset=DATASET, split=split, classes=NUSCENES_CLASSES,
                             bev_size=part[0].shape[1:]) as writer:
                for k, bev in enumerate(part, start=start):
                    writer.append(pano=pano, bev=bev, frame_id=f"{split}-{k}", scene=f"{split}-scene",
                                  timestamp=k)
                shards.append({"file": rel, "frames": len(part), "sha256": writer.commit()})
        splits[split] = {"frames": len(labels), "scenes": 1, "shards": shards}
    side = frames[next(iter(frames))][0].shape[1]
    write_manifest(out, make_manifest(
        dataset=DATASET, classes=NUSCENES_CLASSES, splits=splits, skipped=[], source={"test": "hand-made"},
        panorama={"height": 8, "width": 128, "codec": "jpeg", "quality": 95, "geometry": "paper"},
        bev={"size": [side, side], "resolution_m": 100 / side, "range_m": [-50, 50, -50, 50]}))
    return out


# Random selective-scan inputs.
ARG_NAMES = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")


def make_inputs(
    batch: int = 2,
    dim: int = 6,
    groups: int = 2,
    n_state: int = 4,
    length: int = 37,
    *,
    extras: bool = True,
    softplus: bool = False,
    delta_scale: float = 1.0,
    dtype: torch.dtype = torch.float64,
    seed: int = 0,
) -> dict[str, torch.Tensor | None]:
    """Random scan inputs requiring grad; A = -exp(A_logs) as in VMamba; extras = D, z and delta_bias.

    Inside the scan's domain: delta + delta_bias is a step length >= 0 once through the optional softplus,
    so for a scan without ``softplus`` both are drawn non-negative.
    """
    gen = torch.Generator().manual_seed(seed)

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen, dtype=torch.float64)

    def step(*shape: int) -> torch.Tensor:
        values = rand(*shape)
        return values if softplus else values.abs()

    tensors = {
        "u": rand(batch, dim, length),
        "delta": step(batch, dim, length) * delta_scale,
        "A": -torch.exp(rand(dim, n_state)),
        "B": rand(batch, groups, n_state, length),
        "C": rand(batch, groups, n_state, length),
        "D": rand(dim) if extras else None,
        "z": rand(batch, dim, length) if extras else None,
        "delta_bias": step(dim) if extras else None,
    }
    return {k: None if v is None else v.to(dtype).requires_grad_() for k, v in tensors.items()}


def scan_and_grads(fn, inputs: dict, seed: int = 1, **kwargs) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Output and the gradients of <y, w> (w random) with respect to every given tensor."""
    y = fn(**inputs, **kwargs)
    weight = torch.randn(y.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64).to(y.dtype)
    given_names = [k for k in ARG_NAMES if inputs[k] is not None]
    grads = torch.autograd.grad(y, [inputs[k] for k in given_names], weight)
    return y, dict(zip(given_names, grads))


# The LIDAR_TOP pose of the genuine scene-0061 key frame (its calibrated_sensor and ego_pose records), rounded:
# lidar x yaw ~160 deg.
LIDAR_XYZ = (411.3, 1180.9, 1.84)
LIDAR_YAW_DEG = 159.9


def lidar_pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    """A level lidar -> global transform: x-axis at ``yaw_deg``, z up."""
    pose = np.eye(4)
    pose[:3, :3] = Quaternion(axis=[0, 0, 1], degrees=yaw_deg).rotation_matrix
    pose[:3, 3] = (x, y, LIDAR_XYZ[2])
    return pose


def levelled(pose: np.ndarray) -> np.ndarray:
    """The pose with roll and pitch dropped, its x-axis keeping its yaw: the BEV grid ignores the lidar's tilt."""
    yaw = math.degrees(math.atan2(pose[1, 0], pose[0, 0]))
    return lidar_pose(pose[0, 3], pose[1, 3], yaw)


def independent_mask(records: list[dict], pose: np.ndarray, prefix: str) -> tuple[np.ndarray, np.ndarray]:
    """(cells Lift-Splat-Shoot's ``get_binimg`` sets for a class's boxes, cells a rounding tie could flip).

    Written from LSS's rule, not from the module under test: the devkit's ``Box`` is moved into the lidar
    frame by the inverse pose, its bottom corners go to grid coordinates with LSS's ``bx`` (the first cell's
    centre) and ``dx`` (the cell size) as ``round((p - bx + dx / 2) / dx)``, x and y are swapped and
    ``cv2.fillPoly`` fills them, box by box. A corner within 1e-6 cells of a rounding tie is drawn both ways.
    """
    dx = np.array([0.5, 0.5])
    bx = np.array([-50.0, -50.0]) + dx / 2
    mask, ambiguous = np.zeros((200, 200), np.uint8), np.zeros((200, 200), bool)
    inverse = Quaternion(matrix=pose[:3, :3]).inverse
    for record in records:
        if not record["category_name"].startswith(prefix):
            continue
        box = Box(record["translation"], record["size"], Quaternion(record["rotation"]))
        box.translate(-pose[:3, 3])
        box.rotate(inverse)
        grid = (box.bottom_corners()[:2].T - bx + dx / 2) / dx
        points = np.round(grid).astype(np.int32)[:, ::-1]
        cv2.fillPoly(mask, [points], 1)
        tie = np.abs(grid - np.floor(grid) - 0.5) < 1e-6
        if tie.any():
            other = np.where(tie, np.where(np.round(grid) > grid, np.floor(grid), np.ceil(grid)), np.round(grid))
            this, alternative = np.zeros_like(mask), np.zeros_like(mask)
            cv2.fillPoly(this, [points], 1)
            cv2.fillPoly(alternative, [other.astype(np.int32)[:, ::-1]], 1)
            ambiguous |= this != alternative
    return mask.astype(bool), ambiguous


def reference_stitch(table: LookupTable, images: list[np.ndarray]) -> np.ndarray:
    """A table's stitch written plainly: (H, W, 3) uint8 round(sum of weight x sample / WEIGHT_ONE).

    Every segment is remapped on its own with cv2.remap, the weighted samples are summed over the whole
    panorama in int64 and rounded once (the pre-fusion pipeline: sample buffer, then blend); the
    border-rule pixels are then recomputed with numpy, entry by entry in table order, in the authors'
    float arithmetic.
    """
    total = np.zeros((*table.pano_size, 3), dtype=np.int64)
    for cam, row, col, height, width, offset in table.segments:
        span = slice(offset, offset + height * width)
        sample = cv2.remap(images[cam], table.map1[span].reshape(height, width, 2),
                           table.map2[span].reshape(height, width), cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
        total[row:row + height, col:col + width] += table.weights[span].reshape(height, width, 1).astype(np.int64) * sample
    out = ((total + WEIGHT_ONE // 2) // WEIGHT_ONE).astype(np.uint8)
    if len(table.border_pixels):
        out.reshape(-1, 3)[table.border_pixels] = _border_values(table, images)
    return out


def _border_values(table: LookupTable, images: list[np.ndarray]) -> np.ndarray:
    """(border pixels, 3) uint8 values of the border rule (stitcher.stitching.panorama.CameraSampling)."""
    cams = table.border_cameras
    qx, qy = np.floor(table.border_x * SUBPIXEL + 0.5), np.floor(table.border_y * SUBPIXEL + 0.5)
    x0, y0 = np.floor(qx / SUBPIXEL).astype(np.int64), np.floor(qy / SUBPIXEL).astype(np.int64)
    fx, fy = qx / SUBPIXEL - x0, qy / SUBPIXEL - y0
    value = np.zeros((len(cams), 3))
    for dy in (0, 1):
        for dx in (0, 1):
            w = (fx if dx else 1.0 - fx) * (fy if dy else 1.0 - fy)
            xx, yy = x0 + dx, y0 + dy
            box = table.boxes[cams]
            inside = (box[:, 0] <= xx) & (xx <= box[:, 2]) & (box[:, 1] <= yy) & (yy <= box[:, 3])
            tap = np.full((len(cams), 3), -1.0)
            for cam in np.unique(cams):
                read = inside & (w != 0) & (cams == cam)
                tap[read] = images[cam][yy[read], xx[read]]
            value += np.where((w != 0)[:, None], w[:, None] * tap, 0.0)
    kept = value[:, 0] >= 0
    starts, stops = table.border_starts[:-1], table.border_starts[1:]
    totals, weight_sums = np.zeros((len(starts), 3)), np.zeros(len(starts))
    for j in range(int((stops - starts).max())):  # entry j of every pixel, in table order
        has = starts + j < stops
        e = (starts + j)[has]
        use = kept[e]
        weight_sums[has] += np.where(use, table.border_weights[e], 0.0)
        totals[has] += np.where(use[:, None], table.border_weights[e][:, None] * value[e], 0.0)
    safe = np.where(weight_sums > 0, weight_sums, 1.0)
    rounded = np.where(weight_sums[:, None] > 0, np.floor(totals / safe[:, None] + 0.5), 0.0)
    return np.clip(rounded, 0, 255).astype(np.uint8)


# Real builds and real damage, for the checks of shard sets (onebev-verify).


def build_synthetic_nuscenes(workdir: Path, *, scenes: int = 2, frames_per_scene: int = 3,
                             shard_size: int = 2) -> Path:
    """A synthetic nuScenes root (``workdir/root``) built by the real pipeline into ``workdir/out``
    (paper geometry, JPEG, one worker); returns the output folder."""
    root, out = workdir / "root", workdir / "out"
    make_nuscenes(root, version="v1.0-mini", scenes=scenes, frames_per_scene=frames_per_scene, image_size=(400, 225))
    prepared = prepare_build(NuScenesSource(root, "v1.0-mini"), out,
                             options=BuildOptions(shard_size=shard_size, workers=1))
    assert run_build(prepared).manifest_written
    return out


def stored_panorama(path: Path, frame: int) -> tuple[int, int]:
    """(byte offset, length) of frame ``frame``'s encoded panorama inside the shard file ``path``."""
    with h5py.File(path, "r") as shard:
        pano = shard["pano"][frame].tobytes()
    raw = path.read_bytes()
    middle = len(pano) // 2  # JPEG headers repeat from frame to frame; the entropy-coded middle does not
    at = raw.find(pano[middle:middle + 4096]) - middle
    assert at >= 0 and raw[at:at + len(pano)] == pano, f"{path}: frame {frame}'s panorama is not stored in one piece"
    return at, len(pano)


def flip_panorama_bytes(path: Path, frame: int, start: int = 0, count: int = 64) -> None:
    """Invert ``count`` bytes of a frame's stored panorama from its byte ``start`` on, in place in the file."""
    offset, length = stored_panorama(path, frame)
    assert start + count <= length
    with open(path, "r+b") as handle:
        handle.seek(offset + start)
        damaged = bytes(b ^ 0xFF for b in handle.read(count))
        handle.seek(offset + start)
        handle.write(damaged)


def truncate_file(path: Path, fraction: float = 0.5) -> None:
    """Cut ``path`` to ``fraction`` of its size, as an interrupted copy leaves it."""
    os.truncate(path, int(path.stat().st_size * fraction))


def set_label_value(path: Path, frame: int, value: int, cls: int = 0) -> None:
    """Write ``value`` into one cell of class ``cls`` of frame ``frame``'s label, in place in the shard."""
    with h5py.File(path, "r+") as shard:
        labels = shard["bev"][frame]
        labels[cls, 0, 0] = value
        shard["bev"][frame] = labels


def edit_manifest(out: Path, change: Callable[[dict], None]) -> None:
    """Apply ``change(manifest)`` to ``out/manifest.json`` and write it back (the shards stay as they are)."""
    path = out / "manifest.json"
    manifest = json.loads(path.read_text())
    change(manifest)
    path.write_text(json.dumps(manifest))


# Small real file systems (a tmpfs, where this machine lets the tests mount one), to fill up or make read-only.


@contextlib.contextmanager
def small_file_system(path: Path, size: int) -> Iterator[Path]:
    """A tmpfs of ``size`` bytes mounted at ``path`` for the block; skips the test where mounting is not allowed."""
    path.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({mounted.stderr.strip() or 'mount failed'})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "--lazy", str(path)], check=True)


def remount(path: Path, options: str) -> None:
    """Change a mounted :func:`small_file_system`: ``size=64m`` frees space, ``ro`` makes it read-only."""
    subprocess.run(["mount", "-o", f"remount,{options}", str(path)], check=True, capture_output=True)


def temporaries(out: Path) -> list[Path]:
    """Leftovers of unfinished atomic writes (stitcher.formats.atomic's naming) anywhere under ``out``."""
    return [p for p in out.rglob(".*.tmp-*") if p.is_file()]


def shrunk_copy(data_dir: Path, split: str, out: Path, size: tuple[int, int],
                copies: dict[str, int]) -> Path:
    """A shard set in ``out`` holding the frames of ``split`` of ``data_dir`` with their panoramas resized to
    ``size`` (H, W, lossless PNG) and their labels as stored: ``copies[name]`` copies of every frame in split
    ``name``. The model resizes any panorama to its input, so a run on it sees what it would see on the
    stored frames, without decoding 600x9600 JPEGs every step."""
    manifest = read_manifest(data_dir)
    frames = []
    for path in manifest_shards(manifest, data_dir, split):
        with h5py.File(path, "r") as h5:
            for pano, bev, frame_id, scene in zip(h5["pano"], h5["bev"], h5["frame_id"].asstr(), h5["scene"].asstr()):
                image = cv2.imdecode(np.frombuffer(pano.tobytes(), np.uint8), cv2.IMREAD_COLOR)
                small = cv2.resize(image, size[::-1], interpolation=cv2.INTER_AREA)
                frames.append((cv2.imencode(".png", small)[1].tobytes(), bev, frame_id, scene))
    splits = {}
    for name, count in copies.items():
        rel = shard_relpath(name, 0)
        with ShardWriter(out / rel, dataset=manifest["dataset"], split=name, classes=manifest["classes"],
                         bev_size=tuple(manifest["bev"]["size"])) as writer:
            for copy in range(count):
                for k, (pano, bev, frame_id, scene) in enumerate(frames):
                    writer.append(pano=pano, bev=bev, frame_id=f"{frame_id}-{copy}", scene=scene, timestamp=k)
            sha256 = writer.commit()
        splits[name] = {"frames": count * len(frames), "scenes": len({f[3] for f in frames}),
                        "shards": [{"file": rel, "frames": count * len(frames), "sha256": sha256}]}
    write_manifest(out, make_manifest(
        dataset=manifest["dataset"], classes=manifest["classes"], splits=splits, skipped=[],
        source={"shrunk_from": str(data_dir), "split": split},
        panorama={**manifest["panorama"], "height": size[0], "width": size[1], "codec": "png"},
        bev=manifest["bev"]))
    return out


def private_copy(source: Path, tmp_path: Path) -> Path:
    """A copy of a session's or module's data folder that one test may damage (``tmp_path/copy``)."""
    copy = tmp_path / "copy"
    shutil.copytree(source, copy)
    return copy


# The OneBEV authors' mmengine checkpoints, made from our networks with an inverse key map written from the
# authors' module names (``SegOneBEV``: ``Backbone_VSSM`` with ``patch_embed.0/2``, ``layers.i.blocks.j.norm/op``,
# ``outnormI``; ``NeckOneBEV`` with ``linear_c2..4`` and ``linear_fuse``; ``ProcessorOneBEV`` with
# ``bev_embedding`` and ``mvt.layers.L.{sampling,vssm}``, each MVT VSSM one stage ``layers.0``;
# ``HeadOneBEV.layer``, an ``nn.Sequential`` of conv-BN-ReLU triples and the classifier), not with the
# importer's map; beside the weights they hold objects of mmengine classes whose package is not installed.


def authors_name(key: str, head_blocks: int) -> str:
    """Our state-dict key -> the authors' (module names of their SegOneBEV, neck levels c2, c3, c4)."""
    component, rest = key.split(".", 1)
    if component == "backbone":
        rest = rest.replace("patch_embed.proj.", "patch_embed.0.").replace("patch_embed.norm.", "patch_embed.2.")
        rest = rest.replace(".ss2d.", ".op.")
        if rest.startswith("out_norms."):
            _, level, tail = rest.split(".", 2)
            rest = f"outnorm{level}.{tail}"
        return f"backbone.{rest}"
    if component == "neck":
        parts = rest.split(".")
        return f"neck.linear_fuse.{parts[1]}" if parts[0] == "fuse" else f"neck.linear_c{int(parts[1]) + 2}.{parts[2]}"
    if component == "view_transform":
        if rest.startswith("bev_embedding."):
            return f"view_trans.{rest}"
        _, layer, tail = rest.split(".", 2)
        for ours, theirs in (("vssm.patch_embed.proj.", "vssm.patch_embed.0."),
                             ("vssm.patch_embed.norm.", "vssm.patch_embed.2."),
                             ("vssm.blocks.", "vssm.layers.0.blocks."), (".ss2d.", ".op.")):
            tail = tail.replace(ours, theirs)
        return f"view_trans.mvt.layers.{layer}.{tail}"
    assert component == "head", key
    parts = rest.split(".")
    block = int(parts[0])
    if block == head_blocks:  # the 1x1 classifier after the conv-BN-ReLU triples
        return f"head.layer.{3 * block}.{parts[1]}"
    return f"head.layer.{3 * block + int(parts[1])}.{parts[2]}"


def authors_state(model: torch.nn.Module) -> OrderedDict:
    """``model``'s state dict under the authors' names."""
    blocks = len(model.config.head_channels)
    return OrderedDict((authors_name(key, blocks), tensor) for key, tensor in model.state_dict().items())


def save_authors_checkpoint(path: Path, state: dict, **extra) -> Path:
    """An mmengine-style checkpoint; its meta and message hub hold objects of (fake) mmengine classes."""
    with pytest.MonkeyPatch.context() as patch:
        modules = {name: types.ModuleType(name) for name in
                   ("mmengine", "mmengine.logging", "mmengine.logging.history_buffer", "mmengine.config",
                    "mmengine.config.config")}
        for name, module in modules.items():
            patch.setitem(sys.modules, name, module)

        class HistoryBuffer:
            def __init__(self):
                self._log_history, self._count_history, self.max_length = np.arange(3.0), np.ones(3), 10

        class ConfigDict(dict):
            pass

        for cls, module in ((HistoryBuffer, "mmengine.logging.history_buffer"), (ConfigDict, "mmengine.config.config")):
            cls.__module__, cls.__qualname__ = module, cls.__name__
            setattr(modules[module], cls.__name__, cls)
        content = {
            "meta": {"epoch": 50, "iter": 703250, "mmengine_version": "0.10.3", "seed": np.int64(1234),
                     "dataset_meta": ConfigDict(classes=list(NUSCENES_CLASSES))},
            "state_dict": state,
            "message_hub": {"log_scalars": {"train/loss": HistoryBuffer()}, "runtime_info": {"epoch": 50}},
            "optimizer": {"state": {}, "param_groups": [{"lr": 5e-4, "params": [0, 1]}]},
            "param_schedulers": [{"base_lrs": [5e-4], "last_step": 703250}],
            **extra,
        }
        torch.save(content, path)
    return path


def tiny_network() -> OneBEV:
    """The ``onebev-tiny`` network (seed 0) with BN statistics as trained ones, not their initial values."""
    torch.manual_seed(0)
    model = build_model("onebev-tiny")
    for buffer in model.buffers():
        if buffer.is_floating_point():
            buffer.uniform_(0.5, 1.5)
    return model


STATS_SIDE = 20  # small labels keep the shards tiny; statistics do not depend on the grid size


def stats_label(**pixels: int) -> np.ndarray:
    """A (6, STATS_SIDE, STATS_SIDE) nuScenes label with the first ``n`` cells (row-major) of each named class set."""
    bev = np.zeros((len(NUSCENES_CLASSES), STATS_SIDE, STATS_SIDE), np.uint8)
    for name, n in pixels.items():
        bev[NUSCENES_CLASSES.index(name)].reshape(-1)[:n] = 1
    return bev


# stop_line: exactly 1 pixel in train-0 (not present) and exactly 2 in train-1 (present); ped_crossing
# has pixels but is never present; train-2 is empty; classes overlap as on a real map.
HAND_MADE_STATS = {
    "train": [stats_label(drivable_area=200, stop_line=1, divider=2),
              stats_label(drivable_area=STATS_SIDE * STATS_SIDE, stop_line=2, ped_crossing=1),
              stats_label()],
    "val": [stats_label(carpark_area=2, walkway=30), stats_label(walkway=1, drivable_area=7)],
}


def largest_blob_centre(image_rgb: np.ndarray, colour: np.ndarray) -> tuple[float, float, int]:
    """(x, y, area) of the largest connected region of exactly ``colour`` (legend swatches are smaller)."""
    mask = np.all(image_rgb == colour, axis=2).astype(np.uint8)
    n, _, stats, centres = cv2.connectedComponentsWithStats(mask)
    assert n > 1, f"colour {colour} not in the picture"
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return float(centres[best][0]), float(centres[best][1]), int(stats[best, cv2.CC_STAT_AREA])


def corner_label() -> np.ndarray:
    """walkway ahead-left, carpark behind-right, drivable area around the ego vehicle."""
    bev = np.zeros((6, 200, 200), np.uint8)
    bev[NUSCENES_CLASSES.index("walkway"), :50, 150:] = 1  # i small = left, j large = ahead
    bev[NUSCENES_CLASSES.index("carpark_area"), 150:, :50] = 1
    bev[0, 80:120, 80:120] = 1
    return bev


def read_rgb(path: Path) -> np.ndarray:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def write_v01_checkpoint(saved: dict, path: Path) -> Path:
    """``saved`` (a current checkpoint dict, changed in place) rewritten to ``path`` in the 0.1 layout: the network
    config apart (``model_config``, ``model_name``) and the model fields among the training ones."""
    cfg = saved.pop("train_config")
    model = cfg.pop("model")
    saved["model_config"], saved["model_name"] = model, cfg.pop("model_preset")
    saved["train_config"] = {"model": saved["model_name"], **cfg, "input_size": model["input_size"],
                             "normalization": None, "drop_path_rate": model["drop_path_rate"]}
    torch.save(saved, path)
    return path
