"""`python -m r2live_ti.apps.mapper` is `r2live-mapper`."""
import sys

from .cli import entry

sys.exit(entry())
