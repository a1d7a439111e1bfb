"""``python -m hanim_tools ...`` runs hanim-rebase."""

import sys

from hanim_tools.cli.rebase import main as rebase_main

if __name__ == "__main__":
    sys.exit(rebase_main())
