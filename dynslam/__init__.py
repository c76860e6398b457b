"""dynslam: RGB-D SLAM for scenes where people and objects move.

The pipeline (one module per stage): io -> detection -> masking -> odometry -> keyframes
-> loops -> backend -> mapping, with evaluation and synth beside it. See README.md.
"""

__version__ = "0.1.0"
