"""`synth damage`: a copy of a sequence with a stretch of blank frames, for tracking-loss tests.

Frames K .. K+length-1 get black colour and zero depth (no reading anywhere), as a covered
lens or a dropped sensor stream would give; every other frame is copied byte for byte. Ground
truth, masks and the generator's side files (camera.yaml, scene_mesh.ply, people.json, ...)
are copied unchanged, so a tracker can be judged on how it loses and regains the pose.
"""

from __future__ import annotations

import os
import shutil

import numpy as np

from dynslam.errors import DynSlamError
from dynslam.io.files import write_json
from dynslam.io.tum import TumSequence
from dynslam.synth.writer import SequenceWriter, copy_atomic, prepare_output

_REWRITTEN = {"rgb.txt", "depth.txt", "associations.txt", "groundtruth.txt", "camera.yaml", "damage.json"}
_FRAME_DIRS = {"rgb", "depth", "masks"}


def damage_sequence(src, out_dir, start: int, length: int = 30, overwrite: bool = False, progress=None) -> str:
    """Copy sequence ``src`` to ``out_dir`` with frames start .. start+length-1 blanked.

    start, length count associated frames (0-based, as TumSequence numbers them). The damaged
    frames keep their names and timestamps. Writes damage.json with the range. Returns out_dir.
    """
    seq = TumSequence(src)
    n = len(seq)
    if length < 1:
        raise DynSlamError(f"synth damage: length must be at least 1, got {length}")
    if not 0 <= start < n:
        raise DynSlamError(f"synth damage: start {start} is outside the sequence {seq.folder} (frames 0..{n - 1})")
    end = min(start + length, n)
    out_dir = prepare_output(out_dir, overwrite, source=seq.folder)
    writer = SequenceWriter(out_dir, seq.intrinsics, with_masks=seq.has_true_masks)
    h, w = seq.shape
    black = np.zeros((h, w, 3), np.uint8)
    empty = np.zeros((h, w), np.float32)
    for i, r in enumerate(seq.records):
        mask_file = seq.mask_path(i) if seq.has_true_masks else None
        if start <= i < end:
            name = os.path.splitext(os.path.basename(r.rgb_file))[0]
            depth_name = os.path.splitext(os.path.basename(r.depth_file))[0]
            mask = seq.true_mask(i) if mask_file is not None else None
            writer.add(r.timestamp, black, empty, mask, name=name, depth_timestamp=r.depth_timestamp,
                       depth_name=depth_name)
        else:
            writer.copy(seq.folder, r.timestamp, r.rgb_file, r.depth_timestamp, r.depth_file, mask_file)
        if progress is not None:
            progress(i + 1, n)
    gt = os.path.join(seq.folder, "groundtruth.txt")
    writer.close(None, f"dynslam synth damage of {seq.name}: frames {start}..{end - 1} blank",
                 groundtruth_path=gt if os.path.isfile(gt) else None)
    # Side files of generated sequences (scene mesh, movers, people, ...) stay with the copy.
    for entry in sorted(os.listdir(seq.folder)):
        src_path = os.path.join(seq.folder, entry)
        if entry in _REWRITTEN or entry in _FRAME_DIRS or entry.startswith("."):
            continue
        if os.path.isfile(src_path):
            copy_atomic(src_path, os.path.join(out_dir, entry))
        elif os.path.isdir(src_path) and not os.path.exists(os.path.join(out_dir, entry)):
            shutil.copytree(src_path, os.path.join(out_dir, entry))
    write_json(os.path.join(out_dir, "damage.json"), {
        "generator": "dynslam synth damage", "source": os.path.abspath(seq.folder), "start": start,
        "length": end - start, "blank_frames": [start, end - 1],
        "blank_timestamps": [seq.records[start].timestamp, seq.records[end - 1].timestamp],
        "what": "black colour and zero depth; ground truth and masks unchanged"})
    return out_dir
