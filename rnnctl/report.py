"""``python -m rnnctl.report DIR``: the sweep report (rnnctl.experiments.report)."""
import sys

from .experiments.report import main

if __name__ == "__main__":
    sys.exit(main())
