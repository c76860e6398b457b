"""The dynslam pipeline: owns the stages and the per-frame loop.

Per frame k (see Pipeline._process):
  1. read frame k (a worker thread reads frame k+1 and runs detection + semantic masks on it
     while frame k is tracked: onnxruntime and OpenCV release the GIL);
  2. first pose estimate against the current keyframe, with the semantic mask;
  3. model-free motion check with that estimate; moving pixels join the mask; pose re-estimated;
  4. final mask (temporal carry) and commit: the frame's pose, maybe a new keyframe;
  5. per new keyframe: pose graph (iSAM2), loop closure, map fusion with the optimised poses.
Checkpoints are written every ``run.checkpoint_every`` frames so that ``--resume`` continues an
interrupted run to the same result. All files are written atomically.
"""

from __future__ import annotations

import copy
import gc
import logging
import os
import signal
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from dynslam.cache import BoundedCache
from dynslam.config import DynSlamConfig, dump_config, resolve_config
from dynslam.errors import ConfigError, DynSlamError, InputError, TrackingError
from dynslam.io.checkpoint import CheckpointStore
from dynslam.io.files import atomic_open, write_json, write_png, write_text
from dynslam.io.run_folder import write_marker
from dynslam.io.tum import TumSequence, write_trajectory
from dynslam.types import Trajectory

log = logging.getLogger("dynslam")

CHECKPOINT_VERSION = 3  # 2: large byte strings in checkpoint/blobs.bin (dynslam.io.checkpoint); 3: packed records


@dataclass
class FrameResult:
    """What the run knows about one input frame (kept for every frame; small)."""

    index: int
    timestamp: float
    keyframe_id: int  # -1 for a skipped frame
    T_kf_cur: np.ndarray  # 4x4 pose relative to its keyframe
    status: str  # ok | lost | skipped | keyframe
    ms: float = 0.0  # wall-clock time the main loop spent on the frame


_STATUSES = ("ok", "lost", "skipped", "keyframe")


def pack_records(records: list[FrameResult]) -> dict:
    """The per-frame records as a few arrays, for checkpoints.

    Pickling one small object and one 4x4 array per frame cost 145 ms per checkpoint at 10,000
    frames (loaded machine), growing with the run; the arrays cost ~16 ms. Exact: unpack_records
    gives the same values back.
    """
    n = len(records)
    return {"index": np.fromiter((r.index for r in records), np.int64, n),
            "timestamp": np.fromiter((r.timestamp for r in records), np.float64, n),
            "keyframe_id": np.fromiter((r.keyframe_id for r in records), np.int64, n),
            "T_kf_cur": (np.stack([np.asarray(r.T_kf_cur, np.float64) for r in records]) if n
                         else np.zeros((0, 4, 4))),
            "status": np.fromiter((_STATUSES.index(r.status) for r in records), np.int8, n),
            "ms": np.fromiter((r.ms for r in records), np.float64, n)}


def unpack_records(packed: dict) -> list[FrameResult]:
    """Inverse of pack_records."""
    return [FrameResult(int(i), float(t), int(k), T.copy(), _STATUSES[int(st)], float(ms))
            for i, t, k, T, st, ms in zip(packed["index"], packed["timestamp"], packed["keyframe_id"],
                                          packed["T_kf_cur"], packed["status"], packed["ms"])]


@dataclass
class StageTimer:
    """Milliseconds per stage and per call: wall clock, and the CPU time of the thread that ran it.

    The machine is shared, so wall time mixes in other jobs; thread CPU time is the stage's own cost.
    """

    samples: dict = field(default_factory=dict)  # stage -> wall ms per call
    cpu: dict = field(default_factory=dict)  # stage -> thread CPU ms per call (stages timed with _Clock)

    def add(self, stage: str, ms: float, cpu_ms: float | None = None) -> None:
        self.samples.setdefault(stage, []).append(float(ms))
        if cpu_ms is not None:
            self.cpu.setdefault(stage, []).append(float(cpu_ms))

    def summary(self) -> dict:
        out = {}
        for stage, values in self.samples.items():
            v = np.asarray(values)
            out[stage] = {"mean_ms": float(v.mean()), "median_ms": float(np.median(v)),
                          "max_ms": float(v.max()), "count": int(v.size)}
            if self.cpu.get(stage):
                out[stage]["cpu_mean_ms"] = float(np.mean(self.cpu[stage]))
        return out


class _Clock:
    def __init__(self, timer: StageTimer, stage: str):
        self.timer, self.stage = timer, stage

    def __enter__(self):
        self.t0, self.c0 = time.perf_counter(), time.thread_time()
        return self

    def __exit__(self, *exc):
        self.timer.add(self.stage, (time.perf_counter() - self.t0) * 1000.0, (time.thread_time() - self.c0) * 1000.0)
        return False


def _since(t0: float, c0: float) -> tuple[float, float]:
    """(wall ms, thread CPU ms) since perf_counter ``t0`` / thread_time ``c0``."""
    return (time.perf_counter() - t0) * 1000.0, (time.thread_time() - c0) * 1000.0


@dataclass
class _Read:
    """What the reader thread hands the main loop for one frame."""

    index: int
    frame: object = None  # RGBDFrame, None if unreadable
    error: DynSlamError | None = None
    semantic: object = None  # masking.SemanticResult, or None without semantic masking
    prepared: object = None  # the frame-only part of the odometry preparation (_PrepareAhead)
    read_ms: tuple = (0.0, 0.0)
    semantic_ms: tuple | None = None
    prepare_ms: tuple | None = None


def open_sequence(path: str, cfg: DynSlamConfig) -> TumSequence:
    """Open a sequence folder with the input section of the config."""
    camera = None if cfg.input.camera == "auto" else cfg.input.camera
    depth_factor = cfg.input.depth_factor or None
    return TumSequence(path, intrinsics=camera, depth_factor=depth_factor, max_difference=cfg.input.max_difference)


