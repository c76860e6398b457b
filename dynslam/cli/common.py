"""Small helpers shared by the CLI commands (printing only happens in the CLI)."""

from __future__ import annotations

import logging
import os
import sys


def setup_logging(quiet: bool = False) -> None:
    """Warnings of the library go to stderr as 'dynslam: warning: ...' lines."""
    logger = logging.getLogger("dynslam")
    if not logger.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("dynslam: %(levelname)s: %(message)s"))
        logger.addHandler(handler)
    logger.setLevel(logging.ERROR if quiet else logging.WARNING)
    logger.propagate = False


def print_summary(out_dir: str, summary: dict) -> None:
    print(f"run folder: {os.path.abspath(out_dir)}")
    line = (f"frames {summary['frames']} (skipped {summary['skipped']}, lost {summary['lost']}), "
            f"keyframes {summary['keyframes']}, loops {summary['loops']}, {summary['fps']:.1f} frames/s")
    print(line)
    if "ate_rmse" in summary:
        print(f"ATE RMSE {summary['ate_rmse']:.4f} m (SE(3)-aligned), RPE {summary['rpe_trans_rmse']:.4f} m/frame")
    print(f"report: {os.path.join(os.path.abspath(out_dir), 'report.md')}")
