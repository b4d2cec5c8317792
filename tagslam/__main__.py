import sys

from tagslam.cli.main import main

sys.exit(main())
