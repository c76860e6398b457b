"""Reading and writing: TUM/Bonn sequences, TUM trajectories, atomic output files."""

from dynslam.io.tum import (  # noqa: F401
    INTRINSICS_PRESETS,
    TumSequence,
    associate,
    read_file_list,
    read_trajectory,
    write_trajectory,
)
