"""Choices and defaults of the evaluation, in one place (no numpy: the CLI reads them for --help)."""

#: Association tolerance (s) of the TUM benchmark tools; evo's own default is 0.01 s.
DEFAULT_MAX_DIFF = 0.02
#: Alignment of the estimate to the ground truth before measuring (Umeyama 1991).
ALIGN_CHOICES = ("se3", "sim3", "none")
#: Units of the RPE delta.
DELTA_UNITS = ("frames", "seconds")
#: Planes of the top-down trajectory plot, as (horizontal, vertical) axis indices.
PLANES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
