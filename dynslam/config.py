"""Configuration: one dataclass per stage under DynSlamConfig.

Defaults live here and only here. A YAML file lists overrides; ``--set a.b=v`` overrides on top.
Unknown keys are an error naming the dotted path and the closest valid key; values are type-
checked and range-checked from the field metadata (``choices``, ``min``, ``max``). The resolved
config is written into every run folder (config.yaml) and can be loaded back.
"""

from __future__ import annotations

import copy
import dataclasses
import datetime
import difflib
import math
import types
import typing
from dataclasses import dataclass, field

from dynslam.errors import ConfigError


def _f(default, help: str, **meta):
    """A config field with its help text and checks (choices, min, max)."""
    meta["help"] = help
    if isinstance(default, list):
        return field(default_factory=lambda d=default: list(d), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class InputConfig:
    camera: str = _f("auto", "camera calibration: auto (camera.yaml, else from the folder name) or a preset",
                     choices=("auto", "freiburg1", "freiburg2", "freiburg3", "ros_default", "bonn"))
    depth_factor: float = _f(0.0, "stored depth units per metre; 0 = the camera's (5000 for TUM)", min=0.0)
    max_difference: float = _f(0.02, "rgb-depth association tolerance in seconds (no associations.txt)", min=0.0)
    min_depth: float = _f(0.1, "depth readings nearer than this (m) are treated as invalid", min=0.0)
    max_depth: float = _f(6.0, "depth readings further than this (m) are treated as invalid", min=0.0)
    on_bad_frame: str = _f("skip", "a frame whose files are missing or corrupt: skip it (with a warning) or stop",
                           choices=("skip", "stop"))


@dataclass
class DetectionConfig:
    model: str = _f("", "path of a YOLO ONNX model ('' = no detector; semantic masking needs one)")
    names: str = _f("", "class names file, one per line ('' = coco.names beside the model, else COCO)")
    format: str = _f("auto", "output layout of the model", choices=("auto", "fastestv2", "yolov5", "yolov8"))
    input_size: int = _f(0, "network input size in pixels (0 = from the model)", min=0)
    score_threshold: float = _f(0.25, "minimum class score of a detection (YOLO-FastestV2 scores the cut, headless "
                                      "people of synth people 0.25-0.35 and a monitor 'person' up to 0.39: with "
                                      "semantic+motion the motion check drops box pixels verified static; missed "
                                      "frames are bridged by the tracks and the temporal carry)",
                                min=0.0, max=1.0)
    nms_threshold: float = _f(0.45, "IoU above which overlapping boxes of a class are suppressed", min=0.0, max=1.0)
    dynamic_classes: list = _f(["person"], "class names treated as dynamic")
    threads: int = _f(1, "onnxruntime intra-op threads", min=1)


@dataclass
class MaskingConfig:
    mode: str = _f("motion", "what marks pixels dynamic", choices=("none", "semantic", "motion", "semantic+motion"))
    box_expand: float = _f(0.1, "detector boxes grow by this fraction of their size on each side before "
                                "segmentation (boxes are often tight)", min=0.0, max=1.0)
    depth_band: float = _f(0.3, "pixels within this depth (m) of an object's depth belong to it; further "
                                "behind is background", min=0.01)
    margin_px: int = _f(1, "masks are dilated by this many pixels (full resolution)", min=0)
    detect_every: int = _f(3, "run the detector on every Nth frame only (by frame index); the motion check's "
                              "tracks and the temporal carry keep the movers masked in between", min=1)
    grabcut_every: int = _f(10, "refine box masks with GrabCut on every Nth frame (0 = never, 1 = always); "
                                "other frames use depth segmentation", min=0)
    grabcut_scale: float = _f(0.3, "GrabCut runs on the box crop resized by this factor", min=0.05, max=1.0)
    grabcut_max_pixels: int = _f(0, "GrabCut's crop is made smaller when it would hold more than this many pixels "
                                    "(its cost grows with them: 2-7 us CPU each; 0 = no limit, the default: 8000 saved "
                                    "0.4 ms per frame but moved synth people s1's recall 0.909 -> 0.891, BENCHMARKS.md)",
                                 min=0)
    grabcut_iterations: int = _f(1, "GrabCut iterations (it starts from the depth prior: a second one moved recall and precision by <= 0.0006 on synth people, BENCHMARKS.md)", min=1)
    motion_scale: float = _f(0.2, "the motion check compares depths at this fraction of the resolution",
                             min=0.05, max=1.0)
    motion_depth_threshold: float = _f(0.04, "a current point this far (m) in front of the reference depth "
                                             "is moving (plus the quadratic term)", min=0.0)
    motion_depth_quadratic: float = _f(0.01, "threshold growth with depth squared (m per m^2), like depth noise",
                                       min=0.0)
    motion_search_px: int = _f(1, "the reference depth compared is the nearest within this radius (pixels at "
                                  "motion_scale), so small pose errors do not look like motion", min=0)
    motion_mad_factor: float = _f(3.0, "the depth threshold is at least this many robust standard deviations of "
                                       "the frame's residuals (0 = fixed threshold only)", min=0.0)
    motion_intensity_threshold: float = _f(0.15, "intensity residual (0..1) that, with half the depth "
                                                 "residual, also marks motion (0 = depth only)", min=0.0, max=1.0)
    motion_static_intensity: float = _f(0.04, "a compared pixel whose depth agrees and whose intensity differs "
                                              "less than this (0..1) is static: moving regions do not grow over it",
                                        min=0.0, max=1.0)
    motion_static_close: int = _f(2, "gaps in the verified-static pixels up to this radius (pixels at motion_scale) "
                                     "are closed, so moving regions cannot leak through them", min=0)
    motion_colour_bins: int = _f(8, "tracked moving regions keep only pixels coloured like the movers (histogram "
                                    "with this many bins per RGB channel, a power of 2; 0 = no colour test)", min=0)
    motion_colour_strong: float = _f(3.0, "a pixel this many times likelier under the movers' colours than the static "
                                          "scene's joins a moving region even where it matches the earlier views "
                                          "(a mover overlapping its own old place)", min=1.0)
    motion_colour_memory: float = _f(0.8, "weight of the earlier frames in the movers' colour histogram",
                                     min=0.0, max=1.0)
    motion_semantic_colour: float = _f(0.0, "semantic-mask pixels whose colour is less than this many times as likely "
                                            "under the movers' colours as under the static scene's seed no moving "
                                            "region (the desk or monitor a detected person touches at the same "
                                            "depth); 0 = off, the default: 0.5 measured +0.4-7.3 points precision "
                                            "but -0.2-2.1 recall (BENCHMARKS.md)", min=0.0)
    motion_semantic_still: float = _f(0.0, "semantic-mask pixels whose depth agrees with every earlier view that saw "
                                           "them (two or more, masked places included) seed no moving region unless "
                                           "their colour is at least this many times as likely under the movers' "
                                           "colours as under the static scene's (the desk a detected person leans "
                                           "over, synth people s1/s8; 0 = off, the default: 1.0 lifted s8 0.755 -> 0.809 but cost "
                                           "precision on 5 of 9 seeds and ATE on 7 in the pipeline, BENCHMARKS.md)", min=0.0)
    motion_min_area: float = _f(0.0005, "moving regions smaller than this fraction of the image are noise",
                                min=0.0, max=1.0)
    motion_history: list[int] = _f([5, 15, 40], "besides the keyframe, the motion check compares against the frames "
                                                "this many frames back (a mover that overlaps its place in the keyframe "
                                                "has often left it in an older frame); [] = keyframe only")
    motion_view_fit: float = _f(0.6, "an older view (motion_history) whose share of pixels agreeing in depth is below "
                                     "this fraction of the keyframe's is misplaced (the world poses jumped between "
                                     "it and the keyframe) and is left out of the motion check (0 = use every view)",
                                min=0.0, max=1.0)
    motion_refine_tolerance: float = _f(0.1, "a boundary pixel of a moving region belongs to it when its full-resolution "
                                             "depth is within this (m) of the region's local depth", min=0.0)
    motion_grow_max: float = _f(20.0, "a moving seed grown over its depth region may grow at most this many "
                                      "times its area", min=1.0)
    motion_confirm: bool = _f(True, "a moving region that touches neither the semantic mask nor an earlier "
                                    "region joins the final mask only when seen again in the next frame")
    motion_pending_frames: int = _f(1, "a moving region not yet confirmed waits this many frames without new "
                                       "evidence for its second sighting (0 = the next frame only)", min=0, max=5)
    motion_park_frames: int = _f(0, "a confirmed region's pixels that leave the image (those that moved: not the ones "
                                    "whose depth agreed with every view) are remembered as world points for at most "
                                    "this many frames; back in view at the current depth they are a track again "
                                    "(people the camera looked away from and back to; 0 = off, the default: 60 "
                                    "found synth people's re-entering people, recall +1.4 points pooled, but cost "
                                    "precision on most seeds and ~8 % masking CPU, BENCHMARKS.md)", min=0)
    carry_frames: int = _f(10, "a tracked region with no new evidence (motion or a detection) lives at most this "
                              "many frames (and a region is carried, warped, at most this long on frames the "
                              "motion check does not see)", min=0)
    carry_overlap: float = _f(0.3, "a carried region counts as observed again when this fraction of it is "
                                   "covered by the new observations", min=0.0, max=1.0)
    carry_dilate_px: int = _f(2, "carried regions grow by this many pixels per frame since last seen", min=0)
    motion_verify_area: float = _f(1.0, "when the motion check adds more than this fraction of the image, it runs "
                                   "again with the re-estimated pose and that result is used (flags of a pose error "
                                   "vanish with a better pose; 0 = always, 1 = never: off by default, see "
                                   "BENCHMARKS.md)", min=0.0, max=1.0)
    release_score: float = _f(0.4, "a tracked region no detection of at least this score ever supported may be "
                                   "released (see release_frames); a confident person standing still stays masked",
                              min=0.0, max=1.0)
    release_frames: int = _f(2, "a tracked region without a confident detection (release_score) that does not move "
                                "and agrees with every earlier view, its masked places included, for this many frames "
                                "in a row is released: a false detection on a static object, masked from its first "
                                "frame, is never verified static otherwise (semantic+motion only; 0 = never release)", min=0)


@dataclass
class OdometryConfig:
    method: str = _f("dvo", "frame-to-keyframe tracker",
                     choices=("dvo", "open3d-hybrid", "open3d-p2plane", "open3d-intensity", "groundtruth"))
    levels: int = _f(4, "dvo: image pyramid levels (each halves the resolution)", min=1, max=8)
    finest_level: int = _f(0, "dvo: finest pyramid level used (0 = full resolution, 1 = half)", min=0, max=7)
    max_points: int = _f(2500, "dvo: most reference pixels used per pyramid level", min=50)
    selection: str = _f("uniform", "dvo: which pixels to keep when more than max_points qualify: an even "
                                   "subsample of all (uniform) or the strongest gradients", choices=("uniform", "strongest"))
    min_gradient: float = _f(0.004, "dvo: reference pixels need an intensity gradient above this "
                                    "(intensity 0..1 per pixel)", min=0.0)
    iterations: int = _f(20, "dvo: most Gauss-Newton iterations per pyramid level", min=1)
    epsilon: float = _f(1e-4, "dvo: a level has converged when the twist increment norm is below this", min=0.0)
    epsilon_level_scale: float = _f(1.0, "dvo: pyramid level l converges at epsilon * this^l (2: coarse levels stop "
                                         "at the precision of their wider pixels; ~23 % fewer iterations, "
                                         "BENCHMARKS.md)", min=1.0)
    use_depth: bool = _f(True, "dvo: add the depth residual to the photometric one (IROS 2013)")
    depth_noise: str = _f("constant", "dvo: depth residual noise model: constant, growing with depth^2 "
                                      "(structured-light sensors), or quadratic-far: growing with depth^2 beyond "
                                      "the median depth of the reference pixels, constant nearer (movers not yet "
                                      "masked are often the nearest surfaces; BENCHMARKS.md issue 4)",
                          choices=("constant", "quadratic", "quadratic-far"))
    sync_depth: bool = _f(False, "dvo: compensate the capture-time offset between depth and colour images "
                                 "(frame.depth_timestamp) with the tracker's constant-velocity motion (exact on "
                                 "synthetic frames; did not help on TUM fr1_rpy)")
    brightness: str = _f("constant", "dvo: photometric model: constant brightness, or an affine gain/bias fitted per "
                                   "iteration (auto-exposure)", choices=("constant", "affine"))
    dof: float = _f(5.0, "dvo: degrees of freedom of the Student-t residual model", min=0.1)
    scale_iterations: int = _f(3, "dvo: fixed-point steps re-estimating the Student-t scale per iteration", min=1)
    prior_sigma_rot_deg: float = _f(10.0, "dvo: std of the constant-velocity motion prior, rotation (deg; 0 = off)",
                                    min=0.0)
    prior_sigma_trans: float = _f(0.1, "dvo: std of the constant-velocity motion prior, translation (m; 0 = off)",
                                  min=0.0)
    information_scale: float = _f(1.0, "factor on the information matrix handed to the back end "
                                       "(pixels are not independent, so it is optimistic)", min=0.0)
    min_valid_points: int = _f(200, "health: an estimate from fewer valid pixels is not ok", min=6)
    min_valid_fraction: float = _f(0.1, "health: an estimate matching fewer reference pixels than this is not ok",
                                   min=0.0, max=1.0)
    max_step_translation: float = _f(0.5, "health: a correction of the initial guess above this (m) is not ok",
                                     min=0.0)
    max_step_rotation_deg: float = _f(30.0, "health: a correction of the initial guess above this (deg) is not ok",
                                      min=0.0)
    warm_start: bool = _f(True, "tracker: a frame estimated again (the motion check grew its mask) starts from "
                                "its first estimate instead of the prediction (the prior stays on the prediction)")
    warm_start_levels: int = _f(1, "dvo: pyramid levels (finest first) run from such a warm start (0 = all); one "
                                   "that does not converge is redone from the prediction", min=0, max=8)
    refine_min_share: float = _f(0.0, "tracker (dvo): such a second estimate runs only when the pixels added to "
                                      "the mask hold at least this share of the points the first estimate matched "
                                      "(warped with it); below, the first estimate stands (0 = always re-estimate)",
                                 min=0.0, max=1.0)
    rolling_shutter_ms: float = _f(0.0, "dvo: rolling shutter readout time top to bottom row (ms; 0 = global "
                                        "shutter): each row is warped from its own pose, interpolated with the "
                                        "frames' velocities", min=0.0)


@dataclass
class KeyframeConfig:
    max_translation: float = _f(0.10, "new keyframe when the camera moved this far (m) from the keyframe", min=0.0)
    max_rotation_deg: float = _f(8.0, "new keyframe when the camera turned this much (deg)", min=0.0)
    min_valid_fraction: float = _f(0.45, "new keyframe when fewer reference pixels than this still match",
                                   min=0.0, max=1.0)
    max_frames: int = _f(60, "new keyframe at least every this many frames", min=1)
    max_residual: float = _f(0.07, "new keyframe when the odometry residual (robust photometric scale, intensity "
                                   "0..1) exceeds this (0 = off)", min=0.0)
    reset_after_lost: int = _f(30, "after this many lost frames in a row, start a new keyframe at the last pose "
                                   "(0 = keep trying the old keyframe forever)", min=0)
    verify_after_lost: int = _f(5, "after this many lost frames, the first tracked frame starts a keyframe with a "
                                   "weak edge (relocalisation decides its pose; 0 = trust the tracker)", min=0)
    reset_sigma_rot_deg: float = _f(30.0, "std (deg) of the weak edge to a keyframe started after loss", min=1e-3)
    reset_sigma_trans: float = _f(1.0, "std (m) of the weak edge to a keyframe started after loss", min=1e-3)
    local_constraints: int = _f(3, "each new keyframe is also aligned densely to this many earlier keyframes "
                                   "before the previous one; the verified alignments join the pose graph as extra "
                                   "constraints (Kerl et al., IROS 2013; 0 = off)", min=0)
    local_max_residual: float = _f(0.07, "such an alignment is kept only when its odometry residual (robust "
                                         "photometric scale) is at most this", min=0.0)
    local_min_entropy_ratio: float = _f(0.9, "... and when the entropy of its estimate, relative to that of the new "
                                             "keyframe's own edge (log-determinant ratio of the informations), is at "
                                             "least this (IROS 2013 Sec. IV-B)", min=0.0)
    symmetric_edges: bool = _f(False, "each keyframe edge and local constraint is also aligned the other way (the "
                                      "older keyframe against the newer) and the back end gets the midpoint of the "
                                      "two directions (their errors partly cancel: loops-on ATE 0.68-1.03x on the "
                                      "one-lap rooms, but the loops-off runs gain as much, and people s1 is 1.9x "
                                      "worse; BENCHMARKS.md issue 6)")
    symmetric_max_m: float = _f(0.1, "... unless the two directions disagree by more than this (m)", min=0.0)
    symmetric_max_deg: float = _f(5.0, "... or by more than this (deg)", min=0.0)
    poor_fit_frames: int = _f(2, "an ok estimate that fits poorly (residual above max_residual) and corrects the "
                                 "constant-velocity prediction by more than poor_fit_max_correction(_deg) was pulled "
                                 "off (a mover not yet masked): the frame keeps the prediction, unmeasured (flagged "
                                 "lost), instead of starting a keyframe with that estimate as its edge, for up to "
                                 "this many frames in a row (then the keyframe counts as stale; 0 = off)", min=0)
    poor_fit_max_correction: float = _f(0.075, "... (m)", min=0.0)
    poor_fit_max_correction_deg: float = _f(3.0, "... (deg)", min=0.0)
    first_mask_frames: int = _f(60, "the first keyframe (no earlier view for the motion check) takes the dynamic "
                                    "masks of up to this many frames tracked against it, warped into it; 0 = off",
                                min=0)
    first_mask_dilate_px: int = _f(3, "... dilated by this many pixels (the mover's motion between the frames)", min=0)
    reuse: bool | str = _f("auto", "when a new keyframe is due, first try to track the frame against an earlier "
                                   "keyframe near its pose and switch to it instead (revisits do not grow the map). "
                                   "Its edge to the earlier keyframe closes the cycle like a loop, so auto = "
                                   "loops.enabled (off: no revisit mechanism at all); true/false decide on their own. "
                                   "A run's config.yaml says what auto gave",
                           choices=("auto", True, False))
    reuse_max_distance: float = _f(0.06, "... candidates: earlier keyframes within this distance (m) of the frame's "
                                         "world pose (optimised poses)", min=0.0)
    reuse_max_angle_deg: float = _f(5.0, "... and within this angle (deg) of its orientation", min=0.0)
    reuse_skip_recent: int = _f(4, "... the most recent this many keyframes are never candidates (the odometry "
                                   "chain and the local constraints tie them already)", min=1)
    reuse_min_overlap: float = _f(0.75, "... the predicted share of the frame's pixels with depth that fall inside "
                                        "the candidate's image must reach this", min=0.0, max=1.0)
    reuse_candidates: int = _f(2, "... the best this many candidates (by predicted overlap) are tracked against, "
                                  "until one is accepted", min=1)
    reuse_min_valid_fraction: float = _f(0.6, "a reuse is accepted only when this share of the candidate's pixels "
                                              "matches (and the keyframe tests, the local-constraint tests of "
                                              "keyframes.local_* against the frame's own estimate, pass)",
                                         min=0.0, max=1.0)
    reuse_max_correction: float = _f(0.05, "... and when the tracked pose is at most this far (m) from the one the "
                                           "world poses predict", min=0.0)
    reuse_max_correction_deg: float = _f(1.0, "... and turned at most this much (deg) from it (a larger turn is "
                                              "left to loop closure, which verifies geometrically)", min=0.0)
    reuse_change_mask: bool = _f(True, "for a reuse try, pixels of the earlier keyframe that see something in "
                                       "front of the surface the frame sees there (a mover that has left since) are "
                                       "masked, with the loops.change_* tolerances, while it is reused")
    reuse_store_memory_mb: float = _f(64.0, "the tracker's copies of earlier keyframes' images (for reuse) stay in "
                                            "memory up to this many MB, the rest in a temporary spill file", min=0.0)


@dataclass
class LoopConfig:
    enabled: bool = _f(True, "detect and close loops between keyframes; false = no revisit mechanism at all (the "
                             "odometry chain and the recent local constraints only; keyframes.reuse=auto follows "
                             "this switch)")
    orb_features: int = _f(1000, "ORB keypoints per keyframe (static pixels with depth only)", min=50)
    fast_threshold: int = _f(12, "FAST corner threshold of the ORB detector (intensity levels)", min=1, max=255)
    mask_dilate_px: int = _f(5, "dynamic masks are dilated by this many pixels before feature detection", min=0)
    vocabulary_keyframes: int = _f(8, "the word vocabulary is trained on the first this many keyframes", min=1)
    vocabulary_branching: int = _f(8, "branching factor k of the vocabulary tree", min=2, max=64)
    vocabulary_depth: int = _f(4, "levels of the vocabulary tree (up to k^depth words)", min=1, max=8)
    vocabulary_iterations: int = _f(8, "k-majority iterations per tree node", min=1)
    skip_recent: int = _f(15, "the most recent this many keyframes are never loop candidates", min=1)
    candidates: int = _f(3, "best-scoring candidates verified per keyframe", min=1)
    max_verified: int = _f(1, "candidates are verified best first until this many passed (the rest are not "
                           "verified)", min=1)
    closed_place_keyframes: int = _f(10, "for this many keyframes after a loop is accepted, candidates near its older "
                                     "end are skipped: the place is already closed (0 = never skip)", min=0)
    min_normalized_score: float = _f(0.3, "candidate score divided by the score against the previous "
                                     "keyframe must reach this", min=0.0)
    island_size: int = _f(2, "candidates within this many keyframes of a better one are the same place", min=0)
    ratio_test: float = _f(0.8, "Lowe ratio: best descriptor distance below this times the second best", min=0.0,
                           max=1.0)
    max_descriptor_distance: int = _f(64, "largest Hamming distance of a descriptor match (of 256 bits)",
                                      min=0, max=256)
    ransac_threshold: float = _f(0.05, "3D-3D RANSAC inlier distance (m)", min=1e-6)
    ransac_iterations: int = _f(400, "most RANSAC hypotheses (fewer when the inlier ratio is high)", min=1)
    min_inliers: int = _f(30, "a loop needs at least this many RANSAC inliers", min=3)
    min_inlier_ratio: float = _f(0.3, "RANSAC inliers / descriptor matches must reach this", min=0.0, max=1.0)
    refine_max_translation: float = _f(0.10, "dense refinement may move the RANSAC pose at most this far (m)",
                                       min=0.0)
    refine_max_rotation_deg: float = _f(5.0, "dense refinement may turn the RANSAC pose at most this much",
                                        min=0.0)
    refine_max_chi2: float = _f(300.0, "... and move it at most this far in the RANSAC pose's own uncertainty (chi2 of "
                                "the change under the 3D-3D inliers' information): a dense alignment that slid into "
                                "another minimum fails. True loops: median ~4 as chi2(6), with a heavy tail (RANSAC a "
                                "few cm off, refinement right: up to ~90 on synth rooms, ~200 on fr1_rpy); a slid one "
                                "2437 (BENCHMARKS.md, issue 6; 0 = no test)", min=0.0)
    consistency_window: int = _f(2, "a loop is accepted when a loop from one of the next this many keyframes "
                                 "agrees with it (0 = accept verified loops at once)", min=0)
    consistency_translation: float = _f(0.10, "two loops agree when their cycle closes within this (m)", min=0.0)
    consistency_rotation_deg: float = _f(5.0, "... and within this rotation (deg)", min=0.0)
    final_loops: bool = _f(True, "at the end of the run, verified loops still waiting for a confirming loop are "
                           "decided by the stricter test below (else dropped)")
    final_min_inliers: int = _f(60, "... such a lone loop needs this many RANSAC inliers (and a dense refinement) ...",
                                min=3)
    final_max_chi2: float = _f(16.8, "... and its squared Mahalanobis distance from the pose graph's prediction "
                               "(graph covariance of the relative pose + the loop's) at most this (chi2(6) 99 %; "
                               "the run's loops are gated at backend.loop_gate_chi2)", min=0.0)
    prematch_every: int = _f(4, "verification first matches every this-th descriptor of the new keyframe (1 = all "
                             "at once) ...", min=1)
    prematch_max: int = _f(1, "... and rejects the pair when at most this many of them match (a pair with min_inliers "
                           "matches shows at most 1 of every 4th with probability 0.2 %)", min=0)
    proximity_candidates: int = _f(2, "also verify this many keyframes nearest the current pose estimate "
                                   "(within the drift budget, looking the same way)", min=0)
    proximity_max_angle_deg: float = _f(45.0, "a proximity candidate's viewing direction differs by at most this",
                                        min=0.0, max=180.0)
    max_drift_ratio: float = _f(0.1, "a loop may correct the estimated relative pose by at most this fraction of "
                                "the path travelled between its keyframes (m/m) ...", min=0.0)
    max_drift_offset: float = _f(0.3, "... plus this (m)", min=0.0)
    max_drift_rotation_deg_per_m: float = _f(2.0, "a loop may correct the relative rotation by at most this per "
                                             "metre travelled ...", min=0.0)
    max_drift_rotation_offset_deg: float = _f(10.0, "... plus this (deg)", min=0.0)
    change_mask: bool = _f(True, "before the dense refinement of a loop, pixels of either keyframe that see something in "
                           "front of the surface the other one saw there (under the RANSAC pose: a mover that has "
                           "left) are masked too")
    change_tolerance: float = _f(0.05, "... nearer by more than this (m) ...", min=0.0)
    change_relative: float = _f(0.02, "... plus this fraction of the depth", min=0.0)
    change_dilate_px: int = _f(3, "... and the pixels found are dilated by this many pixels", min=0)
    seed: int = _f(0, "seed of vocabulary training and RANSAC (runs are reproducible)", min=0)
    store_memory_mb: float = _f(256.0, "keyframe images kept in memory, raw (no codec), for the dense refinement of "
                                       "loop candidates (~2.2 MB each at 640x480, 0.55 at 320x240); beyond this they "
                                       "go to a temporary file, read back on demand (at most one candidate per "
                                       "keyframe)", min=0.0)


@dataclass
class BackendConfig:
    robust_kernel: str = _f("cauchy", "robust kernel on loop factors", choices=("cauchy", "huber", "none"))
    kernel_width: float = _f(1.0, "robust kernel width in whitened units (sigmas) of the loop residual", min=1e-6)
    odometry_kernel: str = _f("cauchy", "robust kernel on odometry edges (a failed edge then gives way to the cycles "
                              "through it, local constraints and loops, instead of shifting everything after it)",
                              choices=("cauchy", "huber", "none"))
    odometry_kernel_width: float = _f(1.5, "... its width in whitened units (sigmas) of the edge residual (at 1, a "
                                      "false loop let in at full weight by the warm start could break the chain: "
                                      "BENCHMARKS.md, issue 6)", min=1e-6)
    loop_gate_chi2: float = _f(30.0, "a new loop whose squared Mahalanobis distance from the current estimate "
                               "(loop covariance + the graph's covariance of the relative pose) is above this "
                               "is not added (0 = no gate)", min=0.0)
    loop_warm_start: bool = _f(True, "solve with new loops at full (Gaussian) weight before switching on their "
                               "robust kernel (else a true loop after long drift looks like an outlier)")
    warm_start_chi2: float = _f(9.0, "a new loop whose squared whitened residual at the current estimate is "
                                "at most this already agrees: it skips the gate and the warm start", min=0.0)
    loop_outlier_chi2: float = _f(40.0, "after optimising, a loop whose squared whitened residual is above this is "
                                  "removed from the graph (0 = keep every loop)", min=0.0)
    odometry_information_scale: float = _f(0.001, "multiplies the information the odometry reports (dense "
                                           "odometry is overconfident: its pixel errors are correlated); with the "
                                           "floors, the maximum-likelihood fit of keyframe-edge errors against "
                                           "ground truth on fr1_rpy (BENCHMARKS, issue 6)", min=0.0)
    loop_information_scale: float = _f(0.001, "multiplies the information of loop and local constraints (dense "
                                       "alignments too: the same noise model as odometry edges)", min=0.0)
    rotation_sigma_floor: float = _f(0.008, "rotation noise (rad, 1 sigma) added to every constraint's "
                                     "covariance, so no constraint is trusted beyond it (model error: blur, "
                                     "rolling shutter, timing)", min=0.0)
    translation_sigma_floor: float = _f(0.002, "translation noise (m, 1 sigma) added to every constraint's "
                                        "covariance", min=0.0)
    default_rotation_sigma: float = _f(0.01, "rotation sigma (rad) of a constraint given without information",
                                       min=1e-9)
    default_translation_sigma: float = _f(0.02, "translation sigma (m) of a constraint given without "
                                          "information", min=1e-9)
    prior_sigma: float = _f(1e-4, "sigma (rad and m) of the prior that anchors the first keyframe", min=1e-12)
    segment_prior_sigma: float = _f(10.0, "sigma (rad and m) of the weak prior on a keyframe added without an "
                                    "odometry constraint (a new segment after tracking loss)", min=1e-9)
    relinearize_threshold: float = _f(0.001, "iSAM2 relinearises a variable whose update exceeds this", min=0.0)
    relinearize_skip: int = _f(50, "iSAM2 checks for relinearisation every this many updates (loop batches and "
                              "finish() always relinearise; between them odometry barely moves old keyframes)",
                               min=1)
    loop_iterations: int = _f(10, "extra iSAM2 iterations after a batch with loops, until the estimate moves "
                              "less than converge_tolerance", min=0)
    converge_tolerance: float = _f(1e-9, "stop the extra iterations when no pose moves more than this (rad/m)",
                                   min=0.0)


@dataclass
class MappingConfig:
    enabled: bool = _f(True, "fuse keyframes into a TSDF map and export mesh and points")
    voxel_size: float = _f(0.02, "TSDF voxel size (m)", min=0.001)
    truncation_voxels: float = _f(4.0, "TSDF truncation distance, in voxel sizes", min=1.0)
    max_depth: float = _f(4.0, "depth beyond this (m) is not fused (also capped by input.max_depth): "
                               "far Kinect depth is noisy", min=0.1)
    mask_margin: int = _f(6, "dynamic masks are dilated by this many pixels before their depth is removed", min=0)
    min_weight: float = _f(2.0, "map points/triangles need this many fused observations (drops one-off noise)",
                           min=0.0)
    integration_scale: float = _f(0.0, "keyframes are fused (and stored) at this image scale; 0 = auto: the "
                                       "smallest of 1, 1/2, 1/4 whose pixels at max_depth are still no wider "
                                       "than a voxel", min=0.0, max=1.0)
    refuse_translation: float = _f(0.01, "a keyframe whose optimised pose moved this far (m) is re-fused", min=0.0)
    refuse_rotation_deg: float = _f(0.5, "... or turned this much (deg)", min=0.0)
    refuse: str = _f("deferred", "when moved keyframes are re-fused: when the map is next read (once), or at "
                                 "every pose update", choices=("deferred", "immediate"))
    store_memory_mb: float = _f(512.0, "compressed keyframe images kept in memory for re-fusion; beyond this "
                                       "they go to a temporary folder", min=0.0)
    carve: bool = _f(True, "a keyframe that sees through mapped voxels pushes them towards free space, so "
                           "what moved but was not masked fades out of the map")


@dataclass
class SmoothingConfig:
    enabled: bool = _f(True, "at the end of a run, re-solve every frame's position from the tracker's measurements, "
                             "the optimised keyframe positions and a motion prior (dynslam.smoothing); "
                             "trajectory.txt and metrics.json are then the smoothed trajectory, "
                             "trajectory_raw.txt the one before")
    accel_sigma: float = _f(1.0, "motion prior: std (m/s^2, per axis) of the camera's acceleration averaged over a "
                                 "1/30 s frame; white-noise acceleration, so it scales with the real time steps. "
                                 "Handheld ground truths (TUM fr1_rpy, fr1_xyz, fr2_desk, Bonn) have 0.24-0.56 RMS; "
                                 "1 covers 88-99.5 % of their frames per axis", min=1e-6)
    keyframe_weight: float = _f(1.0, "the back end's optimised keyframe positions are kept with this many times "
                                     "the information of the keyframe's own edge (robustly: a keyframe its frames "
                                     "disagree with gives way)", min=1e-6)
    noise_scale: float = _f(0.0, "factor on the odometry's information (it treats pixels as independent); 0 = "
                                 "estimated from the data (within-keyframe second differences)", min=0.0)
    robust_iterations: int = _f(3, "reweighting passes (Cauchy kernel) against bad frame measurements", min=0)


@dataclass
class RunConfig:
    initial_pose: str = _f("identity", "pose of the first frame", choices=("identity", "groundtruth"))
    threads: int = _f(2, "worker threads (OpenCV, OpenMP, onnxruntime share them)", min=1)
    checkpoint_every: int = _f(200, "frames between resume checkpoints", min=1)
    async_keyframes: bool = _f(True, "do keyframe work (loops, pose graph, map) in a background thread, one "
                                     "keyframe behind tracking (results do not depend on timing)")
    keyframe_queue: int = _f(3, "with async_keyframes: keyframe jobs that may be pending before tracking waits for "
                                "the oldest; each job's optimised poses reach tracking when the keyframe this many "
                                "keyframes later arrives (a fixed point: results still do not depend on timing)",
                             min=1)
    read_ahead: int = _f(2, "frames the reader thread (decoding, detection, the frame-only part of the odometry's "
                            "preparation) may work ahead of tracking", min=1)
    prepare_ahead: bool = _f(False, "the reader thread also makes the frame-only part of the dense odometry's "
                                    "preparation (pyramids, gradients), off the tracking thread (same result; "
                                    "more CPU in all, off until shown faster on an idle machine, BENCHMARKS.md)")
    worker_nice: int = _f(0, "nice value added to the reader and keyframe threads (Linux), so the tracking "
                             "thread, the pipeline's critical path, gets a core first (same result)", min=0)


@dataclass
class DynSlamConfig:
    input: InputConfig = field(default_factory=InputConfig)
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    masking: MaskingConfig = field(default_factory=MaskingConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    loops: LoopConfig = field(default_factory=LoopConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    smoothing: SmoothingConfig = field(default_factory=SmoothingConfig)
    run: RunConfig = field(default_factory=RunConfig)


# ---- loading, overriding, dumping ------------------------------------------------------------

def _closest(name: str, options) -> str:
    """'; did you mean X?' with the option spelled closest to ``name``, ignoring case."""
    by_lower: dict[str, str] = {}
    for option in options:
        by_lower.setdefault(str(option).lower(), str(option))
    match = difflib.get_close_matches(name.lower(), list(by_lower), n=1, cutoff=0.0)
    return f"; did you mean {by_lower[match[0]]!r}?" if match else ""


def _sections(cfg=None) -> dict:
    cfg = cfg if cfg is not None else DynSlamConfig()
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}


def _suggest(dotted: str) -> str:
    """'; did you mean X?' for an unknown dotted key: the same key name in another section
    first (a key put in the wrong section), else the closest spelling among all keys."""
    keys = all_keys()
    leaf = dotted.rsplit(".", 1)[-1].lower()
    same_leaf = [k for k in keys if k.rsplit(".", 1)[-1] == leaf]
    if same_leaf:
        return _closest(dotted, same_leaf)
    if "." not in dotted:
        return _closest(dotted, list(_sections()) + keys)
    section = dotted.split(".", 1)[0].lower()
    in_section = [k for k in keys if k.startswith(section + ".")]
    return _closest(dotted, in_section or keys)


_TRUE = ("true", "yes", "on", "1")
_FALSE = ("false", "no", "off", "0")


def _type_name(hint) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def _convert(value, hint, default):
    """Convert one value to the type ``hint``; TypeError/ValueError/OverflowError if it is not one."""
    origin = typing.get_origin(hint) or hint
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _convert(value, arg, None)
            except (TypeError, ValueError, OverflowError):
                continue
        raise TypeError
    if origin is bool:
        if isinstance(value, str) and value.strip().lower() in _TRUE + _FALSE:
            return value.strip().lower() in _TRUE
        if not isinstance(value, bool):
            raise TypeError
        return value
    if origin is int:
        if isinstance(value, bool) or isinstance(value, (list, tuple, dict)):
            raise TypeError
        if isinstance(value, float):
            if not value.is_integer():
                raise ValueError
            return int(value)
        return int(value)  # int or a str of digits
    if origin is float:
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            raise TypeError
        value = float(value)
        if not math.isfinite(value):
            raise ValueError
        return value
    if origin is str:
        if value is None:
            return ""
        if isinstance(value, datetime.date):  # YAML reads 2024-01-31 as a date
            return value.isoformat()
        if isinstance(value, bool) or not isinstance(value, (str, int, float)):
            raise TypeError
        return str(value)
    if origin in (list, tuple):
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise TypeError
        # Element type from the annotation (list[float]), else from the default's elements.
        if args and args[0] is not Ellipsis:
            item = args[0]
        elif default:
            item = type(default[0])
        else:
            item = str
        if isinstance(value, str) or any(isinstance(v, (list, tuple, dict)) for v in value):
            raise TypeError
        return origin(_convert(v, item, None) for v in value)
    # Any other annotation: accept a value of the default's type.
    if default is not None and not isinstance(value, type(default)):
        raise TypeError
    return value


def _coerce(dotted: str, value, f: dataclasses.Field, type_hint, default=None):
    """Check one value against its field's type and metadata; return it converted."""
    try:
        value = _convert(value, type_hint, default)
    except (TypeError, ValueError, OverflowError):
        shown = repr(value)
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        extra = " (finite)" if (typing.get_origin(type_hint) or type_hint) is float else ""
        raise ConfigError(f"config key {dotted}: expected {_type_name(type_hint)}{extra}, got {shown}") from None
    meta = f.metadata
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(f"config key {dotted}: {value!r} is not one of {', '.join(map(str, meta['choices']))}"
                          f"{_closest(str(value), [str(c) for c in meta['choices']])}")
    items = value if isinstance(value, (list, tuple)) else [value]
    for item in items:
        if "min" in meta and item is not None and item < meta["min"]:
            raise ConfigError(f"config key {dotted}: {item!r} is below the minimum {meta['min']}")
        if "max" in meta and item is not None and item > meta["max"]:
            raise ConfigError(f"config key {dotted}: {item!r} is above the maximum {meta['max']}")
    return value


def _apply(obj, data, prefix: str, source: str) -> None:
    if not isinstance(data, dict):
        where = f"section {prefix.rstrip('.')!r}" if prefix else "the top level"
        raise ConfigError(f"{source}: {where} must be a mapping of keys to values, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    hints = typing.get_type_hints(type(obj))
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if not isinstance(key, str) or key not in fields:
            section, _, name = str(key).partition(".")
            if not prefix and name and f"{section}.{name}" in all_keys():
                raise ConfigError(f"{source}: unknown config key {dotted!r} (YAML sections are nested: write "
                                  f"'{section}:' and under it '  {name}: ...')")
            raise ConfigError(f"{source}: unknown config key {dotted!r}{_suggest(str(dotted))}")
        f = fields[key]
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            _apply(current, value if value is not None else {}, dotted + ".", source)
        else:
            try:
                setattr(obj, key, _coerce(dotted, value, f, hints[key], current))
            except ConfigError as exc:
                raise ConfigError(f"{source}: {exc}") from None


def all_keys(cfg=None) -> list[str]:
    """Every dotted key of the config, in order."""
    cfg = cfg or DynSlamConfig()
    keys = []
    for f in dataclasses.fields(cfg):
        for g in dataclasses.fields(getattr(cfg, f.name)):
            keys.append(f"{f.name}.{g.name}")
    return keys


def _yaml_value(raw: str):
    """A --set value parsed as YAML (0.05, true, [a, b]); text that is not YAML stays text."""
    import yaml

    if not raw.strip():
        return ""
    try:
        value = yaml.safe_load(raw)
    except (yaml.YAMLError, ValueError, OverflowError, RecursionError):
        # PyYAML raises ValueError for dates such as 2020-13-45; keep such text as text.
        return raw.strip()
    if value is not None and not isinstance(value, (str, int, float, bool, list, dict)):
        return raw.strip()  # dates, binary: the user meant the text
    return value


def parse_override(text: str) -> dict:
    """'a.b=v' -> {'a': {'b': v}} with v parsed as YAML (so 0.05, true, [a, b] work)."""
    if not isinstance(text, str) or "=" not in text:
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE, e.g. odometry.method=dvo")
    key, raw = text.split("=", 1)
    key = key.strip()
    parts = key.split(".")
    if len(parts) != 2 or not all(p.strip() for p in parts):
        raise ConfigError(f"--set {text!r}: expected SECTION.KEY=VALUE{_suggest(key)}")
    section, name = parts[0].strip(), parts[1].strip()
    sections = _sections()
    if section not in sections or name not in {f.name for f in dataclasses.fields(sections[section])}:
        raise ConfigError(f"--set {text!r}: unknown config key {key!r}{_suggest(key)}")
    return {section: {name: _yaml_value(raw)}}


def _read_yaml(text: str, source: str):
    import yaml

    from dynslam.io.files import load_yaml  # safe_load, with a key given twice an error

    try:
        return load_yaml(text)
    except yaml.YAMLError as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ConfigError(f"{source}: not valid YAML ({first})") from None
    except (ValueError, OverflowError) as exc:  # e.g. an impossible date such as 2020-13-45
        raise ConfigError(f"{source}: not valid YAML ({exc})") from None
    except RecursionError:
        raise ConfigError(f"{source}: not valid YAML (nested too deeply)") from None


def config_from_yaml(text: str, overrides: list[str] | None = None, base: DynSlamConfig | None = None,
                     source: str = "<config text>") -> DynSlamConfig:
    """Like load_config, with the YAML given as text (``source`` names it in errors)."""
    cfg = copy.deepcopy(base) if base is not None else DynSlamConfig()
    data = _read_yaml(text, source) if text else None
    if data is not None:
        _apply(cfg, data, "", source)
    for item in overrides or []:
        _apply(cfg, parse_override(item), "", "--set")
    _validate(cfg, [name for name, given in ((source, data is not None), ("--set", overrides)) if given])
    return cfg


def load_config(path: str | None = None, overrides: list[str] | None = None,
                base: DynSlamConfig | None = None) -> DynSlamConfig:
    """Defaults (or a copy of ``base``), then the YAML file at ``path``, then ``overrides``
    ('a.b=v' strings). Raises ConfigError naming the file or --set and the key."""
    text = ""
    if path:
        try:
            with open(path, encoding="utf-8-sig") as fh:
                text = fh.read()
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except IsADirectoryError:
            raise ConfigError(f"{path}: is a folder, expected a YAML config file") from None
        except UnicodeDecodeError:
            raise ConfigError(f"{path}: not a text file (expected a YAML config file)") from None
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read config ({exc.strerror})") from None
    return config_from_yaml(text, overrides, base, source=str(path))


def _validate(cfg: DynSlamConfig, sources: list[str] = ()) -> None:
    """Checks that involve more than one key; ``sources`` (the YAML file, --set) name where the
    values came from in the message."""
    where = f"{' and '.join(sources)}: " if sources else ""
    if cfg.input.min_depth >= cfg.input.max_depth:
        raise ConfigError(f"{where}config keys input.min_depth ({cfg.input.min_depth}) and input.max_depth "
                          f"({cfg.input.max_depth}): min_depth must be below max_depth")


def keyframe_reuse(cfg: DynSlamConfig) -> bool:
    """Whether keyframes are reused on revisits: keyframes.reuse, where auto means loops.enabled
    (a reuse edge to a keyframe of an earlier pass closes a cycle, as a loop does)."""
    reuse = cfg.keyframes.reuse
    return bool(cfg.loops.enabled) if reuse == "auto" else bool(reuse)


def resolve_config(cfg: DynSlamConfig) -> DynSlamConfig:
    """A copy of ``cfg`` with the automatic values decided (keyframes.reuse=auto -> true/false),
    as a run uses and records it (config.yaml); ``cfg`` itself is not changed."""
    out = copy.deepcopy(cfg)
    out.keyframes.reuse = keyframe_reuse(cfg)
    return out


def config_to_dict(cfg: DynSlamConfig) -> dict:
    def plain(v):
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    return plain(dataclasses.asdict(cfg))


def dump_config(cfg: DynSlamConfig) -> str:
    """The resolved config as YAML; load_config of this text gives ``cfg`` back."""
    import yaml

    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False)


def describe_keys() -> str:
    """A listing of every key with its default and help text (for `dynslam config`)."""
    lines = []
    cfg = DynSlamConfig()
    for f in dataclasses.fields(cfg):
        section = getattr(cfg, f.name)
        lines.append(f"{f.name}:")
        for g in dataclasses.fields(section):
            default = getattr(section, g.name)
            meta = g.metadata
            extra = f" [{'|'.join(map(str, meta['choices']))}]" if "choices" in meta else ""
            if "min" in meta or "max" in meta:  # the range the loader enforces
                extra += f" [{meta.get('min', '')}..{meta.get('max', '')}]"
            lines.append(f"  {g.name}: {default!r}{extra}  # {meta.get('help', '')}")
    return "\n".join(lines)
