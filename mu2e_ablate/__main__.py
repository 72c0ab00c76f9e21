"""``python -m mu2e_ablate``: see ``mu2e_ablate.cli``."""

from mu2e_ablate.cli import main

raise SystemExit(main())
