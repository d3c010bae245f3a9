import sys

from hcap.cli import main

sys.exit(main())
