import sys

from ninode_ros.cli import main

sys.exit(main())