def configure_threads(n: int) -> None:
    """Keep OpenMP/OpenCV/onnxruntime from oversubscribing the cores (two are easily swamped)."""
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, n // 2)))
    try:
        import cv2

        cv2.setNumThreads(max(1, n // 2))
    except Exception:  # pragma: no cover - cv2 is a base dependency
        pass


def _return_free_memory() -> None:
    """Hand memory freed on the heap back to the system (glibc's malloc_trim; elsewhere a no-op).

    Freed small blocks stay in the process otherwise, and the next large arrays (the map
    extraction's) are mapped anew on top of them, so freeing would not lower the peak.
    """
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def process_clock() -> dict:
    """The process so far, in seconds: its age (wall time since it started: the interpreter, the
    imports, the command line; Linux /proc, else nan) and its CPU time (all threads), with the
    perf_counter reading they belong to. ``process_phases`` turns a few of these into the
    start-up / loop / finish split that timings.json reports."""
    now, cpu = time.perf_counter(), time.process_time()
    age = float("nan")
    try:
        with open("/proc/self/stat", encoding="ascii") as fh:
            start_ticks = int(fh.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime", encoding="ascii") as fh:
            age = float(fh.read().split()[0]) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        pass
    return {"wall": now, "cpu": cpu, "age": age}


def process_phases(marks: dict) -> dict:
    """Seconds (wall, and CPU of the whole process) of each phase between consecutive ``marks``
    (name -> process_clock(), in the order they were taken; the first one's age is the phase
    before it: interpreter, imports and command line, to 10 ms)."""
    names = list(marks)
    out = {}
    if names:
        first = marks[names[0]]
        out["before_" + names[0]] = {"wall_s": first["age"], "cpu_s": first["cpu"]}
    for a, b in zip(names, names[1:]):
        out[b] = {"wall_s": marks[b]["wall"] - marks[a]["wall"], "cpu_s": marks[b]["cpu"] - marks[a]["cpu"]}
    if len(names) > 1:
        out["total"] = {"wall_s": marks[names[-1]]["wall"] - first["wall"] + (first["age"] if np.isfinite(first["age"]) else 0.0),
                        "cpu_s": marks[names[-1]]["cpu"]}
    return out


def thread_usage() -> dict:
    """Clocks of the calling thread, in seconds: wall (perf_counter), CPU (thread_time) and, on Linux,
    the time it was runnable but waited for a core (run queue, /proc/self/task/TID/schedstat).

    The difference of two readings in the same thread gives its CPU, its wait for a core, and the
    rest of its wall time: blocked (on a queue, a lock, the GIL, I/O) or idle.
    """
    out = {"wall": time.perf_counter(), "cpu": time.thread_time(), "runqueue": float("nan")}
    try:
        with open(f"/proc/self/task/{threading.get_native_id()}/schedstat", encoding="ascii") as fh:
            out["runqueue"] = int(fh.read().split()[1]) * 1e-9
    except (OSError, ValueError, IndexError):
        pass
    return out


def usage_between(start: dict, end: dict) -> dict:
    """Seconds a thread spent between two thread_usage() readings: wall, cpu, runqueue, blocked."""
    wall, cpu, queue = end["wall"] - start["wall"], end["cpu"] - start["cpu"], end["runqueue"] - start["runqueue"]
    blocked = wall - cpu - (queue if np.isfinite(queue) else 0.0)
    return {"wall_s": wall, "cpu_s": cpu, "runqueue_s": queue, "blocked_s": blocked}


def _worker_start(nice: int, started: dict, name: str) -> None:
    """Initializer of a pipeline worker thread: its first clock reading, then its priority."""
    started[name] = thread_usage()
    _lower_thread_priority(nice)


def _lower_thread_priority(nice: int) -> None:
    """Raise the calling thread's nice value by ``nice`` (Linux: per thread; elsewhere a no-op).

    The main thread (tracking) is the pipeline's critical path; the reader and keyframe threads
    have slack (the reader runs ahead, keyframe jobs may queue). With three busy threads on two
    cores, the scheduler otherwise splits the cores evenly and the main thread waits for a core.
    """
    if nice <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + int(nice)))
    except OSError:  # not permitted or not per-thread here: only a scheduling hint
        pass


class _CtrlC:
    """Ctrl-C during a run stops it at the next frame boundary, where the state is consistent.

    The first SIGINT only sets ``requested`` (the loop then checkpoints what it has done and
    raises KeyboardInterrupt itself); a second one raises at once and sets ``forced``: the state
    may then be half-updated, so no new checkpoint is written (the last one stays valid).
    Installed only in the main thread and only over Python's default SIGINT handler.
    """

    def __init__(self):
        self.requested = False
        self.forced = False
        self._installed = False

    def __enter__(self):
        if (threading.current_thread() is threading.main_thread()
                and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
            signal.signal(signal.SIGINT, self._handler)
            self._installed = True
        return self

    def _handler(self, signum, frame):
        if self.requested:
            self.forced = True
            raise KeyboardInterrupt
        self.requested = True
        log.warning("Ctrl-C: stopping after this frame, with a checkpoint to --resume from "
                    "(Ctrl-C again to stop at once)")

    def __exit__(self, *exc):
        if self._installed:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            self._installed = False
        return False


class _PrepareAhead:
    """The mask-independent part of the odometry's preparation, made in the reader thread.

    DvoOdometry splits a preparation into a part that depends on the frame only (grey and depth
    pyramids, gradients, validity; ``frame_part``) and the masked part, and keeps the last frame's
    first part for the second estimate of the same frame. The reader thread computes that part
    for frame k+1 with its own odometry object (same config: bit-identical arrays) while frame k
    is tracked; the main thread hands it to the tracker's odometry just before the frame's first
    estimate. Only for odometry methods with that split (dvo); otherwise ``available`` is False.
    """

    def __init__(self, tracker, cfg: DynSlamConfig, cam):
        from dynslam.odometry import DvoOdometry

        self.target = getattr(tracker, "odometry", None)
        self.available = bool(cfg.run.prepare_ahead) and isinstance(self.target, DvoOdometry)
        self._own = (DvoOdometry(cfg.odometry, cam, (cfg.input.min_depth, cfg.input.max_depth))
                     if self.available else None)

    def compute(self, frame):
        """Reader thread: the frame-only part of the preparation of ``frame``."""
        return self._own.frame_part(frame)

    def install(self, frame, parts) -> None:
        """Main thread: make ``parts`` the tracker odometry's cached preparation of ``frame``."""
        self.target.adopt_frame_part(frame, parts)


class _CheckpointWriter(threading.Thread):
    """Writes one checkpoint state (a private copy) with a CheckpointStore, beside the run."""

    def __init__(self, store: CheckpointStore, state: dict, timer: StageTimer):
        super().__init__(name="dynslam-checkpoint")
        self.store, self.state, self.timer = store, state, timer
        self.frame = int(state.get("next_index", 0))  # the frame a resume from this checkpoint starts at
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            with _Clock(self.timer, "checkpoint_write"):
                self.store.write(self.state)
        except BaseException as exc:  # handed to the thread that waits for it
            self.error = exc
        finally:
            self.state = None

    def result(self) -> None:
        if self.error is not None:
            raise self.error


class Pipeline:
    """Runs dynslam on one sequence into one run folder."""

    def __init__(self, cfg: DynSlamConfig, sequence: TumSequence, out_dir: str, save_masks: bool = False,
                 progress: bool = False):
        # Automatic values decided here (keyframes.reuse=auto follows loops.enabled), so that
        # config.yaml and the checkpoints say what ran; an old checkpoint may decide them (resume).
        self.cfg = resolve_config(cfg)
        self._reuse_auto = cfg.keyframes.reuse == "auto"
        self.seq = sequence
        self.out = os.path.abspath(out_dir)
        self.save_masks = save_masks
        self.progress = progress
        self.cam = sequence.intrinsics
        self.timer = StageTimer()
        self.records: list[FrameResult] = []
        self.warnings: list[str] = []
        self.loop_log: dict = {"accepted": [], "rejected": []}
        self.keyframe_times: dict[int, float] = {}
        self.keyframe_poses: dict[int, np.ndarray] = {}
        self.next_index = 0
        self.reuse_count = 0  # frames that switched to an earlier keyframe instead of making one
        self.elapsed_s = 0.0
        self._kf_jobs: deque = deque()  # pending keyframe jobs, oldest first
        self._kf_executor = None
        self._job_failed = False
        self._checkpoints = CheckpointStore(os.path.join(self.out, "checkpoint"))
        self._checkpoint_writer: _CheckpointWriter | None = None  # the checkpoint being written, if any
        self._checkpointed = 0  # next_index of the last checkpoint on disk (where a resume starts)
        self._refine_cache = BoundedCache(6)  # keyframe id -> prepared images, for loop refinement
        self._handed, self._handed_rows = np.zeros((0, 4, 4)), {}  # poses last handed on (_changed_poses)
        self._gt = None
        self.ate_result = None
        self.store_stats: dict = {}  # keyframe image stores at the end: name -> (memory, disk bytes, entries)
        self._smoothed = None  # (Trajectory, SmoothResult) once smoothing ran at the end (smoothing.enabled)
        self.thread_times: dict = {}  # thread -> usage_between over the loop (wall, cpu, runqueue, blocked s)
        # process_clock() readings of this process's phases, in order (run_sequence adds the
        # start-up's); timings.json "process" holds the split (process_phases).
        self.process_marks: dict = {}
        configure_threads(cfg.run.threads)
        self._build_stages()
        self._ahead = _PrepareAhead(self.tracker, cfg, self.cam)
        # Loop refinement (keyframe thread) prepares with an odometry object of its own: the same
        # config gives the same result, and the tracker's cache of the frame being tracked stays.
        odo = getattr(self.tracker, "odometry", None)
        if odo is not None and cfg.odometry.method == "dvo":
            from dynslam.odometry import make_odometry

            odo = make_odometry(cfg.odometry, self.cam, (cfg.input.min_depth, cfg.input.max_depth))
        self._refine_odometry = odo

    # ---- stages -------------------------------------------------------------------------------

    def _build_stages(self) -> None:
        cfg = self.cfg
        gt_T0 = None
        if cfg.run.initial_pose == "groundtruth" or cfg.odometry.method == "groundtruth":
            gt = self.seq.groundtruth_at()
            if gt is None:
                raise InputError(os.path.join(self.seq.folder, "groundtruth.txt"),
                                 "not found (needed by run.initial_pose=groundtruth or odometry.method=groundtruth)")
            self._gt = gt
            gt_T0 = gt[0][0] if gt[1][0] else None
            if gt_T0 is None:
                raise InputError(os.path.join(self.seq.folder, "groundtruth.txt"),
                                 "has no pose at the first frame's timestamp")
        T0 = gt_T0 if cfg.run.initial_pose == "groundtruth" else np.eye(4)
        if cfg.odometry.method == "groundtruth":
            self.tracker = GroundTruthTracker(cfg, self._gt[0], self._gt[1])
        else:
            from dynslam.tracking import Tracker

            self.tracker = Tracker(cfg, self.cam, T_world_first=T0)
        self._keyframe = None  # the tracker's current keyframe (dynslam.types.Keyframe)
        self.masker = None
        if cfg.masking.mode != "none":
            from dynslam.masking import Masker

            self.masker = Masker(cfg, self.cam)
        self.graph = None
        self.loops = None
        if cfg.odometry.method != "groundtruth":
            from dynslam.backend import PoseGraph

            self.graph = PoseGraph(cfg.backend)
            if cfg.loops.enabled:
                from dynslam.loops import LoopDetector

                self.loops = LoopDetector(cfg.loops, self.cam)
        self.map = None
        if cfg.mapping.enabled:
            from dynslam.mapping import StaticMap

            self.map = StaticMap(cfg.mapping, self.cam, (cfg.input.min_depth, cfg.input.max_depth))

    # ---- frames -------------------------------------------------------------------------------

    def _read(self, index: int) -> "_Read":
        """Read frame ``index``, its semantic mask and the frame-only part of its odometry
        preparation (runs in the reader thread, up to ``run.read_ahead`` frames ahead)."""
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            # A frame without any depth reading is not bad input but a tracking problem (sensor
            # blinded, covered): it goes through the tracker and is flagged lost, keeping a pose.
            # Readings outside input.min_depth..max_depth are no readings (0), made so while decoding.
            frame = self.seq.frame(index, allow_empty_depth=True,
                                   depth_range=(self.cfg.input.min_depth, self.cfg.input.max_depth))
        except InputError as exc:
            return _Read(index, error=exc, read_ms=_since(t0, c0))
        out = _Read(index, frame=frame, read_ms=_since(t0, c0))
        if self.masker is not None and self.cfg.masking.mode in ("semantic", "semantic+motion"):
            t1, c1 = time.perf_counter(), time.thread_time()
            out.semantic = self.masker.semantic(frame)
            out.semantic_ms = _since(t1, c1)
        if self._ahead.available:
            t2, c2 = time.perf_counter(), time.thread_time()
            out.prepared = self._ahead.compute(frame)
            out.prepare_ms = _since(t2, c2)
        return out

    # ---- the loop -----------------------------------------------------------------------------

    def run(self, max_frames: int | None = None) -> dict:
        """Process the sequence (from the checkpoint, if resumed) and write every output."""
        n = len(self.seq) if max_frames is None else min(len(self.seq), max_frames)
        if self.next_index > n:
            # A resumed checkpoint beyond the frames asked for would "complete" the run at the
            # frames already done, not at n (the CLI checks run.json too, but a killed run's says
            # only "running"): refuse, and leave the run folder as it is.
            raise ConfigError(f"--max-frames {max_frames}: the run in {self.out} has already processed "
                              f"{self.next_index} frames (its checkpoint); expected at least {self.next_index}")
        write_text(os.path.join(self.out, "config.yaml"), dump_config(self.cfg))
        write_marker(self.out, "running", sequence=os.path.abspath(self.seq.folder), frames=n)
        bar = self._progress_bar(n)
        self.process_marks["run"] = process_clock()
        start = time.perf_counter() - self.elapsed_s
        nice = self.cfg.run.worker_nice
        started = {"main": thread_usage()}  # each thread's clocks when it starts (see thread_usage)
        process_start = time.process_time()
        executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dynslam-read",
                                      initializer=_worker_start, initargs=(nice, started, "reader"))
        self._kf_executor = (ThreadPoolExecutor(max_workers=1, thread_name_prefix="dynslam-keyframes",
                                                initializer=_worker_start, initargs=(nice, started, "keyframes"))
                             if self.cfg.run.async_keyframes else None)
        # The reader works up to run.read_ahead frames ahead, so a burst on the main thread or a
        # keyframe job that takes the reader's core for a while does not leave tracking waiting.
        reads: deque = deque()
        ahead = max(1, int(self.cfg.run.read_ahead))
        to_read = self.next_index

        def top_up() -> None:
            nonlocal to_read
            while len(reads) < ahead and to_read < n:
                reads.append(executor.submit(self._read, to_read))
                to_read += 1

        with _CtrlC() as ctrl_c:
            try:
                top_up()
                while reads:
                    with _Clock(self.timer, "read_wait"):  # tracking waiting for the reader thread
                        got = reads.popleft().result()
                    top_up()
                    t_frame, c_frame = time.perf_counter(), time.thread_time()
                    self.timer.add("read", *got.read_ms)
                    if got.semantic_ms is not None:
                        self.timer.add("detect+semantic_mask", *got.semantic_ms)
                    if got.prepare_ms is not None:
                        self.timer.add("prepare_ahead", *got.prepare_ms)
                    if got.error is not None:
                        self._skip(got.index, got.error)
                    else:
                        if got.prepared is not None:
                            self._ahead.install(got.frame, got.prepared)
                        self._process(got.frame, got.semantic)
                    index = got.index
                    del got  # the frame may be freed as soon as the stages let go of it
                    frame_ms = (time.perf_counter() - t_frame) * 1000.0
                    self.timer.add("frame_total", frame_ms, (time.thread_time() - c_frame) * 1000.0)
                    if self.records and self.records[-1].index == index:
                        self.records[-1].ms = frame_ms
                    self.next_index = index + 1
                    self.elapsed_s = time.perf_counter() - start
                    if "first_frame" not in self.process_marks:
                        self.process_marks["first_frame"] = process_clock()
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix_str(self._status_text(), refresh=False)
                    if self.next_index % self.cfg.run.checkpoint_every == 0 and self.next_index < n:
                        self._write_checkpoint()
                    if ctrl_c.requested and reads:
                        raise KeyboardInterrupt
            except BaseException:
                self._stop_after(clean=not ctrl_c.forced, executor=executor)
                raise
            finally:
                if bar is not None:
                    bar.close()
        ended = {"main": thread_usage()}
        if "reader" in started:
            ended["reader"] = executor.submit(thread_usage).result()
        executor.shutdown(wait=True)
        self._sync_keyframe_work()
        if self._kf_executor is not None and "keyframes" in started:
            ended["keyframes"] = self._kf_executor.submit(thread_usage).result()
        self._shutdown_keyframe_thread()
        # Per thread over the loop (this process only, after a resume): CPU, wait for a core, blocked;
        # the process's CPU (all threads) from the loop's start to the last thread's end.
        self.thread_times = {name: usage_between(started[name], ended[name]) for name in ended}
        self.thread_times["process"] = {"wall_s": time.perf_counter() - started["main"]["wall"],
                                        "cpu_s": time.process_time() - process_start}
        self.elapsed_s = time.perf_counter() - start
        self.process_marks["loop"] = process_clock()
        try:
            summary = self._finish(n)
        except BaseException:
            # Ctrl-C or an error in the end-of-run work: the checkpoint is only removed when the
            # finish is done, so the run resumes from it; say so instead of leaving "running".
            try:
                self._await_checkpoint()
            finally:
                write_marker(self.out, "interrupted")
            raise
        write_marker(self.out, "complete", next_frame=self.next_index, summary=summary)
        return summary

    def _stop_after(self, clean: bool, executor) -> None:
        """Leave an interrupted or failed run resumable: finish the keyframe jobs already queued,
        checkpoint what is consistent, mark the run folder ``interrupted``.

        An interruption (Ctrl-C, see _CtrlC; SystemExit) only stops the loop: the frames processed
        so far are kept and the run resumes after them. Not checkpointed (the last checkpoint
        stays): after an error inside a keyframe job (its stages are half-updated), after a
        forced second Ctrl-C (``clean`` False), or when Ctrl-C comes again while saving.
        """
        executor.shutdown(wait=True, cancel_futures=True)
        try:
            deferred = None
            try:
                # Finished but NOT applied: an uninterrupted run takes them back only at their fixed
                # points, so the checkpoint keeps them for the resumed run to apply there too.
                deferred = self._sync_keyframe_work(apply=False)
            except Exception:  # a keyframe job failed half-way: its stages cannot be checkpointed
                self._kf_jobs.clear()
            self._shutdown_keyframe_thread()
            if self.next_index > 0 and clean and not self._job_failed and deferred is not None:
                self._write_checkpoint(deferred=deferred, wait=True)
        except KeyboardInterrupt:
            log.warning("interrupted again while saving: the last checkpoint written is kept")
            for job in self._kf_jobs:
                job.cancel()
            self._kf_jobs.clear()
        finally:
            try:
                self._await_checkpoint()  # a scheduled one still being written: the run resumes from it
            finally:
                # next_frame = where a resume starts: the last checkpoint written, which is the frame
                # in progress after a clean stop, an earlier one when the stop's own checkpoint was
                # not written (a failed keyframe job, a second Ctrl-C, a full disk).
                write_marker(self.out, "interrupted", next_frame=self._checkpointed)

    def _shutdown_keyframe_thread(self) -> None:
        if self._kf_executor is not None:
            self._kf_executor.shutdown(wait=True)
            self._kf_executor = None

    def _status_text(self) -> str:
        # tqdm itself shows frames/s; add what a SLAM user watches.
        return (f"{len(self.keyframe_times)} keyframes ({self.reuse_count} reused), "
                f"{len(self.loop_log['accepted'])} loops")

    def _progress_bar(self, n: int):
        if not self.progress:
            return None
        from tqdm import tqdm

        import shutil

        class _Bar(tqdm):
            # No monitor thread (tqdm's refresher of stalled bars: this one moves every frame): it
            # would outlive the bar, and the finish forks its plots only without other threads.
            monitor_interval = 0

        # A terminal that reports no width (some ptys) would get an empty bar: assume 100 columns.
        width = shutil.get_terminal_size((100, 24)).columns or 100
        return _Bar(total=n, initial=self.next_index, unit="frame", ncols=width, desc="dynslam", mininterval=0.5)

    def _skip(self, index: int, error: DynSlamError) -> None:
        if self.cfg.input.on_bad_frame == "stop":
            raise error
        message = f"skipped frame {index}: {error}"
        log.warning(message)
        self.warnings.append(message)
        self.records.append(FrameResult(index, self.seq.records[index].timestamp, -1, np.eye(4), "skipped"))

    def _process(self, frame, semantic) -> None:
        cfg = self.cfg
        mask = None
        if semantic is not None:
            mask = semantic.mask
        # 2. first estimate against the current keyframe
        with _Clock(self.timer, "odometry"):
            estimate = self.tracker.estimate(frame, mask)
        # 3. model-free motion check, then re-estimate with the moving pixels masked
        motion_mask = None
        if self.masker is not None and cfg.masking.mode in ("motion", "semantic+motion"):
            keyframe = self._keyframe
            if keyframe is not None and estimate.ok:
                with _Clock(self.timer, "motion_check"):
                    motion_mask = self.masker.motion(keyframe.frame, keyframe.mask, frame, estimate.T_ref_cur, mask)
                if motion_mask is not None and motion_mask.any():
                    sem_mask = mask
                    mask = motion_mask if mask is None else (mask | motion_mask)
                    with _Clock(self.timer, "odometry_refine"):
                        estimate = self.tracker.estimate(frame, mask)
                    # 3b. a large new area may be the trace of a first pose the movers (or blur)
                    #     pulled off: the residual test is only as good as its pose, so check
                    #     again with the refined one and use that (off by default: measured
                    #     mixed, BENCHMARKS.md). The masker's second check replaces its first.
                    area = cfg.masking.motion_verify_area * motion_mask.size
                    if estimate.ok and np.count_nonzero(motion_mask) > area:
                        with _Clock(self.timer, "motion_check"):
                            motion_mask = self.masker.motion(keyframe.frame, keyframe.mask, frame,
                                                             estimate.T_ref_cur, sem_mask)
                        mask = motion_mask if sem_mask is None else (sem_mask | motion_mask)
                        with _Clock(self.timer, "odometry_refine"):
                            estimate = self.tracker.estimate(frame, mask)
        # 4. final mask and commit
        if self.masker is not None:
            with _Clock(self.timer, "mask_combine"):
                sem = semantic.mask if semantic is not None else None
                T_guess = self._world_pose_guess(estimate)
                mask = self.masker.combine(frame.index, sem, motion_mask, T_guess, depth=frame.depth)
        with _Clock(self.timer, "commit"):  # keyframe policy, reuse tries, a new keyframe's preparation
            step = self.tracker.commit(frame, mask, estimate)
        status = "lost" if step.lost else ("keyframe" if step.new_keyframe is not None else "ok")
        self.records.append(FrameResult(frame.index, frame.timestamp, step.keyframe_id, step.T_kf_cur, status))
        if self.save_masks:
            out = np.zeros(frame.depth.shape, np.uint8) if mask is None else (mask.astype(np.uint8) * 255)
            write_png(os.path.join(self.out, "masks", frame.name + ".png"), out)
        # 5. keyframe work: graph, loops, map
        if step.reuse_log:
            self.loop_log.setdefault("reuse", []).extend(step.reuse_log)
        if step.new_keyframe is not None:
            self._keyframe = step.new_keyframe
            self._on_keyframe(step)
        elif step.reused is not None:
            # A new keyframe was due, but the frame is tracked against an earlier one instead
            # (keyframes.reuse): that keyframe is the reference from now on, nothing new is made.
            self._keyframe = step.reused
            self._on_reuse(step)

    def _world_pose_guess(self, estimate) -> np.ndarray:
        """World pose of the frame being tracked, from the current keyframe (before commit)."""
        if self._keyframe is None:
            return np.eye(4)
        T_world_kf = self.keyframe_poses.get(self._keyframe.id, self._keyframe.T_world_cam)
        return T_world_kf @ estimate.T_ref_cur

    def _on_keyframe(self, step) -> None:
        """Hand a new keyframe to the back end, loop closure and the map.

        That work runs in the keyframe thread while the next frames are tracked. Its result (the
        optimised keyframe poses) is taken back at a fixed point, when the ``run.keyframe_queue``-th
        keyframe after it arrives (or at a checkpoint / the end), never "when it happens to
        finish", so a run gives the same result every time and a resumed run the same as an
        uninterrupted one. Up to that many jobs may wait, so one slow keyframe (a burst of loop
        candidates, a big relinearisation) does not stall tracking at the next keyframe.
        """
        kf = step.new_keyframe
        # Recorded first: the frame's record already names this keyframe, whatever happens next.
        self.keyframe_times[kf.id] = kf.timestamp
        self.keyframe_poses[kf.id] = kf.T_world_cam
        if self._kf_executor is None:
            self._apply_poses(self._keyframe_job(step))
            return
        with _Clock(self.timer, "keyframe_wait"):  # tracking waiting for the keyframe thread
            self._sync_keyframe_work(keep=self.cfg.run.keyframe_queue - 1)
        self._kf_jobs.append(self._kf_executor.submit(self._keyframe_job, step))

    def _on_reuse(self, step) -> None:
        """Hand the back end the constraint of a keyframe reuse (the previous keyframe to the reused
        one, through the frame: it closes a cycle, so it goes behind the robust loop kernel).

        Queued like a keyframe job, and its poses are taken back at the same kind of fixed point,
        so runs stay deterministic and ``--resume`` exact.
        """
        self.reuse_count += 1
        if self._kf_executor is None:
            self._apply_poses(self._reuse_job(step))
            return
        with _Clock(self.timer, "keyframe_wait"):
            self._sync_keyframe_work(keep=self.cfg.run.keyframe_queue - 1)
        self._kf_jobs.append(self._kf_executor.submit(self._reuse_job, step))

    def _reuse_job(self, step) -> dict:
        """Back end (and the stages that follow its poses) for one keyframe reuse."""
        poses = {}
        if self.graph is not None:
            with _Clock(self.timer, "backend"):
                self.graph.add_loop(step.reuse_edge)
            poses = self._optimise()
        if self.map is not None and poses:
            with _Clock(self.timer, "mapping"):
                self.map.update_poses(poses)
        return poses

    def _sync_keyframe_work(self, keep: int = 0, apply: bool = True) -> list:
        """Wait for the oldest pending keyframe jobs, in order, until ``keep`` are left, applying
        their optimised poses (``apply`` False: returning them, in order, unapplied)."""
        results = []
        while len(self._kf_jobs) > keep:
            job = self._kf_jobs[0]
            try:
                poses = job.result()
            except BaseException as exc:
                if not (job.done() and not job.cancelled() and job.exception() is exc):
                    raise  # the WAIT was interrupted (Ctrl-C): the job runs on and stays queued
                self._kf_jobs.popleft()
                self._job_failed = True  # the stages may be half-updated: no checkpoint of them
                for later in self._kf_jobs:  # they would run on the half-updated stages
                    later.cancel()
                self._kf_jobs.clear()
                raise
            self._kf_jobs.popleft()
            if apply:
                self._apply_poses(poses)
            else:
                results.append(poses)
        return results

    def _apply_poses(self, poses: dict) -> None:
        self.keyframe_poses.update(poses)
        if self.graph is not None:
            self.tracker.set_keyframe_poses(poses)

    def _keyframe_job(self, step) -> dict:
        """Pose graph, loops and map for one keyframe; returns {id: optimised T_world_kf}."""
        from dataclasses import replace

        kf = step.new_keyframe
        poses = {kf.id: kf.T_world_cam}
        if self.graph is not None:
            edge = step.edge
            if step.edge_ref is not None:  # keyframes.symmetric_edges: the edge aligned both ways
                with _Clock(self.timer, "local_constraints"):
                    edge = self.tracker.symmetric_edge(step)
            with _Clock(self.timer, "backend"):
                if edge is None:
                    self.graph.add_keyframe(kf.id, kf.T_world_cam)
                else:
                    self.graph.add_keyframe(kf.id, kf.T_world_cam, prev_id=edge.prev_id,
                                            T_prev_cur=edge.T_prev_new, information=edge.information,
                                            measured=edge.reliable)
            if step.local_refs:
                # Kerl et al. (IROS 2013): the new keyframe is also aligned densely to a few earlier
                # keyframes; the verified alignments join the graph like loops (robust kernel).
                with _Clock(self.timer, "local_constraints"):
                    local = self.tracker.local_constraints(step)
                for constraint in local.accepted:
                    self.graph.add_loop(constraint)
                self.loop_log.setdefault("local", []).extend(local.log)
            if self.loops is not None and edge is not None and not edge.reliable:
                # Started after tracking was lost: its edge says only "somewhere near". Look it up
                # among ALL earlier keyframes (loop detection skips the recent ones, which are the
                # likeliest match after a short loss) and tie it back with a verified constraint.
                with _Clock(self.timer, "relocalise"):
                    self._relocalise(kf)
            if self.loops is not None:
                self._seed_refine(step)
                with _Clock(self.timer, "loops"):
                    result = self.loops.add_keyframe(kf, refine=self._refine)
                self._take_loops(result)
            poses = self._optimise()
        if self.map is not None:
            with _Clock(self.timer, "mapping"):
                self.map.add_keyframe(replace(kf, T_world_cam=poses[kf.id]))
                if self.graph is not None:
                    self.map.update_poses(poses)
        return poses

    def _take_loops(self, result) -> None:
        """The loop detector's accepted loops into the pose graph, and its decisions into loops.json."""
        for loop in result.accepted:
            self.graph.add_loop(loop)
        self.loop_log["accepted"].extend(result.accepted_dicts())
        self.loop_log["rejected"].extend(result.rejected_dicts())

    def _optimise(self) -> dict:
        """Update the pose graph with what was added; hand the poses that changed to the loop
        detector and return them."""
        with _Clock(self.timer, "backend"):
            poses = self._changed_poses(self.graph.update())
        if self.loops is not None:
            self.loops.update_poses(poses)
        return poses

    def _changed_poses(self, poses: dict) -> dict:
        """The poses of ``poses`` that differ from the last ones handed on (or are new).

        The back end returns every keyframe's pose after each update, but iSAM2 changes only some
        (Kaess et al., IJRR 2012: partial relinearisation and back-substitution). Handing on only
        the changed ones gives the stages the same state at a cost that does not grow with the
        number of keyframes (the tracker, the loop detector and the map each check every pose
        they are given). Runs in the keyframe thread.
        """
        if not poses:
            return poses
        ids = list(poses)
        new = np.stack([np.asarray(poses[k], np.float64) for k in ids])
        rows = np.array([self._handed_rows.get(k, -1) for k in ids])
        known = rows >= 0
        changed = ~known
        if known.any():
            changed[known] = np.any(new[known] != self._handed[rows[known]], axis=(1, 2))
        self._handed, self._handed_rows = new, {k: r for r, k in enumerate(ids)}
        return {k: poses[k] for k, c in zip(ids, changed) if c}

    def _relocalise(self, kf) -> None:
        from dynslam.types import LoopConstraint

        found = self.loops.query(kf.frame, kf.mask)
        if found is None:
            self.loop_log.setdefault("relocalised", []).append({"keyframe": kf.id, "found": False})
            return
        # A RANSAC pose from >= loops.min_inliers 3-D matches: about 2 cm and 2 deg.
        rot, trans = 1.0 / np.radians(2.0) ** 2, 1.0 / 0.02 ** 2
        info = np.diag([rot, rot, rot, trans, trans, trans])
        loop = LoopConstraint(found.keyframe_id, kf.id, found.T_kf_cur, info, found.inliers,
                              self.keyframe_times.get(found.keyframe_id, 0.0), kf.timestamp)
        self.graph.add_loop(loop)
        self.loop_log.setdefault("relocalised", []).append(
            {"keyframe": kf.id, "found": True, "against": found.keyframe_id, "inliers": found.inliers})

    def _refine(self, kf_i, kf_j, T_i_j):
        """Dense alignment of keyframe j to keyframe i for loop verification (T_ref_cur = T_i_j).

        Preparations (pyramids, pixel selection) are cached: all candidates of a new keyframe share
        its own, and on a revisit the same old keyframes are candidates again and again.
        """
        return self._refine_odometry.track(self._prepared(kf_i), self._prepared(kf_j), T_i_j)

    def _seed_refine(self, step) -> None:
        """The tracker's preparation of the new keyframe into the refinement's cache, when it is
        the one ``_prepared`` would make: the same frame and mask (the Keyframe keeps the mask it
        was started with), no depth-to-colour offset (refinement prepares without one) and the
        same odometry config. The loop detector hands the refinement the new keyframe's own
        object (``LoopDetector._unpacked``), so every candidate of it then skips ~7 ms of
        preparation at 640x480; the result is the same (a preparation depends only on those)."""
        prepared = step.prepared
        if (prepared is None or prepared.T_color_depth is not None or self._refine_odometry is None
                or getattr(self.tracker, "odometry", None) is None
                or self.tracker.odometry.cfg != self._refine_odometry.cfg
                or getattr(self.tracker.odometry, "depth_range", None) != getattr(self._refine_odometry, "depth_range", None)
                or prepared.method != self._refine_odometry.method
                or prepared.index != step.new_keyframe.frame.index):
            return
        self._refine_cache.get(step.new_keyframe.id, lambda: prepared)

    def _prepared(self, kf):
        """Odometry preparation of a keyframe, from a small cache."""
        return self._refine_cache.get(kf.id, lambda: self._refine_odometry.prepare(kf.frame, kf.mask))

    # ---- outputs ------------------------------------------------------------------------------

    def trajectory(self) -> Trajectory:
        """The run's trajectory: after the end-of-run smoothing (smoothing.enabled) the smoothed
        one, else (and during the run) ``raw_trajectory()``."""
        if self._smoothed is not None:
            return self._smoothed[0]
        return self.raw_trajectory()

    def raw_trajectory(self) -> Trajectory:
        """One pose per processed (not skipped) frame: optimised keyframe pose @ T_kf_cur.

        Frames where tracking was lost have no measurement of their own; once tracking is back,
        their poses are interpolated in time (linear + SLERP) between the last pose before and
        the first pose after the gap, which is closer to the truth than holding the last pose.
        frames.csv keeps them flagged ``lost``.
        """
        from dynslam.geometry import interpolate_poses

        kept = [r for r in self.records if r.keyframe_id >= 0]
        times = np.array([r.timestamp for r in kept])
        poses = np.array([self.keyframe_poses[r.keyframe_id] @ r.T_kf_cur for r in kept]).reshape(-1, 4, 4)
        lost = np.array([r.status == "lost" for r in kept], dtype=bool)
        if lost.any() and (~lost).sum() >= 2:
            good = np.flatnonzero(~lost)
            inside = lost & (np.arange(len(kept)) > good[0]) & (np.arange(len(kept)) < good[-1])
            if inside.any():
                filled, ok = interpolate_poses(times[good], poses[good], times[inside])
                idx = np.flatnonzero(inside)
                poses[idx[ok]] = filled[ok]
        return Trajectory(times, poses, "dynslam")

    def keyframe_trajectory(self) -> Trajectory:
        ids = sorted(self.keyframe_times)
        return Trajectory(np.array([self.keyframe_times[i] for i in ids]),
                          np.array([self.keyframe_poses[i] for i in ids]).reshape(-1, 4, 4), "keyframes")

    def _smooth(self):
        """(Trajectory, SmoothResult) of dynslam.smoothing over the whole run, or None."""
        from dynslam.smoothing import smooth_run

        frames = [r.index for r in self.records if r.keyframe_id >= 0]
        kf_poses, kf_frames, meas = self._smoothing_inputs()
        traj, result = smooth_run(self.raw_trajectory(), frames, kf_poses, kf_frames, meas, self.cfg.smoothing)
        return None if result is None else (traj, result)

    def _smoothing_inputs(self):
        """(keyframe poses, keyframe frames, measurements) for the smoother.

        After a frame switched to an earlier keyframe (keyframes.reuse), the frames that follow
        are measured against a keyframe made long before, and so are the next switching frame and
        the next new keyframe: measurements that span thousands of frames break the band structure
        the smoother's sparse solve relies on (3,000 frames of a revisited room: 21 s instead of
        0.4; 10,000 frames: minutes and +0.6 GiB). For the smoother, each such stretch of frames
        gets a stand-in keyframe at its first frame s, as if that frame were a keyframe: anchored at
        its optimised pose (reused keyframe pose @ its measurement), and every measurement against
        the reused keyframe from within the stretch (up to the frame that leaves it) is re-expressed
        relative to it (T_s_cur = T_c_s^-1 T_c_cur: a fixed left factor, so the right-perturbation
        information is unchanged). The switching frame's own measurement against the keyframe it
        came from stays its anchor's measurement, like a keyframe's edge.
        """
        import bisect

        kf_poses = dict(self.keyframe_poses)
        kf_frames = self.tracker.keyframe_frames()
        meas = self.tracker.measurements()
        if not self.reuse_count or len(meas.frame_index) == 0:
            return kf_poses, kf_frames, meas
        from dynslam.geometry import inverse
        from dynslam.tracking import FrameMeasurements

        # Stretches: maximal runs of processed frames with the same keyframe that do not start at
        # that keyframe's own frame; per keyframe, their first frames in order.
        starts: dict[int, list] = {}  # keyframe id -> [first frame index, ...]
        stand_in: dict[int, list] = {}  # keyframe id -> [(stand-in id, T_c_s^-1), ...]
        next_id = max(kf_poses) + 1
        prev_kf = None
        for r in self.records:
            if r.keyframe_id < 0 or r.keyframe_id == prev_kf:
                continue
            prev_kf = r.keyframe_id
            if kf_frames.get(r.keyframe_id) == r.index:
                continue
            T_c_s = np.asarray(r.T_kf_cur, np.float64)
            kf_poses[next_id] = self.keyframe_poses[r.keyframe_id] @ T_c_s
            kf_frames[next_id] = r.index
            starts.setdefault(r.keyframe_id, []).append(r.index)
            stand_in.setdefault(r.keyframe_id, []).append((next_id, inverse(T_c_s)))
            next_id += 1
        index, ref = meas.frame_index.copy(), meas.ref_keyframe.copy()
        T = meas.T_ref_cur.copy()
        keep = np.ones(len(index), bool)
        for m in range(len(index)):
            k, f = int(ref[m]), int(index[m])
            if k not in starts:
                continue
            # A frame measured against keyframe k is in k's latest stretch that began at or before
            # it (k's own first run comes before all its stretches).
            pos = bisect.bisect_right(starts[k], f) - 1
            if pos < 0:
                continue
            if starts[k][pos] == f:
                keep[m] = False  # the switching frame against the reused keyframe: its anchor
                continue
            sid, T_inv = stand_in[k][pos]
            ref[m] = sid
            T[m] = T_inv @ T[m]
        return kf_poses, kf_frames, FrameMeasurements(index[keep], ref[keep], T[keep], meas.information[keep])

    def _write_trajectory_files(self) -> None:
        header = f"dynslam trajectory of {self.seq.folder}: T_world_cam per frame"
        write_trajectory(os.path.join(self.out, "trajectory.txt"), self.trajectory(), header)
        if self._smoothed is not None:
            write_trajectory(os.path.join(self.out, "trajectory_raw.txt"), self.raw_trajectory(),
                             header + ", before smoothing")
        write_trajectory(os.path.join(self.out, "keyframes.txt"), self.keyframe_trajectory(),
                         "dynslam keyframes: T_world_cam (optimised)")
        with atomic_open(os.path.join(self.out, "frames.csv")) as fh:
            fh.write("index,timestamp,keyframe_id,status,ms\n")
            for r in self.records:
                fh.write(f"{r.index},{r.timestamp:.6f},{r.keyframe_id},{r.status},{r.ms:.3f}\n")

    def _finish(self, n: int) -> dict:
        if self.loops is not None and self.graph is not None:
            # Loops found from the last keyframes can no longer be confirmed by a later one: the
            # detector decides them with a stricter test against the graph (LoopDetector.finish).
            with _Clock(self.timer, "loops_finish"):
                result = self.loops.finish(self.graph.loop_prediction_chi2)
            self._take_loops(result)
        # First: a long run's memory peaks at its end, before the finish's release (10,000
        # frames: 1.97 GiB ru_maxrss, 1.27 GiB right after the release).
        self._release_for_finish()
        if self.graph is not None:
            # iSAM2 postpones some relinearisation between loops (relinearize_skip): settle it.
            # Its own stage: it runs once, on the main thread (the "backend" stage is the keyframe thread's).
            with _Clock(self.timer, "backend_finish"):
                self._apply_poses(self.graph.finish())
        if self.cfg.smoothing.enabled and self.cfg.odometry.method != "groundtruth":
            with _Clock(self.timer, "smoothing"):
                self._smoothed = self._smooth()
        self._write_trajectory_files()
        write_json(os.path.join(self.out, "loops.json"), self.loop_log)
        processed = sum(1 for r in self.records if r.keyframe_id >= 0)
        timings = {"stages": None, "frames": len(self.records), "processed_frames": processed,
                   "wall_s": self.elapsed_s, "fps": len(self.records) / max(self.elapsed_s, 1e-9),
                   "threads": self.thread_times}
        summary = {
            "frames": len(self.records), "processed": processed,
            "skipped": sum(1 for r in self.records if r.status == "skipped"),
            "lost": sum(1 for r in self.records if r.status == "lost"),
            "keyframes": len(self.keyframe_times), "loops": len(self.loop_log["accepted"]),
            "keyframe_reuses": self.reuse_count,
            "fps": timings["fps"],
        }
        metrics = self._metrics()
        summary["warnings"] = self.warnings[:50]  # after the metrics: they may add "no metrics: ..."
        if metrics is not None:
            write_json(os.path.join(self.out, "metrics.json"), metrics)
            summary["ate_rmse"] = metrics["ate"]["rmse"]
            summary["rpe_trans_rmse"] = metrics["rpe"]["trans_rmse"]
        from dynslam.report import start_plots, write_report

        # The report's plots (matplotlib, ~0.9 s of CPU) are drawn by a child process on the
        # other core while this one extracts and writes the map (Open3D, ~1.1 s); both hold
        # the GIL, so threads would not overlap. Inline where a child cannot be forked.
        self._await_checkpoint()  # no other thread of ours left running when it forks
        plots = start_plots(self)
        try:
            if self.map is not None:
                with _Clock(self.timer, "mapping_finalize"):
                    self.map.update_poses(self.keyframe_poses)
                    self.map.finalize()
                    self.map.save(self.out)
            if self.graph is not None and hasattr(self.graph, "save_g2o"):
                self.graph.save_g2o(os.path.join(self.out, "pose_graph.g2o"))
            if self.map is not None:
                summary["map"] = self.map.stats()
            with _Clock(self.timer, "report"):
                write_report(self, summary, metrics, plots=plots)
        finally:
            if plots is not None:
                plots.cancel()  # after an error or Ctrl-C above: the child is not left behind
        # Last, so that it holds the whole finish: the stages, and the process's phases (start-up,
        # first frame, loop, finish; "before_run_sequence" = interpreter, imports, command line).
        self.process_marks["finish"] = process_clock()
        timings["stages"] = self.timer.summary()
        timings["process"] = process_phases(self.process_marks)
        write_json(os.path.join(self.out, "timings.json"), timings)
        self._remove_checkpoint()
        return summary

    def _release_for_finish(self) -> None:
        """Let go of what the finish does not need before the map is extracted.

        After the last keyframe job, the loop detector (features, word index, its keyframe
        images) and the cached keyframe preparations are dead weight, and the finish (the back
        end's final settle, the map extraction) is where a long run's memory peaks (10,000
        frames: 0.29 GiB above the last frame's). ``store_stats`` keeps the image stores' figures.
        """
        for name, owner, attr in (("loops", self.loops, "_images"), ("mapping", self.map, "_store")):
            store = getattr(owner, attr, None)
            if store is not None:
                self.store_stats[name] = (store.memory_bytes, store.disk_bytes, len(store.memory), len(store.disk))
        self.loops = None
        self._refine_cache.clear()
        gc.collect()
        _return_free_memory()

    def _metrics(self) -> dict | None:
        gt = self.seq.groundtruth
        traj = self.trajectory()
        if gt is None or len(traj) < 3:
            return None
        from dynslam.evaluation import ate, rpe

        try:
            a = ate(gt, traj, align="se3")
            r = rpe(gt, traj, delta=1, delta_unit="frames", align="none")
        except DynSlamError as exc:
            self.warnings.append(f"no metrics: {exc}")
            return None
        self.ate_result = a  # the report plots it
        metrics = {"ate": a.to_dict(), "rpe": r.to_dict(), "align": "se3", "rpe_delta": "1 frame"}
        # Depth in other units than the depth factor (millimetres read at TUM's 5000) scales the
        # whole run and looks like any other run: the ground truth's scale tells. Good runs are
        # within 0.6-1.03 (0.70 on fr1_rpy, where rotation dominates; 1.00 on the synth rooms).
        scale = ate(gt, traj, align="sim3").scale
        if a.pairs >= 20 and not 1 / 3 < scale < 3:
            self.warnings.append(f"the trajectory is {1 / scale:.3g} times the size of the ground truth (Sim(3) "
                                 f"scale {scale:.3g}): is the depth in units of the depth factor "
                                 f"{self.cam.depth_factor:g} (millimetres need input.depth_factor=1000), and the "
                                 "ground truth in metres?")
            log.warning(self.warnings[-1])
        if self._smoothed is not None:  # ate/rpe above are of the smoothed trajectory.txt
            raw = self.raw_trajectory()
            result = self._smoothed[1]
            metrics["smoothing"] = {
                "evaluated": "trajectory.txt (smoothed)", "noise_scale": result.noise_scale,
                "reweighted": result.reweighted, "raw_ate_rmse": ate(gt, raw, align="se3").rmse,
                "raw_rpe_trans_rmse": rpe(gt, raw, delta=1, delta_unit="frames", align="none").trans_rmse}
        return metrics

    # ---- checkpoints --------------------------------------------------------------------------

    def _checkpoint_path(self) -> str:
        return self._checkpoints.state_path

    def _state(self) -> dict:
        return {
            "version": CHECKPOINT_VERSION,
            "sequence": os.path.abspath(self.seq.folder),
            "config": dump_config(self.cfg),
            "next_index": self.next_index,
            "reuse_count": self.reuse_count,
            "elapsed_s": self.elapsed_s,
            "records": pack_records(self.records),
            "warnings": self.warnings,
            "loop_log": self.loop_log,
            "keyframe_times": self.keyframe_times,
            "keyframe_poses": self.keyframe_poses,
            "keyframe": self._keyframe,
            "timer": self.timer.samples,
            "timer_cpu": self.timer.cpu,
            **{name: (stage.state_dict() if stage is not None else None) for name, stage in self._stages().items()},
        }

    def _stages(self) -> dict:
        """The stateful stages, by checkpoint key."""
        return {"tracker": self.tracker, "masker": self.masker, "graph": self.graph, "loops": self.loops,
                "map": self.map}

    def _write_checkpoint(self, deferred: list | None = None, wait: bool = False) -> None:
        """Checkpoint after the keyframe jobs: at the scheduled points their poses are applied
        first (uninterrupted and resumed runs both do that there); after an interruption between
        them, ``deferred`` are the finished jobs' poses not yet applied, kept for the resumed run.

        The state is copied here, and written (pickled, the new blobs appended, fsync'ed, renamed
        into place) by a thread of its own while the run goes on, unless ``wait``: the fsync
        alone took ~0.3 s of a 0.77 s checkpoint in which both cores idled (people s1, frame
        200). Every later checkpoint, the finish and an interruption wait for it first
        (_await_checkpoint), so the checkpoint on disk is always a complete, consistent one.
        """
        if deferred is None:
            self._sync_keyframe_work()
        with _Clock(self.timer, "checkpoint"):
            self._await_checkpoint()
            # Keyframe images already in an earlier checkpoint are not written again (see
            # dynslam.io.checkpoint), so the cost stays flat over a long run. The copy shares
            # those (bytes are immutable, and so are the stores' SpilledBytes references).
            state = self._state()
            state["deferred_poses"] = list(deferred or [])
            state = copy.deepcopy(state)
            self._write_trajectory_files()
        writer = _CheckpointWriter(self._checkpoints, state, self.timer)
        if wait:
            writer.run()
            writer.result()
            self._checkpointed = writer.frame
        else:
            writer.start()
            self._checkpoint_writer = writer

    def _await_checkpoint(self) -> None:
        """Wait for the checkpoint being written in the background, if any (its error, if it failed)."""
        writer, self._checkpoint_writer = self._checkpoint_writer, None
        if writer is not None:
            writer.join()
            writer.result()
            self._checkpointed = writer.frame

    def _remove_checkpoint(self) -> None:
        self._await_checkpoint()
        self._checkpoints.remove()

    def resume(self) -> None:
        """Load the checkpoint of an interrupted run in this run folder."""
        path = self._checkpoint_path()
        if not os.path.isfile(path):
            raise TrackingError(f"{path}: no checkpoint to resume from (the run stopped before its first "
                                "checkpoint: start it again with --overwrite)")
        try:
            state = self._checkpoints.read()
        except InputError:
            raise  # names the damaged file (blobs.bin)
        except Exception as exc:
            raise InputError(path, f"unreadable checkpoint ({exc.__class__.__name__}; expected one written by "
                                   "dynslam run: start again with --overwrite)") from None
        if state.get("version") != CHECKPOINT_VERSION:
            raise InputError(path, f"checkpoint version {state.get('version')} (expected {CHECKPOINT_VERSION})")
        if state["config"] != dump_config(self.cfg) and self._reuse_auto:
            # Written before keyframes.reuse followed loops.enabled (reuse was on in every run):
            # continue it as it ran. The tracker shares self.cfg, so it sees the value.
            other = resolve_config(self.cfg)
            other.keyframes.reuse = not other.keyframes.reuse
            if state["config"] == dump_config(other):
                self.cfg.keyframes.reuse = other.keyframes.reuse
        if state["config"] != dump_config(self.cfg):
            raise InputError(path, "the checkpoint was written with another config (resume with the same "
                                   "--config/--set as the interrupted run)")
        if state["sequence"] != os.path.abspath(self.seq.folder):
            raise InputError(path, f"the checkpoint belongs to sequence {state['sequence']}")
        self._check_same_frames(state["records"], state["next_index"])
        self.next_index = self._checkpointed = state["next_index"]
        self.reuse_count = state.get("reuse_count", 0)
        self.elapsed_s = state["elapsed_s"]
        self.records = unpack_records(state["records"])
        self.warnings = state["warnings"]
        self.loop_log = state["loop_log"]
        self.keyframe_times = state["keyframe_times"]
        self.keyframe_poses = state["keyframe_poses"]
        self._keyframe = state["keyframe"]
        self.timer.samples = state["timer"]
        self.timer.cpu = state.get("timer_cpu", {})
        for name, stage in self._stages().items():
            if stage is not None:
                stage.load_state_dict(state[name])
        # Keyframe jobs that had finished when the run was interrupted, not yet applied: they
        # are taken back at the same points as in an uninterrupted run.
        from concurrent.futures import Future

        for poses in state.get("deferred_poses", []):
            done = Future()
            done.set_result(poses)
            self._kf_jobs.append(done)
        del state
        self._checkpoints.release_unreferenced()

    def _check_same_frames(self, done: dict, next_index: int) -> None:
        """The frames a checkpoint has processed must still be the sequence's first frames (an
        edited rgb.txt would shift every later index and the run would go on with other frames);
        frames added after them are fine (a recording that grew)."""
        frames = len(self.seq)
        where = f"the interrupted run in {self.out} has already processed {next_index}"
        advice = f"expected the same first {next_index} frames; start again with --overwrite"
        if frames < next_index:
            raise InputError(self.seq.folder, f"now has {frames} frames, but {where} (its checkpoint): the "
                                              f"sequence changed since ({advice})")
        for i, t in zip(done["index"].tolist(), done["timestamp"].tolist()):
            now = self.seq.records[i].timestamp
            if now != t:
                raise InputError(self.seq.folder, f"frame {i} is now at {now:.6f} s, but {where} frames and "
                                                  f"had it at {t:.6f} s: the sequence changed since ({advice})")


def run_sequence(sequence_path: str, out_dir: str, cfg: DynSlamConfig, max_frames: int | None = None,
                 save_masks: bool = False, resume: bool = False, progress: bool = False,
                 overwrite: bool = False) -> dict:
    """Library entry point of `dynslam run`: check the input, prepare the folder, (resume,) run.

    The sequence is opened and checked, and the stages built, BEFORE the run folder is touched,
    so bad input leaves no empty or half-made run folder behind and --overwrite loses nothing.
    """
    from dynslam.io.run_folder import prepare_run_folder, release_run_folder
    from dynslam.io.tum import validate_sequence

    marks = {"run_sequence": process_clock()}
    seq = open_sequence(sequence_path, cfg)
    # Fail in a second, not after an hour: list files, files present, first frame's sizes, ground truth.
    check = validate_sequence(seq, check_images="first", on_bad_frame=cfg.input.on_bad_frame,
                              depth_range=(cfg.input.min_depth, cfg.input.max_depth))
    # The stages are built (detector model, ground truth they need) before the folder is touched,
    # so that --overwrite never deletes an earlier run for a run that cannot start.
    marks["validate"] = process_clock()
    pipeline = Pipeline(cfg, seq, out_dir, save_masks=save_masks, progress=progress)
    marks["build_stages"] = process_clock()
    pipeline.process_marks = marks
    prepare_run_folder(out_dir, overwrite=overwrite, resume=resume, input_folder=seq.folder)  # locks it
    try:
        return _run_prepared(pipeline, check, resume, max_frames)
    finally:
        release_run_folder(out_dir)


def _run_prepared(pipeline: "Pipeline", check, resume: bool, max_frames: int | None) -> dict:
    for text in check.warnings:
        log.warning(text)
    skipped = [e for e in check.bad_frames if e.kind != "empty_depth"]
    blank = [e for e in check.bad_frames if e.kind == "empty_depth"]  # tracked as lost, not skipped
    if skipped:
        log.warning(f"{len(skipped)} frame(s) have missing or unreadable files and will be skipped "
                    f"(first: {skipped[0]})")
    if blank:
        log.warning(f"{len(blank)} frame(s) checked have no depth reading and will be tracked as lost "
                    f"(first: {blank[0]})")
    pipeline.warnings.extend(check.warnings)  # also in report.md and run.json, not on stderr only
    if resume:
        pipeline.resume()
    return pipeline.run(max_frames=max_frames)


class GroundTruthTracker:
    """odometry.method = groundtruth: poses from the sequence's ground truth, same keyframe policy.

    Lets mapping (and masking) be judged on their own, with the tracker's interface.
    """

    def __init__(self, cfg: DynSlamConfig, poses: np.ndarray, valid: np.ndarray):
        from dynslam.keyframes import KeyframePolicy

        self.policy = KeyframePolicy(cfg.keyframes)
        self.odometry = None
        self._poses, self._valid = poses, valid
        self._kf_poses: dict[int, np.ndarray] = {}
        self._kf_id = -1
        self._frames_since = 0

    def estimate(self, frame, mask=None):
        from dynslam.types import OdometryEstimate

        if not self._valid[frame.index]:
            return OdometryEstimate(np.eye(4), np.zeros((6, 6)), ok=False, converged=False,
                                    reason="no ground-truth pose at this frame's timestamp")
        if self._kf_id < 0:
            return OdometryEstimate(np.eye(4), np.eye(6), ok=True)
        from dynslam.geometry import inverse

        T = inverse(self._kf_poses[self._kf_id]) @ self._poses[frame.index]
        return OdometryEstimate(T, np.eye(6) * 1e6, ok=True)

    def commit(self, frame, mask, estimate):
        from dynslam.keyframes import KeyframeEdge
        from dynslam.tracking import TrackStep
        from dynslam.types import Keyframe

        T_world = self._poses[frame.index]
        if not estimate.ok:
            T_kf = np.eye(4) if self._kf_id < 0 else estimate.T_ref_cur
            return TrackStep(frame.index, frame.timestamp, T_world, T_kf, self._kf_id, None, None, True, estimate)
        self._frames_since += 1
        new = self._kf_id < 0 or bool(self.policy.decide(estimate.T_ref_cur, estimate, self._frames_since))
        if not new:
            return TrackStep(frame.index, frame.timestamp, T_world.copy(), estimate.T_ref_cur.copy(), self._kf_id,
                             None, None, False, estimate)
        prev = self._kf_id
        self._kf_id += 1
        self._frames_since = 0
        self._kf_poses[self._kf_id] = T_world.copy()
        kf = Keyframe(self._kf_id, frame.index, frame.timestamp, frame, T_world.copy(), mask)
        edge = None if prev < 0 else KeyframeEdge(prev, self._kf_id, estimate.T_ref_cur.copy(), estimate.information)
        return TrackStep(frame.index, frame.timestamp, T_world.copy(), np.eye(4), self._kf_id, kf, edge, False,
                         estimate)

    def set_keyframe_poses(self, poses) -> None:  # ground truth is not corrected
        pass

    def state_dict(self) -> dict:
        return {"kf_poses": dict(self._kf_poses), "kf_id": self._kf_id, "frames_since": self._frames_since}

    def load_state_dict(self, state: dict) -> None:
        self._kf_poses = dict(state["kf_poses"])
        self._kf_id = int(state["kf_id"])
        self._frames_since = int(state["frames_since"])
