import sys

from morphcomp.cli import main

sys.exit(main())
