"""``python -m hanim_tools ...`` runs hanim-rebase."""

import sys

from .cli import rebase_main

if __name__ == "__main__":
    sys.exit(rebase_main())
