import sys

from codgs_warp.cli import main

sys.exit(main())
