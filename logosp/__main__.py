import sys

from logosp.cli import main

sys.exit(main())
