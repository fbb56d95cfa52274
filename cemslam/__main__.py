"""``python -m cemslam ...`` (also under ``torchrun -m cemslam train ...``): the `cemslam.cli` entry point."""

import sys

from cemslam.cli import main

if __name__ == "__main__":
    sys.exit(main())
