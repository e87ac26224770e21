import sys

from controller_node.cli import main

sys.exit(main())
