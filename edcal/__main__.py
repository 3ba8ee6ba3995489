import sys

from edcal.cli import main

sys.exit(main())
