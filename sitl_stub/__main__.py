import sys

from sitl_stub.cli import main

sys.exit(main())
