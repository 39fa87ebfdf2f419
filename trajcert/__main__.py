"""``python -m trajcert`` runs the command line."""

import sys

from trajcert.cli import main

sys.exit(main())
