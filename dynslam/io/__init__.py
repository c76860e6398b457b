"""Reading and writing: TUM/Bonn sequences, TUM trajectories, atomic output files."""

from dynslam.io.tum import (  # noqa: F401
    INTRINSICS_PRESETS,
    SequenceCheck,
    TumSequence,
    associate,
    read_file_list,
    read_trajectory,
    validate_sequence,
    write_trajectory,
)
