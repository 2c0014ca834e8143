import sys

from morphcomp.cli import entry

sys.exit(entry())
