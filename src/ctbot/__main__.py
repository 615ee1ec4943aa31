import sys

from ctbot.cli import main

sys.exit(main())
