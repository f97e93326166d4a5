"""``python -m selfgeom`` runs the CLI."""

import sys

from selfgeom.cli import main

sys.exit(main())
