import sys

from tofjax.cli import main

sys.exit(main())
