import sys

from trajbench.cli import main

sys.exit(main())
