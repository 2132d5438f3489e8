"""``python -m comat_core.cli``: the ``comat`` command (what ``torchrun -m comat_core.cli train ...`` runs)."""

import sys

from comat_core.cli import main

sys.exit(main())
