"""Thin entry point, same as the ``gv-evaluate`` console script: ``python evaluate.py --data crops/``."""

import sys

from greenhouse_vision.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
