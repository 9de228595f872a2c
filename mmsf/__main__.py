import sys

from mmsf.cli import main

sys.exit(main())
