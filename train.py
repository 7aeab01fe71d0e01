"""Thin entry point, same as the ``gv-train`` console script: ``python train.py --config volume/pointnet2``."""

import sys

from greenhouse_vision.train import main

if __name__ == "__main__":
    sys.exit(main())
