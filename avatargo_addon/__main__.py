"""``python -m avatargo_addon ...`` is the ``avatargo`` command."""
import sys

from .cli import main

sys.exit(main())
