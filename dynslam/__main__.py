import sys

from dynslam.cli import main

sys.exit(main())
