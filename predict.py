"""Thin entry point, same as the ``gv-predict`` console script: ``python predict.py --model M SOURCE``."""

import sys

from greenhouse_vision.predict import main

if __name__ == "__main__":
    sys.exit(main())
