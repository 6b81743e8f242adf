"""`python -m vidar`."""

import sys

from vidar.cli import main

if __name__ == "__main__":  # not when a spawned process (idm_beside_video) imports the parent's main module
    sys.exit(main())
