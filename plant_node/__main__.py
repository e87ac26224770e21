import sys

from plant_node.cli import main

sys.exit(main())
